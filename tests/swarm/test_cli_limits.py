"""The command line's limits and its last words: the processes engine's tested size, a step
longer than the run, SIGTERM said like Ctrl-C, and error lines that echo values cut."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import typer

from cli_checks import one_line, swarm
from swarm import config
from swarm.apps import console, new
from swarm.engines.processes.engine import MAX_AGENTS

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"








# ---- the processes engine's size ----------------------------------------------------------------


@pytest.mark.slow
def test_more_agents_than_the_processes_engine_is_tested_with(tmp_path: Path) -> None:
    """200 agents timed out wiring after 60 s: beyond the tested number of processes the
    processes engine is refused at once, naming the limit, agent hosts and the in-process
    engine, which run it."""
    n = MAX_AGENTS + 1
    big = tmp_path / "big.toml"
    big.write_text(tomli_w.dumps(new.make(n, "grid", duration=0.002)))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{big}"\n[grid]\n"run.seed" = [1]\n')
    calls = [
        ("up", big, "--out", tmp_path / "a", "--no-live"),
        ("sweep", sweep_file, "--out", tmp_path / "s", "--engine", "processes", "--no-report"),
        ("up", big, "--out", tmp_path / "b", "--engine", "inprocess", "--no-plots"),
    ]
    with ThreadPoolExecutor(max_workers=len(calls)) as pool:
        refused, refused_sweep, ran = pool.map(lambda c: swarm(*c), calls)
    want = (f"error: agents: {n} agents at run.agents_per_process = 1 are {n} agent "
            f"processes, more than the processes engine is tested with (at most {MAX_AGENTS}): "
            f"expected run.agents_per_process >= 2 (agent hosts), or --engine inprocess "
            f"(lockstep only)")
    assert one_line(refused, 2) == want
    # a sweep names the run the engine refuses (swarm.apps.sweep.check_engine)
    line = one_line(refused_sweep, 2)
    assert line.startswith("error: run 00000-") and line.endswith(want[len("error: "):]), line
    assert not (tmp_path / "a").exists() and not (tmp_path / "s").exists()
    assert ran.returncode == 0, ran.stderr
    assert (tmp_path / "b" / "trajectory.npz").is_file()


# ---- a step longer than the run -----------------------------------------------------------------


@pytest.mark.parametrize("dt, duration", [(2.0, 1.0), (0.5, 0.499)])
def test_a_step_longer_than_the_run_is_refused(dt: float, duration: float) -> None:
    doc = new.make(3, "line")
    doc["run"].update(dt=dt, duration=duration)
    with pytest.raises(config.ConfigError, match=f"^run.dt: expected a step of at most "
                                                 f"run.duration = {duration:g} s, got {dt:g}$"):
        config.validate(doc)


def test_a_step_equal_to_the_run_is_one_step() -> None:
    doc = new.make(3, "line")
    doc["run"].update(dt=0.5, duration=0.5)
    assert config.validate(doc)["run"]["dt"] == 0.5


# ---- SIGTERM is said like Ctrl-C ----------------------------------------------------------------


def _start(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                             "--no-plots", "--set", "run.duration=60", *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _interrupt(proc: subprocess.Popen, ready, sig: int) -> tuple[int, str, str]:
    """Send ``sig`` once ``ready()``; (exit code, stderr, stdout)."""
    try:
        deadline = time.monotonic() + 60
        while not ready():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run did not start within 60 s"
            time.sleep(0.01)
        proc.send_signal(sig)
        so, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, err, so


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["TERM", "INT"])
def test_sigterm_and_ctrl_c_say_the_same_line(tmp_path: Path, sig: int) -> None:
    """... and the in-process engine writes what it recorded, marked interrupted, and says
    where it stopped, as the processes engine does."""
    out = tmp_path / "run"
    proc = _start(out, "--engine", "inprocess")
    code, err, so = _interrupt(proc, (out / "config.toml").exists, sig)
    assert code == 128 + sig, err
    assert [line for line in err.splitlines() if line.strip()] == ["error: interrupted"]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["engine"] == "inprocess"
    assert 0 <= s["ticks"] < s["ticks_expected"] == 60001
    # the signal is acted on between two roles' turns, never inside one: the monitor checked
    # every tick the recorder kept
    assert s["monitor"]["ticks_checked"] == s["ticks"]
    with np.load(out / "trajectory.npz") as z:
        assert z["p"].shape == (s["ticks"], 4, 3) and np.isfinite(z["p"]).all()
    said = (f"interrupted at tick {s['ticks']} of 60001" if s["ticks"] else
            "no trajectory recorded")
    assert said in so, so


@pytest.mark.slow
def test_sigterm_to_a_processes_run_says_interrupted(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _start(out, "--no-live")
    journal = out / "frames.msgpack"
    code, err, _ = _interrupt(proc, lambda: journal.exists() and journal.stat().st_size > 0,
                           signal.SIGTERM)
    assert code == 143, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "error: interrupted", err
    assert (out / "trajectory.npz").is_file()  # what was recorded is kept


# ---- what an error line echoes ------------------------------------------------------------------


def test_clip() -> None:
    assert config.clip("x" * 80) == "x" * 80
    assert config.clip("x" * 81) == "x" * 77 + "..."
    assert len(config.clip("x" * 100_000)) == config.ECHO_MAX
    assert config.clip_path("/a/" + "b" * 300 + "/paper.toml").endswith("b/paper.toml")
    assert len(config.clip_path("/" + "b" * 300)) == 2 * config.ECHO_MAX


def test_a_long_line_loses_its_middle(capsys) -> None:
    """The last resort for a value that no check cut (a sweep file's, say)."""
    with pytest.raises(typer.Exit) as exc:
        console.fail("head " + "v" * 100_000 + " tail (from --set x)")
    line = capsys.readouterr().err
    assert exc.value.exit_code == 2 and line.count("\n") == 1
    assert line.startswith("error: head vvv") and line.endswith(" tail (from --set x)\n")
    assert len(line) <= console.LINE_MAX + len("error: \n")


def test_a_message_with_newlines_stays_one_line(capsys) -> None:
    with pytest.raises(typer.Exit):
        console.fail("first\nsecond", 4)
    assert capsys.readouterr().err == "error: first second\n"


@pytest.mark.slow
def test_usage_errors_echo_cut(tmp_path: Path) -> None:
    proc = swarm("up", PAPER, "--engine", "x" * 100_000)
    line = one_line(proc, 2, "Invalid value for '--engine'")
    assert len(line) < 300
