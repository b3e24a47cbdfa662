"""The console of real `swarm up` runs whose stdout is not a terminal: the monitor's progress
lines on stderr, an interrupted run's final line and summary.json, a realtime run's timing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from deadlines import deadline

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]  # real processes: not the fast tier


def _up(out: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                             "--no-plots", *args], cwd=ROOT, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "80"}, start_new_session=True)


def test_progress_lines_then_an_interrupt_says_where_it_stopped(tmp_path: Path) -> None:
    """A long run (live view asked for, stdout a pipe) prints a progress line on stderr every
    few seconds; SIGINT after the first ends it with 130, 'interrupted at tick k of K' and
    its real speed, and summary.json says interrupted, with ticks_per_second."""
    out = tmp_path / "run"
    proc = _up(out, "--set", "run.duration=600")
    lines: list[str] = []
    progress = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if line.startswith("[monitor] tick"):
                progress.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert progress.wait(deadline(120)), "".join(lines)
        os.killpg(proc.pid, signal.SIGINT)
        stdout = proc.stdout.read()
        assert proc.wait(deadline(60)) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(deadline(30))
    reader.join(deadline(10))
    first = next(line for line in lines if line.startswith("[monitor] tick"))
    assert "/600001, " in first and "alerts: " in first, first
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["ticks"] > 0
    assert summary["ticks_per_second"] > 0
    # the monitor was stopped, or it had already taken the world's end, after every frame
    # made (the stop and the end travel apart: either may come first)
    mon = summary["monitor"]
    assert mon.get("stopped") == "interrupted" or mon.get("ended_at") == summary["ticks"], mon
    assert (f"interrupted at tick {summary['ticks']} of 600001, "
            f"{summary['ticks_per_second']:.0f} ticks/s") in stdout, stdout
    assert all(len(line) <= 80 for line in stdout.splitlines()[:-1]), stdout
    assert lines[-1].strip() == "error: interrupted"


def test_a_realtime_run_prints_its_timing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _up(out, "--mode", "realtime", "--no-live", "--set", "run.duration=2")
    stdout, stderr = proc.communicate(timeout=deadline(120))
    assert proc.returncode == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is False
    late = summary["late_ticks_fraction"]
    assert f"realtime: {100 * late:.1f} % of ticks late, lateness p99" in stdout, stdout
    assert ("% of ticks late (over 1 %)" in stderr) == (late > 0.01), stderr
    assert not any(line.startswith("[monitor] tick") for line in stderr.splitlines())
