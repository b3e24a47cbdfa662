"""The processes of a run, one command each (world, agent, monitor, viewer, recorder): what
swarm up's processes engine spawns, also started by hand for runs across machines."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from swarm.apps.checks import (check_dial, check_endpoints, check_listen, check_run_id,
                               check_view, load_config, start_view)
from swarm.apps.commands.options import SetOpt
from swarm.apps.console import fail
from swarm.apps.outdir import check_writes
from swarm.config import clip, clip_path

#: The options of every role's command.
RunIdOpt = Annotated[str, typer.Option("--run-id", help="The run's id: every key lives under "
                                                        "swarm/<run-id>/")]
ListenOpt = Annotated[list[str], typer.Option(
    "--listen", help="Zenoh endpoint to listen on (default 127.0.0.1:0, tls/ if the config "
                     "has [transport.tls], else tcp/)")]
ConnectOpt = Annotated[list[str], typer.Option("--connect", help="Zenoh endpoint to connect to "
                                                                 "(the hub)")]
SupervisedOpt = Annotated[bool, typer.Option("--supervised", hidden=True)]


def _child(role: str, ident: int, supervised: bool, body) -> None:
    """Run one role in this process (see swarm.engines.processes.child.run_role) and exit
    with its code."""
    from swarm.engines.processes.child import run_role

    raise typer.Exit(run_role(role, ident, supervised, body))


def _endpoints(cfg: dict, listen: list[str], connect: list[str], run_id: str
               ) -> tuple[list[str], list[str]]:
    from swarm.bus import security

    check_run_id(run_id)
    check_endpoints("--listen", listen, dial=False)
    check_endpoints("--connect", connect, dial=True)
    if cfg["transport"]["topology"] == "sparse":
        fail("transport.topology = 'sparse' is for processes that swarm up spawns (it gives "
             "each the endpoints to dial); a process started by hand finds the others by "
             "gossip: expected 'auto' or 'mesh'")
    lis = listen or cfg["transport"]["listen"] or [security.loopback(cfg)]
    con = connect or cfg["transport"]["connect"]
    problem = security.check_endpoints(cfg, [*lis, *con])
    if problem:
        fail(problem)
    check_listen("--listen" if listen else "transport.listen", lis)
    check_dial("--connect" if connect else "transport.connect", con, lis)
    return lis, con


def world(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
          listen: ListenOpt = [], connect: ConnectOpt = [],
          supervised: SupervisedOpt = False) -> None:
    """Run the world process of a run (dynamics and sensing)."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    _child("world", 0, supervised, body_of("world", cfg, run_id, lis, con))


def agent(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt,
          id: Annotated[int, typer.Option("--id", help="Agent id, 1 = the leader")],
          set_: SetOpt = [], listen: ListenOpt = [], connect: ConnectOpt = [],
          supervised: SupervisedOpt = False) -> None:
    """Run one agent's process (its controller)."""
    cfg = load_config(config, set_)
    if not 1 <= id <= len(cfg["agents"]):
        fail(f"--id {clip(str(id))}: expected an agent id in 1..{len(cfg['agents'])}")
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    _child("agent", id, supervised, body_of("agent", cfg, run_id, lis, con, ident=id))


def monitor(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
            listen: ListenOpt = [], connect: ConnectOpt = [],
            live: Annotated[bool, typer.Option(help="Live terminal view")] = True,
            supervised: SupervisedOpt = False) -> None:
    """Run the monitor process: checks d_i > 0 and every pair on every tick, in real time."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    _child("monitor", 0, supervised, body_of("monitor", cfg, run_id, lis, con, live=live))


def viewer(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt, set_: SetOpt = [],
           listen: ListenOpt = [], connect: ConnectOpt = [],
           view: Annotated[str, typer.Option(
               "--view", help="native, web or rerun+http://127.0.0.1:PORT/proxy")
           ] = "native",
           supervised: SupervisedOpt = False) -> None:
    """Run the viewer process: the run in 3-D in Rerun (swarm up ... --external viewer)."""
    cfg = load_config(config, set_)
    check_view(view, cfg, processes=True)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    from swarm.engines.processes.child import body_of

    sink = start_view(view)
    try:
        _child("viewer", 0, supervised, body_of("viewer", cfg, run_id, lis, con,
                                                 view_url=sink.url))
    finally:
        sink.hold()
        sink.stop()


def recorder(config: Annotated[Path, typer.Argument()], run_id: RunIdOpt,
             out: Annotated[Path, typer.Option("--out")], set_: SetOpt = [],
             listen: ListenOpt = [], connect: ConnectOpt = [],
             supervised: SupervisedOpt = False) -> None:
    """Run the recorder process: journals every frame to OUT/frames.msgpack."""
    cfg = load_config(config, set_)
    lis, con = _endpoints(cfg, listen, connect, run_id)
    if not out.is_dir() or not os.access(out, os.W_OK | os.X_OK):
        fail(f"--out {clip_path(out)}: expected a folder this process can write in (the "
             f"supervisor's run directory)")
    from swarm.roles.recorder.recorder import JOURNAL

    check_writes(out, [JOURNAL], "the recorder", f"--out {clip_path(out)}: ",
                 "choose another --out")
    from swarm.engines.processes.child import body_of

    _child("recorder", 0, supervised, body_of("recorder", cfg, run_id, lis, con, out=out))
