"""An agent killed with SIGKILL mid-run, under each run.on_agent_loss policy and in both time
modes: the world notices through the agent's liveliness token, applies the policy, and the run
records it (summary.json agent_losses, events.jsonl)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import read_events
from deadlines import deadline, wait_for

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]  # real processes: not the fast tier


_events = read_events


def _run_and_kill(out: Path, policy: str, mode: str, victim: int = 3, *sets: str,
                  at_start: bool = False) -> tuple[int, str]:
    """Run paper.toml for 6 s and SIGKILL agent ``victim`` mid-run (once frames are being
    recorded), or with ``at_start`` as soon as the supervisor has announced the start."""
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"), "--out",
            str(out), "--no-plots", "--no-live", "--set", "run.duration=6",
            "--set", f"run.on_agent_loss={policy}", "--set", f"run.mode={mode}"]
    for s in sets:
        args += ["--set", s]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        journal = out / "frames.msgpack"

        def going() -> bool:  # mid-run: the run has started and frames are being recorded
            assert proc.poll() is None, proc.communicate()
            return (any(e["event"] == "started" for e in _events(out))
                    and (at_start or journal.exists() and journal.stat().st_size > 20000))

        wait_for(going, 90, "the run to get going", step=0.02)
        pid = next(e["pid"] for e in _events(out)
                   if e["event"] == "spawned" and e["role"] == "agent" and e["id"] == victim)
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=deadline(120))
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
    seen = [(p["agent"], p["event"]) for p in s["monitor"]["agent_presence"]]
    assert seen == [(3, "gone")], seen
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


def test_an_agent_killed_at_the_start_is_seen_going_by_the_monitor(tmp_path: Path) -> None:
    """The monitor watches the agents' presence from before the start and is wired only once
    it has seen every agent's token: an agent killed right after the start (before the
    monitor's link to it was up, it used to be, in about one run of ten) is still reported
    gone, with every tick checked."""
    out = tmp_path / "early"
    code, err = _run_and_kill(out, "hold", "lockstep", at_start=True)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 6001
    seen = [(p["agent"], p["event"]) for p in s["monitor"]["agent_presence"]]
    assert seen == [(3, "gone")], seen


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
    _every_tick_or_counted(s)
    # the survivors kept taking measurements and commanding for the whole 6 s: agent 2's
    # input changes in each half of the last second. (How many of the 6001 measurements an
    # agent takes depends on how loaded the machine is: it takes the freshest one when it
    # wakes; at a load that slowed the machine 2.9 times, 30 distinct commands in that second.
    # An agent stuck on its last command gives one.) Each new command was computed from a
    # measurement it took.
    assert s["wire_errors"] == {}, s["wire_errors"]
    rec = np.load(out / "trajectory.npz")
    t, u2 = rec["t"], rec["u"][:, 1]  # (by time: the rows of frames dropped are not there)
    assert s["links"]["sense"]["2"]["delivered"] >= len(np.unique(u2, axis=0)) > 1
    for half in (u2[(5.0 < t) & (t <= 5.5)], u2[t > 5.5]):
        assert len(np.unique(half, axis=0)) > 1, half


def _every_tick_or_counted(s: dict) -> None:
    """Realtime: the world never waits, so a consumer starved long enough (a loaded machine)
    has frames dropped for it; each tick is recorded and checked, or counted missing."""
    missing = s.get("frames_missing", {})
    assert s["ticks"] + missing.get("recorder", 0) == 6001, s
    assert s["monitor"]["ticks_checked"] + missing.get("monitor", 0) == 6001, s


# ---- restarts (run.restart = 'on-failure') ------------------------------------------------------

RESTART = ("run.restart=on-failure", "run.restart_backoff=0.2")


def _kinds(out: Path, role: str = "agent", ident: int = 3) -> list[str]:
    return [e["event"] for e in _events(out)
            if e.get("id", e.get("agent")) == ident and e.get("role", role) == role]


def test_lockstep_restart_rejoins_and_equals_in_process(tmp_path: Path) -> None:
    """A killed agent is restarted and resumes from the world's state; in lockstep the world
    waits for it, and since this controller keeps no state of its own between ticks (the
    distributed law, velocity-based flow), the run equals the in-process one bit for bit."""
    out = tmp_path / "restart"
    code, err = _run_and_kill(out, "abort", "lockstep", 3, *RESTART)
    assert code == 0, err
    assert "restarting it in 0.2 s (restart 1 of 3)" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 6001  # (lockstep: every one)
    ev = s["agent_events"]
    assert (ev["down"], ev["rejoined"], ev["lost"], ev["restarts"]) == (1, 1, 0, 1), ev
    assert s["processes"]["agent 3"]["restarts"] == 1
    # the monitor saw it go and come back (and no one else leave: the others left at the end,
    # after their done report)
    seen = [(p["agent"], p["event"]) for p in s["monitor"]["agent_presence"]]
    assert seen == [(3, "gone"), (3, "back")], seen
    kinds = _kinds(out)
    rest = iter(kinds)  # in this order (other events in between)
    assert all(k in rest for k in ["spawned", "exited", "restarting", "spawned", "rejoined"]
               ), kinds
    assert "agent_down" in kinds and "agent_rejoined" in kinds
    for e in _events(out):
        if e["event"] in ("agent_down", "agent_rejoined"):
            assert e["wall_time"] > 0 and 0 <= e["t"] < 6 and e["tick"] >= 0  # wall and sim
    twin = tmp_path / "inprocess"
    done = subprocess.run([sys.executable, "-m", "swarm", "up",
                           str(ROOT / "configs" / "paper.toml"), "--engine", "inprocess",
                           "--out", str(twin), "--no-plots", "--set", "run.duration=6"],
                          cwd=ROOT, capture_output=True, text=True, timeout=deadline(120))
    assert done.returncode == 0, done.stderr
    a, b = np.load(out / "trajectory.npz"), np.load(twin / "trajectory.npz")
    for name in ("p", "v", "u"):
        np.testing.assert_array_equal(a[name], b[name])


def test_realtime_restart_rejoins_and_commands_again(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    code, err = _run_and_kill(out, "hold", "realtime", 3, *RESTART)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    _every_tick_or_counted(s)
    ev = s["agent_events"]
    assert (ev["down"], ev["rejoined"], ev["lost"], ev["restarts"]) == (1, 1, 0, 1), ev
    down = next(e for e in ev["events"] if e["event"] == "agent_down")
    back = next(e for e in ev["events"] if e["event"] == "agent_rejoined")
    assert down["meanwhile"] == "hold" and down["tick"] < back["tick"] < 6000
    rec = np.load(out / "trajectory.npz")  # (rows by tick: those of dropped frames are not there)
    tick, u3 = np.rint(rec["t"] / 0.001).astype(int), rec["u"][:, 2]
    held = u3[(down["tick"] < tick) & (tick < back["tick"] - 1)]
    assert np.all(held == held[0])  # its last command, held while it was down
    after = u3[tick > back["tick"]]  # then its own commands again, to the end
    for half in (after[:len(after) // 2], after[len(after) // 2:]):
        assert len(np.unique(half, axis=0)) > 1, half


def test_restarts_used_up_then_the_policy(tmp_path: Path) -> None:
    """max_restarts = 0: nothing restarts it, and the world, which counts its deaths as the
    supervisor does, applies run.on_agent_loss at once: it used to wait run.rejoin_timeout
    for it (lockstep stood still that long, 20 s here)."""
    out = tmp_path / "spent"
    code, err = _run_and_kill(out, "zero", "lockstep", 3, *RESTART, "run.max_restarts=0",
                              "run.rejoin_timeout=20")
    assert code == 0, err
    assert "restarts used" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 6001  # (lockstep: every one)
    ev = s["agent_events"]
    assert (ev["down"], ev["rejoined"], ev["lost"], ev["restarts"]) == (0, 0, 1, 0), ev
    lost = next(e for e in ev["events"] if e["event"] == "agent_lost")
    assert lost["why"] == "its run.max_restarts = 0 restarts are used", lost
    assert lost["policy"] == "zero"
    u3 = np.load(out / "trajectory.npz")["u"][lost["tick"] + 1:, 2]
    assert np.all(u3 == 0.0)


def test_communicated_law_survives_its_parent_restarting(tmp_path: Path) -> None:
    """Agent 3 needs agent 2's input (communicated law): while agent 2 is down and after, it
    does not wait for inputs that are gone; the run completes."""
    out = tmp_path / "peer"
    code, err = _run_and_kill(out, "abort", "lockstep", 2, *RESTART,
                              "controller.nominal=communicated")
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 6001
    assert s["agent_events"]["rejoined"] == 1
