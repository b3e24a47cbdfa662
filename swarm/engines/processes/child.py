"""The role processes of the processes engine: ``python -m swarm.engines.processes.child ROLE
CONFIG ...``, the process the supervisor spawns, and ``swarm ROLE CONFIG ...``, the same role
started by hand (possibly on another machine). Both parse with swarm.runtime.process's one
parser and run through its one entry, run_process; a supervised child skips typer, click and
rich, which cost start-up time and memory in every one of the N + 3 processes of a run. A
supervised child's config is the supervisor's own resolved config.toml, validated again here.
"""

from __future__ import annotations

import os
import sys
from importlib import import_module

from swarm.engines.processes.hosts import host_problem

#: Role -> the module whose HOSTING runs it in a process of its own.
HOSTINGS = {
    "world": "world.process",
    "agent": "agents.process",
    "monitor": "swarm.roles.monitor.process",
    "recorder": "swarm.roles.recorder.process",
    "viewer": "swarm.roles.viewer.process",
}


def hosting(role: str):
    return import_module(HOSTINGS[role]).HOSTING


def prepare(role: str, argv: list[str], load, host: bool = False):
    """A role started by hand (``host``: an agent host, ``swarm agents``): its arguments,
    parsed and checked, and its config as ``load(path, overrides)`` gives it; raises
    UsageError naming what is wrong. Returns (RoleArgs, config, the parsed namespace)."""
    from swarm import config as config_mod
    from swarm.bus import endpoints, security
    from swarm.runtime.process import UsageError, options_problem, parse

    args, ns = parse(argv, role, host)
    cfg = load(args.config, args.overrides)
    problem = options_problem(args.run_id, args.listen, args.connect)
    if problem:
        raise UsageError(problem)
    if role == "agent" and not all(1 <= i <= len(cfg["agents"]) for i in args.agent_ids):
        flag = "--ids" if args.ids else "--id"
        given = ns.ids if args.ids else str(args.ident)
        raise UsageError(f"{flag} {config_mod.clip(given)}: expected agent ids in "
                         f"1..{len(cfg['agents'])}")
    if role == "agent" and len(args.agent_ids) > 1:
        problem = host_problem(cfg)
        if problem:
            raise UsageError(f"--ids: {problem}")
    if cfg["transport"]["topology"] == "sparse":
        raise UsageError("transport.topology = 'sparse' is for processes that swarm up "
                         "spawns (it gives each the endpoints to dial); a process started by "
                         "hand finds the others by gossip: expected 'auto' or 'mesh'")
    args.listen = args.listen or cfg["transport"]["listen"] or [security.loopback(cfg)]
    args.connect = args.connect or cfg["transport"]["connect"]
    problem = (security.check_endpoints(cfg, [*args.listen, *args.connect])
               or endpoints.listen_problem("--listen" if ns.listen else "transport.listen",
                                           args.listen)
               or endpoints.dial_problem("--connect" if ns.connect else "transport.connect",
                                         args.connect, args.listen))
    if problem:
        raise UsageError(problem)
    if role == "recorder" and not (args.out.is_dir() and os.access(args.out, os.W_OK | os.X_OK)):
        raise UsageError(f"--out {config_mod.clip_path(args.out)}: expected a folder this "
                         f"process can write in (the supervisor's run directory)")
    return args, cfg, ns


def alone(args) -> str | None:
    """Why a role started by hand could never be reached (no --connect, and it listens on
    free ports only: there is no multicast scouting), or None."""
    from swarm.bus.endpoints import split_endpoint

    free = [(proto in ("tcp", "udp", "tls", "quic") and port == "0")
            for proto, _, port in map(split_endpoint, args.listen)]
    if args.connect or not all(free):
        return None
    return ("expected --connect HUB (the supervisor's --listen), or a --listen on a port the "
            "hub dials: nothing could reach this process (there is no multicast scouting)")


def run(args, cfg: dict | None = None) -> int:
    """Run the role of ``args`` in this process; its exit code."""
    from swarm.runtime.process import run_process

    return run_process(hosting(args.role), args, cfg)


def main(argv: list[str] | None = None) -> int:
    from swarm.runtime.process import UsageError, parse

    try:
        args, _ = parse(sys.argv[1:] if argv is None else argv)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    return run(args)


if __name__ == "__main__":
    if "--supervised" in sys.argv:
        from swarm.runtime.node import die_with_parent

        die_with_parent()
    sys.exit(main())
