"""A `swarm new` swarm of 64 agents as 67 processes, in both time modes: lockstep equals the
in-process engine bit for bit and the monitor checks every tick; realtime completes with every
tick checked. (Speed and memory at scale are benchmarks: benchmarks/bench_scale.py.)"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from deadlines import deadline
from test_processes import assert_no_leftovers, assert_same_trajectory, run_up, summary

pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]  # real processes: not the fast tier

ROOT = Path(__file__).resolve().parents[2]
N = 64


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("grid") / f"grid-{N}.toml"
    done = subprocess.run([sys.executable, "-m", "swarm", "new", "--agents", str(N), "--shape",
                           "grid", "--out", str(path)], capture_output=True, text=True,
                          cwd=ROOT, timeout=deadline(60))
    assert done.returncode == 0, done.stderr
    return path


def test_64_agents_lockstep_equal_inprocess(grid: Path, tmp_path: Path) -> None:
    sets = ["run.duration=0.05", "links.sense.latency=0.002", "links.command.dropout=0.1"]
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess", config=grid)
    assert code == 0, se
    code, so, se, out = run_up(tmp_path / "processes", sets, config=grid, timeout=300)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert_same_trajectory(ref, out)
    s, r = summary(out), summary(ref)
    assert len(s["processes"]) == N + 3 and s["topology"] == "sparse"
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 51
    assert s["collided"] is r["collided"] is False and s["monitor"]["edge_alerts"] == 0
    assert s["links"]["command"] == r["links"]["command"]
    assert_no_leftovers(out, [s["run_id"], str(out)])


def test_64_agents_realtime_completes_and_is_checked(grid: Path, tmp_path: Path) -> None:
    sets = ["run.mode=realtime", "run.dt=0.01", "run.duration=0.5"]
    code, so, se, out = run_up(tmp_path / "realtime", sets, config=grid, timeout=300)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    assert s["mode"] == "realtime" and len(s["processes"]) == N + 3
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 51
    assert s["collided"] is False and s["monitor"]["edge_alerts"] == 0
    assert set(s["links"]["sense"]) == {str(i) for i in range(1, N + 1)}
    assert_no_leftovers(out, [s["run_id"], str(out)])
