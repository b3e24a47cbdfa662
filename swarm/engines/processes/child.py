"""The entry of a process the supervisor spawns: ``python -m swarm.engines.processes.child ROLE CONFIG ...``.

It is the same job as ``swarm world|agent|monitor|recorder`` (which people start by hand, see
swarm/apps/cli.py) without the CLI framework: a supervised child parses a handful of arguments the
supervisor wrote itself, so it skips typer, click and rich, which cost start-up time
and memory in every one of the N + 3 processes of a run. The config is the supervisor's own
resolved config.toml, validated again here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path
from typing import Callable


def run_role(role: str, ident: int, supervised: bool, body: Callable[[list], object]) -> int:
    """Run one role in this process: signals, parent death, error reporting; the exit code."""
    from swarm.runtime import node as node_mod

    if supervised:
        node_mod.die_with_parent()
        # Ctrl-C reaches the whole process group; the supervisor coordinates the stop.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, _raise_stop)
    else:
        node_mod.raise_stop_on_signals()
    import numpy as np

    # a law or a state past float64's range overflows: that is the verdict 'diverged' (or,
    # finite, the run's numbers), not a warning per operation
    np.seterr(over="ignore", invalid="ignore", divide="ignore")
    holder: list = []
    run = lambda: body(holder)  # noqa: E731
    profile_dir = os.environ.get("SWARM_PROFILE")
    if profile_dir:  # developers: SWARM_PROFILE=DIR writes DIR/<role>-<id>.prof per process
        import cProfile

        prof = cProfile.Profile()
        run = lambda: prof.runcall(body, holder)  # noqa: E731
    code = node_mod.run_child(role, ident, run, lambda: holder[0] if holder else None)
    if profile_dir:
        prof.dump_stats(str(Path(profile_dir) / f"{role}-{ident}.prof"))
    return code


def _raise_stop(signum: int, _frame: object) -> None:
    from swarm.runtime.node import Stop

    raise Stop("SIGTERM")


def body_of(role: str, cfg: dict, run_id: str, listen: list[str], connect: list[str],
            ident: int = 0, out: Path | None = None, live: bool = False,
            rejoin: dict | None = None, view_url: str | None = None,
            frame_consumers: tuple[str, ...] | None = None) -> Callable[[list], object]:
    """The main() of a role, bound to its arguments."""
    if role == "world":
        from world import process as world_process

        consumers = world_process.FRAME_CONSUMERS if frame_consumers is None else \
            frame_consumers
        return lambda h: world_process.main(cfg, run_id, listen, connect, h,
                                            frame_consumers=consumers)
    if role == "agent":
        from agents import process as agent_process

        return lambda h: agent_process.main(cfg, ident, run_id, listen, connect, h,
                                            rejoin=rejoin)
    if role == "monitor":
        from swarm.roles.monitor import process as monitor_process

        return lambda h: monitor_process.main(cfg, run_id, listen, connect, h, live)
    if role == "recorder":
        from swarm.roles.recorder import process as recorder_process

        assert out is not None
        return lambda h: recorder_process.main(cfg, run_id, out, listen, connect, h)
    if role == "viewer":
        from swarm.roles.viewer import process as viewer_process

        assert view_url is not None
        return lambda h: viewer_process.main(cfg, run_id, listen, connect, h, view_url)
    raise ValueError(f"unknown role {role!r}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m swarm.engines.processes.child")
    ap.add_argument("role", choices=["world", "agent", "monitor", "recorder", "viewer"])
    ap.add_argument("config", type=Path)
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--id", type=int, default=0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--live", action="store_true")
    ap.add_argument("--view-url", help="the viewer: the Rerun gRPC proxy it streams to")
    ap.add_argument("--supervised", action="store_true")
    ap.add_argument("--frame-consumers",
                    help="the world: who takes its frames, comma-separated (lockstep waits "
                         "for them; default monitor,recorder)")
    ap.add_argument("--rejoin", help="a restarted agent: the run's start information (JSON)")
    ap.add_argument("--topology", choices=["mesh", "sparse"], default="mesh",
                    help="the topology swarm up resolved (transport.topology may say 'auto')")
    args = ap.parse_args(argv)
    from swarm import config
    from swarm.bus import security

    cfg = config.load(args.config)
    cfg["transport"]["topology"] = args.topology
    listen = args.listen or cfg["transport"]["listen"] or [security.loopback(cfg)]
    connect = args.connect or cfg["transport"]["connect"]
    rejoin = json.loads(args.rejoin) if args.rejoin else None
    consumers = (tuple(c for c in args.frame_consumers.split(",") if c)
                 if args.frame_consumers is not None else None)
    body = body_of(args.role, cfg, args.run_id, listen, connect, args.id, args.out, args.live,
                   rejoin, args.view_url, consumers)
    return run_role(args.role, args.id if args.role == "agent" else 0, args.supervised, body)


if __name__ == "__main__":
    if "--supervised" in sys.argv:
        from swarm.runtime.node import die_with_parent

        die_with_parent()
    sys.exit(main())
