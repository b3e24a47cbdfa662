"""The fast paths of the usual lockstep tick: an agent's lane (AgentRole._lane: a measurement
read, checked, answered and published in one go) and the world's command path (the usual
command pushed in a few lines). Each must do exactly what the general path does with the same
messages: the same commands, bit for bit, the same link statistics, the same wire errors,
whatever else arrives between them (junk, batches, repeats, messages from the future)."""

from __future__ import annotations

import random
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents.agent import AgentRole
from swarm import config, keys
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.messages import SCHEMA_VERSION, Command, Control, SenseAll, SenseBatch
from swarm.scenario import Scenario
from world.world import WorldRole

ROOT = Path(__file__).resolve().parents[2]
RUN = "lane"


def _scenario(sets: list[str]) -> Scenario:
    return Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                            ["run.duration=0.2", *sets]))


def _measurements(s: Scenario, rnd: random.Random) -> list[SenseAll]:
    """One SenseAll per control period, with random values (the law does not care)."""
    out = []
    for seq in range(s.ticks // s.period + 1):
        k = seq * s.period
        a = [rnd.uniform(-3, 3) for _ in range(3 * s.n)]
        b = [rnd.uniform(-2, 2) for _ in range(3 * s.n)]
        out.append(SenseAll(seq, k, k * s.dt, a, b))
    return out


def _stream(s: Scenario, seed: int) -> list[bytes]:
    """What an agent may hear on its measurement key: mostly each tick's SenseAll in order,
    and now and then something else."""
    rnd = random.Random(seed)
    sense = _measurements(s, rnd)
    n3 = 3 * s.n
    out: list[bytes] = []
    seq = 0
    while seq < len(sense):
        r = rnd.random()
        if r < 0.04 and seq + 2 < len(sense):  # two periods in one batch
            out.append(SenseBatch.join(sense[seq:seq + 2]).to_msgpack())
            seq += 2
            continue
        if r < 0.08 and seq + 1 < len(sense):  # out of order: the next one first
            out += [sense[seq + 1].to_msgpack(), sense[seq].to_msgpack()]
            seq += 2
            continue
        extra = []
        if r < 0.11:
            extra.append(b"\x93junk")
        elif r < 0.14:
            extra.append(Control("probe", "world/0").to_msgpack())
        elif r < 0.17 and seq > 0:
            extra.append(sense[seq - 1].to_msgpack())  # a repeat of the last one
        elif r < 0.20:
            bad = [0.5] * n3
            bad[rnd.randrange(n3)] = float("nan")
            extra.append(msgpack.packb([SCHEMA_VERSION, "senseall", seq, seq * s.period,
                                        seq * s.period * s.dt, bad, [0.5] * n3]))
        elif r < 0.22:
            extra.append(SenseAll(seq + 5000, (seq + 5000) * s.period, 0.0, [0.0] * n3,
                                  [0.0] * n3).to_msgpack())  # far from the window
        elif r < 0.24:
            extra.append(SenseAll(seq, seq * s.period + 1, 0.0, [0.0] * n3,
                                  [0.0] * n3).to_msgpack())  # tick does not match seq
        before = rnd.random() < 0.5
        out += extra if before else []
        out.append(sense[seq].to_msgpack())
        out += [] if before else extra
        seq += 1
    return out


def _run_agent(s: Scenario, i: int, stream: list[bytes], lane: bool, in_c: bool = False
               ) -> dict:
    net = MemoryNetwork(objects=False)
    sent = MemoryBus(net).inbox([keys.cmd(RUN, "*")])
    errors: list[str] = []
    role = AgentRole(s, i, MemoryBus(net), RUN, on_wire_error=lambda e: errors.append(e.kind))
    if lane:
        assert role.lane_in_c == in_c
    else:
        role._lane = None
    published = []
    for payload in stream:
        role.handle(keys.sense(RUN), payload)
        role.progress()
        while (item := sent.get_nowait()) is not None:
            published.append(item[1])
    return {"published": published, "k": role.k, "errors": errors,
            "stats": role.agent.sense.stats, "held": role.agent.sense.held_seq}


CASES = [[], ["controller.barrier=none"], ["controller.a_max=3.0"], ["run.control_dt=0.002"],
         ["leader.trajectory=line", "leader.velocity=[0.1, 0.0, 0.0]"]]


@pytest.mark.parametrize("in_c", [True, False], ids=["C", "python"])
@pytest.mark.parametrize("sets", CASES, ids=lambda c: ",".join(c) or "paper")
@pytest.mark.parametrize("i", [0, 1, 3])
@pytest.mark.parametrize("seed", [1, 2])
def test_the_lane_does_what_the_general_path_does(sets: list[str], i: int, seed: int,
                                                  in_c: bool,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """With the lane's C parts (agents/_lane.c, which pip builds on this kind of machine)
    and without them (SWARM_PURE_PYTHON=1): the general path's bytes either way."""
    if not in_c:
        monkeypatch.setenv("SWARM_PURE_PYTHON", "1")
    s = _scenario(sets)
    stream = _stream(s, seed)
    fast = _run_agent(s, i, stream, True, in_c)
    general = _run_agent(s, i, stream, False)
    assert fast["published"] == general["published"]
    assert fast["errors"] == general["errors"]
    assert fast["stats"] == general["stats"] and fast["held"] == general["held"]
    assert fast["k"] == general["k"]
    assert len(general["published"]) > s.ticks // s.period // 2  # the run went on


def test_the_lane_takes_the_usual_tick_and_leaves_the_rest() -> None:
    s = _scenario([])
    role = AgentRole(s, 1, MemoryBus(MemoryNetwork(objects=False)), RUN,
                     on_wire_error=lambda err: None)
    assert role._lane is not None
    calls = []
    general = role._lane

    def lane(payload):
        taken = general(payload)
        calls.append(taken)
        return taken

    role._lane = lane
    for payload in _stream(s, 3):
        role.handle(keys.sense(RUN), payload)
        role.progress()
    assert calls.count(True) > s.ticks * 0.6 and calls.count(False) > 5


@pytest.mark.parametrize("sets", [["links.sense.latency=0.001"], ["links.sense.dropout=0.1"],
                                  ["run.mode=realtime"], ["controller.nominal=communicated"],
                                  ["controller.barrier=cbf_qp", "controller.a_max=5.0"],
                                  ["controller.flow_source=range"],
                                  ["controller.predict=constant_velocity"]],
                         ids=lambda c: ",".join(c))
def test_no_lane_where_the_usual_case_does_not_hold(sets: list[str]) -> None:
    s = _scenario(sets)
    realtime = s.cfg["run"]["mode"] == "realtime"
    for i in range(1, s.n):
        role = AgentRole(s, i, MemoryBus(MemoryNetwork(objects=False)), RUN,
                         realtime=realtime)
        assert role._lane is None, i


# ---- the world's usual command ------------------------------------------------------------


def _commands(s: Scenario, seed: int) -> list[tuple[str, bytes]]:
    """Every agent's command of every control period, in a shuffled order within the period,
    and now and then something else on a command key."""
    rnd = random.Random(seed)
    out = []
    for seq in range(s.ticks // s.period + 1):
        k = seq * s.period
        batch = []
        for agent in range(1, s.n + 1):
            u = [rnd.uniform(-1, 1) for _ in range(3)]
            batch.append((keys.cmd(RUN, agent), Command(agent, seq, k, k * s.dt, u,
                                                        rnd.uniform(-1, 1)).to_msgpack()))
        rnd.shuffle(batch)
        r = rnd.random()
        if r < 0.05:
            batch.insert(rnd.randrange(len(batch)), (keys.cmd(RUN, 2), b"\x00junk"))
        elif r < 0.10:  # another agent's command on agent 2's key
            batch.insert(rnd.randrange(len(batch)), (keys.cmd(RUN, 2), Command(
                3, seq, k, 0.0, [0.0] * 3, 0.0).to_msgpack()))
        elif r < 0.15:  # from far ahead
            batch.insert(0, (keys.cmd(RUN, 1), Command(1, seq + 5000, (seq + 5000) * s.period,
                                                       0.0, [0.0] * 3, 0.0).to_msgpack()))
        elif r < 0.20:  # tick that does not match its seq
            batch.insert(0, (keys.cmd(RUN, 1), Command(1, seq, k + 1, 0.0, [0.0] * 3,
                                                       0.0).to_msgpack()))
        elif r < 0.25 and seq:  # a repeat of the previous period's command
            batch.insert(0, (keys.cmd(RUN, 3), Command(3, seq - 1, k - s.period, 0.0,
                                                       [9.0] * 3, 0.0).to_msgpack()))
        out += batch
    return out


def _run_world(s: Scenario, stream: list[tuple[str, bytes]], fast: bool) -> dict:
    net = MemoryNetwork(objects=False)
    senses = MemoryBus(net).inbox([keys.sense(RUN)])
    errors: list[str] = []
    frames = []
    role = WorldRole(s, MemoryBus(net), RUN, on_frame=frames.append,
                     on_wire_error=lambda e: errors.append(e.kind))
    role._fast_commands = fast
    published = []
    role.progress()
    for key, payload in stream:
        role.handle(key, payload)
        role.progress()
        while (item := senses.get_nowait()) is not None:
            published.append(item[1])
    return {"published": published, "errors": errors, "k": role.k,
            "frames": [(f.tick, f.p, f.v, f.u) for f in frames],
            "stats": role.world.link_stats()}


@pytest.mark.parametrize("sets", [[], ["run.control_dt=0.003"], ["links.command.latency=0.002"]],
                         ids=lambda c: ",".join(c) or "paper")
@pytest.mark.parametrize("seed", [1, 2])
def test_the_worlds_usual_command_is_taken_as_the_general_path_takes_it(sets: list[str],
                                                                       seed: int) -> None:
    s = _scenario(sets)
    stream = _commands(s, seed)
    fast, general = _run_world(s, stream, True), _run_world(s, stream, False)
    assert fast == general
    assert fast["k"] == s.ticks and len(fast["frames"]) == s.ticks
    assert {"malformed", "wrong_sender"} <= set(fast["errors"])
    assert np.isfinite(np.array(fast["frames"][-1][1])).all()
