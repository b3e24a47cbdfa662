"""A realtime world behind the run clock learns of an agent's divergence before it reaches that
tick (the agent's tick is the run clock's): it steps on to it, as lockstep does, so that the
record holds every tick before the divergence. On a loaded machine it used to end where it
learnt of it (tick 36 of a divergence at 51), and the record read incomplete."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm import config
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.errors import Diverged
from swarm.scenario import Scenario
from world.process import _realtime
from world.world import WorldRole

ROOT = Path(__file__).resolve().parents[2]


class LateClock:
    """The run clock of a world far behind: every tick is already due."""

    def now(self) -> float:
        return 10.0

    def wait_until(self, node, role, t: float, wake_on_message: bool = False) -> None:
        pass


@pytest.mark.parametrize("learnt_at, ends_at", [(0, 31), (40, 40)],
                         ids=["behind-the-divergence", "past-it"])
def test_a_late_realtime_world_steps_on_to_the_divergence(learnt_at: int,
                                                          ends_at: int) -> None:
    s = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                         ["run.mode=realtime", "run.duration=0.1"]))
    frames = []
    role = WorldRole(s, MemoryBus(MemoryNetwork()), "rt", on_frame=lambda frame: None,
                     realtime=True)
    record = Diverged(2, 31, 0.031, "command").record

    def step(k: int) -> None:
        if k == learnt_at:  # (the divergence record arrives while the world is at tick k)
            role.diverged_agents.append(record)

    role.on_frame = lambda frame: (frames.append(frame), step(frame.tick + 1))
    step(0)
    with pytest.raises(Diverged) as raised:
        _realtime(None, role, LateClock())
    assert raised.value.record == record
    assert role.k == ends_at and [f.tick for f in frames] == list(range(ends_at))
