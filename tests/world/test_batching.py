"""Lockstep batching: with a link latency of a tick or more the world runs ahead, and what it
computed before it must wait goes out in one message (SenseBatch); an agent's commands too."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.agent import AgentRole
from swarm import config
from swarm.wire import keys
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Command, CommandBatch, SenseAll, SenseBatch
from swarm.scenario import Scenario
from world.world import WorldRole

ROOT = Path(__file__).resolve().parents[2]
RUN = "b"


def _scenario(*sets: str) -> Scenario:
    return Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                            ["run.duration=0.05", *sets]))


def test_the_world_sends_what_it_ran_ahead_in_one_message() -> None:
    s = _scenario("links.command.latency=0.002")
    net = MemoryNetwork(objects=False)
    world = WorldRole(s, MemoryBus(net), RUN)
    sense = MemoryBus(net).inbox([keys.sense(RUN)])
    world.progress()
    # no command is due before tick 2 (2 ms at dt = 1 ms): ticks 0 and 1 run, tick 2 waits
    assert world.k == 2
    (item,) = [sense.get_nowait()]
    batch = decode(item[1])
    assert type(batch) is SenseBatch and (batch.seq, batch.count) == (0, 3)
    assert sense.get_nowait() is None
    # without latency: one SenseAll per call, as before
    s0 = _scenario()
    world0 = WorldRole(s0, MemoryBus(net), "b0")
    sense0 = MemoryBus(net).inbox([keys.sense("b0")])
    world0.progress()
    assert type(decode(sense0.get_nowait()[1])) is SenseAll and sense0.get_nowait() is None


def test_an_agent_sends_the_commands_it_could_compute_together() -> None:
    s = _scenario()
    net = MemoryNetwork(objects=False)
    agent = AgentRole(s, 1, MemoryBus(net), RUN)
    cmds = MemoryBus(net).inbox([keys.cmd(RUN, 2)])
    rows = [SenseAll(j, j, j * s.dt, np.ones(3 * s.n) * (j + 1), np.zeros(3 * s.n))
            for j in range(4)]
    agent.handle(keys.sense(RUN), encode(SenseBatch.join(rows)))
    agent.progress()
    batch = decode(cmds.get_nowait()[1])
    assert type(batch) is CommandBatch and (batch.agent, batch.seq, batch.count) == (2, 0, 4)
    one = [c for c in batch.split(s.period)]
    assert [c.seq for c in one] == [0, 1, 2, 3] and all(type(c) is Command for c in one)


def test_a_command_on_another_agents_key_is_refused_as_wrong_sender() -> None:
    s = _scenario()
    net = MemoryNetwork(objects=False)
    errors: list = []
    world = WorldRole(s, MemoryBus(net), RUN, on_wire_error=errors.append)
    ok = encode(Command(2, 0, 0, 0.0, np.zeros(3), 0.0))
    cases = [
        (keys.cmd(RUN, 3), ok),                       # agent 2's command on agent 3's key
        (keys.cmd(RUN, "02"), ok),                    # not the key agent 2 publishes on
        (keys.cmd("other", 2), ok),                   # another run's key
        (keys.cmd(RUN, 0), encode(Command(0, 0, 0, 0.0, np.zeros(3), 0.0))),
        (keys.cmd(RUN, s.n + 1), encode(Command(s.n + 1, 0, 0, 0.0, np.zeros(3), 0.0))),
    ]
    for key, payload in cases:
        world.handle(key, payload)
    assert [e.kind for e in errors] == ["wrong_sender"] * len(cases)
    assert world.world.commands[1].newest_seq == -1  # nothing was taken
    world.handle(keys.cmd(RUN, 2), ok)
    assert len(errors) == len(cases) and world.world.commands[1].newest_seq == 0


def test_a_command_whose_input_is_not_three_values_is_refused_and_the_world_goes_on() -> None:
    """A command with u of 2 or 4 values decodes (vectors have no fixed length on the wire)
    but must not reach the state: it is a wire error, and the world waits for a good one."""
    s = _scenario()
    net = MemoryNetwork(objects=False)
    errors: list = []
    world = WorldRole(s, MemoryBus(net), RUN, on_wire_error=errors.append)
    world.progress()
    for i in range(1, s.n + 1):
        if i != 3:
            world.handle(keys.cmd(RUN, i), encode(Command(i, 0, 0, 0.0, np.zeros(3), 0.0)))
    for bad in (np.zeros(2), np.zeros(4), np.zeros(0)):
        world.handle(keys.cmd(RUN, 3), encode(Command(3, 0, 0, 0.0, bad, 0.0)))
    assert [e.kind for e in errors] == ["malformed"] * 3 and "cmd.u" in str(errors[0])
    assert not world.progress() and world.k == 0  # still waiting for agent 3
    world.handle(keys.cmd(RUN, 3), encode(Command(3, 0, 0, 0.0, np.ones(3), 0.0)))
    assert world.progress() and world.k == 1


def test_a_neighbour_input_that_is_not_three_values_is_refused() -> None:
    """The communicated law's u_{i-1} feeds the control law: a Peer of the wrong length is a
    wire error, and the agent waits for a good one."""
    from swarm.wire.messages import Peer
    s = _scenario("controller.nominal=communicated")
    net = MemoryNetwork(objects=False)
    errors: list = []
    agent = AgentRole(s, 1, MemoryBus(net), RUN, on_wire_error=errors.append)
    agent.handle(keys.sense(RUN), encode(SenseAll(0, 0, 0.0, np.ones(3 * s.n),
                                                  np.zeros(3 * s.n))))
    for bad in (np.zeros(2), np.zeros(6)):
        agent.handle(keys.peer(RUN, 1), encode(Peer(1, 0, 0, 0.0, bad)))
    assert [e.kind for e in errors] == ["malformed"] * 2 and "peer.u" in str(errors[0])
    assert not agent.progress() and agent.k == 0  # still waiting for its neighbour's input
    agent.handle(keys.peer(RUN, 1), encode(Peer(1, 0, 0, 0.0, np.ones(3))))
    assert agent.progress() and agent.k == 1
