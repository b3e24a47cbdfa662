"""An interrupt at any moment of a run's end leaves a readable run directory and the exit code
of the signal (128 + its number): while the supervisor turns the journal into arrays and
writes summary.json (its last moments, after every child is gone), and while it is still
stopping a child that does not go.

The moments are made long from outside, without a hook in the supervisor: summary.json is a
FIFO, so the supervisor's write of it waits until the test reads it (and trajectory.npz, which
it writes just before, tells the test that it is there); a monitor stopped with SIGSTOP does
not leave at the stop, so the supervisor waits for it through its grace periods, which
events.jsonl announces ('signal')."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import read_events
from deadlines import deadline, wait_for

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]  # real processes: not the fast tier


def _up(out: Path, sets: list[str]) -> subprocess.Popen:
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"), "--out",
            str(out), "--no-plots", "--no-live"]
    for s in sets:
        args += ["--set", s]
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / "stderr", "w") as se:
        return subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=se, start_new_session=True)


def _wait_for(pred, proc: subprocess.Popen, what: str, timeout: float = 120.0):
    """``pred()`` once true (polling a file), failing if the run ended first."""
    def check():
        value = pred()
        assert value or proc.poll() is None, \
            f"the run ended (code {proc.returncode}) before {what}"
        return value

    return wait_for(check, timeout, what, step=0.02)


def _trajectory(out: Path) -> dict | None:
    """trajectory.npz's arrays once it is completely written (a zip is readable only then)."""
    try:
        with np.load(out / "trajectory.npz") as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError):
        return None
    except Exception as exc:  # zipfile.BadZipFile while it is being written
        if type(exc).__name__ == "BadZipFile":
            return None
        raise


def _no_process_left(out: Path) -> None:
    """No process of the run is left (their command lines name the run directory)."""
    def left() -> list:
        return [p.info["cmdline"] for p in psutil.process_iter(["cmdline"])
                if any(str(out) in part for part in (p.info["cmdline"] or []))]

    try:
        wait_for(lambda: not left(), 15, "every process of the run to exit")
    except AssertionError:
        raise AssertionError(f"left behind: {left()}") from None


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=deadline(30))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_the_run_is_written_still_writes_it(tmp_path: Path, signum: int) -> None:
    """The run completed; the signal comes while the supervisor writes trajectory.npz and
    summary.json (it is held there by the FIFO until the test reads it)."""
    out = tmp_path / "run"
    fifo = out / "summary.json"
    proc = _up(out, ["run.duration=5.0"])
    got: dict[str, bytes] = {}

    def read() -> None:
        with open(fifo, "rb") as f:  # returns once the supervisor opened it for writing
            got["summary"] = f.read()

    reader = threading.Thread(target=read, daemon=True)
    try:
        # once the run is on (swarm up refuses a directory that holds a summary.json already)
        _wait_for(lambda: any(e["event"] == "started" for e in read_events(out)), proc,
                  "the start")
        os.mkfifo(fifo)  # FileExistsError if the run were over already: then it would fail
        arrays = _wait_for(lambda: _trajectory(out), proc, "trajectory.npz")
        # trajectory.npz is written, summary.json cannot be yet: the supervisor is in there
        assert proc.poll() is None
        if signum == signal.SIGINT:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in a terminal: the whole group
        else:
            proc.send_signal(signal.SIGTERM)
        reader.start()
        code = proc.wait(timeout=deadline(60))
    finally:
        _kill(proc)
        if reader.is_alive():  # the supervisor never opened summary.json: let the reader go
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        if reader.ident:
            reader.join(timeout=deadline(10))
    se = (tmp_path / "stderr").read_text()
    assert code == 128 + signum, se
    assert "Traceback" not in se, se
    summary = json.loads(got["summary"])
    assert summary["ticks"] == len(arrays["t"]) == 5001
    assert summary["monitor"]["ticks_checked"] == 5001
    assert np.array_equal(arrays["t"], np.arange(5001) * 0.001)
    interrupted = [e for e in read_events(out) if e["event"] == "interrupted"]
    assert [e["signal"] for e in interrupted] == [signal.Signals(signum).name]
    _no_process_left(out)


def test_a_signal_while_a_child_is_being_stopped_still_writes_the_run(tmp_path: Path) -> None:
    """A monitor stopped with SIGSTOP reports nothing and does not leave: after
    run.end_timeout the supervisor stops it (stop message, grace, SIGTERM, grace, SIGKILL).
    Ctrl-C while it waits after the SIGTERM still leaves trajectory.npz and summary.json.
    (The recorder, not stopped, must be done within run.end_timeout: 3 s on a quiet machine,
    scaled like every deadline.)"""
    out = tmp_path / "run"
    proc = _up(out, ["run.duration=1.0", f"run.end_timeout={round(deadline(3.0), 1):g}"])
    try:
        spawned = _wait_for(lambda: {(e["role"], e["id"]): e["pid"] for e in read_events(out)
                                     if e["event"] == "spawned"} if any(
            e["event"] == "started" for e in read_events(out)) else None, proc, "the start")
        monitor = spawned[("monitor", 0)]
        os.kill(monitor, signal.SIGSTOP)
        _wait_for(lambda: any(e["event"] == "signal" and e["signal"] == "SIGTERM"
                              and e["role"] == "monitor" for e in read_events(out)), proc,
                  "the SIGTERM to the monitor")
        os.killpg(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=deadline(60))
    finally:
        _kill(proc)
    se = (tmp_path / "stderr").read_text()
    assert code == 128 + signal.SIGINT, se
    assert "Traceback" not in se, se
    assert "no end-of-run report from monitor" in se, se
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ticks"] == 1001  # the recorder had every tick
    assert summary["processes"]["monitor"]["exit_code"] == -signal.SIGKILL
    assert len(_trajectory(out)["t"]) == 1001
    assert [e["signal"] for e in read_events(out) if e["event"] == "interrupted"] == ["SIGINT"]
    _no_process_left(out)
