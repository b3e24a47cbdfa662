"""The `swarm` command line. It only parses and dispatches; every role has its own main()."""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import socket
import sys
from datetime import datetime
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from swarm import config as config_mod
from swarm.config import ConfigError, clip, clip_path

# Plain help (no rich markup, which ate bracketed text such as [transport.auth]): click's
# layout, readable at 80 columns, with the value names of command() below.
app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  rich_markup_mode=None,
                  help="Emulate leader-follower formations with constructive barrier feedback.")


class Engine(str, Enum):
    processes = "processes"
    inprocess = "inprocess"


class SweepEngine(str, Enum):
    batch = "batch"
    inprocess = "inprocess"
    processes = "processes"


class KeepRuns(str, Enum):
    all = "all"
    summary = "summary"


class Mode(str, Enum):
    lockstep = "lockstep"
    realtime = "realtime"


#: The most agents the processes engine is tested with (tests/e2e/test_scale.py runs 64). 128
#: did not wire within the supervisor's 60 s on the 2-core machine of the tests (2026-12).
PROCESSES_MAX_AGENTS = 64
#: At most this many runs of a sweep in parallel (each is a process, or N + 4 of them).
MAX_JOBS = 256
#: An error line longer than this (a value no check clipped) loses its middle.
LINE_MAX = 1000
#: What a run writes in its directory: a folder holding one of these holds a run.
RUN_FILES = ("config.toml", "config.toml.part", "summary.json", "trajectory.npz", "frames.msgpack",
             "events.jsonl", "trajectories.png", "distances.png", "errors.png")
#: The lock file a swarm up (or sweep) holds in its directory for its whole run.
LOCK_FILE = ".swarm.lock"
_locks: list = []  # (path, open file, pid) of the locks held until this process ends


def fail(message: str, code: int = 2) -> None:
    """One line on stderr, ``error: message``, and exit ``code`` (2: a mistake, before
    anything starts; 4: a run that cannot finish)."""
    message = " ".join(str(message).split("\n"))
    if len(message) > LINE_MAX:
        message = message[:600] + " ... " + message[-(LINE_MAX - 605):]
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _cannot_finish(directory: Path, exc: OSError, what: str = "the run") -> str:
    """The one line of ``what`` failing as it writes ``directory`` (or with another OSError)."""
    why = exc.strerror or type(exc).__name__
    where = clip_path(directory)
    if exc.filename:
        return f"cannot write {clip_path(exc.filename)} ({why}); {what} in {where} is incomplete"
    if exc.errno in (errno.EFBIG, errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM,
                     errno.EROFS, errno.EIO):
        return f"cannot write in {where} ({why}); {what} there is incomplete"
    return f"{what} in {where} failed: {why}"


def load_config(path: Path, overrides: list[str], mode: Optional[Mode] = None) -> dict:
    try:
        if mode is not None:
            overrides = [*overrides, f"run.mode={mode.value}"]
        return config_mod.load(path, overrides)
    except config_mod.OverrideError as exc:
        fail(str(exc))
    except ConfigError as exc:
        fail(f"{path}: {exc}" if exc.path and not exc.path.startswith("--set") else str(exc))
        raise  # unreachable: fail() exits


def _fresh_default(name: str) -> Path:
    """runs/<name>-<time>, made now; -2, -3, ... appended if that folder exists (two runs of
    one name started in the same second never share a folder)."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{name}-{stamp}"
    for k in range(1, 1000):
        out = base if k == 1 else base.with_name(f"{base.name}-{k}")
        try:
            out.mkdir(parents=True)
            return out
        except FileExistsError:
            continue
        except OSError as exc:
            fail(f"cannot create the run directory {clip_path(out)} ({exc.strerror}); "
                 f"choose one with --out")
    fail(f"cannot find a free run directory name {clip_path(base)}-<k>; choose one with --out")
    raise AssertionError  # unreachable: fail() exits


def lock_folder(out: Path, what: str = "--out") -> None:
    """Take the folder for this process's whole life: an exclusive lock (flock) on
    ``out/.swarm.lock``, which holds the owner's pid, removed by release_locks() as the
    process ends (a lock left by a process killed outright is stale: not held, it is taken
    again). Exit 2 if the folder cannot be written or another swarm process holds it (two
    runs started at once with one --out)."""
    shown = clip_path(out)
    path = out / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            fail(f"{what} {shown}: cannot write in it ({exc.strerror})")
        lock = os.fdopen(fd, "r+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                fail(f"{what} {shown}: cannot lock {LOCK_FILE} in it ({exc.strerror})")
            owner = lock.read(32).strip()
            lock.close()
            who = f" (pid {owner})" if owner.isdigit() else ""
            fail(f"{what} {shown}: another swarm process{who} is using this folder; wait for "
                 f"it to end or choose another {what}")
        if _same_file(path, lock):
            break
        lock.close()  # its owner removed it as it ended, between our open and our lock: anew
    if not os.access(out, os.W_OK | os.X_OK):  # the lock file may be older than a chmod
        lock.close()
        fail(f"{what} {shown}: cannot write in it (Permission denied)")
    try:
        lock.truncate(0)
        lock.write(f"{os.getpid()}\n")
        lock.flush()
    except OSError as exc:
        lock.close()
        fail(f"{what} {shown}: cannot write in it ({exc.strerror})")
    _locks.append((path, lock, os.getpid()))


def _same_file(path: Path, f) -> bool:
    """``path`` is (still) the file open as ``f``."""
    try:
        there, mine = os.stat(path, follow_symlinks=False), os.fstat(f.fileno())
    except OSError:
        return False
    return (there.st_dev, there.st_ino) == (mine.st_dev, mine.st_ino)


def release_locks() -> None:
    """Remove the lock files this process holds (removed while held, then let go: a process
    that opened one meanwhile finds it gone once it has the lock, and takes a new one)."""
    while _locks:
        path, lock, pid = _locks.pop()
        if pid == os.getpid() and _same_file(path, lock):
            try:
                path.unlink()
            except OSError:
                pass
        lock.close()


def run_files(out: Path) -> list[str]:
    """The files of a run that ``out`` holds: of RUN_FILES, and every other file swarm wrote
    there (swarm.files: its figures over another run, its animation)."""
    from swarm import files

    mine = files.present(out)
    return [name for name in RUN_FILES if name in mine] + [name for name in mine
                                                           if name not in RUN_FILES]


def _kinds() -> dict[str, tuple[str, ...]]:
    """The files that make a folder a run's, a sweep's or a margin search's."""
    from swarm.apps import margin, sweep

    return {"run": RUN_FILES, "sweep": sweep.FILES, "margin search": margin.FILES}


def check_writes(folder: Path, names, what: str, where: str, instead: Optional[str],
                 source: Optional[Path] = None) -> None:
    """Exit 2 if ``folder`` holds a file of one of ``names`` that swarm did not write (not in
    its .swarm-files), which ``what`` would replace: ``where`` starts the line (an option and
    its value), ``instead`` ends it (what to do). ``source``, the file being run, may be there
    under its own name (a sweep's sweep.toml, copied onto itself: nothing is written)."""
    from swarm import files

    for name in files.foreign(folder, names):
        path = folder / name
        try:
            if source is not None and path.samefile(source):
                continue
        except OSError:
            pass
        fail(f"{where}{clip_path(path)} is not a file swarm wrote and {what} would replace it; "
             f"move it away{f' or {instead}' if instead else ''}")


def _listed(names: list[str], most: int = 6) -> str:
    return ", ".join(names[:most]) + (f", and {len(names) - most} more" if len(names) > most
                                      else "")


def prepare_out(out: Optional[Path], cfg: Optional[dict], force: bool = False,
                config: Optional[Path] = None, kind: str = "run", writes: tuple = ()) -> Path:
    """The directory of a run (or of a sweep or a margin search: ``kind``), made, locked for
    this process and checked writable (exit 2 if not). Refused, with or without ``force``: a
    folder holding a file of a name the command writes (the kind's, and ``writes``) that
    swarm did not write (a user's config.toml; swarm.files), or a folder of another kind (a
    run into a sweep's folder).
    A run's folder that holds a run already (files swarm wrote there) is refused unless
    ``force``, which removes every file swarm wrote there first, and only those; a folder of
    other files only is fine, and so is one whose only file swarm wrote is ``config`` itself
    (a run directory prepared and never run, as a sweep's processes engine makes). A sweep's
    or margin search's folder is resumed: what is there stays."""
    from swarm import files

    if out is None:
        out = _fresh_default(cfg["run"]["name"] if cfg else "run")
    else:
        shown = clip_path(out)
        if out.exists() and not out.is_dir():
            fail(f"--out {shown}: expected a directory, found a file")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            fail(f"--out {shown}: cannot create it ({exc.strerror})")
    lock_folder(out)
    kinds = _kinds()
    check_writes(out, (*kinds[kind], *writes), "a run" if kind == "run" else f"the {kind}",
                 f"--out {clip_path(out)}: ", "choose another --out",
                 source=config if kind != "run" else None)
    mine = files.present(out)
    for other, names in kinds.items():
        found = [name for name in names if name in mine]
        if other != kind and found:
            fail(f"--out {clip_path(out)}: holds a {other} ({_listed(found)}); a {kind} needs "
                 f"a folder of its own: choose another --out")
    if kind != "run":
        return out
    found = run_files(out)
    if found == ["config.toml"] and config is not None:
        try:
            if (out / "config.toml").samefile(config):
                found = []
        except OSError:
            pass
    if found and not force:
        fail(f"--out {clip_path(out)}: holds a run already ({_listed(found)}); use --force "
             f"to replace it, or choose another --out")
    if found:
        try:
            files.clear(out)
        except OSError as exc:
            fail(f"--out {clip_path(out)}: cannot remove {Path(exc.filename or '?').name} of "
                 f"the run there ({exc.strerror})")
    return out


def check_endpoints(option: str, endpoints: list[str], dial: bool) -> None:
    """Exit 2 on an endpoint that is not one (see config.endpoint_problem)."""
    for ep in endpoints:
        problem = config_mod.endpoint_problem(ep, dial)
        if problem:
            fail(f"{option}: {problem}")


def check_listen(option: str, endpoints: list[str]) -> None:
    """Exit 2 unless every tcp/udp/tls/quic endpoint to listen on can be bound now: its host
    resolves to an address of this machine and its port is free (a probe, closed at once)."""
    for ep in endpoints:
        from swarm.engines.processes.topology import split_endpoint

        proto, host, port = split_endpoint(ep)
        if proto not in ("tcp", "udp", "tls", "quic"):
            continue
        kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
        try:
            family, kind, _, _, address = socket.getaddrinfo(host.strip("[]"), int(port),
                                                             type=kind)[0]
        except (socket.gaierror, UnicodeError) as exc:
            fail(f"{option}: cannot resolve the host of {clip(repr(ep))} "
                 f"({getattr(exc, 'strerror', None) or exc})")
        try:
            with socket.socket(family, kind) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind(address)
        except OSError as exc:
            fail(f"{option}: cannot listen on {clip(repr(ep))} ({exc.strerror})")


def check_dial(option: str, endpoints: list[str], listen: list[str]) -> None:
    """Exit 2 unless something answers at every endpoint to dial (a probe, see
    zenoh_bus.unreachable; this process's own ``listen`` endpoints aside)."""
    from swarm.bus import zenoh_bus

    for ep in endpoints:
        problem = None if ep in listen else zenoh_bus.unreachable(ep, zenoh_bus.DIAL_WAIT)
        if problem:
            fail(f"{option}: {problem}")


def check_run_id(run_id: Optional[str]) -> None:
    """A run id becomes part of every key (swarm/<run-id>/...): the run name's rule."""
    if run_id is not None:
        problem = config_mod.name_problem(run_id, config_mod.RUN_ID_MAX)
        if problem:
            fail(f"--run-id: {problem}")


def check_processes_scale(n: int) -> None:
    if n > PROCESSES_MAX_AGENTS:
        fail(f"agents: {n} agents is more than the processes engine is tested with (at most "
             f"{PROCESSES_MAX_AGENTS}); the in-process engine runs it: --engine inprocess "
             f"(lockstep only)")


SetOpt = Annotated[list[str], typer.Option("--set", help="Override a key: dotted.key=value "
                                                          "(repeatable), e.g. run.dt=0.002")]
OutOpt = Annotated[Optional[Path], typer.Option("--out", help="Run directory (default "
                                                               "runs/<name>-<timestamp>)")]


@app.command()
def up(
    config: Annotated[Path, typer.Argument(help="The run's TOML config.")],
    engine: Annotated[Engine, typer.Option(help="processes: one OS process per role over "
                                                "Zenoh; inprocess: one process, in memory")
                      ] = Engine.processes,
    out: OutOpt = None,
    set_: SetOpt = [],
    mode: Annotated[Optional[Mode], typer.Option(help="Override run.mode")] = None,
    fail_on_collision: Annotated[bool, typer.Option(help="Exit 3 if some d_i <= 0 was seen")
                                 ] = False,
    plots: Annotated[bool, typer.Option(help="Draw the figures at the end")] = True,
    live: Annotated[bool, typer.Option(help="Show the monitor's live view (processes)")] = True,
    run_id: Annotated[Optional[str], typer.Option(help="Key prefix swarm/<run-id>/ (default: "
                                                       "fresh)")] = None,
    listen: Annotated[list[str], typer.Option(help="Zenoh endpoint the hub listens on")] = [],
    connect: Annotated[list[str], typer.Option(help="Zenoh endpoint to connect to")] = [],
    external: Annotated[list[str], typer.Option(help="A role started by hand, elsewhere: "
                                                     "world, monitor, recorder or agent:<id> "
                                                     "(repeatable)")] = [],
    force: Annotated[bool, typer.Option(help="Replace a run already in --out (the files "
                                             "swarm wrote there are removed first)")] = False,
    view: Annotated[Optional[str], typer.Option(
        "--view", help="Watch it in Rerun (view extra): bare, a window; web, on "
                       "127.0.0.1; or a viewer's URL")] = None,
) -> None:
    """Run a config: the world, every agent and the monitor, and leave a run directory."""
    cfg = load_config(config, set_, mode)
    if view is not None:
        check_view(view, cfg, engine is Engine.processes)
    check_endpoints("--listen", listen, dial=False)
    check_endpoints("--connect", connect, dial=True)
    check_run_id(run_id)
    if external and engine is Engine.inprocess:
        fail("--external needs --engine processes")
    from swarm.engines.processes.supervisor import parse_external

    try:
        external_roles = parse_external(external, len(cfg["agents"]))
        if ("viewer", 0) in external_roles:
            check_viewer_auth(cfg, "--external viewer")
        if engine is not Engine.inprocess:
            from swarm.engines.processes import topology

            topology.resolve(cfg, external_roles)
    except ValueError as exc:
        fail(str(exc))
    if engine is Engine.inprocess and cfg["run"]["mode"] == "realtime":
        fail("run.mode = 'realtime' needs --engine processes (the in-process engine is "
             "lockstep only)")
    if engine is Engine.processes:
        check_processes_scale(len(cfg["agents"]))
    from swarm.bus import security

    problem = security.check_endpoints(cfg, [*listen, *connect, *cfg["transport"]["listen"],
                                             *cfg["transport"]["connect"]])
    if problem:
        fail(problem)
    if engine is Engine.processes:
        check_listen("--listen", listen)
        check_listen("transport.listen", cfg["transport"]["listen"])
        check_dial("--connect" if connect else "transport.connect",
                   connect or cfg["transport"]["connect"], listen)
    if engine is Engine.inprocess:  # loaded before the run directory is: an interrupt from
        from swarm.engines import inprocess  # noqa: F401  then on finds the run's writer ready
    directory = prepare_out(out, cfg, force, config)
    from swarm.roles.recorder.recorder import write_config

    try:
        write_config(directory, cfg)
    except OSError as exc:
        fail(f"--out {clip_path(directory)}: cannot write in it ({exc.strerror})")
    sink = start_view(view) if view is not None else None
    try:
        summary, code = _run(engine, cfg, directory, run_id, listen, connect, live, plots,
                             external_roles, sink.url if sink else None)
        _print_summary(directory, summary)
        if sink is not None and code == 0:
            sink.hold()
    finally:
        if sink is not None:
            sink.stop()
    if code:
        raise typer.Exit(code)
    if fail_on_collision and summary.get("verdict") != "safe":
        raise typer.Exit(3)  # collided, diverged, or no verdict (swarm.safety.verdict)


def _run(engine: Engine, cfg: dict, directory: Path, run_id: Optional[str], listen: list[str],
         connect: list[str], live: bool, plots: bool, external_roles: set,
         view_url: Optional[str]) -> tuple[dict, int]:
    """swarm up's run in its engine, and its figures: (summary, exit code)."""
    try:
        if engine is Engine.inprocess:
            from swarm.engines import inprocess
            from swarm.errors import RunFailure, RunInterrupted

            code = 0
            try:
                summary = inprocess.run(cfg, directory, view_url=view_url,
                                        on_interrupt=_ignore_interrupts)
            except RunFailure as exc:  # what was recorded is written; the run failed
                fail(f"{exc} ({_recorded(directory)})", 4)
            except RunInterrupted as stop:  # what was recorded is written: say where it got
                summary = stop.summary
                code = 128 + signal.SIGTERM if _terminated else 130
        else:
            import zenoh

            from swarm.engines.processes import supervisor

            try:
                summary, code = supervisor.run(cfg, directory, run_id=run_id, listen=listen,
                                               connect=connect, live=live,
                                               external=external_roles, view_url=view_url)
            except zenoh.ZError as exc:  # e.g. an endpoint taken since it was checked
                fail(f"the transport failed: {clip(str(exc).split(' at /')[0], 300)}", 4)
            if code > 128:  # ended by a signal: what is left is reporting, which a signal
                _ignore_interrupts()  # must not cut
        if plots and summary.get("ticks", 0) > 1:
            from swarm.apps.plot import plot_run

            plot_run(directory)
    except OSError as exc:  # the folder made unwritable, the disk full: what is written stays
        fail(_cannot_finish(directory, exc), 4)
    return summary, code


def _recorded(directory: Path) -> str:
    """What a failed run left: "20 of 201 ticks recorded in DIR"."""
    import json

    try:
        s = json.loads((directory / "summary.json").read_text())
        return f"{s['ticks']} of {s['ticks_expected']} ticks recorded in {clip_path(directory)}"
    except (OSError, ValueError, KeyError, TypeError):
        return f"nothing recorded in {clip_path(directory)}"


VIEW_KINDS = ("native", "web")


def check_view(kind: str, cfg: Optional[dict], processes: bool = False,
               flag: str = "--view") -> None:
    """Exit 2 unless a 3-D view of ``kind`` can be had: rerun-sdk installed, ``kind`` one of
    native, web or a loopback Rerun URL, a display for native, no [transport.auth] for the
    viewer process (the users file has no viewer user). ``flag``: the command's option that
    gave ``kind``, which the messages name."""
    from swarm.roles.viewer.viewer import missing

    problem = missing()
    if problem:
        fail(problem)
    if kind not in VIEW_KINDS:
        from swarm.apps.view import url_problem

        problem = url_problem(kind, flag)
        if problem:
            fail(f"{flag}: {problem}")
    if kind == "native" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        fail(f"{flag}: the native viewer needs a display (DISPLAY is not set): use {flag} web "
             f"and open its page in a browser")
    if processes and cfg is not None:
        check_viewer_auth(cfg, "--view")


def check_viewer_auth(cfg: dict, what: str) -> None:
    """Exit 2 if a viewer process would have to sign in: the users file has no viewer."""
    if cfg["transport"].get("auth"):
        fail(f"{what} with [transport.auth]: the viewer process has no user in the users "
             f"file; use --engine inprocess, or run without it and replay with swarm view")


def start_view(kind: str, flag: str = "--view"):
    """Start the Rerun viewer or server for ``kind`` (exit 4 if it cannot start)."""
    from swarm.apps.view import start

    try:
        sink = start(kind, flag)
    except RuntimeError as exc:
        fail(str(exc), 4)
    if sink.page:
        typer.echo(f"web viewer: {sink.page}", err=True)
    return sink


#: A realtime run whose late ticks pass this fraction gets a warning at its end.
LATE_WARN = 0.01


def lay_out(fields: list[str], width: int, sep: str = "  |  ") -> list[str]:
    """Fields joined by ``sep`` into lines of at most ``width`` characters, a field never cut
    (one longer than the width has a line of its own)."""
    lines: list[str] = []
    for f in fields:
        if lines and len(lines[-1]) + len(sep) + len(f) <= width:
            lines[-1] += sep + f
        else:
            lines.append(f)
    return lines


def summary_lines(s: dict, width: int) -> list[str]:
    """The final lines of a run, laid out for a terminal ``width`` wide: the verdict on the
    edges (a collision is some d_i <= 0) and, apart, the pairs of agents that are not
    neighbours and came within r (the paper does not cover them); tracking; the run's speed,
    how far an interrupted run got; a realtime run's timing. A run that failed (``failure``)
    has no verdict: it says so, and what was recorded."""
    if s.get("failure"):
        failed = (f"FAILED: the run did not finish, {s['ticks']} of {s['ticks_expected']} "
                  f"ticks recorded (no verdict)")
        return lay_out([failed], width)
    ordered = sorted(s["min_d"].items(), key=lambda kv: kv[1])
    mins = ", ".join(f"d{k} {v:.3f}" for k, v in (ordered if len(ordered) <= 6 else ordered[:3]))
    if len(ordered) > 6:
        mins += f" (smallest 3 of {len(ordered)})"
    hit = s.get("collided_edges", [])
    verdict = s.get("verdict")
    if verdict == "collided":
        head = f"COLLISION: {len(hit)} of {len(ordered)} edges reached d_i <= 0"
    elif verdict == "safe":
        head = "no collision: every edge kept d_i > 0"
    elif verdict == "diverged":
        head = f"DIVERGED: judged up to tick {s['diverged']['tick']} only, no collision there"
    else:
        head = (f"NO VERDICT: {s['ticks']} of {s['ticks_expected']} ticks recorded, "
                f"none collided")
    fields = [head]
    div = s.get("diverged")
    if div:
        fields.append(f"{div['quantity']} of agent {div['agent']} not finite at tick "
                      f"{div['tick']} (t = {div['t']:.3f} s): the run ended there")
    partial = "" if s.get("complete", True) else f" (of {s['ticks']} ticks)"
    if ordered:
        fields.append(f"min {mins}{partial}")
    pairs = s.get("non_neighbour_pairs_inside_r")
    if pairs and pairs["count"]:
        shown = ", ".join(f"{a}-{b}" for a, b in pairs["pairs"][:3])
        more = ", ..." if pairs["count"] > 3 else ""
        fields.append(f"{pairs['count']} non-neighbour pair{'s' * (pairs['count'] > 1)} "
                      f"inside r ({shown}{more}; closest {pairs['min_distance']:.3f} m)")
    elif s.get("min_pair_distance") is not None:
        fields.append(f"min pair distance {s['min_pair_distance']:.3f} m")
    if "final_tracking_error" in s:
        fields.append(f"final tracking error {s['final_tracking_error']:.2e} m")
    speed = s.get("ticks_per_second")
    speed = f"{speed:.0f} ticks/s" if speed and s["ticks"] else "speed unknown"
    if s.get("interrupted"):
        fields.append(f"interrupted at tick {s['ticks']} of {s['ticks_expected']}, {speed}")
    else:
        fields.append(f"{s['ticks']} ticks at {speed}")
    if "late_ticks_fraction" in s:
        fields.append(f"realtime: {100 * s['late_ticks_fraction']:.1f} % of ticks late, "
                      f"lateness p99 {1e3 * s['lateness_s']['p99']:.3g} ms")
    return lay_out(fields, width)


def _print_summary(directory: Path, s: dict) -> None:
    from rich.console import Console

    con = Console(stderr=False, highlight=False)
    if not s.get("ticks") and not s.get("diverged"):
        con.print(f"no trajectory recorded -> {directory}", style="red", markup=False)
        return
    for line in summary_lines(s, con.width):
        style = "red" if line.startswith(("COLLISION", "DIVERGED", "NO VERDICT", "FAILED")) \
            else "green" if line.startswith("no collision") else None
        con.print(line, style=style, markup=False, soft_wrap=True)
    con.print(f"run directory: {directory}", markup=False, soft_wrap=True)
    late = s.get("late_ticks_fraction")
    if late is not None and late > LATE_WARN:
        # within 80 columns: the machine did not keep the clock, so the run's delays were not
        # the emulated links' alone
        typer.echo(f"warning: {100 * late:.1f} % of ticks late (over {100 * LATE_WARN:g} %): "
                   f"real delays added to the emulated ones", err=True)


@app.command()
def plot(
    run_dir: Annotated[Path, typer.Argument(help="A run directory")],
    overlay: Annotated[Optional[Path], typer.Option(
        help="A second run of the same formation drawn dashed (e.g. barrier off); its figures "
             "are named <figure>-vs-<OVERLAY's folder>.png")] = None,
    to: Annotated[Optional[Path], typer.Option(
        "--to", metavar="DIR", help="Write the figures in DIR (default: RUN_DIR)")] = None,
    animate: Annotated[bool, typer.Option(
        help="Also write animation.gif: the agents moving, d_i traced beside them")] = False,
) -> None:
    """Redraw a run's figures, optionally over a second run the way the paper's Fig. 5-6 do."""
    from swarm.apps.plot import ANIMATION_FILE, animate_run, figure_names, plot_run

    for d in [run_dir] + ([overlay] if overlay else []):
        if not (d / "trajectory.npz").is_file():
            fail(f"{clip_path(d)}: expected a run directory with trajectory.npz")
    if to is not None and to.exists() and not to.is_dir():
        fail(f"--to {clip_path(to)}: expected a directory, found a file")
    target = to if to is not None else run_dir
    check_plot_target(run_dir, to, [*figure_names(overlay), *([ANIMATION_FILE] if animate
                                                              else [])])
    from swarm.apps.rundir import RunFileError

    try:
        paths = plot_run(run_dir, overlay, target)
        if animate:
            paths.append(animate_run(run_dir, target / ANIMATION_FILE))
    except RunFileError as exc:  # a damaged file: named in the message
        fail(str(exc))
    except ValueError as exc:  # a run that cannot be drawn, an overlay of another formation
        fail(clip(str(exc), 2 * config_mod.ECHO_MAX))
    except OSError as exc:
        fail(_cannot_finish(target, exc, "the figures"), 4)
    for path in paths:
        typer.echo(path)


def check_plot_target(run_dir: Path, to: Optional[Path], names: list[str]) -> None:
    """Exit 2 if swarm plot would replace a file swarm did not write (a user's
    trajectories.png), or draw a run's figures into another run's directory (--to)."""
    if to is None:
        return check_writes(run_dir, names, "swarm plot", "",
                            "write the figures elsewhere with --to DIR")
    try:
        same = to.is_dir() and to.samefile(run_dir)
    except OSError:
        same = False
    if to.is_dir() and not same:
        held = [name for name in RUN_FILES if not name.endswith(".png") and (to / name).exists()]
        if held:
            fail(f"--to {clip_path(to)}: holds a run of its own ({', '.join(held)}), whose "
                 f"figures would be {clip_path(run_dir)}'s; choose another --to")
        check_writes(to, names, "swarm plot", f"--to {clip_path(to)}: ", "choose another --to")


def check_target(option: str, path: Path, force: bool) -> None:
    """Exit 2 unless ``path``, a file a user named to be written, can be: not a folder, and
    not there already unless ``force``."""
    if path.is_dir():
        fail(f"{option} {clip_path(path)}: is a folder; expected the name of the file to write")
    if os.path.lexists(path) and not force:
        fail(f"{option} {clip_path(path)}: already exists (use --force to overwrite)")


def _run_dir(d: Path) -> None:
    """Exit 2 unless ``d`` is a run directory: config.toml and a trajectory (trajectory.npz,
    or the journal of a run cut short)."""
    if not (d / "config.toml").is_file() or not ((d / "trajectory.npz").is_file()
                                                 or (d / "frames.msgpack").is_file()):
        fail(f"{clip_path(d)}: expected a run directory with config.toml and trajectory.npz")


@app.command()
def view(
    run_dir: Annotated[Path, typer.Argument(help="A run directory, finished or interrupted")],
    save: Annotated[Optional[Path], typer.Option(help="Write the recording to this .rrd file "
                                                      "instead of opening a viewer")] = None,
    overlay: Annotated[Optional[Path], typer.Option(help="A second run shown beside it (e.g. "
                                                         "barrier off)")] = None,
    viewer: Annotated[str, typer.Option(help="native (a window), web (the web viewer on "
                                             "127.0.0.1) or rerun+http://127.0.0.1:PORT/proxy "
                                             "(a viewer already open)")] = "native",
    rate: Annotated[Optional[float], typer.Option(help="Samples per second of sim time "
                                                       "(default: the run's view.rate)")] = None,
    trail: Annotated[Optional[float], typer.Option(help="Seconds of path behind each agent "
                                                        "(default: the run's view.trail)")
                     ] = None,
    force: Annotated[bool, typer.Option(help="Overwrite --save")] = False,
) -> None:
    """Replay a run in Rerun's 3-D viewer, or save it as an .rrd recording."""
    from swarm.roles.viewer.viewer import missing

    if missing():
        fail(missing())
    given = {k: v for k, v in (("rate", rate), ("trail", trail)) if v is not None}
    try:
        config_mod.SCHEMA.fields["view"][0]("view", given)
    except ConfigError as exc:
        fail(f"--{exc.path.rpartition('.')[2]}: {str(exc).partition(': ')[2]}")
    for d in [run_dir] + ([overlay] if overlay else []):
        _run_dir(d)
    if save is not None:
        if save.suffix != ".rrd":
            fail(f"--save {clip_path(save)}: expected a file name ending in .rrd")
        if not save.parent.is_dir():
            fail(f"--save {clip_path(save)}: its folder does not exist")
        check_target("--save", save, force)
    else:
        check_view(viewer, None, flag="--viewer")
    from swarm.apps.rundir import RunFileError
    from swarm.apps.view import load_run, replay

    try:  # read and checked before any viewer starts
        runs = [load_run(d) for d in [run_dir] + ([overlay] if overlay else [])]
    except RunFileError as exc:
        fail(str(exc))
    sink = start_view(viewer, "--viewer") if save is None else None
    try:
        done = replay(runs[0], runs[1] if overlay else None, save, sink.url if sink else None,
                      given)
        for name, what in done.items():
            typer.echo(f"{name}: {what['samples']} samples of {what['ticks']} ticks, "
                       f"{what['alerts']} alerts")
        if save is not None:
            typer.echo(f"recording: {save}")
        else:
            sink.hold(always=True)  # serving the replay is the command's job: until Ctrl-C
    except (OSError, ValueError, RuntimeError) as exc:  # ConfigError is a ValueError
        fail(f"{clip_path(run_dir)}: cannot replay it ({clip(str(exc), 300)})", 4)
    finally:
        if sink is not None:
            sink.stop()


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (also a sweep's "
                                                 "SWEEP_DIR/runs/...)")],
    mcap: Annotated[Path, typer.Option("--mcap", help="The .mcap file to write")],
    force: Annotated[bool, typer.Option(help="Overwrite --mcap")] = False,
) -> None:
    """Write a run as MCAP (Foxglove, Lichtblick, PlotJuggler and Rerun open it)."""
    try:
        import mcap as _mcap  # noqa: F401
    except ImportError:
        fail("swarm export needs mcap, which is not installed: pip install -e '.[view]'")
    _run_dir(run_dir)
    if mcap.suffix != ".mcap":
        fail(f"--mcap {clip_path(mcap)}: expected a file name ending in .mcap")
    if not mcap.parent.is_dir():
        fail(f"--mcap {clip_path(mcap)}: its folder does not exist")
    check_target("--mcap", mcap, force)
    from swarm.apps.export import export_mcap
    from swarm.apps.rundir import RunFileError

    try:
        counts = export_mcap(run_dir, mcap)
    except RunFileError as exc:  # a damaged file of the run: named in the message
        fail(str(exc))
    except (OSError, ValueError, ConfigError) as exc:
        fail(f"{clip_path(run_dir)}: cannot export it ({clip(str(exc), 300)})", 4)
    typer.echo(f"{mcap}: {sum(counts.values())} messages on {len(counts)} channels")


@app.command()
def sweep(
    sweep_file: Annotated[Path, typer.Argument(help="The sweep's TOML file")],
    out: Annotated[Path, typer.Option("--out", help="The sweep's directory (reuse it to "
                                                    "resume)")],
    jobs: Annotated[Optional[int], typer.Option(help="Runs in parallel (default: the number "
                                                     "of cores)")] = None,
    engine: Annotated[SweepEngine, typer.Option(
        help="batch: runs that differ only in seed, links and noise share one vectorized "
             "simulation (the same results as inprocess); inprocess; processes")
    ] = SweepEngine.batch,
    report_: Annotated[bool, typer.Option("--report/--no-report", help="Write the report at "
                                                                       "the end")] = True,
    cluster: Annotated[Optional[str], typer.Option(
        help="Run on a Dask cluster: its scheduler's address, tcp://HOST:8786 or tls://...; "
             "needs the cluster extra")] = None,
    keep_runs: Annotated[KeepRuns, typer.Option(
        help="all: every run's files; summary: only config.toml and summary.json")
    ] = KeepRuns.all,
    connect_timeout: Annotated[float, typer.Option(
        help="With --cluster: seconds to reach the scheduler before giving up")
    ] = 10.0,
    max_runs: Annotated[Optional[int], typer.Option(
        help="Refuse a sweep of more runs than this (default 100000) before it starts")
    ] = None,
) -> None:
    """Run a base config over a grid, a list or random samples of dotted keys, with seeds."""
    from swarm.apps import sweep as sweep_mod

    if max_runs is not None and max_runs < 1:
        fail(f"--max-runs {clip(str(max_runs))}: expected an integer >= 1")
    if jobs is not None and not 1 <= jobs <= MAX_JOBS:
        fail(f"--jobs {clip(str(jobs))}: expected an integer from 1 to {MAX_JOBS}")
    if cluster is not None:
        from swarm.apps import cluster as cluster_mod

        if jobs is not None:
            fail("--jobs and --cluster: pick one (on a cluster the workers' threads run the "
                 "runs in parallel)")
        if cluster_mod.address_problem(cluster):
            fail(f"--cluster {clip(cluster)}: {cluster_mod.address_problem(cluster)}")
        if not 0 < connect_timeout <= cluster_mod.MAX_CONNECT_TIMEOUT:
            fail(f"--connect-timeout {clip(str(connect_timeout))}: expected seconds above 0 "
                 f"and at most {cluster_mod.MAX_CONNECT_TIMEOUT:g}")
    try:
        sw = sweep_mod.load(sweep_file, max_runs or sweep_mod.MAX_RUNS)
    except ConfigError as exc:
        hint = _run_config_hint(sweep_file)
        if hint:
            fail(hint)
        fail(f"{clip_path(sweep_file)}: {exc}" if exc.path else str(exc))
    # A sweep's name (default: its file's name) is printed through rich, where '[/]' in a
    # name given in the file was a MarkupError traceback: it follows the run name's rule.
    if config_mod.name_problem(sw.name) and "name" in config_mod.read_toml(sweep_file):
        fail(f"{clip_path(sweep_file)}: name: {config_mod.name_problem(sw.name)}")
    if engine is SweepEngine.processes:
        for run in sw.runs:
            check_processes_scale(len(sweep_mod.resolve(sw, run)["agents"]))
    client, failed, cluster_errors = None, 0, ()
    if cluster is not None:
        cluster_errors = (cluster_mod.ClusterError,)
        try:
            client = cluster_mod.connect(cluster, connect_timeout)
        except cluster_mod.ClusterError as exc:
            fail(str(exc))
    # A sweep resumes into its --out on purpose: no refusal of what it wrote there, but one
    # sweep at a time (the lock is held until the sweep ends).
    from swarm.apps.report import FILES as REPORT_FILES

    prepare_out(out, None, config=sweep_file, kind="sweep", writes=REPORT_FILES)
    for run in sw.runs:  # the directories of the runs to do hold no file swarm did not write
        if not (out / "runs" / run.dirname / "done").exists():
            check_writes(out / "runs" / run.dirname, (*RUN_FILES, "done"), "the sweep",
                         f"--out {clip_path(out)}: ", "choose another --out")
    try:
        if client is None:
            ran, skipped, failed = sweep_mod.execute(sw, out, jobs, engine.value,
                                                     keep=keep_runs.value)
        else:
            ran, skipped, failed = cluster_mod.execute(sw, out, client, engine.value,
                                                       keep_runs.value)
        typer.echo(f"{ran} runs done now, {skipped} already done"
                   f"{f', {failed} failed' if failed else ''}; results: {out / 'results.csv'}")
        if report_ and ran + skipped:
            from swarm.apps.report import report as write_report

            typer.echo(f"report: {write_report(out, say=typer.echo)}")
    except OSError as exc:
        fail(_cannot_finish(out, exc, "the sweep"), 4)
    except cluster_errors as exc:
        fail(str(exc), 4)
    if failed:
        fail(f"{failed} of {len(sw.runs)} runs failed (each named above with its point and "
             f"seed); results.csv has the others", 4)


@app.command()
def margin(
    margin_file: Annotated[Path, typer.Argument(help="The margin file (e.g. "
                                                     "configs/sweeps/latency-margin.toml)")],
    out: Annotated[Path, typer.Option("--out", help="Its directory (reuse it to resume)")],
    jobs: Annotated[Optional[int], typer.Option(help="Runs in parallel (default: the number "
                                                     "of cores)")] = None,
    only: Annotated[Optional[list[str]], typer.Option(
        "--only", help="Search only this controller of the file (repeatable)")] = None,
    axis: Annotated[Optional[list[str]], typer.Option(
        "--axis", help="Search only this axis of the file: sense, command or both "
                       "(repeatable)")] = None,
) -> None:
    """Find each controller's latency margin by bisection: table and figure."""
    from swarm.apps import margin as margin_mod

    if jobs is not None and not 1 <= jobs <= MAX_JOBS:
        fail(f"--jobs {clip(str(jobs))}: expected an integer from 1 to {MAX_JOBS}")
    try:
        m = margin_mod.load(margin_file, only, axis)
    except ConfigError as exc:
        fail(f"{clip_path(margin_file)}: {exc}" if exc.path else str(exc))
    prepare_out(out, None, config=margin_file, kind="margin search")
    from swarm.apps.rundir import RunFileError
    from swarm.errors import RunFailure

    try:
        margin_mod.execute(m, out, jobs, say=lambda line: typer.echo(line, err=True))
    except RunFileError as exc:  # a damaged file of an earlier search in --out
        fail(str(exc))
    except OSError as exc:
        fail(_cannot_finish(out, exc, "the margin search"), 4)
    except RunFailure as exc:  # a run with no result: the search cannot go on
        fail(f"the margin search stopped: {exc}", 4)
    typer.echo((out / "margin.md").read_text().rstrip())
    typer.echo(f"table: {out / 'margin.md'}  figure: {out / 'margin.png'}")


#: Top-level keys of a run config that a sweep file never has.
RUN_KEYS = ("run", "controller", "agents", "leader", "formation", "links", "sensing",
            "metrics", "transport")


def _run_config_hint(path: Path) -> Optional[str]:
    """If ``path`` is a run config given to swarm sweep, say so and what a sweep file holds."""
    try:
        doc = config_mod.read_toml(path)
    except ConfigError:
        return None
    keys = [k for k in RUN_KEYS if k in doc]
    if "base" in doc or not keys:
        return None
    return (f"{clip_path(path)}: this looks like a run config (it has "
            f"{', '.join(keys[:3])}), not a sweep file: a sweep file names its run config in "
            f"base = \"...\" and what to vary in [grid], [[points]] or [random] (README, "
            f"Sweeps); to run this config once: swarm up {clip_path(path)}")


@app.command()
def report(out: Annotated[Path, typer.Argument(help="A sweep directory")]) -> None:
    """Draw a sweep's figures and write its report.md."""
    if not (out / "results.csv").is_file():
        fail(f"{clip_path(out)}: expected a sweep directory with results.csv")
    from swarm.apps.report import FILES
    from swarm.apps.report import report as write_report

    check_writes(out, FILES, "swarm report", "", None)

    try:
        typer.echo(write_report(out, say=typer.echo))
    except ValueError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(_cannot_finish(out, exc, "the report"), 4)


@app.command()
def new(
    agents: Annotated[int, typer.Option("--agents", help="Number of agents, the leader included")],
    out: Annotated[Path, typer.Option("--out", help="The config file to write")],
    shape: Annotated[str, typer.Option(help="line | v | grid | helix | sphere")] = "line",
    topology: Annotated[str, typer.Option(help="chain (i follows i-1) | tree (i follows the "
                                               "nearest agent before it)")] = "chain",
    spacing: Annotated[float, typer.Option(help="Distance between neighbours [m]")] = 1.0,
    r: Annotated[float, typer.Option(help="Safety distance [m]")] = 0.3,
    scatter: Annotated[float, typer.Option(help="Start offsets, in spacings")] = 0.35,
    seed: Annotated[int, typer.Option(help="Seed of the starts and of the run")] = 1,
    duration: Annotated[float, typer.Option(help="run.duration [s]")] = 20.0,
    force: Annotated[bool, typer.Option(help="Overwrite --out")] = False,
) -> None:
    """Write a valid config for a formation of N agents (try large swarms without writing N
    tables by hand)."""
    from swarm.apps import new as new_mod

    try:
        new_mod.check_args(agents, shape, topology, spacing, r, scatter, seed, duration)
    except ValueError as exc:
        fail(str(exc))
    if out.is_dir():
        fail(f"--out {clip_path(out)}: is a folder; expected the name of the config file to "
             f"write, such as grid-16.toml")
    if out.exists() and not force:
        fail(f"--out {clip_path(out)}: already exists (use --force to overwrite)")
    try:
        doc = new_mod.make(agents, shape, topology, spacing, r, scatter, seed, duration)
        cfg = config_mod.validate(doc)
    except (ValueError, ConfigError) as exc:
        fail(str(exc))
    header = (f"# Written by: swarm new --agents {agents} --shape {shape} --topology {topology} "
              f"--spacing {spacing:g} --r {r:g} --scatter {scatter:g} --seed {seed} "
              f"--duration {duration:g}\n")
    import tomli_w

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(header + tomli_w.dumps(doc))
    except OSError as exc:
        fail(f"--out {clip_path(out)}: cannot write it ({exc.strerror})")
    typer.echo(f"{out}: {len(cfg['agents'])} agents, {shape}, {topology}")


@app.command("users")
def users_cmd(agents: Annotated[int, typer.Option("--agents", help="Agents in the run")],
              out: Annotated[Path, typer.Option("--out", help="The users file to write")]
              ) -> None:
    """Write a users file (user:password, fresh random passwords) for [transport.auth]: one
    line per process of a run of AGENTS agents. Copy the same file to every machine."""
    from swarm.apps.new import MAX_AGENTS

    if not 2 <= agents <= MAX_AGENTS:
        fail(f"--agents {clip(str(agents))}: expected an integer from 2 to {MAX_AGENTS}")
    from swarm.bus import security

    if os.path.lexists(out):
        fail(f"--out {clip_path(out)}: it exists; remove it first (it may hold passwords in "
             f"use)")
    try:
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(security.make_users(agents))
    except OSError as exc:
        fail(f"--out {clip_path(out)}: cannot write it ({exc.strerror})")
    typer.echo(f"{out}: {agents + 4} users (supervisor, world, monitor, recorder, agent-1.."
               f"agent-{agents}), readable by you only")


# ---- the processes of a run, also started by hand for runs across machines -------------------

RunIdOpt = Annotated[str, typer.Option("--run-id", help="The run's id: every key lives under "
                                                        "swarm/<run-id>/")]
ListenOpt = Annotated[list[str], typer.Option(
    "--listen", help="Zenoh endpoint to listen on (default 127.0.0.1:0, tls/ if the config "
                     "has [transport.tls], else tcp/)")]
ConnectOpt = Annotated[list[str], typer.Option("--connect", help="Zenoh endpoint to connect to "
                                                                 "(the hub)")]
SupervisedOpt = Annotated[bool, typer.Option("--supervised", hidden=True)]


def _child(role: str, ident: int, supervised: bool, body) -> None:
    """Run one role in this process (see swarm.engines.processes.child.run_role) and exit with its code."""
    from swarm.engines.processes.child import run_role

    raise typer.Exit(run_role(role, ident, supervised, body))


def _endpoints(cfg: dict, listen: list[str], connect: list[str], run_id: str
               ) -> tuple[list[str], list[str]]:
    from swarm.bus import security

    check_run_id(run_id)
    check_endpoints("--listen", listen, dial=False)
    check_endpoints("--connect", connect, dial=True)
    if cfg["transport"]["topology"] == "sparse":
        fail("transport.topology = 'sparse' is for processes that swarm up spawns (it gives "
             "each the endpoints to dial); a process started by hand finds the others by "
             "gossip: expected 'auto' or 'mesh'")
    lis = listen or cfg["transport"]["listen"] or [security.loopback(cfg)]
    con = connect or cfg["transport"]["connect"]
    problem = security.check_endpoints(cfg, [*lis, *con])
    if problem:
        fail(problem)
    check_listen("--listen" if listen else "transport.listen", lis)
    check_dial("--connect" if connect else "transport.connect", con, lis)
    return lis, con


@app.command("world")
def world_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
              listen: ListenOpt = [], connect: ConnectOpt = [],
              supervised: SupervisedOpt = False) -> None:
    """Run the world process of a run (dynamics and sensing)."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    _child("world", 0, supervised, body_of("world", cfg, run_id, lis, con))


@app.command("agent")
def agent_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt,
              id: Annotated[int, typer.Option("--id", help="Agent id, 1 = the leader")],
              set_: SetOpt = [], listen: ListenOpt = [], connect: ConnectOpt = [],
              supervised: SupervisedOpt = False) -> None:
    """Run one agent's process (its controller)."""
    cfg = load_config(config, set_)
    if not 1 <= id <= len(cfg["agents"]):
        fail(f"--id {clip(str(id))}: expected an agent id in 1..{len(cfg['agents'])}")
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    _child("agent", id, supervised, body_of("agent", cfg, run_id, lis, con, ident=id))


@app.command("monitor")
def monitor_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
                listen: ListenOpt = [], connect: ConnectOpt = [],
                live: Annotated[bool, typer.Option(help="Live terminal view")] = True,
                supervised: SupervisedOpt = False) -> None:
    """Run the monitor process: checks d_i > 0 and every pair on every tick, in real time."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    _child("monitor", 0, supervised, body_of("monitor", cfg, run_id, lis, con, live=live))


@app.command("viewer")
def viewer_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
               listen: ListenOpt = [], connect: ConnectOpt = [],
               view: Annotated[str, typer.Option(
                   "--view", help="native, web or rerun+http://127.0.0.1:PORT/proxy")
               ] = "native",
               supervised: SupervisedOpt = False) -> None:
    """Run the viewer process: the run in 3-D in Rerun (swarm up ... --external viewer)."""
    cfg = load_config(config, set_)
    check_view(view, cfg, processes=True)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    sink = start_view(view)
    try:
        _child("viewer", 0, supervised, body_of("viewer", cfg, run_id, lis, con,
                                                 view_url=sink.url))
    finally:
        sink.hold()
        sink.stop()


@app.command("recorder", hidden=True)
def recorder_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt,
                 out: Annotated[Path, typer.Option("--out")], set_: SetOpt = [],
                 listen: ListenOpt = [], connect: ConnectOpt = [],
                 supervised: SupervisedOpt = False) -> None:
    """Run the recorder process: journals every frame to OUT/frames.msgpack."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    if not out.is_dir() or not os.access(out, os.W_OK | os.X_OK):
        fail(f"--out {clip_path(out)}: expected a folder this process can write in (the "
             f"supervisor's run directory)")
    from swarm.roles.recorder.recorder import JOURNAL

    check_writes(out, [JOURNAL], "the recorder", f"--out {clip_path(out)}: ",
                 "choose another --out")
    from swarm.engines.processes.child import body_of

    _child("recorder", 0, supervised, body_of("recorder", cfg, run_id, lis, con, out=out))


_terminated: list[int] = []


def _on_sigterm(signum: int, _frame: object) -> None:
    """SIGTERM ends a command as Ctrl-C does (the same cleanup, the same line), with 143."""
    _terminated.append(signum)
    raise KeyboardInterrupt


#: The value names --help shows for options whose type does not say it.
METAVARS = {"set_": "KEY=VALUE", "listen": "ENDPOINT", "connect": "ENDPOINT", "external": "ROLE",
            "run_id": "ID"}
TYPE_NAMES = {"str": "TEXT", "int": "INTEGER", "float": "FLOAT", "Path": "PATH"}


def command():
    """The click command of ``app`` with a value name for every option and argument that takes
    a value (typer's own are type names in angle brackets, such as <list[str]>, and <bool>
    for flags): KEY=VALUE for --set, [a|b] for choices, the type's name (PATH, INTEGER, ...)
    otherwise, the argument's name for arguments."""
    cmd = typer.main.get_command(app)
    for sub in getattr(cmd, "commands", {}).values():
        for param in sub.params:
            if param.metavar is not None or getattr(param, "is_flag", False):
                continue
            desc = param.type_descriptor
            if param.param_type_name == "argument":
                param.metavar = param.name.upper()
            elif desc.is_choice and desc.choices:
                param.metavar = "[" + "|".join(str(getattr(c, "value", c))
                                               for c in desc.choices) + "]"
            else:
                bare = param.bare_type().removeprefix("list[").removesuffix("]")
                param.metavar = METAVARS.get(param.name, TYPE_NAMES.get(bare, bare.upper()))
    return cmd


def main() -> None:
    """The console entry: usage mistakes get one line on stderr and exit 2, like config ones."""
    try:
        from typer import _click as click  # typer >= 0.20 vendors click
    except ImportError:  # pragma: no cover
        import click  # type: ignore[no-redef]

    abort = getattr(click.exceptions, "Abort", KeyboardInterrupt)
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        code = command()(args=bare_view(sys.argv[1:]), standalone_mode=False)
    except getattr(click.exceptions, "NoArgsIsHelpError", ()) as exc:  # bare `swarm`: usage
        typer.echo(exc.ctx.get_help(), err=True)
        sys.exit(2)
    except click.exceptions.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx else "swarm"
        message = " ".join(exc.format_message().split())
        typer.echo(f"error: {clip(message, 2 * config_mod.ECHO_MAX)} (see '{where} --help')",
                   err=True)
        sys.exit(2)
    except (abort, KeyboardInterrupt):
        code = 130
    finally:  # however the command ended (an exit code, an interrupt, a bug): its folder is free
        _ignore_interrupts()
        release_locks()
    if code == 130 and _terminated:  # typer turns the KeyboardInterrupt into Exit(130)
        code = 128 + signal.SIGTERM
    if code in (130, 128 + signal.SIGTERM):  # Ctrl-C or SIGTERM: say what happened
        _ignore_interrupts()  # before printing: a signal inside the print would escape main
        typer.echo("error: interrupted", err=True)
    _exit_quietly(code if isinstance(code, int) else 0)


def bare_view(args: list[str]) -> list[str]:
    """``swarm up ... --view`` with no value means ``--view native``: a bare --view (last,
    or followed by an option or by the config) gets its value here, before parsing."""
    out = []
    for k, arg in enumerate(args):
        nxt = args[k + 1] if k + 1 < len(args) else None
        if arg == "--view" and (nxt is None or not (nxt in VIEW_KINDS or "://" in nxt)):
            arg = "--view=native"
        out.append(arg)
    return out


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _exit_quietly(code: int) -> None:
    """Exit with ``code`` even if Ctrl-C keeps coming while the interpreter shuts down (it
    restores the default SIGINT action then, which would turn the exit code into -2).

    After an interrupt (130, or 143 for SIGTERM) the process leaves with os._exit, past the
    interpreter's own exit: a KeyboardInterrupt that passed through an ``exec()`` of source
    text on its way to main() (dataclasses, namedtuples and our generated codecs make functions
    that way) can mark it "unhandled" in CPython, and ``python -m`` then ends the process by
    SIGINT (-2) although main() caught it (seen with strace: SIG_DFL, then kill(self, SIGINT),
    in 1 of about 6 interrupted sweeps). Everything a command writes is closed by then (with
    blocks), and its child processes are reaped."""
    _ignore_interrupts()
    sys.stdout.flush()
    sys.stderr.flush()
    if code in (130, 128 + signal.SIGTERM):
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
