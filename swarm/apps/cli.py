"""The `swarm` command line: one typer app of the commands in swarm.apps.commands, by group.
It only parses and dispatches; every role has its own main()."""

from __future__ import annotations

import signal
import sys

import typer

from swarm import config as config_mod
from swarm.apps import outdir, signals
from swarm.apps.checks import VIEW_KINDS
from swarm.apps.commands import analysis, review, roles, run, scaffold
from swarm.config import clip

# Plain help (no rich markup, which ate bracketed text such as [transport.auth]): click's
# layout, readable at 80 columns, with the value names of command() below.
app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  rich_markup_mode=None,
                  help="Emulate leader-follower formations with constructive barrier feedback.")

#: Every command and the function it runs, in the order --help lists them.
COMMANDS = {
    "up": run.up,
    "plot": review.plot, "view": review.view, "export": review.export,
    "sweep": analysis.sweep, "margin": analysis.margin, "report": analysis.report,
    "new": scaffold.new, "users": scaffold.users,
    "world": roles.world, "agent": roles.agent, "monitor": roles.monitor,
    "viewer": roles.viewer, "recorder": roles.recorder,
}
#: Commands --help does not list (swarm up's processes engine starts them).
HIDDEN = ("recorder",)

for _name, _function in COMMANDS.items():
    app.command(_name, hidden=_name in HIDDEN)(_function)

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
    signal.signal(signal.SIGTERM, signals.on_sigterm)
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
        signals.ignore_interrupts()
        outdir.release_locks()
    if code == 130 and signals.terminated:  # typer turns the KeyboardInterrupt into Exit(130)
        code = 128 + signal.SIGTERM
    if code in (130, 128 + signal.SIGTERM):  # Ctrl-C or SIGTERM: say what happened
        signals.ignore_interrupts()  # before printing: a signal inside the print would escape
        typer.echo("error: interrupted", err=True)
    signals.exit_quietly(code if isinstance(code, int) else 0)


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


if __name__ == "__main__":  # pragma: no cover
    main()
