"""Who dials whom among the processes of a run: the ``mesh`` or the ``sparse`` topology.

``transport.topology`` in the config:

- ``mesh``: every process dials the hub (the supervisor) and Zenoh's gossip links every peer
  to every other one, N + 4 processes in all: about (N + 4)^2 / 2 links. It is what processes
  started by hand, on this machine or others, need: they find the others by gossip.
- ``sparse``: gossip is off and each process dials exactly the processes it exchanges messages
  with (:func:`dials`): the world, its parent under the communicated law, and for the monitor
  every agent (it watches their presence and reports). Each spawned child listens on a port
  that the supervisor picked and reserved from the other runs starting on this machine
  (:func:`reserve_ports`). About 3N links. Every process still dials the hub.
- ``auto`` (the default): ``sparse`` when swarm up spawns every process one agent each,
  ``mesh`` when some are started by hand (``--external``) or agents share processes
  (``run.agents_per_process``: few processes, so few links).

Measured with 64 agents in lockstep (benchmarks/bench_scale.py, medians of 3 rounds; the
README's Scale table has every size): agent RSS 67.1 MB in the mesh and 47.3 MB sparse, 16.4 s
and 7.0 s to the first tick, 52 and 67 ticks/s. Zenoh keeps memory per link, and a mesh gives
every process N + 3 of them.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import stat
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from swarm.bus.endpoints import split_endpoint
from swarm.bus.zenoh_bus import free_ports

Name = tuple[str, int]  # (role, id): ("world", 0), ("agent", 3), ...

#: Dial again after 20 ms, then back off to 200 ms: a process may dial a peer that is still
#: starting (Zenoh's default is 1 s, which would add a second to the start-up).
RETRY = "#retry_period_init_ms=20;retry_period_max_ms=200"


#: With datagrams, an agent's dial of a data peer's tcp/ endpoint: awaited (retried until it
#: links) before the next endpoint is dialed. Zenoh sends what it has over whichever link a
#: peer has, reliable or not, so a udp/ link that came up first would carry the declarations
#: (subscribers, liveliness tokens) as datagrams, and a lost one would never be sent again.
TCP_FIRST = ";exit_on_failure=true"

#: Ports picked by a supervisor are kept from every other supervisor on this machine for this
#: long: its children bind them within their start-up.
RESERVE_S = 300.0
REGISTRY = "ports.json"


def _private(folder: Path) -> bool:
    """Whether ``folder`` is a real folder (not a link) of this user's that no one else can
    write in; a folder of ours with a looser mode is tightened to 0700."""
    try:
        st = os.lstat(folder)
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid():
            return False
        if st.st_mode & 0o022:
            os.chmod(folder, 0o700)
        return True
    except OSError:
        return False


def registry_dir() -> Path | None:
    """Where this user's port registry lives: ``$XDG_RUNTIME_DIR/swarm`` (a folder of the
    user's own, by the XDG specification), else ``swarm-<uid>`` in the temp folder, created
    with mode 0700. None when neither is a private folder of this user's (another user made
    ``/tmp/swarm-<uid>``, say): then ports are picked without the registry."""
    uid = os.getuid()
    candidates = []
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isabs(xdg):
        candidates.append((Path(xdg), Path(xdg) / "swarm"))
    tmp = Path(tempfile.gettempdir())
    candidates.append((tmp, tmp / f"swarm-{uid}"))
    for parent, folder in candidates:
        if parent != tmp and not _private(parent):
            continue  # an XDG_RUNTIME_DIR that is not this user's own: not trusted
        try:
            folder.mkdir(mode=0o700)
        except FileExistsError:
            pass
        except OSError:
            continue
        if _private(folder):
            return folder
    return None


def _aside(path: Path) -> bool:
    """Move a damaged file (or a directory in its place) out of the way, kept for a look;
    whether the name is free now."""
    try:
        os.replace(path, path.with_name(f"{path.name}.damaged-{int(time.time())}-"
                                        f"{os.getpid()}"))
    except FileNotFoundError:
        pass
    except OSError:
        return False
    return True


def _open_lock(path: Path) -> int | None:
    """The lock file's descriptor (created 0600, never through a symbolic link); a directory
    or a link in its place is moved aside first. None if it cannot be had."""
    flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC
    for attempt in range(2):
        try:
            return os.open(path, flags, 0o600)
        except OSError as exc:
            if attempt or exc.errno not in (errno.EISDIR, errno.ELOOP) or not _aside(path):
                return None
    return None


def _read_registry(path: Path) -> dict[int, float]:
    """The reservations in ``path``: {port: time picked}. A missing file is an empty
    registry; anything but a JSON object of port numbers to times (not JSON, another shape,
    a directory, a link) is damaged: it is moved aside and the registry starts afresh."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        return {}
    except OSError:
        _aside(path)
        return {}
    try:
        with os.fdopen(fd, "rb") as f:
            data = json.loads(f.read(1 << 20).decode("utf-8"))
        held = {}
        for port, picked in data.items():
            if not (isinstance(port, str) and port.isascii() and port.isdigit()
                    and 0 < int(port) < 65536) or isinstance(picked, bool) \
                    or not isinstance(picked, (int, float)) or not math.isfinite(picked):
                raise ValueError(f"not a reservation: {port!r}")
            held[int(port)] = float(picked)
        return held
    except (OSError, ValueError, AttributeError, RecursionError):
        _aside(path)
        return {}


def _write_registry(path: Path, held: dict[int, float]) -> None:
    """Replace the registry by ``held`` (a write that fails leaves the ports picked, only not
    kept from other runs)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW | os.O_CLOEXEC,
                     0o600)
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps({str(p): t for p, t in held.items()}))
        os.replace(tmp, path)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass


def reserve_ports(host: str, count: int, avoid: set[int] = frozenset(),
                  registry: Path | None = None) -> list[int]:
    """free_ports(), and kept from the other runs starting on this machine: a port picked and
    released here is free again for the OS until our child binds it, so two supervisors
    starting at once could pick the same one (measured: 8 of 2000 pairs of 7-port picks
    overlapped). The picks of the last RESERVE_S seconds are written to ``registry`` (default:
    ports.json in :func:`registry_dir`, a folder only this user can write), read and written
    under an exclusive lock on a lock file beside it. A damaged registry is moved aside and
    started afresh; without a usable folder ports are picked without it."""
    if registry is None:
        folder = registry_dir()
        if folder is None:
            print(f"warning: no private folder for the port registry ($XDG_RUNTIME_DIR/swarm "
                  f"or {Path(tempfile.gettempdir()) / f'swarm-{os.getuid()}'} is not this "
                  f"user's alone): ports are picked without it", file=sys.stderr, flush=True)
            return free_ports(host, count, avoid)
        registry = folder / REGISTRY
    fd = _open_lock(registry.with_suffix(".lock"))
    if fd is None:  # no usable lock file: pick without the registry
        return free_ports(host, count, avoid)
    with os.fdopen(fd, "r+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        held = _read_registry(registry)
        now = time.time()
        held = {p: t for p, t in held.items() if 0 <= now - t < RESERVE_S}
        ports = free_ports(host, count, set(avoid) | set(held))
        held.update((p, now) for p in ports)
        _write_registry(registry, held)
    return ports


def resolve(cfg: dict, external: set[Name] | frozenset = frozenset()) -> str:
    """The topology a run uses ('mesh' or 'sparse'); ValueError if the config asks for
    'sparse' with processes started by hand."""
    asked = cfg["transport"]["topology"]
    if asked == "sparse" and external:
        raise ValueError("transport.topology = 'sparse' needs every process spawned by swarm "
                         "up (processes started by hand find the others by gossip): expected "
                         "'auto' or 'mesh' with --external")
    if asked == "auto":
        return "mesh" if external or cfg["run"]["agents_per_process"] > 1 else "sparse"
    return asked


def dials(parents: list[int], communicated: bool) -> dict[Name, list[Name]]:
    """Whom each process dials in the sparse topology, besides the hub. ``parents``: each
    agent's parent index (-1 for the leader), as in Scenario.parent."""
    world: Name = ("world", 0)
    agents: list[Name] = [("agent", i + 1) for i in range(len(parents))]
    out: dict[Name, list[Name]] = {world: []}
    for i, parent in enumerate(parents):
        # The communicated law: agent i hears its parent's inputs and watches its presence.
        out[agents[i]] = [world] + ([("agent", parent + 1)] if communicated and parent >= 0
                                    else [])
    out[("monitor", 0)] = [world, *agents]  # frames; every agent's presence and reports
    out[("recorder", 0)] = [world]
    out[("viewer", 0)] = [world, ("monitor", 0)]  # frames; alerts
    return out


@dataclass
class Plan:
    """Endpoints of every spawned process: where it listens and whom it dials."""

    listen: dict[Name, list[str]]
    connect: dict[Name, list[str]]

    def args(self, name: Name) -> list[str]:
        """The --listen / --connect arguments of process ``name``."""
        out: list[str] = []
        for ep in self.listen[name]:
            out += ["--listen", ep]
        for ep in self.connect[name]:
            out += ["--connect", ep]
        return out


#: The processes that send and receive a realtime run's data (measurements, commands,
#: neighbour inputs): with datagrams, each listens on a udp/ endpoint too.
DATA_ROLES = ("world", "agent")


def plan(topology: str, names: list[Name], hub_links: list[str], child_listen: list[str],
         parents: list[int], communicated: bool,
         host_of: Callable[[Name], str] | None = None, datagrams: bool = False) -> Plan:
    """Endpoints for the processes ``names``. Everyone dials ``hub_links``. In the mesh each
    listens on ``child_listen`` (ephemeral ports); sparse, each listens on a port picked now
    on the address of ``child_listen[0]`` and dials what :func:`dials` says. ``host_of``:
    each process's own address instead (network namespaces: one address per namespace).
    ``datagrams`` (network.protocol = 'udp'; sparse, with ``host_of``): the world and every
    agent also listen on ``udp/`` at the same port as on TCP (their namespaces' own
    addresses), and an agent dials the ``udp/`` of each data peer it dials, after its
    ``tcp/``: see :data:`TCP_FIRST`."""
    proto, host, _ = split_endpoint(child_listen[0])
    if datagrams and (topology != "sparse" or host_of is None):
        raise ValueError("datagrams need the sparse topology and each process's own address")
    if topology == "mesh":
        if host_of is not None:
            return Plan({n: [f"{proto}/{host_of(n)}:0"] for n in names},
                        {n: list(hub_links) for n in names})
        return Plan({n: list(child_listen) for n in names},
                    {n: list(hub_links) for n in names})
    taken = {int(port) for _, _, port in map(split_endpoint, hub_links) if port.isdigit()}
    ports = dict(zip(names, reserve_ports(host.strip("[]"), len(names), taken)))
    mine = {n: f"{proto}/{host_of(n) if host_of else host}:{ports[n]}" for n in names}
    if datagrams:
        # a link that loses its handshake is dialled again after the short open timeout of
        # a session with datagrams (DATAGRAM_OPEN_MS), the hub's too
        hub_links = [ep if "#" in ep else ep + RETRY for ep in hub_links]
    graph = dials(parents, communicated)
    listen = {n: [mine[n]] for n in names}
    connect = {n: [*hub_links, *(mine[m] + RETRY for m in graph.get(n, []) if m in mine)]
               for n in names}
    if datagrams:
        for n in names:
            if n[0] in DATA_ROLES:
                listen[n].append(f"udp/{host_of(n)}:{ports[n]}")
            if n[0] == "agent":  # whom it dials are data peers: the world, its parent
                peers = [m for m in graph[n] if m in mine]
                connect[n] = [*hub_links, *(mine[m] + RETRY + TCP_FIRST for m in peers),
                              *(f"udp/{host_of(m)}:{ports[m]}{RETRY}" for m in peers)]
    return Plan(listen, connect)
