"""Robustness experiments at the edge of what the links can do, in both engines, bit for bit:
latencies of a thousand control periods and more, latencies longer than the run, and the huge
inputs a law produces on stale measurements. The window a message may run ahead of its
receiver and the wire's value checks follow from the config (swarm.wire.protocol.horizon; only
finiteness for floats), so every config the validator accepts runs to its end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_processes import assert_no_leftovers, assert_same_trajectory, run_up, summary, trajectory

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]  # real processes: not the fast tier


@pytest.mark.parametrize("sets", [
    ["run.duration=3", "links.sense.latency=1.2"],
    ["run.duration=3", "links.command.latency=1.2"],
    ["run.duration=2", "links.sense.latency=5"],
    ["run.duration=2", "links.command.latency=1.1", "links.command.jitter=0.5",
     "links.command.jitter_dist=exponential"],
], ids=["sense-1200-periods", "command-1200-periods", "sense-longer-than-the-run",
        "command-exponential-jitter"])
def test_latencies_of_a_thousand_periods_and_more_run_to_the_end(tmp_path: Path,
                                                                 sets: list[str]) -> None:
    code, _, err, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, err
    code, _, err, out = run_up(tmp_path / "processes", sets)
    assert code == 0, err
    assert "Traceback" not in err
    s = summary(out)
    assert s["ticks"] == s["ticks_expected"] == s["monitor"]["ticks_checked"]
    assert not any(s["wire_errors"].values()), s["wire_errors"]
    assert_same_trajectory(ref, out)
    assert_no_leftovers(out, [str(out)])


def test_huge_inputs_of_a_stale_law_cross_the_wire(tmp_path: Path) -> None:
    """60 ms of sense latency without an actuator limit: the stale braking drives |u| past
    1e9 m/s^2, a value the law really produces, which the wire carries like any other."""
    sets = ["run.duration=3", "links.sense.latency=0.06"]
    code, _, err, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, err
    assert np.abs(trajectory(ref)["u"]).max() > 1e9  # the regime this test is about
    code, _, err, out = run_up(tmp_path / "processes", sets)
    assert code == 0, err
    s = summary(out)
    assert s["ticks"] == s["ticks_expected"] == s["monitor"]["ticks_checked"]
    assert_same_trajectory(ref, out)
