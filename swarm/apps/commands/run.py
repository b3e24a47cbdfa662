"""swarm up: a config run once, in an engine, into a run directory, and its summary."""

from __future__ import annotations

from dataclasses import replace
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from swarm import engines
from swarm.apps import signals
from swarm.apps.checks import check_view, load_config, start_view
from swarm.apps.commands.options import SetOpt
from swarm.apps.console import cannot_finish, fail, print_summary
from swarm.apps.outdir import prepare_out
from swarm.text import clip


#: --engine: every engine of the registry, by name.
Engine = Enum("Engine", {name: name for name in engines.NAMES}, type=str)
ENGINE_HELP = "; ".join(f"{name}: {engines.get(name).summary}" for name in ("processes",
                                                                             "inprocess",
                                                                             "batch"))

class Mode(str, Enum):
    lockstep = "lockstep"
    realtime = "realtime"


OutOpt = Annotated[Optional[Path], typer.Option("--out", help="Run directory (default "
                                                               "runs/<name>-<timestamp>)")]


def up(
    config: Annotated[Path, typer.Argument(help="The run's TOML config.")],
    engine: Annotated[Engine, typer.Option(help=ENGINE_HELP)] = Engine["processes"],
    out: OutOpt = None,
    set_: SetOpt = [],
    mode: Annotated[Optional[Mode], typer.Option(help="Override run.mode")] = None,
    agents_per_process: Annotated[Optional[int], typer.Option(
        metavar="K", min=1, max=4096, help="Override run.agents_per_process: K agents to a process "
                          "(processes)")] = None,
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
    if agents_per_process is not None:  # checked by the config's validator, as --set is
        set_ = [*set_, f"run.agents_per_process={agents_per_process}"]
    cfg = load_config(config, set_, mode.value if mode is not None else None)
    runner = engines.get(engine.value)
    options = engines.RunOptions(run_id=run_id, listen=tuple(listen), connect=tuple(connect),
                                 external=tuple(external), live=live, view_url=view,
                                 on_interrupt=signals.ignore_interrupts)
    if view is not None:
        check_view(view)
    try:  # before the run directory is made: a refused run leaves nothing
        runner.check(cfg, options)
    except engines.Refused as exc:
        fail(str(exc))
    directory = prepare_out(out, cfg, force, config)
    sink = start_view(view) if view is not None else None
    try:
        outcome = run_in(runner, cfg, directory, replace(options, view_url=sink and sink.url),
                         plots)
        print_summary(directory, outcome.summary)
        if sink is not None and outcome.code == engines.DONE:
            sink.hold()
    finally:
        if sink is not None:
            sink.stop()
    if outcome.code:
        raise typer.Exit(outcome.code)
    if fail_on_collision and outcome.summary.get("verdict") != "safe":
        raise typer.Exit(3)  # collided, diverged, or no verdict (swarm.safety.verdict)


def run_in(runner: engines.Engine, cfg: dict, directory: Path, options: engines.RunOptions,
           plots: bool) -> engines.Outcome:
    """swarm up's run in its engine, and its figures. A failed run has said why (its engine
    did, on stderr, as it happened); an interrupted one gets the CLI's code for its signal."""
    try:
        outcome = runner.run(cfg, directory, options)
        if outcome.code == engines.INTERRUPTED:  # (143 if it was SIGTERM that the CLI took)
            outcome.code = signals.interrupted_code()
        if plots and outcome.summary.get("ticks", 0) > 1:
            from swarm.apps.plot import plot_run

            try:
                plot_run(directory)
            except ValueError as exc:  # (RunFileError) what the run wrote is kept, undrawn
                typer.echo(f"warning: no figures: {clip(str(exc), 300)}", err=True)
    except engines.Refused as exc:  # the run directory cannot be written
        fail(str(exc))
    except OSError as exc:  # the folder made unwritable, the disk full: what is written stays
        fail(cannot_finish(directory, exc), 4)
    return outcome
