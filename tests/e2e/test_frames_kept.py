"""Nothing lost when a process falls behind, and one verdict in every engine.

Lockstep: a recorder or a monitor stopped (SIGSTOP) for seconds holds the run back, and every
frame still reaches it: the run equals the in-process one bit for bit. Realtime: the world never
waits; frames a stalled consumer cannot take are dropped, counted by that consumer, and the run
says so (a warning, no verdict from the incomplete record but a collision). A run whose numbers
stop being finite ends with the same 'diverged' verdict in the processes engine as in process."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tests.e2e.test_processes import (_kill_group, assert_no_leftovers,
                                      assert_same_trajectory, outputs, reap_leftovers,
                                      run_up, spawned, start_up, summary, ticks_for,
                                      wait_for, wait_started)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

#: Long enough that the world must wait for the consumer: paper.toml's 4 agents fit
#: frame_window(4) = 3148 ticks of frames in flight.
LONG = ["run.duration=8"]


def _frames_written(out: Path) -> int:
    journal = out / "frames.msgpack"
    return journal.stat().st_size if journal.exists() else 0


def _stop_for(out: Path, proc, role: str, seconds: float) -> None:
    """SIGSTOP ``role`` once frames flow, SIGCONT it ``seconds`` later (wall clock: the
    stall itself is what is tested)."""
    pid = spawned(wait_started(out, proc))[(role, 0)]
    wait_for(lambda: _frames_written(out) > 0, 60, "the first frames")
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)  # the stall under test, not synchronization
    finally:
        os.kill(pid, signal.SIGCONT)


@pytest.mark.parametrize("role", ["recorder", "monitor"])
def test_a_stalled_consumer_holds_lockstep_back_and_loses_nothing(tmp_path: Path,
                                                                  role: str) -> None:
    code, _, se, ref = run_up(tmp_path / "inprocess", LONG, engine="inprocess")
    assert code == 0, se
    out = tmp_path / "processes"
    proc = start_up(out, LONG, ["--no-plots", "--no-live"])
    try:
        _stop_for(out, proc, role, 6.0)  # (the window fills in about 3 s)
        proc.wait(timeout=300)
        so, se = outputs(out)
        assert proc.returncode == 0, f"stdout:\n{so}\nstderr:\n{se}"
        s = summary(out)
        assert s["ticks"] == s["monitor"]["ticks_checked"] == ticks_for(8.0)
        assert s["complete"] and s["verdict"] == "safe" and not s["frames_missing"]
        assert_same_trajectory(ref, out)
        assert_no_leftovers(out, [s["run_id"], str(out)])
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


def test_a_stalled_recorder_in_realtime_never_holds_the_clock(tmp_path: Path) -> None:
    """The recorder stopped for 5 s of a 10 s realtime run: the world keeps its clock (its
    frames wait in a queue of their own, FrameSender), and the record says exactly what it
    holds: every tick, or the ticks it got with the missing ones counted and no verdict."""
    out = tmp_path / "realtime"
    proc = start_up(out, ["run.mode=realtime", "run.duration=10"], ["--no-plots", "--no-live"])
    try:
        _stop_for(out, proc, "recorder", 5.0)
        proc.wait(timeout=300)
        so, se = outputs(out)
        assert proc.returncode == 0, f"stdout:\n{so}\nstderr:\n{se}"
        assert "Traceback" not in se
        s = summary(out)
        missing = s["frames_missing"].get("recorder", 0)
        # not held for the 5 s stall: the world dropped what the recorder could not take
        # (beyond the 3148 frames in flight: a world that waits drops none), or it was
        # never 2.5 s late (a loaded machine's world can be, without waiting)
        assert missing > 0 or s["lateness_s"]["max"] < 2.5, s["lateness_s"]
        assert s["ticks"] + missing == ticks_for(10.0)
        if missing:
            assert s["complete"] is False and s["verdict"] == "unknown"
            assert f"{missing} frames dropped for the recorder" in se
            assert "NO VERDICT" in so and "no collision:" not in so
        else:
            # (the record's own verdict: a realtime run's control depends on the machine)
            assert s["complete"] is True
            assert s["verdict"] == ("collided" if s["monitor"]["edge_alerts"] else "safe")
        assert_no_leftovers(out, [s["run_id"], str(out)])
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


LAWS = '''
def infinite(x):
    return [float("inf"), 0.0, 0.0] if x.tick >= 50 else [0.0, 0.0, 0.0]

def onto(x):  # finite, so large that the followers land on one point: e_3 = 0, phi_3 NaN
    return [1e308, 1e308, 1e308]

def odd(x):  # slow from tick 40, so that it runs at ticks between control ticks (realtime)
    import time
    if x.tick >= 40:
        time.sleep(0.003)
    return [float("inf"), 0.0, 0.0] if x.tick >= 50 and x.tick % 2 else [0.0, 0.0, 0.0]

def late(x):  # behind a sense latency: computed while the world is 50 ticks behind
    return [float("nan"), 0.0, 0.0] if x.tick >= 300 and x.agent == 3 else [0.0, 0.0, 0.0]
'''


@pytest.mark.parametrize("case", ["spinning", "law", "phi", "latency"])
def test_divergence_is_the_same_verdict_in_both_engines(tmp_path: Path, case: str) -> None:
    """A formation spinning at the bound of its rates (1000 rad/s: a radian a step, the
    sampled feed-forward grows without bound), a law that returns inf, one whose finite
    inputs leave a follower on its neighbour, where phi_i has no value (the processes engine
    refused that command and stalled; the state there is judged: a collision), and a law
    that fails behind a sense latency (each world steps every tick before it)."""
    law = tmp_path / "laws.py"
    law.write_text(LAWS)
    sets = {"spinning": ["run.duration=2", "formation.omega=[1e3, -1e3, 1e3]"],
            "law": ["run.duration=1", f"controller.law={law}:infinite"],
            "phi": ["run.duration=0.2", f"controller.law={law}:onto"],
            "latency": ["run.duration=0.5", "links.sense.latency=0.05",
                        f"controller.law={law}:late"]}[case]
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, se
    code, so, se, out = run_up(tmp_path / "processes", sets)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s, r = summary(out), summary(ref)
    verdict = "collided" if case == "phi" else "diverged"
    assert s["diverged"] == r["diverged"] and s["verdict"] == r["verdict"] == verdict
    assert s["ticks"] == r["ticks"] == r["diverged"]["tick"]
    assert s["last_tick_judged"] == r["last_tick_judged"] == r["diverged"]["tick"]
    assert_same_trajectory(ref, out)
    assert ("COLLISION" if case == "phi" else "DIVERGED") in so
    assert_no_leftovers(out, [s["run_id"], str(out)])


def test_a_realtime_divergence_between_control_ticks_ends_the_run(tmp_path: Path) -> None:
    """In realtime a law runs at the tick it is given time, no multiple of the control
    period: the world dropped such a divergence record as malformed and ran on to the end."""
    law = tmp_path / "laws.py"
    law.write_text(LAWS)
    code, so, se, out = run_up(tmp_path / "rt", ["run.mode=realtime", "run.duration=1",
                                                 "run.control_dt=0.002",
                                                 f"controller.law={law}:odd"])
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    assert s["verdict"] == "diverged" and s["diverged"]["tick"] % 2 == 1
    assert "world" not in s["wire_errors"] and "dropped a message" not in se, se


FAILS = '''
def law(x):
    if x.tick >= 30:
        raise ZeroDivisionError("my bad")
    return [0.0, 0.0, 0.0]
'''


def test_a_failed_run_keeps_every_tick_before_the_failure(tmp_path: Path) -> None:
    """A law that raises at tick 30 stops the run; the world flushes the frames it computed
    before it leaves, so the processes engine keeps the same 30 ticks as the in-process one."""
    law = tmp_path / "fails.py"
    law.write_text(FAILS)
    sets = ["run.duration=1", f"controller.law={law}:law"]
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 4, se
    code, so, se, out = run_up(tmp_path / "processes", sets)
    assert code == 4, f"stdout:\n{so}\nstderr:\n{se}"
    assert summary(out)["ticks"] == summary(ref)["ticks"] == 30
    assert_same_trajectory(ref, out)
