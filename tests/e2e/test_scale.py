"""`swarm new` swarms, short runs, so that a regression in wiring a large run shows here: 128
agents as 131 processes and 512 agents in hosts of 64 in lockstep equal the in-process engine
bit for bit and the monitor checks every tick; 64 agents in realtime complete with every tick
checked. (Speed and memory at scale are benchmarks: benchmarks/bench_scale.py.)"""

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


def _grid(tmp: Path, n: int) -> Path:
    path = tmp / f"grid-{n}.toml"
    done = subprocess.run([sys.executable, "-m", "swarm", "new", "--agents", str(n), "--shape",
                           "grid", "--out", str(path)], capture_output=True, text=True,
                          cwd=ROOT, timeout=deadline(60))
    assert done.returncode == 0, done.stderr
    return path


@pytest.mark.parametrize("n, k, processes", [(128, 1, 128), (512, 64, 8)])
def test_a_large_swarm_in_lockstep_equals_inprocess(tmp_path: Path, n: int, k: int,
                                                    processes: int) -> None:
    grid = _grid(tmp_path, n)
    sets = ["run.duration=0.02", "links.sense.latency=0.002", "links.command.dropout=0.1"]
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess", config=grid)
    assert code == 0, se
    code, so, se, out = run_up(tmp_path / "processes", sets, ["--agents-per-process", str(k)],
                               config=grid, timeout=300)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert_same_trajectory(ref, out)
    s, r = summary(out), summary(ref)
    assert len(s["processes"]) == n + 3 and s["process_count"] == processes + 3
    assert s["topology"] == ("sparse" if k == 1 else "mesh")
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 21
    assert s["collided"] is r["collided"] is False and s["monitor"]["edge_alerts"] == 0
    assert s["links"]["command"] == r["links"]["command"]
    assert_no_leftovers(out, [s["run_id"], str(out)])


def test_64_agents_realtime_completes_and_is_checked(tmp_path: Path) -> None:
    grid = _grid(tmp_path, N)
    sets = ["run.mode=realtime", "run.dt=0.01", "run.duration=0.5"]
    code, so, se, out = run_up(tmp_path / "realtime", sets, config=grid, timeout=300)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    assert s["mode"] == "realtime" and len(s["processes"]) == N + 3
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 51
    assert s["collided"] is False and s["monitor"]["edge_alerts"] == 0
    assert set(s["links"]["sense"]) == {str(i) for i in range(1, N + 1)}
    assert_no_leftovers(out, [s["run_id"], str(out)])
