"""The world's side of agent restarts (run.restart = 'on-failure'), driven by hand over an
in-memory bus with a fake wall clock: down, rejoin request, Resume, rejoined, timeout, refusal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm import config
from swarm.wire import keys
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Command, Control, Resume, WireError
from swarm.scenario import Scenario
from swarm.wire.protocol import LOSS_GRACE
from world.membership import AgentLost
from world.world import WorldRole

ROOT = Path(__file__).resolve().parents[2]
RUN = "r"


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _world(*sets: str, realtime: bool = False):
    cfg = config.load(ROOT / "configs" / "paper.toml",
                      ["run.duration=0.05", "run.restart=on-failure", "run.rejoin_timeout=2.0",
                       "links.sense.latency=0.002", *sets])
    net = MemoryNetwork(objects=False)
    bus, agent_bus = MemoryBus(net), MemoryBus(net)
    clock = Clock()
    errors: list[WireError] = []
    role = WorldRole(Scenario.from_config(cfg), bus, RUN, on_wire_error=errors.append,
                     realtime=realtime, clock=clock)
    resume = agent_bus.inbox([keys.resume(RUN, 3)])
    return role, clock, errors, resume


def _feed(role: WorldRole, agent: int, seqs) -> None:
    for seq in seqs:
        role.handle(keys.cmd(RUN, agent), encode(Command(agent, seq, seq, seq * 0.001,
                                                          np.ones(3), 0.0)))


def _run_to(role: WorldRole, k: int) -> None:
    """Every agent answers every tick up to k - 1, so the world reaches tick k."""
    for agent in range(1, role.s.n + 1):
        _feed(role, agent, range(k))
    role.progress()
    assert role.k == k


def _rejoin(role: WorldRole, agent: int = 3, info: str | None = None) -> None:
    role.handle(keys.cmd(RUN, agent),
                encode(Control("rejoin", info or f"agent/{agent}")))


def _answers(inbox) -> list[Resume]:
    out = []
    while (item := inbox.get_nowait()) is not None:
        out.append(decode(item[1], Resume))
    return out


def test_down_wait_rejoin_and_resume_from_the_first_missing_command() -> None:
    role, clock, errors, resume = _world()
    _run_to(role, 10)
    _feed(role, 3, [10, 11])  # agent 3 was ahead by two commands when it died
    role.presence(keys.alive(RUN, "agent", 3), "delete")
    clock.now += LOSS_GRACE + 0.01
    role.check_suspects()
    assert 3 in role.members.down and role.members.events[-1]["event"] == "agent_down"
    for agent in (1, 2, 4):
        _feed(role, agent, range(10, 20))
    role.progress()
    assert role.k == 12  # it waits at the first tick whose command is missing
    _rejoin(role)
    (answer,) = _answers(resume)
    assert (answer.first, answer.tick, answer.refused) == (12, 12, "")
    senses = answer.senses(role.s.period)
    # the measurement its 2 ms sense link delivers by tick 12 is the one of tick 10, and later
    assert [m.seq for m in senses] == [10, 11, 12] and all(m.agent == 3 for m in senses)
    _feed(role, 3, range(12, 20))
    role.progress()
    assert role.k == 20 and role.members.events[-1]["event"] == "agent_rejoined"
    assert role.members.events[-1]["seq"] == 12 and not role.members.down and errors == []


def _timed_out(role: WorldRole, clock: Clock) -> None:
    """Agent 3 vanishes at tick 5 and is not back within run.rejoin_timeout (2 s)."""
    _run_to(role, 5)
    role.presence(keys.alive(RUN, "agent", 3), "delete")
    clock.now += LOSS_GRACE + 0.01
    role.check_suspects()
    clock.now += 2.01
    role.check_suspects()


def test_not_back_in_time_is_lost_and_refused() -> None:
    role, clock, errors, resume = _world("run.on_agent_loss=zero")
    _timed_out(role, clock)
    assert role.members.events[-1]["event"] == "agent_lost" and "rejoin_timeout" in role.members.events[-1]["why"]
    _rejoin(role)
    (answer,) = _answers(resume)
    assert "declared lost" in answer.refused


def _down(role: WorldRole, clock: Clock, agent: int = 3) -> None:
    role.presence(keys.alive(RUN, "agent", agent), "delete")
    clock.now += LOSS_GRACE + 0.01
    role.check_suspects()


@pytest.mark.parametrize("policy", ["zero", "hold"])
def test_once_its_restarts_are_used_it_is_lost_without_waiting(policy: str) -> None:
    """The world waited run.rejoin_timeout for an agent the supervisor would not start
    again: lockstep stood still that long before the policy applied."""
    role, clock, errors, resume = _world("run.max_restarts=1", f"run.on_agent_loss={policy}")
    _run_to(role, 5)
    _down(role, clock)
    assert 3 in role.members.down  # its one restart: the world waits for it
    _rejoin(role)
    assert _answers(resume)[0].refused == ""
    _feed(role, 3, [5])
    role.progress()
    _down(role, clock)
    assert 3 not in role.members.down and role.world.commands[2].lost
    lost = role.members.events[-1]
    assert lost["event"] == "agent_lost" and lost["policy"] == policy
    assert lost["why"] == "its run.max_restarts = 1 restarts are used"
    _rejoin(role)  # (a refusal says why it was lost)
    assert _answers(resume)[-1].refused == ("it was declared lost (its run.max_restarts = 1 "
                                            "restarts are used)")


def test_without_any_restart_left_abort_is_at_once() -> None:
    role, clock, _, _ = _world("run.max_restarts=0", "run.on_agent_loss=abort")
    with pytest.raises(AgentLost, match="max_restarts = 0"):
        _down(role, clock)


def test_a_token_back_within_the_grace_is_no_loss() -> None:
    """Zenoh closing one route of an agent's token (a udp/ transport under loss) while another
    stays up: the token vanishes and comes back; the agent never left."""
    role, clock, errors, _ = _world("run.restart=never", "run.on_agent_loss=abort")
    _run_to(role, 5)
    role.presence(keys.alive(RUN, "agent", 3), "delete")
    clock.now += LOSS_GRACE / 2
    role.presence(keys.alive(RUN, "agent", 3), "put")
    clock.now += LOSS_GRACE
    role.check_suspects()  # (it raised AgentLost)
    assert not role.members.suspects and not role.world.commands[2].lost
    _run_to(role, 8)
    role.presence(keys.alive(RUN, "agent", 3), "delete")  # gone for good this time
    clock.now += LOSS_GRACE + 0.01
    with pytest.raises(AgentLost):
        role.check_suspects()


def test_abort_after_the_timeout() -> None:
    role, clock, _, _ = _world("run.on_agent_loss=abort")
    with pytest.raises(AgentLost, match="rejoin_timeout"):
        _timed_out(role, clock)


def test_realtime_holds_while_down_and_takes_it_back() -> None:
    role, clock, errors, resume = _world("run.mode=realtime", realtime=True)
    role.presence(keys.alive(RUN, "agent", 3), "delete")
    clock.now += LOSS_GRACE + 0.01
    role.check_suspects()
    assert role.world.commands[2].lost and role.members.events[-1]["meanwhile"] == "hold"
    _rejoin(role)
    (answer,) = _answers(resume)
    assert (answer.first, answer.count, answer.refused) == (-1, 0, "")
    assert not role.world.commands[2].lost


def test_a_rejoin_request_for_another_agent_is_a_wire_error() -> None:
    role, _, errors, resume = _world()
    _rejoin(role, 3, info="agent/2")
    assert [e.kind for e in errors] == ["wrong_sender"] and _answers(resume) == []


def test_without_restarts_a_rejoin_is_refused() -> None:
    role, _, errors, resume = _world("run.restart=never")
    _rejoin(role)
    (answer,) = _answers(resume)
    assert "never" in answer.refused
