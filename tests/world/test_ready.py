"""World.ready(k) remembers, within a tick, the links already found complete: it must still
answer, and the world step, exactly as asking every link each time."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from swarm import config
from swarm.scenario import Scenario
from swarm.wire.messages import Command
from world.world import World

ROOT = Path(__file__).resolve().parents[2]


def _scenario(*sets: str) -> Scenario:
    return Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                            ["run.duration=0.02", *sets]))


def _bits(x) -> bytes:
    return np.asarray(x, dtype=float).ravel().tobytes()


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
                cmd = Command(agent, seq, seq * s.period, 0.0,
                              np.array([rnd.uniform(-1, 1)] * 3), 0.0)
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
                    cmd = Command(i + 1, seq, seq * s.period, 0.0, np.full(3, 0.5), 0.0)
                    memo.push_command(cmd)
                    every.push_command(cmd)
            assert memo.ready(k) and every.ready(k)
        assert memo.waiting_for(k) == every.waiting_for(k) == []
        assert _bits(memo.step(k).u) == _bits(every.step(k).u)
        assert _bits(memo.p) == _bits(every.p) and _bits(memo.v) == _bits(every.v)
    assert answers > s.ticks
    # (with 2 ticks of latency what is due has long arrived: nothing to skip)
    assert skipped > 0 or "links.command.latency=0.002" in sets
