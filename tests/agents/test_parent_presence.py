"""A follower under the communicated law whose parent's liveliness token vanishes: a parent
that already sent its last input finished (presence and data travel apart), one that did not
died, and after the grace its inputs are used as they come, never waited for."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.agent import AgentRole
from swarm import config
from swarm.wire import keys
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.wire.codec import encode
from swarm.wire.messages import Peer
from swarm.scenario import Scenario
from swarm.wire.protocol import LOSS_GRACE

ROOT = Path(__file__).resolve().parents[2]
RUN = "p"


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _role(clock: Clock) -> tuple[AgentRole, Scenario]:
    s = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                         ["run.duration=0.01", "controller.nominal=communicated"]))
    return AgentRole(s, 2, MemoryBus(MemoryNetwork(objects=False)), RUN, clock=clock), s


def _send_inputs(role: AgentRole, s: Scenario, seqs: range) -> None:
    for seq in seqs:
        role.handle(keys.peer(RUN, 2), encode(Peer(2, seq, seq * s.period, seq * s.dt,
                                                   np.zeros(3))))


def test_a_parent_that_sent_its_last_input_and_left_finished() -> None:
    clock = Clock()
    role, s = _role(clock)
    last = (s.ticks - 1) // s.period
    role.presence(keys.alive(RUN, "agent", 2), "delete")  # seen leaving before its last input
    _send_inputs(role, s, range(last + 1))
    clock.now += 10 * LOSS_GRACE
    role.progress()
    assert role.agent.peer is not None and not role.agent.peer.eager


def test_a_parent_gone_without_its_last_input_died_after_the_grace() -> None:
    clock = Clock()
    role, s = _role(clock)
    last = (s.ticks - 1) // s.period
    _send_inputs(role, s, range(last))  # all but the last
    role.presence(keys.alive(RUN, "agent", 2), "delete")
    peer = role.agent.peer
    assert peer is not None and not peer.eager
    clock.now += LOSS_GRACE / 2
    role.progress()
    assert not peer.eager  # still within the grace
    clock.now += LOSS_GRACE
    role.progress()
    assert peer.eager
    # another agent's token is not the parent's
    other, _ = _role(clock)
    other.presence(keys.alive(RUN, "agent", 1), "delete")
    clock.now += 10 * LOSS_GRACE
    other.progress()
    assert other.agent.peer is not None and not other.agent.peer.eager


def test_a_parent_token_back_within_the_grace_is_no_death() -> None:
    """A route of the parent's token closed and another stayed up: the token vanished and came
    back; its inputs are still waited for (eager would change what the law computes)."""
    clock = Clock()
    role, s = _role(clock)
    role.presence(keys.alive(RUN, "agent", 2), "delete")
    clock.now += LOSS_GRACE / 2
    role.presence(keys.alive(RUN, "agent", 2), "put")
    clock.now += 10 * LOSS_GRACE
    role.progress()
    assert role.agent.peer is not None and not role.agent.peer.eager
