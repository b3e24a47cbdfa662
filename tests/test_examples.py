"""Every script in examples/ runs as it is (from a fresh folder, with no argument) and does
what its docstring says."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _run(script: str, cwd: Path, *args: str, timeout: float = 240) -> str:
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.stdout


def test_every_example_is_tested_and_pointed_to() -> None:
    here = Path(__file__).read_text()
    readme = (ROOT / "README.md").read_text()
    for script in sorted(p.name for p in EXAMPLES.glob("*.py")):
        assert f'"{script}"' in here, f"{script} has no test"
        assert f"examples/{script}" in readme, f"the README does not point to {script}"


@pytest.mark.slow
def test_plot_edge_on_a_given_run(tmp_path: Path) -> None:
    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "swarm", "up", str(ROOT / "configs/paper.toml"),
                    "--engine", "inprocess", "--no-plots", "--out", str(run), "--set",
                    "run.duration=3"], check=True, capture_output=True, timeout=120)
    out = _run("plot_edge.py", tmp_path, str(run), "--edge", "3")
    d = np.load(run / "trajectory.npz")["d"][:, 1]
    assert f"edge 3-2: min d = {d.min():.4f} m" in out
    assert (run / "edge-3.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_plot_edge_as_is_makes_the_paper_run_first(tmp_path: Path) -> None:
    out = _run("plot_edge.py", tmp_path)
    assert "edge 2-1: min d = 0.0810 m" in out
    assert (tmp_path / "runs/paper/edge-2.png").is_file()


@pytest.mark.slow
def test_watch_alerts_hears_the_monitor_from_outside(tmp_path: Path) -> None:
    out = _run("watch_alerts.py", tmp_path)
    summary = json.loads((tmp_path / "runs/watch-example/summary.json").read_text())
    heard = [line for line in out.splitlines() if line.startswith("t = ")]
    assert len(heard) == summary["monitor"]["alerts"] >= 1, out
    assert "pair 1-3 (non-neighbours inside r" in heard[0]
    assert out.rstrip().endswith(f"the run ended: {len(heard)} alert" + "s" * (len(heard) != 1))


@pytest.mark.slow
def test_join_agent_runs_with_an_agent_started_by_hand(tmp_path: Path) -> None:
    out = _run("join_agent.py", tmp_path)
    assert "swarm up exited 0, agent 4 exited 0" in out
    summary = json.loads((tmp_path / "runs/join-example/summary.json").read_text())
    assert summary["ticks"] == 3001 and summary["processes"]["agent 4"]["external"]


@pytest.mark.slow
def test_small_sweep_reads_its_results(tmp_path: Path) -> None:
    out = _run("small_sweep.py", tmp_path)
    with open(tmp_path / "runs/example-sweep/results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    line = next(line for line in out.splitlines() if line.startswith("none "))
    assert line.split()[2:4] == ["2", "2"]  # the nominal law alone: every run collides


@pytest.mark.slow
def test_custom_law_equals_the_builtin_one(tmp_path: Path) -> None:
    out = _run("custom_law.py", tmp_path)
    gap = float(out.split("=")[-1].split()[0])
    assert "over 3001 ticks" in out and gap <= 1e-12, out
