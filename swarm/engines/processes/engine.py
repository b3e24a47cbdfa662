"""The processes engine as the registry gives it: its capabilities and checks, then the
supervisor's run."""

from __future__ import annotations

import signal
from pathlib import Path

from swarm import config as config_mod
from swarm.errors import RunFailure
from swarm.engines.base import (FAILED, INTERRUPTED, TERMINATED, Capabilities, Engine, Outcome,
                                Refused, RunOptions)

#: The most agent processes the processes engine runs: 256, one agent each, started in 9.3 s
#: (forked, swarm.engines.processes.forks) and ran 2 s of lockstep equal to the in-process
#: engine's on the 2-core, 24 GB machine of the tests (docs/large-swarms.md); each takes
#: about 43 MB.
MAX_AGENTS = 256
#: The most agents in agent hosts (run.agents_per_process): 1,024, at most MAX_AGENTS
#: processes of them.
MAX_HOSTED = 1024


class Processes(Engine):
    name = "processes"
    summary = "one OS process per role over Zenoh"
    capabilities = Capabilities(
        frozenset({"lockstep", "realtime"}),
        frozenset({"run_id", "listen", "connect", "external", "view_url"}),
        MAX_HOSTED, "; the in-process engine runs it: --engine inprocess (lockstep only)",
        namespaces=True)

    def _check(self, cfg: dict, options: RunOptions) -> None:
        from swarm.bus import endpoints, security
        from swarm.engines.processes import topology
        from swarm.engines.processes.supervisor import parse_external
        from swarm.runtime.process import options_problem

        problem = options_problem(options.run_id, options.listen, options.connect, hub=True)
        if problem:
            raise Refused(problem)
        self._check_hosts(cfg)
        if cfg["network"]["namespaces"]:
            self._check_namespaces(cfg, options)
        try:
            external = parse_external(list(options.external), len(cfg["agents"]))
            topology.resolve(cfg, external)
        except ValueError as exc:
            raise Refused(str(exc)) from None
        viewer = options.view_url is not None or ("viewer", 0) in external
        if viewer and cfg["transport"].get("auth"):
            what = "--view" if options.view_url is not None else "--external viewer"
            raise Refused(f"{what} with [transport.auth]: the viewer process has no user in "
                          f"the users file; use --engine inprocess, or run without it and "
                          f"replay with swarm view")
        problem = security.check_endpoints(cfg, [*options.listen, *options.connect,
                                                 *cfg["transport"]["listen"],
                                                 *cfg["transport"]["connect"]])
        if problem:
            raise Refused(problem)
        problem = (endpoints.listen_problem("--listen", options.listen)
                   or endpoints.listen_problem("transport.listen", cfg["transport"]["listen"])
                   or endpoints.dial_problem("--connect" if options.connect
                                             else "transport.connect",
                                             options.connect or cfg["transport"]["connect"],
                                             options.listen))
        if problem:
            raise Refused(problem)

    @staticmethod
    def _check_hosts(cfg: dict) -> None:
        """run.agents_per_process: what agent hosts run, and at most MAX_AGENTS processes."""
        from swarm.engines.processes.hosts import host_problem

        n, k = len(cfg["agents"]), cfg["run"]["agents_per_process"]
        problem = host_problem(cfg) if k > 1 else ""
        if problem:
            raise Refused(f"run.agents_per_process = {k}: {problem}")
        processes = -(-n // k)
        if processes > MAX_AGENTS:
            raise Refused(f"agents: {n} agents at run.agents_per_process = {k} are "
                          f"{processes} agent processes, more than the processes engine is "
                          f"tested with (at most {MAX_AGENTS}): expected "
                          f"run.agents_per_process >= {-(-n // MAX_AGENTS)} (agent hosts), "
                          f"or --engine inprocess (lockstep only)")

    @staticmethod
    def _check_namespaces(cfg: dict, options: RunOptions) -> None:
        """network.namespaces: the run makes every address itself, on this machine."""
        from swarm.engines.processes import netns

        given = [flag for flag, value in (("--external", options.external),
                                          ("--listen", options.listen),
                                          ("--connect", options.connect),
                                          ("transport.listen", cfg["transport"]["listen"]),
                                          ("transport.connect", cfg["transport"]["connect"]))
                 if value]
        if given:
            raise Refused(f"{given[0]} with network.namespaces = true: the run makes every "
                          f"process's address in its own namespaces; expected none")
        problem = netns.problem(cfg)
        if problem:
            raise Refused(problem)
        if config_mod.datagrams(cfg) and cfg["transport"]["topology"] == "mesh":
            raise Refused("network.protocol = 'udp' dials every udp/ link after its tcp/ one, "
                          "which the mesh's gossip does not: expected transport.topology "
                          "'auto' or 'sparse'")

    def _run(self, cfg: dict, out: Path, options: RunOptions) -> Outcome:
        from swarm.engines.processes import supervisor

        import zenoh

        external = supervisor.parse_external(list(options.external), len(cfg["agents"]))
        try:
            summary, code = supervisor.run(cfg, out, run_id=options.run_id,
                                           listen=list(options.listen),
                                           connect=list(options.connect), live=options.live,
                                           external=external, view_url=options.view_url,
                                           say=options.tell)
        except zenoh.ZError as exc:  # e.g. an endpoint taken since it was checked
            why = f"the transport failed: {config_mod.clip(str(exc).split(' at /')[0], 300)}"
            options.tell(f"error: {why}")
            return Outcome({"failure": why, "ticks": 0}, FAILED)
        except RunFailure as exc:  # e.g. the run's network namespaces could not be made
            options.tell(f"error: {exc}")
            return Outcome({"failure": str(exc), "ticks": 0}, FAILED)
        if code > 128:
            code = TERMINATED if code == 128 + signal.SIGTERM else INTERRUPTED
            if options.on_interrupt is not None:
                options.on_interrupt()
        elif code:
            code = FAILED
        return Outcome(summary, code)

    def prepare_role(self, role: str, argv: list[str], load=None, host: bool = False):
        """A role started by hand (``swarm ROLE ...``; ``host``: ``swarm agents ...``): its
        arguments parsed and checked, and its config loaded by ``load(path, overrides)``
        (default swarm.config.load). Returns (RoleArgs, config, parsed namespace); raises
        UsageError naming what is wrong."""
        from swarm.engines.processes import child

        return child.prepare(role, argv, load or config_mod.load, host)

    def alone(self, args) -> str | None:
        """Why a role started by hand could never be reached, or None (child.alone)."""
        from swarm.engines.processes import child

        return child.alone(args)

    def run_role(self, args, cfg: dict) -> int:
        """Run a role in this process (swarm.runtime.process.run_process); its exit code."""
        from swarm.engines.processes import child

        return child.run(args, cfg)


ENGINE = Processes()
