"""What every process of ``swarm up`` shares: its bus session, presence, the wiring handshake,
the lifecycle (start, stop, the supervisor's death) and error reporting.

The wiring handshake. Zenoh drops a publication that no known subscriber matches, and peers
learn about each other's subscriptions asynchronously (gossip). Lockstep must lose nothing, so
before tick 0 every publisher repeats a ``probe`` on each of its data keys, and every subscriber
reports ``wired`` once it has heard a probe on each key it needs. The supervisor sends ``start``
when every process is wired: from then on every route exists. The repetition is a retransmit
timer (a probe can itself be dropped for the same reason), not a wait standing in for
synchronization: nothing proceeds until the probes have been heard.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

from swarm.wire import keys
from swarm.bus import Bus, Inbox
from swarm import strict_json
from swarm.lifetime import signal_on_parent_death
from swarm.errors import RunFailure
from swarm.text import clip
from swarm.wire.bodies import check_start, start_body
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Control, Report, WireError

PROBE_PERIOD = 0.02  # s between two probes while wiring, at first
PROBE_PERIOD_MAX = 0.5  # s: the longest period between two probes of a slow start
POLL = 0.05  # s: the longest a blocked process takes to notice a stop


#: Probes per second the world and the supervisor are asked to read while a run wires: each
#: agent's probes and reports come at most every n / PROBE_RATE s (n agents).
PROBE_RATE = 5000.0


def probe_period(waited: float, n: int = 1) -> float:
    """The period of the wiring probes and ``wired`` reports of a process that has been wiring
    for ``waited`` s, in a run of ``n`` agents: PROBE_PERIOD at first, then a 20th of the time
    waited (at most PROBE_PERIOD_MAX), and never under n / PROBE_RATE. A slow start (a large
    swarm, a loaded machine) sends far fewer of them, so that the world and the supervisor,
    which hear every agent's, read them faster than they arrive (1,000 agents probing every
    20 ms are 50,000 a second: a world on a loaded machine fell behind, its transport stopped
    reading, and the agents' probes blocked); it delays a route that forms late by at most
    about 5 % of the wait."""
    return min(PROBE_PERIOD_MAX, max(PROBE_PERIOD, waited / 20, n / PROBE_RATE))


def config_digest(cfg: dict) -> str:
    """A short fingerprint of a resolved config: every process of a run must share it."""
    import zlib

    # Detects an honest mistake (another file, other --set); not a security check, so a
    # CRC does, without loading OpenSSL into every process for hashlib.
    # The transport table is left out: endpoints and certificate paths differ between the
    # machines of one run; so is the view table (a viewer's own rate and trail), and how many
    # agents share a process (run.agents_per_process: how a machine hosts them).
    shared = {k: v for k, v in cfg.items() if k not in ("transport", "view")}
    if "run" in shared:
        shared["run"] = {k: v for k, v in shared["run"].items() if k != "agents_per_process"}
    text = json.dumps(shared, sort_keys=True).encode()
    return f"{zlib.crc32(text):08x}{len(text):08x}"


def memory_mb(pid: int | str = "self", proportional: bool = False) -> dict[str, float]:
    """The resident memory of process ``pid`` (default: this one) now (``rss_mb``) and at its
    peak (``peak_rss_mb``), with ``proportional`` its proportional share too (``pss_mb``), in
    MB, from /proc; empty where there is no /proc or no such process, without ``pss_mb``
    where the kernel does not say it.

    RSS counts every page a process maps in full, also those it shares: a role forked from
    the fork server shares most of its imported modules' pages with the server and its
    siblings, and N processes' RSS summed counts those N times. PSS divides each shared page
    among the processes that map it, so that PSS summed over a run's processes is about the
    memory they take together (less the fork server's own share)."""
    out: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            lines = f.read().splitlines()
        for line in lines:
            if line.startswith(("VmRSS:", "VmHWM:")):
                name = "rss_mb" if line.startswith("VmRSS:") else "peak_rss_mb"
                out[name] = int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return {}
    if not proportional:
        return out
    try:  # Linux 4.14 on; a walk of the page tables, a few ms: asked once, at the end
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    out["pss_mb"] = int(line.split()[1]) / 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    return out


class ConfigMismatch(RunFailure):
    """A process joined a run with a different config than the supervisor's."""


class Stop(Exception):
    """The run is over for this process (stop message, signal or the supervisor is gone)."""


def supervisor_pid() -> int | None:
    """The pid of the supervisor that spawned this process (None when started by hand)."""
    text = os.environ.get("SWARM_SUPERVISOR_PID", "")
    return int(text) if text.isdigit() else None


_SUPERVISOR = supervisor_pid()
_PARENT_CHECK_PERIOD = 0.1  # s between two getppid() calls on the hot path
_parent_checked = [0.0]


def adopt_supervisor() -> None:
    """Read SWARM_SUPERVISOR_PID again: a process forked from one that imported this module
    before (swarm.engines.processes.forks) has its own."""
    global _SUPERVISOR
    _SUPERVISOR = supervisor_pid()


def term_with_parent() -> None:
    """Ask Linux to send SIGTERM to this process when its parent dies, even by SIGKILL
    (PR_SET_PDEATHSIG); nothing elsewhere. Also the ``preexec_fn`` of the Rerun processes a
    command starts (swarm.apps.view.spawn)."""
    signal_on_parent_death(signal.SIGTERM)


def die_with_parent() -> None:
    """term_with_parent(), so that no child outlives a supervisor killed with SIGKILL; and exit
    now if the supervisor already died before the request was made (the kernel would never
    send that signal)."""
    term_with_parent()
    parent = supervisor_pid()
    if parent is not None and os.getppid() != parent:
        sys.exit(1)


def supervisor_alive() -> bool:
    """Whether this process is a supervised child whose supervisor (its parent) still runs.
    Then a supervisor's token that vanishes is a link Zenoh closed, which it dials again (the
    token comes back with it): at 30 % kernel loss over UDP such a close had children stop
    before the start (docs/network.md); the supervisor's death still ends them, by
    PR_SET_PDEATHSIG and parent_gone(). A process started by hand has only the token."""
    return _SUPERVISOR is not None and os.getppid() == _SUPERVISOR


def parent_gone() -> bool:
    if _SUPERVISOR is None:
        return False
    now = time.monotonic()
    if now - _parent_checked[0] < _PARENT_CHECK_PERIOD:
        return False
    _parent_checked[0] = now
    return not supervisor_alive()


def raise_stop_on_signals() -> None:
    def handler(signum: int, _frame: object) -> None:
        raise Stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


@dataclass
class WireErrors:
    """Messages dropped for being malformed, counted per kind and logged once per kind.
    ``late_probes``: a Control where data was expected is not counted (a probe that arrived
    after the start, harmless), for the readers of data keys; the supervisor, which hears no
    probes, counts it."""

    role: str
    counts: dict[str, int] = field(default_factory=dict)
    late_probes: bool = True

    def __call__(self, err: WireError) -> None:
        if self.late_probes and err.kind == "unexpected_type" and "'ctl'" in str(err):
            return  # a late probe, harmless
        n = self.counts.get(err.kind, 0)
        self.counts[err.kind] = n + 1
        if n == 0:
            print(f"[{self.role}] dropped a message: {err} (further ones of this kind are only "
                  f"counted)", file=sys.stderr, flush=True)


class Node:
    """One process's membership of a run: role name and id, its session, control inbox."""

    def __init__(self, bus: Bus, run_id: str, role: str, ident: int, cfg: dict,
                 lead: "Node | None" = None):
        """``lead``: the Node of another role in this process (an agent host's first agent)
        that hears the control key for both: this one has its own presence and reports, and
        takes the lead's start (``members`` of wire())."""
        self.bus = bus
        # (a lead's: the digest of a large config costs tens of ms, for each agent of a host)
        self.config_digest = lead.config_digest if lead is not None else config_digest(cfg)
        self.run_id = run_id
        self.role = role
        self.ident = ident
        self.agents = len(cfg.get("agents", ())) or 1  # the run's size: how fast to probe
        if lead is None:
            self.ctl: Inbox = bus.inbox([keys.control(run_id)])
            bus.watch(keys.alive(run_id, "supervisor", 0), self.ctl)
        else:
            self.ctl = lead.ctl
        bus.token(keys.alive(run_id, role, ident))
        self.report_pub = bus.publisher(keys.report(run_id, role, ident))
        self.start_info: dict = {}
        #: why the run stopped for this process, once a stop came (it stays stopped)
        self.stopped: str | None = None
        self.wire_errors = WireErrors(f"{role} {ident}" if role == "agent" else role)
        self.error_reported = False
        bus.on_failure(self.report_error)

    def report_error(self, exc: BaseException) -> None:
        """Report why this process fails (once; not for a stop or an interrupt), while its
        session is still open: the supervisor names the cause."""
        if self.error_reported or not isinstance(exc, Exception) or isinstance(exc, Stop):
            return
        self.error_reported = True
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        try:
            self.report("error", {"role": self.role, "id": self.ident,
                                  "type": type(exc).__name__, "message": str(exc),
                                  "traceback": tb})
        except Exception:
            pass

    def report(self, what: str, info: dict | str = "") -> None:
        """Report to the supervisor; a 'done' report carries this process's memory too (a
        process may be gone by the time the supervisor could read it from /proc, and may run
        on another machine)."""
        if what == "done" and isinstance(info, dict):
            info = {**info, **memory_mb(proportional=True)}
        text = info if isinstance(info, str) else strict_json.dumps(info)
        self.report_pub(encode(Report(self.role, self.ident, what, text)))

    def _on_control(self, item: tuple[str, bytes | str]) -> None:
        key, payload = item
        if isinstance(payload, str):  # liveliness of the supervisor
            if payload == "delete" and not supervisor_alive():
                self._stop("the supervisor is gone")
            return
        try:
            msg = decode(payload, Control)
            if msg.what == "stop":  # whatever its reason says: no check can tell a forgery
                self._stop(msg.info or "stop")
            if msg.what == "probe":
                return
            if msg.what != "start":
                raise WireError("malformed", f"ctl: unknown control {msg.what[:40]!r}")
            info = start_body(msg)
            if self.start_info:
                raise WireError("out_of_order", "ctl: a start after the start")
        except WireError as err:
            self.wire_errors(err)
            return
        self.accept_start(info)

    def accept_start(self, info: dict) -> None:
        """The run's start information (t0, the config digest), from the start message or,
        for a restarted agent, from the supervisor's command line; raises WireError if it
        does not follow the schema (swarm.wire.bodies), ConfigMismatch if the digest is not
        this process's."""
        info = check_start(info)
        self._mismatch(info["config_digest"])
        self.start_info = info

    def poll_control(self) -> None:
        """Raise Stop if a stop arrived (now or before: a loop that ended at the stop, a
        realtime one, leaves no second one to wait for) or the supervisor vanished."""
        if self.stopped is not None:
            raise Stop(self.stopped)
        while (item := self.ctl.get_nowait()) is not None:
            self._on_control(item)
        if parent_gone():
            self._stop("the supervisor is gone")

    def _stop(self, why: str) -> None:
        self.stopped = why
        raise Stop(why)

    def wire(self, data: Inbox, publish: dict[str, Callable[[bytes], None]],
             expect: set[str], timeout: float, alive: set[str] = frozenset(),
             members: list["Node"] = ()) -> list[tuple[str, bytes | str]]:
        """Run the wiring handshake until ``start``; returns data items that arrived meanwhile
        (presence events, and data in the rare case; kept rather than lost). ``publish``: key
        -> put function of this process's data keys; ``expect``: the concrete keys it must
        hear a probe on. The control key counts too: the coordinator probes it. ``alive``:
        liveliness tokens it must have seen (watched into ``data``) before it reports wired,
        for a process that must see those processes go, however soon after the start. And
        the bus's data links must be up (Bus.links_up: a udp/ link beside a tcp/ one).

        ``timeout`` bounds a wait for a coordinator that is not there: it counts from the
        start of the wiring or from the coordinator's last probe on the control key, and a
        supervised child waits as long as its supervisor lives: however slow the start of the
        others, the supervisor's own deadline decides when wiring failed.

        ``members``: the Nodes of the other roles of this process (made with ``lead`` this
        one), wired with it: ``publish`` and ``expect`` are theirs too, each reports wired
        when this one does and takes its start."""
        probe = encode(Control("probe", f"{self.role}/{self.ident}"))
        expect = set(expect) | {keys.control(self.run_id)}
        heard: set[str] = set()
        seen: set[str] = set()
        early: list[tuple[str, bytes | str]] = []
        began = time.monotonic()
        deadline = began + timeout
        next_probe = 0.0
        next_said = began + WIRING_SAID
        while True:
            now = time.monotonic()
            if now > deadline and _SUPERVISOR is None:
                why = (self._wiring_gap(expect - heard, alive - seen) or
                       f"heard every key, but no start came and no probe for {timeout:g} s")
                raise TimeoutError(f"not wired after {now - began:.0f} s; {why}")
            if now >= next_probe:
                for put in publish.values():
                    put(probe)
                gap = self._wiring_gap(expect - heard, alive - seen)
                for node in (self, *members):
                    if not gap:
                        node.report("wired")
                    elif now >= next_said:  # what the supervisor names if the wiring fails
                        node.report("wiring", {"waits_for": gap})
                if gap and now >= next_said:
                    next_said = now + WIRING_SAID
                next_probe = now + probe_period(now - began, self.agents)
            item = data.get(timeout=PROBE_PERIOD / 2)
            # What arrived, for at most a probe period: messages that come faster than this
            # process reads them (a flood, a slow machine) must not keep it from probing,
            # reporting and hearing the start; the rest waits in the inbox for the next turn.
            until = time.monotonic() + PROBE_PERIOD
            while item is not None:
                key, payload = item
                if isinstance(payload, bytes) and is_probe(payload):
                    heard.add(key)
                else:
                    if payload == "put":
                        seen.add(key)
                    early.append(item)
                item = data.get_nowait() if time.monotonic() < until else None
            if parent_gone():
                raise Stop("the supervisor is gone")
            until = time.monotonic() + PROBE_PERIOD
            while time.monotonic() < until and (c := self.ctl.get_nowait()) is not None:
                key, payload = c
                if isinstance(payload, bytes) and is_probe(payload):
                    self._check_digest(payload)  # (before this process reports wired)
                    heard.add(key)
                    deadline = time.monotonic() + timeout  # the coordinator is still wiring
                    continue
                self._on_control(c)
                if self.start_info:
                    for node in members:
                        node.accept_start(self.start_info)
                    return early

    def _check_digest(self, probe: bytes) -> None:
        """ConfigMismatch if the coordinator's probe on the control key gives a config digest
        (``supervisor/0 DIGEST``) that is not this process's: refused before the start, the
        run goes on waiting for one with the same config."""
        who, _, theirs = decode(probe, Control).info.partition(" ")
        if who == "supervisor/0" and theirs:
            self._mismatch(theirs)

    def _mismatch(self, theirs: str) -> None:
        if theirs != self.config_digest:
            raise ConfigMismatch(
                f"this process's resolved config differs from the supervisor's (digest "
                f"{self.config_digest[:12]} vs {theirs[:12]}): start it with the same "
                f"config file and --set overrides")

    def _wiring_gap(self, unheard: set[str], unseen: set[str]) -> str:
        """What the wiring still waits for ('' once nothing): the keys it heard no probe on,
        the liveliness tokens it never saw, its udp/ links; keys without the run's prefix."""
        prefix = keys.control(self.run_id).rsplit("/", 1)[0] + "/"

        def shown(names: set[str]) -> str:
            return clip(", ".join(sorted(k.removeprefix(prefix) for k in names)), 160)

        if unheard:
            return f"never heard a probe on {shown(unheard)}"
        if unseen:
            return f"never saw {shown(unseen)}"
        if not self.bus.links_up():
            return "its udp/ links to its data peers never came up"
        return ""


#: Seconds of wiring after which, and between which, a process not yet wired reports what it
#: waits for (the supervisor names it if the wiring fails).
WIRING_SAID = 5.0


def is_probe(payload: bytes) -> bool:
    """Whether a payload is a wiring probe (a Control 'probe'), not data."""
    try:
        return decode(payload, Control).what == "probe"
    except WireError:
        return False
