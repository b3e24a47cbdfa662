"""swarm up: a config run once, in an engine, into a run directory, and its summary."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from swarm.apps import signals
from swarm.apps.checks import (check_dial, check_endpoints, check_listen, check_processes_scale,
                               check_run_id, check_view, check_viewer_auth, load_config,
                               start_view)
from swarm.apps.commands.options import SetOpt
from swarm.apps.console import cannot_finish, fail, print_summary
from swarm.apps.outdir import prepare_out
from swarm.config import clip, clip_path


class Engine(str, Enum):
    processes = "processes"
    inprocess = "inprocess"


class Mode(str, Enum):
    lockstep = "lockstep"
    realtime = "realtime"


OutOpt = Annotated[Optional[Path], typer.Option("--out", help="Run directory (default "
                                                               "runs/<name>-<timestamp>)")]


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
    cfg = load_config(config, set_, mode.value if mode is not None else None)
    external_roles = check_engine(engine, cfg, view, listen, connect, run_id, external)
    directory = prepare_out(out, cfg, force, config)
    from swarm.roles.recorder.recorder import write_config

    try:
        write_config(directory, cfg)
    except OSError as exc:
        fail(f"--out {clip_path(directory)}: cannot write in it ({exc.strerror})")
    sink = start_view(view) if view is not None else None
    try:
        summary, code = run_in_engine(engine, cfg, directory, run_id, listen, connect, live,
                                      plots, external_roles, sink.url if sink else None)
        print_summary(directory, summary)
        if sink is not None and code == 0:
            sink.hold()
    finally:
        if sink is not None:
            sink.stop()
    if code:
        raise typer.Exit(code)
    if fail_on_collision and summary.get("verdict") != "safe":
        raise typer.Exit(3)  # collided, diverged, or no verdict (swarm.safety.verdict)


# ---- the engines: what swarm up checks of its engine (check_engine), and the run in it
# (run_in_engine) -------------------------------------------------------------------------------


def check_engine(engine: Engine, cfg: dict, view: Optional[str], listen: list[str],
                 connect: list[str], run_id: Optional[str], external: list[str]) -> set:
    """swarm up's checks before its run directory is made (exit 2 on the first that fails):
    the view, the endpoints and the run id, and what the engine cannot run (--external, a
    realtime run in process, more agents than the processes engine is tested with). Returns
    the roles started by hand (--external)."""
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
    return external_roles


def run_in_engine(engine: Engine, cfg: dict, directory: Path, run_id: Optional[str],
                  listen: list[str], connect: list[str], live: bool, plots: bool,
                  external_roles: set, view_url: Optional[str]) -> tuple[dict, int]:
    """swarm up's run in its engine, and its figures: (summary, exit code)."""
    try:
        if engine is Engine.inprocess:
            from swarm.engines import inprocess
            from swarm.errors import RunFailure, RunInterrupted

            code = 0
            try:
                summary = inprocess.run(cfg, directory, view_url=view_url,
                                        on_interrupt=signals.ignore_interrupts)
            except RunFailure as exc:  # what was recorded is written; the run failed
                fail(f"{exc} ({_recorded(directory)})", 4)
            except RunInterrupted as stop:  # what was recorded is written: say where it got
                summary = stop.summary
                code = signals.interrupted_code()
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
                signals.ignore_interrupts()  # must not cut
        if plots and summary.get("ticks", 0) > 1:
            from swarm.apps.plot import plot_run

            plot_run(directory)
    except OSError as exc:  # the folder made unwritable, the disk full: what is written stays
        fail(cannot_finish(directory, exc), 4)
    return summary, code


def _recorded(directory: Path) -> str:
    """What a failed run left: "20 of 201 ticks recorded in DIR"."""
    import json

    try:
        s = json.loads((directory / "summary.json").read_text())
        return f"{s['ticks']} of {s['ticks_expected']} ticks recorded in {clip_path(directory)}"
    except (OSError, ValueError, KeyError, TypeError):
        return f"nothing recorded in {clip_path(directory)}"
