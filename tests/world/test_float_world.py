"""The world on plain floats (a small swarm without sensing noise) against the world on numpy
arrays: the same frames and measurements, bit for bit, whatever the commands."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm import config
from swarm.messages import Command, Frames
from swarm.scenario import Scenario
from world import dynamics, world as world_mod
from world.world import World

ROOT = Path(__file__).resolve().parents[2]
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=True)


def _scenario(*sets: str) -> Scenario:
    return Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                            ["run.duration=0.02", *sets]))


def _bits(x) -> bytes:
    return np.asarray(x, dtype=float).ravel().tobytes()


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=12, max_size=12), st.lists(finite, min_size=12, max_size=12),
       st.lists(finite, min_size=12, max_size=12), st.sampled_from([1e-3, 0.01, 0.0371]))
def test_step_floats_is_step_bit_for_bit(p, v, u, dt) -> None:
    pa, va = dynamics.step(np.reshape(p, (4, 3)), np.reshape(v, (4, 3)), np.reshape(u, (4, 3)),
                           dt)
    pf, vf = dynamics.step_floats(p, v, u, dt)
    assert _bits(pa) == _bits(pf) and _bits(va) == _bits(vf)


def _run(world: World, commands: list[list[list[float]]], as_arrays: list[bool]) -> list:
    """Feed one command per agent and tick (as a list or an array, as drawn), step through,
    and return everything the world produced: each tick's measurements and frame."""
    out = []
    for k, row in enumerate(commands):
        out.append(world.sense(k))
        for i, u in enumerate(row):
            vec = np.array(u) if as_arrays[(k + i) % len(as_arrays)] else list(u)
            world.push_command(Command(i + 1, k, k, k * world.s.dt, vec, 0.0))
        assert world.ready(k)
        out.append(world.step(k))
    return out


@settings(max_examples=40, deadline=None)
@given(st.data(), st.lists(st.booleans(), min_size=1, max_size=5))
def test_the_float_world_equals_the_array_world(data, as_arrays) -> None:
    p0 = data.draw(st.lists(finite, min_size=12, max_size=12))
    v0 = data.draw(st.lists(finite, min_size=12, max_size=12))
    s = _scenario()
    commands = data.draw(st.lists(st.lists(st.lists(finite, min_size=3, max_size=3),
                                           min_size=4, max_size=4), min_size=1, max_size=8))
    fast = World(s)
    assert fast.floats
    fast.p, fast.v = list(p0), list(v0)
    slow = World(s)
    slow.floats = False  # __init__ made lists; the array path from here on
    slow.p, slow.v = np.reshape(p0, (4, 3)), np.reshape(v0, (4, 3))
    slow.u = np.zeros_like(slow.p)
    for a, b in zip(_run(fast, commands, as_arrays), _run(slow, commands, as_arrays)):
        assert type(a) is type(b)
        for name in ("p", "v", "u") if hasattr(a, "p") else ("a", "b"):
            assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name
        assert (a.tick, a.t) == (b.tick, b.t)


def test_noise_or_a_large_swarm_keeps_the_world_on_arrays(monkeypatch) -> None:
    assert World(_scenario()).floats
    assert not World(_scenario("sensing.position_noise=0.01")).floats
    assert not World(_scenario("sensing.velocity_noise=0.01")).floats
    monkeypatch.setattr(world_mod, "FLOAT_AGENTS", 3)
    assert not World(_scenario()).floats


def test_frames_of_a_float_world_join_to_the_same_message_as_arrays() -> None:
    s = _scenario()
    fast = World(s)
    frames = []
    for k in range(5):
        for i in range(s.n):
            fast.push_command(Command(i + 1, k, k, k * s.dt, [0.5 * k, -1.0, 2.0 + i], 0.0))
        frames.append(fast.step(k))
    assert type(frames[0].p) is list
    as_arrays = [type(f)(f.tick, f.t, np.array(f.p), np.array(f.v), np.array(f.u))
                 for f in frames]
    assert Frames.join(frames).to_msgpack() == Frames.join(as_arrays).to_msgpack()
    back = Frames.join(frames).split()
    assert [f.tick for f in back] == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("agent_id", [1, 2, 4])
def test_rows_of_a_float_world_are_arrays_unless_lists_are_asked_for(agent_id: int) -> None:
    from swarm.messages import sense_rows
    s = _scenario()
    msg = World(s).sense(0)
    assert type(msg.a) is list
    (row,) = sense_rows(msg, agent_id, s.n, s.period)
    assert type(row.a) is np.ndarray and type(row.b) is np.ndarray
    (lrow,) = sense_rows(msg, agent_id, s.n, s.period, as_lists=True)
    assert type(lrow.a) is list
    assert _bits(row.a) == _bits(lrow.a) and _bits(row.b) == _bits(lrow.b)
    (wire,) = sense_rows(msg.to_msgpack(), agent_id, s.n, s.period)
    assert _bits(wire.a) == _bits(row.a)


class _AsksEveryLink(World):
    """ready() that asks every link every time (no memo of the links found complete)."""

    def ready(self, k: int) -> bool:
        self._ready_k = -1
        return super().ready(k)


@pytest.mark.parametrize("sets", [[], ["links.command.latency=0.002"],
                                  ["links.command.dropout=0.3", "links.command.jitter=0.003"],
                                  ["run.control_dt=0.002"]], ids=lambda c: ",".join(c) or "paper")
@pytest.mark.parametrize("seed", [1, 2])
def test_ready_skips_links_found_complete_and_still_answers_as_asking_all(sets, seed) -> None:
    """The world asks ready(k) after every command that arrives; the links before the first
    one found missing are not asked again at k. In any arrival order (early, late, some never)
    it must answer, and the world step, as asking every link each time."""
    import random

    s = _scenario(f"run.seed={seed}", "run.duration=0.2", *sets)
    memo, every = World(s), _AsksEveryLink(s)
    rnd = random.Random(seed)
    pending = [(agent, seq) for seq in range(s.ticks // s.period + 2)
               for agent in range(1, s.n + 1)]
    answers = skipped = 0
    for k in range(s.ticks):
        arrivals = pending[:rnd.randrange(s.n + 3)]  # about a tick's worth, in any order
        del pending[:len(arrivals)]
        rnd.shuffle(arrivals)
        while True:
            for agent, seq in arrivals[:1]:
                cmd = Command(agent, seq, seq * s.period, 0.0, [rnd.uniform(-1, 1)] * 3, 0.0)
                memo.push_command(cmd)
                every.push_command(cmd)
            arrivals = arrivals[1:]
            skipped += memo._ready_k == k and memo._ready_from > 0
            got = memo.ready(k)
            assert got == every.ready(k), k
            answers += 1
            if got or not arrivals:
                break
        if not got:  # what is missing comes now, as the lockstep world would wait for it
            for i, rx in enumerate(every.commands):
                while rx.waiting_for(k) is not None:
                    seq = rx.waiting_for(k)
                    cmd = Command(i + 1, seq, seq * s.period, 0.0, [0.5] * 3, 0.0)
                    memo.push_command(cmd)
                    every.push_command(cmd)
            assert memo.ready(k) and every.ready(k)
        assert _bits(memo.step(k).u) == _bits(every.step(k).u)
        assert _bits(memo.p) == _bits(every.p)
    assert answers > s.ticks
    # (with 2 ticks of latency what is due has long arrived: nothing to skip)
    assert skipped > 0 or "links.command.latency=0.002" in sets
