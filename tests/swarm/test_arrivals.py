"""What a realtime sender put on a link, joined with what its receiver saw
(swarm.wire.arrivals): the share the transport lost, told apart from the messages never
sent (a realtime agent answers only the freshest measurement)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from agents.agent import AgentRole
from swarm import config as config_mod
from swarm.apps import new
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.engines.processes.supervisor import _lost_in_transit
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.arrivals import Arrivals, Sent, lost_in_transit
from swarm.wire.codec import decode, encode
from swarm.wire.messages import SenseAll


def _arrival(seqs: list[int]) -> dict:
    a = Arrivals(late_after=0.01)
    for seq in seqs:
        a.add(seq, 0.001)
    return a.summary()


def test_commands_never_sent_are_not_lost_and_those_in_flight_are_not_counted() -> None:
    sent = Sent()
    for seq in [*range(0, 50), *range(60, 100)]:  # 50..59 never sent (measurements skipped)
        sent.add(seq)
    got = [s for s in range(100) if s not in range(50, 60) and s not in (20, 21, 22)
           and s < 97]  # 20..22 lost on the way; 97..99 in flight at the receiver's end
    out = lost_in_transit(_arrival(got), sent.summary())
    assert out["newest_seq"] == 96 and out["missing"] == 13  # lost and never sent alike
    assert out["sender_sent"] == 87 and out["received"] == 84
    assert out["lost_fraction"] == pytest.approx(3 / 87)


def _sent(seqs) -> dict:
    sent = Sent()
    for seq in seqs:
        sent.add(seq)
    return sent.summary()


@pytest.mark.parametrize("arrival, sent", [
    (_arrival([]), _sent([])),  # nothing sent
    (_arrival([]), _sent(range(10))),  # nothing received: in flight or lost, who can tell
    (_arrival(range(20)), _sent(range(10))),  # more received than sent: not the same run
    ({"received": 5}, _sent(range(10))),  # no newest seq: a world of another version
    ({"received": "5", "newest_seq": 4}, _sent(range(10))),
], ids=["nothing-sent", "nothing-received", "more-received", "no-newest", "not-a-count"])
def test_where_the_two_ends_cannot_be_joined_there_is_no_share(arrival, sent) -> None:
    out = lost_in_transit(arrival, sent)
    assert out["lost_fraction"] is None and out["sender_sent"] is None
    assert {k: v for k, v in out.items() if k not in ("lost_fraction", "sender_sent")} == arrival


def test_more_in_flight_than_the_tail_tells_is_no_share() -> None:
    """The last Sent.TAIL seqs sent all came after the newest received: how many more did,
    the counts cannot tell. One fewer in flight, and they can."""
    n = 3 * Sent.TAIL
    assert lost_in_transit(_arrival(range(n - Sent.TAIL)), _sent(range(n)))[
        "lost_fraction"] is None
    out = lost_in_transit(_arrival(range(n - Sent.TAIL + 1)), _sent(range(n)))
    assert out["sender_sent"] == n - Sent.TAIL + 1 and out["lost_fraction"] == 0.0


def _realtime_agent(net: MemoryNetwork, i: int = 1) -> tuple[AgentRole, Scenario]:
    cfg = config_mod.validate(new.make(4, "line", duration=1.0))
    s = Scenario.from_config(cfg)
    return AgentRole(s, i, MemoryBus(net), "r", realtime=True), s


def _measure(role: AgentRole, s: Scenario, seq: int) -> None:
    a = np.ones(3 * s.n)
    role.handle(role.sense_key, encode(SenseAll(seq, seq * s.period, seq * s.dt, a, 0 * a)))


def test_a_realtime_agent_counts_the_commands_it_sends_and_not_those_it_skips() -> None:
    net = MemoryNetwork(objects=False)
    role, s = _realtime_agent(net)
    commands = MemoryBus(net).inbox([keys.cmd("r", 2)])
    _measure(role, s, 0)
    role.act_realtime(0.0)
    for seq in (1, 2, 3):  # three arrive before it acts: it answers the freshest
        _measure(role, s, seq)
    role.act_realtime(3 * s.dt)
    role.act_realtime(3 * s.dt)  # answered already: nothing sent
    seqs = []
    while (item := commands.get_nowait()) is not None:
        seqs.append(decode(item[1]).seq)
    assert seqs == [0, 3]
    assert role.stats()["sent"] == {"command": {"count": 2, "last_seqs": [0, 3]}}


def test_a_lockstep_agent_reports_nothing_sent() -> None:
    cfg = config_mod.validate(new.make(4, "line", duration=1.0))
    role = AgentRole(Scenario.from_config(cfg), 1, MemoryBus(MemoryNetwork()), "l")
    assert "sent" not in role.stats()


class _Child:
    def __init__(self, role: str, ident: int, done: dict | None):
        self.role, self.ident, self.done, self.restarts = role, ident, done, 0


def test_the_summary_joins_each_agent_s_commands_and_inputs_with_their_receivers() -> None:
    """Agent 2's commands reach the world; its inputs reach its follower, agent 3."""
    cfg = new.make(4, "line", duration=1.0)
    cfg["controller"]["nominal"] = "communicated"
    s = Scenario.from_config(config_mod.validate(cfg))
    sent = Sent()
    for seq in range(10):
        sent.add(seq)
    links = {"command": {"2": {"arrival": _arrival([0, 1, 2, 4, 5, 6, 7, 8, 9])}},
             "sense": {}, "peer": {"3": {"arrival": _arrival(list(range(8)))},
                                   "4": {"sent": 10}}}
    children = [_Child("agent", 2, {"sent": {"command": sent.summary(),
                                             "peer": sent.summary()}}),
                _Child("agent", 3, None), _Child("world", 0, {"sent": "not an agent's"})]
    out = _lost_in_transit(copy.deepcopy(links), children, s, [])
    assert out["command"]["2"]["arrival"]["lost_fraction"] == pytest.approx(1 / 10)
    assert out["peer"]["3"]["arrival"]["sender_sent"] == 8  # 8, 9 in flight
    assert out["peer"]["3"]["arrival"]["lost_fraction"] == 0.0
    assert out["peer"]["4"] == {"sent": 10}  # agent 3's follower: not agent 2's input
    # an agent that rejoined counted only what its last process sent: no share is said
    back = [{"event": "agent_rejoined", "agent": 2, "tick": 5, "t": 0.005, "seq": 5}]
    assert _lost_in_transit(copy.deepcopy(links), children, s, back) == links
    # nor a follower restarted: its arrivals are its last process's, the inputs all of them
    children[1].restarts = 1
    out = _lost_in_transit(copy.deepcopy(links), children, s, [])
    assert out["peer"]["3"] == links["peer"]["3"]
    assert out["command"]["2"]["arrival"]["lost_fraction"] == pytest.approx(1 / 10)
