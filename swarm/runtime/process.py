"""One role in a process of its own: the one entry and the one parser of every role process,
spawned by the supervisor or started by hand (``swarm world|agent|monitor|recorder|viewer``).

A role's module gives a ``Hosting``: how to make the role on a bus (``open``), how it starts
(``start``: the wiring handshake, or a restarted agent's rejoin), its loop (``run``, from
swarm.runtime.drive) and what it does after its 'done' report (``linger``). ``run_process``
does the rest, the same for every role: signals and the supervisor's death, the config, the
Zenoh session, the Node, the 'done' report and, however it ends, the error report.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from swarm import config as config_mod
from swarm.errors import RunFailure
from swarm.runtime import drive
from swarm.runtime.node import ConfigMismatch, Node, Stop, die_with_parent, \
    raise_stop_on_signals, supervisor_pid
from swarm.scenario import Scenario

#: Every role, and what its command does (its --help, and swarm --help's line).
ROLES = {
    "world": "Run the world process of a run (dynamics and sensing).",
    "agent": "Run one agent's process (its controller); with --ids, an agent host.",
    "monitor": "Run the monitor process: checks d_i > 0 and every pair on every tick, in "
               "real time.",
    "recorder": "Run the recorder process: journals every frame to OUT/frames.msgpack.",
    "viewer": "Run the viewer process: the run in 3-D in Rerun (swarm up ... --external "
              "viewer).",
}
#: The agent host's own command, ``swarm agents --ids ...``: the agent role with several ids.
HOST_COMMAND = ("agents", "Run an agent host: the agents --ids names (65-128, 1,3,5-7) in this "
                          "one process, each its own participant of the run.")
WIRE_TIMEOUT = 60.0  # s: the longest a process started by hand waits for its coordinator
STALL_TIMEOUT = 30.0  # s: the longest a lockstep role waits for a message it needs


class UsageError(ValueError):
    """A mistake on a role's command line; str() is the one line to show."""


@dataclass
class RoleArgs:
    """A role process's command line, parsed (``parse``)."""

    role: str
    config: Path
    run_id: str
    ident: int = 0  # an agent's id (1 = the leader); 0 for the other roles
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)  # --set KEY=VALUE
    out: Path | None = None  # the recorder's run directory
    live: bool = True  # the monitor's live view
    view_url: str | None = None  # the viewer's Rerun gRPC proxy
    frame_consumers: tuple[str, ...] | None = None  # the world: whose acks lockstep waits for
    rejoin: dict | None = None  # a restarted agent: the run's start information
    ids: tuple[int, ...] = ()  # an agent host's agents (--ids); ident is the first
    topology: str = "mesh"  # the topology swarm up resolved
    supervised: bool = False

    @property
    def agent_ids(self) -> tuple[int, ...]:
        """The agents this process runs: --ids, else --id."""
        return self.ids or (self.ident,)


def parse_ids(text: str) -> tuple[int, ...]:
    """'65-128', '1,3,5-7' -> the agent ids, in increasing order; UsageError unless it is
    such a list of ids >= 1, each once."""
    ids: list[int] = []
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        if not (low.isdigit() and (not dash or high.isdigit())):
            raise UsageError(f"--ids {text[:40]!r}: expected agent ids and ranges such as "
                             f"65-128 or 1,3,5-7")
        first, last = int(low), int(high) if dash else int(low)
        if not 1 <= first <= last:
            raise UsageError(f"--ids {part.strip()[:40]!r}: expected agent ids from 1, and "
                             f"ranges FIRST-LAST with FIRST <= LAST")
        ids.extend(range(first, last + 1))
    if len(set(ids)) != len(ids):
        raise UsageError(f"--ids {text[:40]!r}: an agent id is listed twice")
    return tuple(sorted(ids))


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        raise UsageError(message)


def parser(role: str | None = None, host: bool = False) -> argparse.ArgumentParser:
    """The role commands' parser: ``ROLE CONFIG --run-id ID ...`` (``role`` given: without the
    ROLE argument, as ``swarm ROLE`` takes it; ``host``: the agent host's ``swarm agents``,
    whose --ids is required)."""
    command, about = HOST_COMMAND if host else (role, ROLES.get(role or ""))
    ap = _Parser(prog=f"swarm {command}" if role else "python -m swarm.engines.processes.child",
                 allow_abbrev=False,
                 description=about or "Run one role of a run in this process.")
    if role is None:
        ap.add_argument("role", choices=list(ROLES))
    ap.add_argument("config", type=Path, help="the run's TOML config")
    ap.add_argument("--run-id", required=True, metavar="ID", help="the run's id: every key lives under "
                                                    "swarm/<run-id>/ (the supervisor's)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override a key of the config (repeatable)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on (default transport.listen, else "
                         "127.0.0.1:0, tls/ if the config has [transport.tls], else tcp/)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to: the hub (default "
                         "transport.connect)")
    if host:
        ap.add_argument("--ids", metavar="IDS", required=True,
                        help="the agents this host runs, e.g. 65-128 or 1,3,5-7")
    elif role in (None, "agent"):
        which = ap.add_mutually_exclusive_group(required=role == "agent")
        which.add_argument("--id", dest="ident", type=int, metavar="ID",
                           default=0 if role is None else None,
                           help="the agent's id, 1 = the leader")
        which.add_argument("--ids", metavar="IDS", help="an agent host: the agents it runs, "
                                                        "e.g. 65-128 or 1,3,5-7")
    if role in (None, "recorder"):
        ap.add_argument("--out", type=Path, required=role == "recorder", metavar="OUT",
                        help="the run directory the journal goes to")
    if role in (None, "monitor"):
        ap.add_argument("--live", action=argparse.BooleanOptionalAction, default=role is not None,
                        help="the live terminal view")
    if role is None:
        ap.add_argument("--view-url", help="the viewer: the Rerun gRPC proxy it streams to")
        ap.add_argument("--frame-consumers", help="the world: who takes its frames, "
                                                  "comma-separated (lockstep waits for them)")
        ap.add_argument("--rejoin", help="a restarted agent: the run's start information")
        ap.add_argument("--topology", choices=["mesh", "sparse"], default="mesh")
    elif role == "viewer":
        ap.add_argument("--view", default="native", help="native, web or "
                                                         "rerun+http://127.0.0.1:PORT/proxy")
    ap.add_argument("--supervised", action="store_true", help=argparse.SUPPRESS)
    return ap


def parse(argv: list[str], role: str | None = None, host: bool = False
          ) -> tuple[RoleArgs, argparse.Namespace]:
    """RoleArgs from a command line (``role``: the command's, else its first argument;
    ``host``: ``swarm agents``), and the namespace for the options only a command started by
    hand has (the viewer's --view); UsageError naming what is wrong."""
    ns = parser(role, host).parse_args(argv)
    args = RoleArgs(role or ns.role, ns.config, ns.run_id, getattr(ns, "ident", 0) or 0,
                    ns.listen, ns.connect, ns.overrides, getattr(ns, "out", None),
                    getattr(ns, "live", True), getattr(ns, "view_url", None),
                    supervised=ns.supervised, topology=getattr(ns, "topology", "mesh"))
    if getattr(ns, "ids", None) is not None:  # ('' too: not taken for no --ids)
        args.ids = parse_ids(ns.ids)
        args.ident = args.ids[0]
    consumers = getattr(ns, "frame_consumers", None)
    if consumers is not None:
        args.frame_consumers = tuple(c for c in consumers.split(",") if c)
    if getattr(ns, "rejoin", None):
        try:
            args.rejoin = json.loads(ns.rejoin)
        except ValueError:
            raise UsageError("--rejoin: expected the run's start information as JSON") from None
    return args, ns


def options_problem(run_id: str | None, listen, connect, hub: bool = False) -> str | None:
    """What is wrong with a role process's --run-id, --listen or --connect (the run name's
    rule; config.endpoint_problem), or None: the one check of those options, whether a role
    is started by hand or swarm up is given them. ``hub``: --listen is the hub's (swarm up),
    which every process dials: port 0 (a free one) cannot be told to them."""
    if run_id is not None:
        problem = config_mod.name_problem(run_id, config_mod.RUN_ID_MAX)
        if problem:
            return f"--run-id: {problem}"
    for option, given, dial in (("--listen", listen, hub), ("--connect", connect, True)):
        for ep in given:
            problem = config_mod.endpoint_problem(ep, dial)
            if problem:
                return f"{option}: {problem}"
    return None


@dataclass
class Context:
    """What a role is made from in its own process."""

    args: RoleArgs
    cfg: dict
    scenario: Scenario
    bus: Any
    node: Node
    #: the Nodes of the other roles this process runs (an agent host's agents after the
    #: first, whose Node is ``node``)
    members: list[Node] = field(default_factory=list)

    @property
    def realtime(self) -> bool:
        return self.cfg["run"]["mode"] == "realtime"


class Hosting:
    """How one role runs in a process of its own; each role module has one (HOSTING)."""

    role = ""

    def open(self, ctx: Context) -> tuple[drive.Role, dict[str, Callable], set[str], set[str]]:
        """The role on ctx.bus, and its wiring: the keys it publishes (-> put), the keys it
        must hear a probe on, the liveliness tokens it must have seen (Node.wire)."""
        raise NotImplementedError

    def start(self, ctx: Context, role: drive.Role, publish: dict, expect: set[str],
              alive: set[str]) -> None:
        """Until the run starts: the wiring handshake."""
        drive.handle_items(role, ctx.node.wire(role.inbox, publish, expect, WIRE_TIMEOUT,
                                               alive=alive))

    def run(self, ctx: Context, role: drive.Role) -> dict:
        """The role's loop until it is done (a frame consumer's by default); its stats."""
        stopped = drive.consume(ctx.node, role)
        stats = role.stats()
        if stopped:
            stats["stopped"] = stopped
        return stats

    def linger(self, ctx: Context, role: drive.Role) -> None:
        """After the 'done' report, before the session closes."""


def run_process(hosting: Hosting, args: RoleArgs, cfg: dict | None = None) -> int:
    """Run one role in this process; its exit code. ``cfg``: the config, already loaded (with
    its overrides) by a caller that checked it; else args.config is loaded here."""
    from swarm.bus import security
    from swarm.bus.zenoh_bus import ZenohBus

    if args.supervised:
        die_with_parent()
        # Ctrl-C reaches the whole process group; the supervisor coordinates the stop.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, _raise_stop)
    else:
        raise_stop_on_signals()
    import numpy as np

    # a law or a state past float64's range overflows: that is the verdict 'diverged' (or,
    # finite, the run's numbers), not a warning per operation
    np.seterr(over="ignore", invalid="ignore", divide="ignore")
    node: Node | None = None

    def body() -> None:
        nonlocal node
        config = cfg if cfg is not None else config_mod.load(args.config, args.overrides)
        config["transport"]["topology"] = args.topology
        listen = args.listen or config["transport"]["listen"] or [security.loopback(config)]
        connect = args.connect or config["transport"]["connect"]
        with ZenohBus(listen=listen, connect=connect,
                      extra=security.zenoh_settings(config, args.role, args.ident),
                      datagrams=config_mod.datagrams(config)) as bus:
            node = Node(bus, args.run_id, args.role, args.ident, config)
            ctx = Context(args, config, Scenario.from_config(config), bus, node)
            role, publish, expect, alive = hosting.open(ctx)
            hosting.start(ctx, role, publish, expect, alive)
            stats = hosting.run(ctx, role)
            stats["wire_errors"] = node.wire_errors.counts
            node.report("done", stats)
            hosting.linger(ctx, role)

    profile_dir = os.environ.get("SWARM_PROFILE")
    try:
        if profile_dir:  # developers: SWARM_PROFILE=DIR writes DIR/<role>-<id>.prof
            import cProfile

            prof = cProfile.Profile()
            try:
                prof.runcall(body)
            finally:
                prof.dump_stats(str(Path(profile_dir) / f"{args.role}-{args.ident}.prof"))
        else:
            body()
        return 0
    except Stop:
        return 0
    except ConfigMismatch as exc:  # a user's mistake: the run goes on without this process
        # (raised inside the bus's block, whose on_failure hook reported it already: the
        # supervisor says it, and waits for another)
        print(f"error: {args.role} {args.ident} refused: {exc}", file=sys.stderr, flush=True)
        return 2
    except Exception as exc:  # a process must report every failure, not die silently
        # A user's mistake or a lost peer gets one line; anything else is a bug: traceback.
        expected = isinstance(exc, (RunFailure, TimeoutError))
        detail = "" if expected else "\n" + traceback.format_exc()
        what = "" if type(exc) is RunFailure else f"{type(exc).__name__}: "  # its text says
        if not (expected and supervisor_pid()):  # a supervisor says it, in its one line
            print(f"[{args.role} {args.ident}] failed: {what}{exc}{detail}", file=sys.stderr,
                  flush=True)
        if node is not None:  # (reported already if it failed inside its bus's with block)
            node.report_error(exc)
        return 1


def _raise_stop(signum: int, _frame: object) -> None:
    raise Stop("SIGTERM")
