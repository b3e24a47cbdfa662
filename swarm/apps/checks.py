"""What the commands check before anything starts (exit 2 and one line otherwise): the
config, endpoints to listen on and to dial, a run id, the processes engine's scale, a 3-D
view; and the viewer a command starts (exit 4 if it cannot)."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Optional

import typer

from swarm import config as config_mod
from swarm.apps.console import fail
from swarm.config import ConfigError, clip

#: The most agents the processes engine is tested with (tests/e2e/test_scale.py runs 64). 128
#: did not wire within the supervisor's 60 s on the 2-core machine of the tests (2026-12).
PROCESSES_MAX_AGENTS = 64


def load_config(path: Path, overrides: list[str], mode: Optional[str] = None) -> dict:
    """The config at ``path`` with ``overrides`` (--set) and ``mode`` (run.mode) applied."""
    try:
        if mode is not None:
            overrides = [*overrides, f"run.mode={mode}"]
        return config_mod.load(path, overrides)
    except config_mod.OverrideError as exc:
        fail(str(exc))
    except ConfigError as exc:
        fail(f"{path}: {exc}" if exc.path and not exc.path.startswith("--set") else str(exc))
        raise  # unreachable: fail() exits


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
