"""An agent killed with SIGKILL mid-run, under each run.on_agent_loss policy and in both time
modes: the world notices through the agent's liveliness token, applies the policy, and the run
records it (summary.json agent_losses, events.jsonl)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import read_events

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(180)


_events = read_events


def _run_and_kill(out: Path, policy: str, mode: str, victim: int = 3) -> tuple[int, str]:
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"), "--out",
            str(out), "--no-plots", "--no-live", "--set", "run.duration=6",
            "--set", f"run.on_agent_loss={policy}", "--set", f"run.mode={mode}"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        journal = out / "frames.msgpack"
        # mid-run: the run has started and frames are being recorded
        while not (any(e["event"] == "started" for e in _events(out))
                   and journal.exists() and journal.stat().st_size > 20000):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run never got going"
            time.sleep(0.02)  # polling files for progress, not a synchronization by delay
        pid = next(e["pid"] for e in _events(out)
                   if e["event"] == "spawned" and e["role"] == "agent" and e["id"] == victim)
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, err


@pytest.mark.parametrize("policy", ["hold", "zero"])
def test_lockstep_policy_applied_and_recorded(tmp_path: Path, policy: str) -> None:
    out = tmp_path / policy
    code, err = _run_and_kill(out, policy, "lockstep")
    assert code == 0, err
    assert "agent 3" in err and policy in err
    s = json.loads((out / "summary.json").read_text())
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 6001  # the run went on to its end
    losses = s["agent_losses"]
    assert losses["count"] == 1, losses
    loss = losses["events"][0]
    assert (loss["agent"], loss["policy"]) == (3, policy)
    k = loss["tick"]
    assert 0 < k < 6000
    u3 = np.load(out / "trajectory.npz")["u"][k + 1:, 2]
    if policy == "zero":
        assert np.all(u3 == 0.0)
    else:
        assert np.all(u3 == u3[0]) and np.any(u3[0] != 0.0)  # its last command, held
    kinds = [e["event"] for e in _events(out)]
    assert "exited" in kinds and "policy" in kinds and "agent_lost" in kinds
    exited = [e for e in _events(out) if e["event"] == "exited" and e.get("id") == 3
              and e["role"] == "agent"]
    assert exited and exited[0]["code"] == -signal.SIGKILL


def test_abort_policy_ends_the_run_non_zero(tmp_path: Path) -> None:
    out = tmp_path / "abort"
    code, err = _run_and_kill(out, "abort", "lockstep")
    assert code == 4, err
    assert "agent 3" in err
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert 0 < s["ticks"] < 6001  # what was recorded before the end is kept


def test_realtime_hold(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    code, err = _run_and_kill(out, "hold", "realtime")
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["agent_losses"]["count"] == 1
    assert s["agent_losses"]["events"][0]["agent"] == 3
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 6001
    # the survivors kept taking measurements for the whole 6 s (6000 control periods)
    assert s["wire_errors"] == {}, s["wire_errors"]
    assert s["links"]["sense"]["2"]["delivered"] > 3000, s["links"]["sense"]["2"]
