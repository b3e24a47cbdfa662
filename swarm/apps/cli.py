"""The `swarm` command line: one typer app of the commands in swarm.apps.commands, by group.
It only parses and dispatches: the engines (swarm.engines) check and run."""

from __future__ import annotations

import os
import signal
import sys
import types
import typing
from enum import Enum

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
    "calibrate": analysis.calibrate,
    "new": scaffold.new, "users": scaffold.users,
    "world": roles.world, "agent": roles.agent, "agents": roles.agents, "monitor": roles.monitor,
    "viewer": roles.viewer, "recorder": roles.recorder,
}
for _name, _function in COMMANDS.items():
    _settings = roles.PASS_THROUGH if _function in roles.ROLE_COMMANDS.values() else {}
    app.command(_name, context_settings=_settings, add_help_option=not _settings)(_function)

#: The value names --help shows for options whose type does not say it.
METAVARS = {"set_": "KEY=VALUE", "listen": "ENDPOINT", "connect": "ENDPOINT", "external": "ROLE",
            "run_id": "ID"}
TYPE_NAMES = {"str": "TEXT", "int": "INTEGER", "float": "FLOAT", "Path": "PATH"}


def command():
    """The click command of ``app`` with a value name for every option and argument that takes
    a value (typer's own are type names in angle brackets, such as <list[str]>, and <bool>
    for flags): KEY=VALUE for --set, [a|b] for choices, the type's name (PATH, INTEGER, ...)
    otherwise, the argument's name for arguments. The type is the one the command's function
    declares."""
    cmd = typer.main.get_command(app)
    for name, sub in cmd.commands.items():
        hints = typing.get_type_hints(COMMANDS[name])
        for param in sub.params:
            if param.metavar is None and not getattr(param, "is_flag", False):
                param.metavar = _value_name(param, hints[param.name])
    return cmd


def _value_name(param, hint) -> str:
    if param.param_type_name == "argument":
        return param.name.upper()
    kind = _one_value(hint)
    if isinstance(kind, type) and issubclass(kind, Enum):
        return "[" + "|".join(str(member.value) for member in kind) + "]"
    name = getattr(kind, "__name__", str(kind))
    return METAVARS.get(param.name, TYPE_NAMES.get(name, name.upper()))


def _one_value(hint):
    """The type of one value of an option declared ``hint``: Optional[list[Path]] -> Path."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType, list):
        return _one_value(next(a for a in typing.get_args(hint) if a is not type(None)))
    return hint


def main() -> None:
    """The console entry: usage mistakes get one line on stderr and exit 2, like config ones."""
    signal.signal(signal.SIGTERM, signals.on_sigterm)
    args = bare_view(sys.argv[1:])
    empty = empty_path(args)
    if empty:
        typer.echo(f"error: {empty} '': expected a path (an empty one would be the working "
                   f"directory; say . for that)", err=True)
        sys.exit(2)
    try:
        code = command()(args=args, standalone_mode=False)
    except typer.TyperException as exc:  # what typer (its click) refuses as it parses
        if exc.exit_code != 2:  # not a usage mistake: as any other exception
            raise
        _usage_mistake(exc, bare=not args)
    except KeyboardInterrupt:
        code = 130
    finally:  # however the command ended (an exit code, an interrupt, a bug): its folder is free
        signals.ignore_interrupts()
        outdir.release_locks()
    if code == 130:  # typer turns the KeyboardInterrupt into Exit(130); SIGTERM's is 143
        code = signals.interrupted_code()
    if code in (130, 128 + signal.SIGTERM):  # Ctrl-C or SIGTERM: say what happened
        signals.ignore_interrupts()  # before printing: a signal inside the print would escape
        typer.echo("error: interrupted", err=True)
    signals.exit_quietly(code if isinstance(code, int) else 0)


def _usage_mistake(exc: typer.TyperException, bare: bool) -> None:
    """Exit 2: a bare `swarm` with its usage on stderr, any other mistake with one line that
    names it and the command's --help."""
    if bare:  # typer's message is the help
        typer.echo(exc.format_message(), err=True)
        sys.exit(2)
    ctx = getattr(exc, "ctx", None)
    where = ctx.command_path if ctx else "swarm"
    message = " ".join(exc.format_message().split())
    typer.echo(f"error: {clip(message, 2 * config_mod.ECHO_MAX)} (see '{where} --help')",
               err=True)
    sys.exit(2)


#: The options whose value is a path that swarm writes.
PATH_OPTIONS = ("--out", "--mcap", "--to")


def empty_path(args: list[str]) -> str | None:
    """The path option given an empty value (``--out ''``, ``--out=``: an unset shell
    variable), which typer would take for the working directory; or None."""
    for k, arg in enumerate(args):
        name, eq, value = arg.partition("=")
        if name in PATH_OPTIONS and ((eq and not value) or (
                not eq and k + 1 < len(args) and args[k + 1] == "")):
            return name
    return None


def bare_view(args: list[str]) -> list[str]:
    """``swarm up ... --view`` with no value means ``--view native``: a bare --view (last,
    or followed by an option or by the config: a .toml name or a file) gets its value here,
    before parsing. Anything else after it is its value, which check_view judges."""
    out = []
    for k, arg in enumerate(args):
        nxt = args[k + 1] if k + 1 < len(args) else None
        if arg == "--view" and (nxt is None or not (nxt in VIEW_KINDS or "://" in nxt) and (
                nxt.startswith("-") or nxt.endswith(".toml") or os.path.isfile(nxt))):
            arg = "--view=native"
        out.append(arg)
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
