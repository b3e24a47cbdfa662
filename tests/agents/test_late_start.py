"""A realtime agent whose start came late (its control link lost packets, so TCP resent the
start message while the world ran) meets measurements of the run under way: it takes them
against where the run is by the start's clock, not against tick 0, which would refuse those
more than the receive window ahead as out of window."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from agents.process import HOSTING
from swarm import config
from swarm.bus.zenoh_bus import ZenohBus
from swarm.runtime.process import Context, RoleArgs
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import encode
from swarm.wire.messages import SenseAll

ROOT = Path(__file__).resolve().parents[2]
RUN = "r"


class _Node:
    """What AgentHosting.start uses of its Node: the wiring, which returns the data that came
    before the start, and the start's epoch; wire errors are kept."""

    def __init__(self, early: list, t0: float):
        self.early, self.start_info, self.errors = early, {"t0": t0}, []

    def wire(self, *args, **kw) -> list:
        return self.early

    def wire_errors(self, err) -> None:
        self.errors.append(err)


def _started(mode: str, seq: int, late: float) -> tuple[_Node, object]:
    cfg = config.load(ROOT / "configs" / "paper.toml", [f"run.mode={mode}"])
    s = Scenario.from_config(cfg)
    n = s.n
    row = np.ones(3 * n)
    early = [(keys.sense(RUN), encode(SenseAll(seq, seq * s.period, seq * s.period * s.dt,
                                                row, 0 * row)))]
    node = _Node(early, time.time() - late)
    with ZenohBus() as bus:  # (a session on loopback: a realtime agent's publishers drop)
        ctx = Context(RoleArgs("agent", ROOT / "configs" / "paper.toml", RUN, 2), cfg, s, bus,
                      node)
        group, publish, expect, alive = HOSTING.open(ctx)
        HOSTING.start(ctx, group, publish, expect, alive)
    return node, group.roles[0]


@pytest.mark.timeout(60)
def test_a_late_realtime_start_takes_the_measurements_of_the_run_so_far() -> None:
    seq = 1500  # 1.5 s into the run, past the window (1000 periods) from tick 0
    node, role = _started("realtime", seq, late=1.5)
    assert node.errors == []
    assert role.agent.sense.newest_seq == seq
    assert role.k >= seq  # the window is at the run's time


@pytest.mark.timeout(60)
def test_in_lockstep_the_window_is_the_agents_own_tick() -> None:
    node, role = _started("lockstep", 1500, late=1.5)
    assert [e.kind for e in node.errors] == ["out_of_window"]
    assert role.k == 0


@pytest.mark.timeout(60)
def test_what_came_before_the_start_was_handled_is_timed() -> None:
    """A measurement that arrived while the agent was starting is an arrival like any other:
    its age counts, and it is not counted missing when later ones come."""
    node, role = _started("realtime", 1500, late=1.5)
    arrivals = role.agent.sense.stats.arrivals
    assert arrivals is not None and arrivals.arrived == 1 and arrivals.newest == 1500
