"""The lockstep window of swarm.wire.protocol: how far ahead of its receiver a message may be,
derived from the config's link delays and the run's length."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm import config
from swarm.scenario import Scenario
from swarm.wire.messages import WireError
from swarm.wire.protocol import EXPONENTIAL_TAIL, WINDOW, check_window

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"


def scenario(*sets: str) -> Scenario:
    return Scenario.from_config(config.load(PAPER, list(sets)))


def test_the_horizon_adds_the_longest_delay_of_each_link_class() -> None:
    assert scenario().horizon == WINDOW
    s = scenario("links.sense.latency=1.2", "links.command.latency=0.3",
                 "links.command.jitter=0.1")
    assert s.horizon == WINDOW + 1600  # (1.2 + 0.3 + 0.1) s at control_dt = 1 ms
    e = scenario("links.peer.jitter=0.01", "links.peer.jitter_dist=exponential")
    assert e.horizon == WINDOW + round(0.01 * EXPONENTIAL_TAIL / 0.001)


def test_a_per_agent_link_counts() -> None:
    s = scenario("agents[2].links.sense.latency=2.0")
    assert s.horizon == WINDOW + 2000


def test_check_window_takes_what_the_run_can_send_and_refuses_the_rest() -> None:
    s = scenario("run.duration=2", "links.sense.latency=1.5")
    h, last = s.horizon, s.last_seq
    assert last == 2000
    check_window(last, last, 1, 0, h, last)  # the run's last message, from far ahead: fine
    with pytest.raises(WireError, match="past the run's last") as err:
        check_window(last + 1, last + 1, 1, 0, h, last)
    assert err.value.kind == "out_of_window"
    long = scenario("run.duration=20")
    with pytest.raises(WireError, match="periods ahead") as err:
        check_window(long.horizon + 1, long.horizon + 1, 1, 0, long.horizon, long.last_seq)
    assert err.value.kind == "out_of_window"
    with pytest.raises(WireError) as err:
        check_window(5, 6, 1, 0, h, last)  # lockstep: tick must be seq * period
    assert err.value.kind == "malformed"
    check_window(5, 6, 1, 0, h, last, realtime=True)
