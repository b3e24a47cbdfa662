"""What the commands check before anything starts (exit 2 and one line otherwise): the
config and a 3-D view; and the viewer a command starts (exit 4 if it cannot). What an engine
can run, it checks itself (swarm.engines)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from swarm import config as config_mod
from swarm.apps.console import fail
from swarm.config import ConfigError


def load_config(path: Path, overrides: list[str], mode: Optional[str] = None) -> dict:
    """The config at ``path`` with ``overrides`` (--set) and ``mode`` (run.mode) applied; a
    warning on stderr for each key it gives that the run never reads, and for a duration that
    is no whole number of steps (config.warnings)."""
    try:
        if mode is not None:
            overrides = [*overrides, f"run.mode={mode}"]
        cfg, doc = config_mod.load_document(path, overrides)
        for line in config_mod.warnings(doc, cfg):
            typer.echo(f"warning: {line}", err=True)
        return cfg
    except config_mod.OverrideError as exc:
        fail(str(exc))
    except ConfigError as exc:
        fail(f"{path}: {exc}" if exc.path and not exc.path.startswith("--set") else str(exc))
        raise  # unreachable: fail() exits


VIEW_KINDS = ("native", "web")


def check_view(kind: str, flag: str = "--view") -> None:
    """Exit 2 unless a 3-D view of ``kind`` can be had: rerun-sdk installed, ``kind`` one of
    native, web or a loopback Rerun URL, a display for native (the engine checks the rest:
    swarm.engines). ``flag``: the command's option that gave ``kind``, which the messages
    name."""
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
