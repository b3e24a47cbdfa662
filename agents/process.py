"""An agent process of ``swarm up``: one robot's controller on a Zenoh session."""

from __future__ import annotations

from agents.agent import AgentRole
from swarm import drive, keys
from swarm.bus.zenoh_bus import ZenohBus
from swarm.node import Node, Stop
from swarm.scenario import Scenario


def main(cfg: dict, agent_id: int, run_id: str, listen: list[str], connect: list[str],
         holder: list, wire_timeout: float = 60.0, stall_timeout: float = 30.0) -> dict:
    """Run agent ``agent_id`` (1 = the leader) until the run's last control tick (lockstep) or
    until stopped (realtime); returns its statistics."""
    scenario = Scenario.from_config(cfg)
    if not 1 <= agent_id <= scenario.n:
        raise ValueError(f"--id {agent_id}: expected an agent id in 1..{scenario.n}")
    realtime = cfg["run"]["mode"] == "realtime"
    with ZenohBus(listen=listen, connect=connect) as bus:
        node = Node(bus, run_id, "agent", agent_id, cfg)
        holder.append(node)
        role = AgentRole(scenario, agent_id - 1, bus, run_id, on_wire_error=node.wire_errors,
                         realtime=realtime)
        a = role.agent
        publish = {keys.cmd(run_id, a.id): role.pub_cmd}
        if role.pub_peer is not None:
            publish[keys.peer(run_id, a.id)] = role.pub_peer
        expect = {role.sense_key} | ({role.peer_key} if role.peer_key else set())
        drive.handle_items(role, node.wire(role.inbox, publish, expect, wire_timeout))
        if realtime:
            try:
                _realtime(node, role, drive.RunClock(node.start_info["t0"]))
            except Stop:
                pass  # the normal end of a realtime agent: the world is done
        else:
            drive.lockstep(node, role, stall_timeout,
                           lambda: f"{a.waiting_for(role.k)} at tick {role.k}")
        stats = {"links": {"sense": a.sense.stats.summary(scenario.dt)},
                 "controller": a.stats(), "wire_errors": node.wire_errors.counts}
        if a.peer is not None:
            stats["links"]["peer"] = a.peer.stats.summary(scenario.dt)
        node.report("done", stats)
        return stats


def _realtime(node: Node, role: AgentRole, clock: drive.RunClock) -> None:
    """Answer each measurement as soon as it is usable (arrived and its emulated delay
    elapsed), until the stop message (the world may run late: an agent never leaves first)."""
    a = role.agent
    while True:
        role.k = int(clock.now() / role.s.dt)  # the receive window's reference
        due = a.sense.next_due()
        now = clock.now()
        target = min(due if due is not None else now + 0.05, now + 0.05)
        clock.wait_until(node, role, target, wake_on_message=True)
        out = a.act_realtime(clock.now())
        if out is not None:
            cmd, peer = out
            role.send_cmd(cmd)
            if peer is not None and role.send_peer is not None:
                role.send_peer(peer)
