"""An agent whose law takes fixed arguments but for its measurement (a static edge, a
constant u*_{i-1}, the built-in law) calls it at once: the same command, to the bit, as the
general path computes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.agent import Agent
from swarm import config
from swarm.scenario import Scenario
from swarm.wire.messages import Sense

ROOT = Path(__file__).resolve().parents[2]


def _agent(*sets: str, i: int = 2) -> Agent:
    cfg = config.load(ROOT / "configs" / "paper.toml", list(sets))
    return Agent(Scenario.from_config(cfg), i)


def _commands(agent: Agent, fixed: bool) -> list:
    agent._fixed = agent._fixed if fixed else None
    rng = np.random.default_rng(7)
    out = []
    for k in range(200):
        # near and far from the neighbour, closing and opening, some inside the floor
        e = list(rng.normal(scale=rng.choice([0.05, 0.5, 3.0]), size=3))
        nu = list(rng.normal(scale=2.0, size=3))
        out.append(agent._follower_input(Sense(agent.id, k, k, k * 0.01, e, nu), k, k * 0.01))
    return out


def test_the_paper_followers_take_the_fixed_path() -> None:
    assert all(_agent(i=i)._fixed is not None for i in range(1, 4))
    assert _agent(i=0)._fixed is None  # the leader has its own law


@pytest.mark.parametrize("sets", [(), ("controller.barrier=none",),
                                  ("controller.a_max=0.5",)])
def test_the_fixed_path_gives_the_general_paths_bits(sets: tuple[str, ...]) -> None:
    agent = _agent(*sets)
    assert agent._fixed is not None
    fixed, general = _commands(agent, True), _commands(agent, False)
    for (u1, phi1), (u2, phi2) in zip(fixed, general):
        assert np.asarray(u1).tobytes() == np.asarray(u2).tobytes()
        assert np.float64(phi1).tobytes() == np.float64(phi2).tobytes()


@pytest.mark.parametrize("sets", [("controller.nominal=communicated",),
                                  ("controller.predict=constant_velocity",),
                                  ("controller.flow_source=range",),
                                  ("controller.barrier=cbf_qp", "controller.a_max=2.0")])
def test_anything_else_takes_the_general_path(sets: tuple[str, ...]) -> None:
    assert _agent(*sets)._fixed is None


@pytest.mark.parametrize("sets", [(), ("controller.nominal=communicated",)])
@pytest.mark.parametrize("i", [0, 2])
def test_an_agent_has_under_30_attributes(sets: tuple[str, ...], i: int) -> None:
    # past 30, CPython 3.11 gives an instance a dict of its own, and every attribute read on
    # the tick's path slows down (benchmarks/bench_instructions.py saw 1.4k instructions)
    assert len(vars(_agent(*sets, i=i))) < 30
