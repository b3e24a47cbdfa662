"""The `swarm` command line. It only parses and dispatches; every role has its own main()."""

from __future__ import annotations

import os
import sys
from datetime import datetime
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from swarm import config as config_mod
from swarm.config import ConfigError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Emulate leader-follower formations with constructive barrier feedback.")


class Engine(str, Enum):
    processes = "processes"
    inprocess = "inprocess"


class SweepEngine(str, Enum):
    batch = "batch"
    inprocess = "inprocess"
    processes = "processes"


class Mode(str, Enum):
    lockstep = "lockstep"
    realtime = "realtime"


def fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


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


def prepare_out(out: Optional[Path], cfg: dict) -> Path:
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{cfg['run']['name']}-{stamp}"
    if out.exists() and not out.is_dir():
        fail(f"--out {out}: expected a directory, found a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"--out {out}: cannot create it ({exc.strerror})")
    return out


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
) -> None:
    """Run a config: the world, every agent and the monitor, and leave a run directory."""
    cfg = load_config(config, set_, mode)
    if external and engine is Engine.inprocess:
        fail("--external needs --engine processes")
    from swarm.engines.processes.supervisor import parse_external

    try:
        external_roles = parse_external(external, len(cfg["agents"]))
        if engine is not Engine.inprocess:
            from swarm.engines.processes import topology

            topology.resolve(cfg, external_roles)
    except ValueError as exc:
        fail(str(exc))
    if engine is Engine.inprocess and cfg["run"]["mode"] == "realtime":
        fail("run.mode = 'realtime' needs --engine processes (the in-process engine is "
             "lockstep only)")
    from swarm.bus import security

    problem = security.check_endpoints(cfg, [*listen, *connect, *cfg["transport"]["listen"],
                                             *cfg["transport"]["connect"]])
    if problem:
        fail(problem)
    directory = prepare_out(out, cfg)
    from swarm.roles.recorder.recorder import write_config

    write_config(directory, cfg)
    if engine is Engine.inprocess:
        from swarm.engines import inprocess

        summary = inprocess.run(cfg, directory)
        code = 0
    else:
        from swarm.engines.processes import supervisor

        summary, code = supervisor.run(cfg, directory, run_id=run_id, listen=listen,
                                       connect=connect, live=live, external=external_roles)
        if code > 128:  # ended by a signal: what is left is reporting, which Ctrl-C must not cut
            _ignore_ctrl_c()
    if plots and summary.get("ticks", 0) > 1:
        from swarm.apps.plot import plot_run

        plot_run(directory)
    _print_summary(directory, summary)
    if code:
        raise typer.Exit(code)
    if fail_on_collision and summary.get("monitor", summary).get("collided"):
        raise typer.Exit(3)


def _print_summary(directory: Path, s: dict) -> None:
    from rich.console import Console

    con = Console(stderr=False)
    if "min_d" not in s:
        con.print(f"[red]no trajectory recorded[/red] -> {directory}")
        return
    verdict = "[red]COLLISION[/red]" if s["collided"] else "[green]no collision[/green]"
    ordered = sorted(s["min_d"].items(), key=lambda kv: kv[1])
    mins = ", ".join(f"d{k} {v:.3f}" for k, v in (ordered if len(ordered) <= 6 else ordered[:3]))
    if len(ordered) > 6:
        mins += f" (smallest 3 of {len(ordered)} edges)"
    con.print(f"{verdict}  min {mins}  | min pair distance {s['min_pair_distance']:.3f} m  "
              f"| final tracking error {s['final_tracking_error']:.2e} m  "
              f"| {s['ticks']} ticks at {s.get('ticks_per_second') or 0:.0f} ticks/s")
    con.print(f"run directory: {directory}")


@app.command()
def plot(
    run_dir: Annotated[Path, typer.Argument(help="A run directory")],
    overlay: Annotated[Optional[Path], typer.Option(help="A second run drawn dashed (e.g. "
                                                         "barrier off)")] = None,
) -> None:
    """Redraw a run's figures, optionally over a second run the way the paper's Fig. 5-6 do."""
    from swarm.apps.plot import plot_run

    for d in [run_dir] + ([overlay] if overlay else []):
        if not (d / "trajectory.npz").is_file():
            fail(f"{d}: expected a run directory with trajectory.npz")
    for path in plot_run(run_dir, overlay):
        typer.echo(path)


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
) -> None:
    """Run a base config over a grid, a list or random samples of dotted keys, with seeds."""
    from swarm.apps import sweep as sweep_mod

    try:
        sw = sweep_mod.load(sweep_file)
    except ConfigError as exc:
        fail(f"{sweep_file}: {exc}" if exc.path else str(exc))
    if jobs is not None and jobs < 1:
        fail(f"--jobs {jobs}: expected an integer >= 1")
    prepare_out(out, {"run": {"name": sw.name}})
    ran, skipped = sweep_mod.execute(sw, out, jobs, engine.value)
    typer.echo(f"{ran} runs done now, {skipped} already done; results: {out / 'results.csv'}")
    if report_:
        from swarm.apps.report import report as write_report

        typer.echo(f"report: {write_report(out)}")


@app.command()
def report(out: Annotated[Path, typer.Argument(help="A sweep directory")]) -> None:
    """Draw a sweep's figures and write its report.md."""
    if not (out / "results.csv").is_file():
        fail(f"{out}: expected a sweep directory with results.csv")
    from swarm.apps.report import report as write_report

    try:
        typer.echo(write_report(out))
    except ValueError as exc:
        fail(str(exc))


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

    if out.exists() and not force:
        fail(f"--out {out}: already exists (use --force to overwrite)")
    try:
        doc = new_mod.make(agents, shape, topology, spacing, r, scatter, seed, duration)
        cfg = config_mod.validate(doc)
    except (ValueError, ConfigError) as exc:
        fail(str(exc))
    out.parent.mkdir(parents=True, exist_ok=True)
    header = (f"# Written by: swarm new --agents {agents} --shape {shape} --topology {topology} "
              f"--spacing {spacing:g} --r {r:g} --seed {seed}\n")
    import tomli_w

    out.write_text(header + tomli_w.dumps(doc))
    typer.echo(f"{out}: {len(cfg['agents'])} agents, {shape}, {topology}")


@app.command("users")
def users_cmd(agents: Annotated[int, typer.Option("--agents", help="Agents in the run")],
              out: Annotated[Path, typer.Option("--out", help="The users file to write")]
              ) -> None:
    """Write a users file (user:password, fresh random passwords) for [transport.auth]: one
    line per process of a run of AGENTS agents. Copy the same file to every machine."""
    if agents < 2:
        fail(f"--agents {agents}: expected at least 2")
    from swarm.bus import security

    if out.exists():
        fail(f"--out {out}: it exists; remove it first (it may hold passwords in use)")
    try:
        out.touch(mode=0o600)
        out.write_text(security.make_users(agents))
    except OSError as exc:
        fail(f"--out {out}: cannot write it ({exc.strerror})")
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


def _endpoints(cfg: dict, listen: list[str], connect: list[str]) -> tuple[list[str], list[str]]:
    from swarm.bus import security

    if cfg["transport"]["topology"] == "sparse":
        fail("transport.topology = 'sparse' is for processes that swarm up spawns (it gives "
             "each the endpoints to dial); a process started by hand finds the others by "
             "gossip: expected 'auto' or 'mesh'")
    lis = listen or cfg["transport"]["listen"] or [security.loopback(cfg)]
    con = connect or cfg["transport"]["connect"]
    problem = security.check_endpoints(cfg, [*lis, *con])
    if problem:
        fail(problem)
    return lis, con


@app.command("world")
def world_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
              listen: ListenOpt = [], connect: ConnectOpt = [],
              supervised: SupervisedOpt = False) -> None:
    """Run the world process of a run (dynamics and sensing)."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect)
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
        fail(f"--id {id}: expected an agent id in 1..{len(cfg['agents'])}")
    lis, con = _endpoints(cfg, listen, connect)
    from swarm.engines.processes.child import body_of

    _child("agent", id, supervised, body_of("agent", cfg, run_id, lis, con, ident=id))


@app.command("monitor")
def monitor_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
                listen: ListenOpt = [], connect: ConnectOpt = [],
                live: Annotated[bool, typer.Option(help="Live terminal view")] = True,
                supervised: SupervisedOpt = False) -> None:
    """Run the monitor process: checks d_i > 0 and every pair on every tick, in real time."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect)
    from swarm.engines.processes.child import body_of

    _child("monitor", 0, supervised, body_of("monitor", cfg, run_id, lis, con, live=live))


@app.command("recorder", hidden=True)
def recorder_cmd(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt,
                 out: Annotated[Path, typer.Option("--out")], set_: SetOpt = [],
                 listen: ListenOpt = [], connect: ConnectOpt = [],
                 supervised: SupervisedOpt = False) -> None:
    """Run the recorder process: journals every frame to OUT/frames.msgpack."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect)
    from swarm.engines.processes.child import body_of

    _child("recorder", 0, supervised, body_of("recorder", cfg, run_id, lis, con, out=out))


def main() -> None:
    """The console entry: usage mistakes get one line on stderr and exit 2, like config ones."""
    try:
        from typer import _click as click  # typer >= 0.20 vendors click
    except ImportError:  # pragma: no cover
        import click  # type: ignore[no-redef]

    abort = getattr(click.exceptions, "Abort", KeyboardInterrupt)
    try:
        code = app(standalone_mode=False)
    except click.exceptions.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx else "swarm"
        typer.echo(f"error: {exc.format_message()} (see '{where} --help')", err=True)
        sys.exit(2)
    except (abort, KeyboardInterrupt):
        code = 130
    if code == 130:  # typer turns Ctrl-C into Exit(130); say what happened
        _ignore_ctrl_c()  # before printing: a Ctrl-C inside the print would escape main
        typer.echo("error: interrupted", err=True)
    _exit_quietly(code if isinstance(code, int) else 0)


def _ignore_ctrl_c() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _exit_quietly(code: int) -> None:
    """Exit with ``code`` even if Ctrl-C keeps coming while the interpreter shuts down (it
    restores the default SIGINT action then, which would turn the exit code into -2).

    After an interrupt (130) the process leaves with os._exit, past the interpreter's own
    exit: a KeyboardInterrupt that passed through an ``exec()`` of source text on its way to
    main() (dataclasses, namedtuples and our generated codecs make functions that way) can
    mark it "unhandled" in CPython, and ``python -m`` then ends the process by SIGINT (-2)
    although main() caught it (seen with strace: SIG_DFL, then kill(self, SIGINT), in 1 of about 6
    interrupted sweeps). Everything a command writes is closed by then (with blocks), and
    its child processes are reaped."""
    _ignore_ctrl_c()
    sys.stdout.flush()
    sys.stderr.flush()
    if code == 130:
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
