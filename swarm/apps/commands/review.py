"""swarm plot, swarm view and swarm export: a recorded run's figures, its replay in 3-D, and
the run as MCAP."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from swarm import config as config_mod
from swarm.apps.checks import check_view, start_view
from swarm.apps.console import cannot_finish, fail
from swarm.apps.outdir import RUN_FILES, check_writes
from swarm.config import ConfigError, clip, clip_path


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
    from swarm.apps.animation import ANIMATION_FILE, animate_run
    from swarm.apps.plot import figure_names, plot_run

    for d in [run_dir] + ([overlay] if overlay else []):
        if not (d / "trajectory.npz").is_file():
            fail(f"{clip_path(d)}: expected a run directory with trajectory.npz")
    if to is not None and to.exists() and not to.is_dir():
        fail(f"--to {clip_path(to)}: expected a directory, found a file")
    target = to if to is not None else run_dir
    check_plot_target(run_dir, to, [*figure_names(overlay), *([ANIMATION_FILE] if animate
                                                              else [])])
    from swarm.apps.rundir import OverlayError, RunFileError

    try:
        paths = plot_run(run_dir, overlay, target, say=lambda line: typer.echo(line, err=True))
        if animate:
            paths.append(animate_run(run_dir, target / ANIMATION_FILE))
    except (RunFileError, OverlayError) as exc:  # a damaged file, another formation: named
        fail(str(exc))
    except ValueError as exc:  # a run that cannot be drawn, an overlay of another formation
        fail(clip(str(exc), 2 * config_mod.ECHO_MAX))
    except OSError as exc:
        fail(cannot_finish(target, exc, "the figures"), 4)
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


def check_target(option: str, path: Path, force: bool, suffix: str) -> None:
    """Exit 2 unless ``path``, a file a user named to be written, can be: a name ending in
    ``suffix``, in a folder that exists, not a folder, and not there already unless ``force``."""
    if path.suffix != suffix:
        fail(f"{option} {clip_path(path)}: expected a file name ending in {suffix}")
    if not path.parent.is_dir():
        fail(f"{option} {clip_path(path)}: its folder does not exist")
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


def view(
    run_dir: Annotated[Path, typer.Argument(help="A run directory, finished or interrupted")],
    save: Annotated[Optional[Path], typer.Option(help="Write the recording to this .rrd file "
                                                      "instead of opening a viewer")] = None,
    overlay: Annotated[Optional[Path], typer.Option(help="A second run shown beside it (e.g. "
                                                         "barrier off)")] = None,
    viewer: Annotated[str, typer.Option(
        "--viewer", "--view", help="native (a window), web (the web viewer on 127.0.0.1) or "
                                   "rerun+http://127.0.0.1:PORT/proxy (a viewer already "
                                   "open); --view as in swarm up")] = "native",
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
        check_target("--save", save, force, ".rrd")
    else:
        check_view(viewer, flag="--viewer")
    from swarm.apps.rundir import RunFileError, incomplete_warning, overlay_problem
    from swarm.apps.view import load_run, replay

    try:  # read and checked before any viewer starts
        runs = [load_run(d) for d in [run_dir] + ([overlay] if overlay else [])]
    except RunFileError as exc:
        fail(str(exc))
    if overlay:
        problem = overlay_problem(run_dir, runs[0].arrays["parent"], overlay,
                                  runs[1].arrays["parent"])
        if problem:
            fail(problem)
    for run in runs:
        if run.incomplete:
            typer.echo(incomplete_warning(run, "its replay holds"), err=True)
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
    check_target("--mcap", mcap, force, ".mcap")
    from swarm.apps.export import export_mcap
    from swarm.apps.rundir import RunFileError

    try:
        counts = export_mcap(run_dir, mcap, say=lambda line: typer.echo(line, err=True))
    except RunFileError as exc:  # a damaged file of the run: named in the message
        fail(str(exc))
    except (OSError, ValueError, ConfigError) as exc:
        fail(f"{clip_path(run_dir)}: cannot export it ({clip(str(exc), 300)})", 4)
    typer.echo(f"{mcap}: {sum(counts.values())} messages on {len(counts)} channels")
