"""Agent hosts: ``run.agents_per_process = K`` puts the spawned agents, in id order, K to a
process (agents.process runs them as a swarm.runtime.group.Group), and ``swarm agent --ids``
starts such a host by hand. Each agent stays its own participant of the run: its keys, its
liveliness token and reports, its links; the supervisor keeps a Child per agent, the K of a
host sharing its process: a host that dies loses its K agents, and the restart and agent-loss
policies apply to each (a restarted agent comes back in a process of its own)."""

from __future__ import annotations


def host_problem(cfg: dict) -> str:
    """Why the agents of this config cannot share a process ('' if they can)."""
    if cfg["controller"]["law"] != "builtin":
        return ("a user's law runs one agent per process (its process's mark names the tick a "
                "law ended it at): expected run.agents_per_process = 1 with controller.law")
    if cfg["transport"]["access_control"] or cfg["transport"].get("auth"):
        return ("with transport.access_control or [transport.auth] each agent's rights are "
                "its own session's: expected run.agents_per_process = 1")
    if cfg["network"]["namespaces"]:
        return ("network.namespaces gives each agent a namespace of its own: expected "
                "run.agents_per_process = 1")
    if cfg["transport"]["topology"] == "sparse":
        return ("transport.topology = 'sparse' dials each agent's process by its id; hosts, "
                "few processes, run in the mesh: expected 'auto' or 'mesh'")
    return ""


def hosts(ids: list[int], k: int) -> list[tuple[int, ...]]:
    """The agents ``ids`` (spawned here, in increasing order) K to a process."""
    return [tuple(ids[j:j + k]) for j in range(0, len(ids), k)]


def ids_text(ids: tuple[int, ...]) -> str:
    """(1, 2, 3, 5) -> '1-3,5': the --ids of a host."""
    parts: list[str] = []
    start = prev = ids[0]
    for i in (*ids[1:], None):
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ",".join(parts)
