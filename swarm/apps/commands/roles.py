"""The processes of a run, one command each (world, agent, monitor, viewer, recorder): what
swarm up's processes engine spawns, also started by hand for runs across machines. Their
options are the role processes' one parser's (swarm.runtime.process.parser), which also gives
their --help; here only the viewer's window and the recorder's folder are added."""

from __future__ import annotations

import typer

from swarm import engines
from swarm.apps.checks import check_view, load_config, start_view
from swarm.apps.console import fail
from swarm.apps.outdir import check_writes
from swarm.config import clip_path
from swarm.runtime.process import ROLES, UsageError

#: typer hands every argument to the role's own parser, --help included.
PASS_THROUGH = {"allow_extra_args": True, "ignore_unknown_options": True,
                "help_option_names": []}


def _run(role: str, ctx: typer.Context, command: str | None = None) -> None:
    """Run ``role`` as ``swarm COMMAND`` (default: the role's name) says."""
    processes = engines.get("processes")
    try:
        args, cfg, ns = processes.prepare_role(role, ctx.args, load_config,
                                               host=command == "agents")
    except UsageError as exc:
        fail(f"{exc} (see 'swarm {command or role} --help')" if "argument" in str(exc)
             else str(exc))
    if role == "recorder":
        from swarm.roles.recorder.recorder import JOURNAL

        check_writes(args.out, [JOURNAL], "the recorder", f"--out {clip_path(args.out)}: ",
                     "choose another --out")
    unreachable = processes.alone(args)
    if unreachable:
        fail(unreachable)
    if role != "viewer":
        raise typer.Exit(processes.run_role(args, cfg))
    check_view(ns.view)
    sink = start_view(ns.view)
    args.view_url = sink.url
    try:
        code = processes.run_role(args, cfg)
    finally:
        sink.hold()
        sink.stop()
    raise typer.Exit(code)


def _command(role: str):
    def command(ctx: typer.Context) -> None:
        _run(role, ctx)

    command.__name__ = role
    command.__doc__ = ROLES[role]
    return command


ROLE_COMMANDS = {role: _command(role) for role in ("world", "agent", "monitor", "viewer",
                                                   "recorder")}
world, agent, monitor, viewer, recorder = ROLE_COMMANDS.values()


def agents(ctx: typer.Context) -> None:
    """Run an agent host: the agents --ids names (65-128, 1,3,5-7) in this one process, each
    its own participant of the run (swarm agent --ids)."""
    _run("agent", ctx, "agents")


ROLE_COMMANDS["agents"] = agents
