"""swarm sweep, swarm margin and swarm report: many runs of a config, and what they say."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from swarm import config as config_mod
from swarm import engines
from swarm.apps.commands.options import SetOpt
from swarm.apps.console import cannot_finish, fail
from swarm.apps.outdir import RUN_FILES, check_writes, prepare_out
from swarm.config import ConfigError, clip, clip_path


#: --engine: every engine of the registry, by name (the batch engine by default).
SweepEngine = Enum("SweepEngine", {name: name for name in engines.NAMES}, type=str)


class KeepRuns(str, Enum):
    all = "all"
    summary = "summary"


#: At most this many runs of a sweep in parallel (each is a process, or N + 4 of them).
MAX_JOBS = 256


def sweep(
    sweep_file: Annotated[Path, typer.Argument(help="The sweep's TOML file")],
    out: Annotated[Path, typer.Option("--out", help="The sweep's directory (reuse it to "
                                                    "resume)")],
    jobs: Annotated[Optional[int], typer.Option(help="Runs in parallel (default: the number "
                                                     "of cores)")] = None,
    engine: Annotated[SweepEngine, typer.Option(
        help="batch: runs that differ only in seed, links and noise share one vectorized "
             "simulation (the same results as inprocess); inprocess; processes")
    ] = SweepEngine["batch"],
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
    _check_sweep_options(jobs, cluster, connect_timeout, max_runs)
    sw = _load_sweep(sweep_file, max_runs, engine)
    client = _connect(cluster, connect_timeout) if cluster is not None else None
    _prepare_sweep_out(out, sw, sweep_file)
    failed = _execute_sweep(sw, out, jobs, engine, keep_runs, client, report_)
    if failed:
        fail(f"{failed} of {len(sw.runs)} runs failed (each named above with its point and "
             f"seed); results.csv has the others", 4)


def _check_jobs(jobs: Optional[int]) -> None:
    if jobs is not None and not 1 <= jobs <= MAX_JOBS:
        fail(f"--jobs {clip(str(jobs))}: expected an integer from 1 to {MAX_JOBS}")


def _check_sweep_options(jobs: Optional[int], cluster: Optional[str], connect_timeout: float,
                         max_runs: Optional[int]) -> None:
    if max_runs is not None and max_runs < 1:
        fail(f"--max-runs {clip(str(max_runs))}: expected an integer >= 1")
    _check_jobs(jobs)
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


def _load_sweep(sweep_file: Path, max_runs: Optional[int], engine: SweepEngine):
    """The sweep of ``sweep_file`` (swarm.apps.sweep.load), checked for ``engine``."""
    from swarm.apps import sweep as sweep_mod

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
    try:  # every run, before any starts: what the engine cannot run is refused now
        sweep_mod.check_engine(sw, engine.value)
    except engines.Refused as exc:
        fail(str(exc))
    return sw


def _connect(cluster: str, connect_timeout: float):
    """The Dask client of the scheduler at ``cluster`` (exit 2 if it cannot be reached)."""
    from swarm.apps import cluster as cluster_mod

    try:
        return cluster_mod.connect(cluster, connect_timeout)
    except cluster_mod.ClusterError as exc:
        fail(str(exc))


def _prepare_sweep_out(out: Path, sw, sweep_file: Path) -> None:
    # A sweep resumes into its --out on purpose: no refusal of what it wrote there, but one
    # sweep at a time (the lock is held until the sweep ends).
    from swarm.apps.report import FILES as REPORT_FILES

    prepare_out(out, None, config=sweep_file, kind="sweep", writes=REPORT_FILES)
    for run in sw.runs:  # the directories of the runs to do hold no file swarm did not write
        if not (out / "runs" / run.dirname / "done").exists():
            check_writes(out / "runs" / run.dirname, (*RUN_FILES, "done"), "the sweep",
                         f"--out {clip_path(out)}: ", "choose another --out")


def _execute_sweep(sw, out: Path, jobs: Optional[int], engine: SweepEngine, keep_runs: KeepRuns,
                   client, report_: bool) -> int:
    """The sweep's runs, here (``client`` None) or on a cluster, and its report: the number
    of runs that failed (exit 4 if the sweep itself cannot go on)."""
    from swarm.apps import sweep as sweep_mod
    from swarm.apps.results import StaleRun

    cluster_errors: tuple = ()
    if client is not None:
        from swarm.apps import cluster as cluster_mod

        cluster_errors = (cluster_mod.ClusterError,)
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
    except StaleRun as exc:  # a run done there from an edited base: refused, kept
        fail(str(exc))
    except OSError as exc:
        fail(cannot_finish(out, exc, "the sweep"), 4)
    except cluster_errors as exc:
        fail(str(exc), 4)
    return failed


def margin(
    margin_file: Annotated[Path, typer.Argument(help="A margin file, e.g. "
                                                     "configs/sweeps/latency-margin.toml")],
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

    _check_jobs(jobs)
    try:
        m = margin_mod.load(margin_file, only, axis)
    except ConfigError as exc:
        fail(f"{clip_path(margin_file)}: {exc}" if exc.path else str(exc))
    from swarm import engines

    try:
        margin_mod.check(m)
    except engines.Refused as exc:
        fail(f"{clip_path(margin_file)}: {exc}")
    prepare_out(out, None, config=margin_file, kind="margin search")
    from swarm.apps.rundir import RunFileError
    from swarm.errors import RunFailure

    try:
        margin_mod.execute(m, out, jobs, say=lambda line: typer.echo(line, err=True))
    except RunFileError as exc:  # a damaged file of an earlier search in --out
        fail(str(exc))
    except OSError as exc:
        fail(cannot_finish(out, exc, "the margin search"), 4)
    except RunFailure as exc:  # a run with no result: the search cannot go on
        fail(f"the margin search stopped: {exc}", 4)
    typer.echo((out / "margin.md").read_text().rstrip())
    typer.echo(f"table: {out / 'margin.md'}  figure: {out / 'margin.png'}")


def calibrate(
    config: Annotated[Path, typer.Argument(help="A config with network.namespaces = true")],
    out: Annotated[Path, typer.Option("--out", help="The TOML fragment to write")],
    set_: SetOpt = [],
    duration: Annotated[float, typer.Option(help="Seconds of realtime to measure")] = 5.0,
    runs: Annotated[int, typer.Option(help="Runs to measure; the fit takes their median "
                                           "quantiles")] = 3,
    force: Annotated[bool, typer.Option(help="Replace --out if it exists")] = False,
) -> None:
    """Measure the kernel links of [network] and write the reliable link model that fits."""
    from swarm.apps import calibrate as calibrate_mod
    from swarm.apps.checks import load_config

    cfg = load_config(config, set_)
    if not cfg["network"]["namespaces"]:
        fail(f"{clip_path(config)}: swarm calibrate measures the kernel links of [network]: "
             f"expected network.namespaces = true (--set network.namespaces=true)")
    if cfg["network"]["protocol"] != "tcp":
        fail(f"{clip_path(config)}: swarm calibrate fits the reliable model of links over "
             f"TCP (over UDP a lost packet is a lost message: the lossy model, dropout = "
             f"network.loss): expected network.protocol = 'tcp'")
    if not 0.5 <= duration <= 3600:
        fail(f"--duration {clip(str(duration))}: expected seconds from 0.5 to 3600")
    if not 1 <= runs <= 100:
        fail(f"--runs {runs}: expected a number of runs from 1 to 100")
    if out.exists() and not force:
        fail(f"--out {clip_path(out)}: exists; choose another or pass --force")
    try:
        engines.get("processes").check({**cfg, "run": {**cfg["run"], "mode": "realtime"}})
        summaries = [calibrate_mod.measure(cfg, duration) for _ in range(runs)]
    except engines.Refused as exc:
        fail(str(exc))
    except RuntimeError as exc:
        fail(str(exc), 4)
    fitted = calibrate_mod.fit(cfg, summaries)
    if not fitted:
        fail("the calibration run timed no message: nothing to fit", 4)
    try:
        out.write_text(calibrate_mod.fragment(str(config), cfg, fitted, duration, runs))
    except OSError as exc:
        fail(f"--out {clip_path(out)}: cannot write it ({exc.strerror})")
    typer.echo(out.read_text().rstrip())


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
        fail(cannot_finish(out, exc, "the report"), 4)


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
