"""End to end: `swarm up --engine processes` with real OS processes over Zenoh (loopback only).

Every `swarm up` runs as a subprocess in its own process group (start_new_session=True), so
that a test can Ctrl-C the whole group the way a terminal does, and so that cleanup can kill
whatever is left of a run (the supervisor and its children share that group). Runs are short
(0.3 .. 1 s of simulated time, no plots, no live view): the machine has 2 cores.

Synchronization is always a poll with a deadline (events.jsonl, psutil), never a fixed sleep;
every deadline is a quiet machine's time scaled by the machine's slowdown (tests/deadlines.py).
"""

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
import psutil
import pytest
from deadlines import deadline, wait_for

pytestmark = pytest.mark.timeout(240)
# The fast tier keeps one whole run under the processes engine (every role's process, the
# supervisor, Zenoh): test_lockstep_processes_equal_inprocess_on_perfect_links; the rest of
# this file is marked slow.

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
DT = 0.001  # paper.toml's run.dt

EXIT_COLLISION = 3
EXIT_FAILED = 4
# Quiet-machine limits, scaled by deadline():
RUN_TIMEOUT = 150.0  # s: hard limit for one short `swarm up` (startup ~1-3 s on 2 cores)
STARTED_TIMEOUT = 90.0  # s: from launch to the "started" event
LEFTOVER_DEADLINE = 15.0  # s: every process of a run is gone within this

# Test 1's impaired links: lossy, late, jittery sense and command links, and the communicated
# nominal law over a peer link with latency, dropout and Gilbert-Elliott burst loss.
IMPAIRED = [
    "links.sense.latency=0.003", "links.sense.jitter=0.004",
    "links.sense.jitter_dist=uniform", "links.sense.dropout=0.2",
    "links.command.latency=0.002", "links.command.jitter=0.002",
    "links.command.jitter_dist=exponential", "links.command.dropout=0.1",
    "controller.nominal=communicated",
    "links.peer.latency=0.001", "links.peer.dropout=0.3",
    "links.peer.burst={p_good_to_bad=0.05,p_bad_to_good=0.3}",
]
FIELDS = ("t", "p", "v", "u", "d")


# ---- helpers ---------------------------------------------------------------------------------


def _up_cmd(out: Path, sets: list[str], extra: list[str], config: Path = PAPER) -> list[str]:
    cmd = [sys.executable, "-m", "swarm", "up", str(config), "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    return cmd + list(extra)


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the run's process group (supervisor and children), if anything is left of it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(timeout=deadline(10))
    except subprocess.TimeoutExpired:
        pass


def start_up(out: Path, sets: list[str], extra: list[str] = (), config: Path = PAPER
             ) -> subprocess.Popen:
    """Launch `swarm up` in its own session; stdout/stderr go to files next to the run dir
    (a pipe nobody reads could fill up and block a long run)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    so = open(out.parent / f"{out.name}.stdout", "w")
    se = open(out.parent / f"{out.name}.stderr", "w")
    try:
        return subprocess.Popen(_up_cmd(out, sets, list(extra), config), cwd=ROOT,
                                stdin=subprocess.DEVNULL, stdout=so, stderr=se,
                                start_new_session=True)
    finally:
        so.close()
        se.close()


def outputs(out: Path) -> tuple[str, str]:
    return ((out.parent / f"{out.name}.stdout").read_text(),
            (out.parent / f"{out.name}.stderr").read_text())


def run_up(out: Path, sets: list[str], extra: list[str] = (), engine: str = "processes",
           timeout: float = RUN_TIMEOUT, config: Path = PAPER) -> tuple[int, str, str, Path]:
    """Run `swarm up` to its end (within deadline(timeout)); returns (returncode, stdout,
    stderr, out_dir)."""
    args = ["--engine", engine, "--no-plots", "--no-live", *extra]
    if "--plots" in extra:
        args.remove("--no-plots")
    proc = start_up(out, sets, args, config)
    try:
        proc.wait(timeout=deadline(timeout))
    finally:
        if proc.poll() is None:
            _kill_group(proc)
    so, se = outputs(out)
    return proc.returncode, so, se, out


def events(out: Path) -> list[dict]:
    path = out / "events.jsonl"
    if not path.exists():
        return []
    recs = []
    for line in path.read_text().splitlines():
        try:
            recs.append(json.loads(line))
        except json.JSONDecodeError:  # a line being written right now
            break
    return recs


def wait_started(out: Path, proc: subprocess.Popen) -> list[dict]:
    """Poll events.jsonl until the supervisor announced the start; returns the events."""
    def started():
        assert proc.poll() is None, f"swarm up ended before starting: {outputs(out)}"
        evs = events(out)
        return evs if any(e["event"] == "started" for e in evs) else None

    return wait_for(started, STARTED_TIMEOUT, "the 'started' event")


def spawned(evs: list[dict]) -> dict[tuple[str, int], int]:
    return {(e["role"], e["id"]): e["pid"] for e in evs if e["event"] == "spawned"}


def _alive(pid: int) -> bool:
    try:
        return psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _mentioning(needle: str) -> list[tuple[int, str]]:
    found = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            cmd = " ".join(p.info["cmdline"] or [])
            if needle in cmd and p.status() != psutil.STATUS_ZOMBIE:
                found.append((p.pid, cmd))
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            pass
    return found


def assert_no_leftovers(out: Path, needles: list[str]) -> None:
    """Every child listed in events.jsonl is gone, and no process mentions the run (its
    run_id or its out dir) on its command line, within LEFTOVER_DEADLINE."""
    pids = list(spawned(events(out)).values())
    assert pids, "no 'spawned' line in events.jsonl"

    def clean():
        return (not [p for p in pids if _alive(p)]
                and not [m for n in needles for m in _mentioning(n)])

    try:
        wait_for(clean, LEFTOVER_DEADLINE, "every process of the run to exit", step=0.1)
    except AssertionError:
        left = [p for p in pids if _alive(p)]
        ment = [m for n in needles for m in _mentioning(n)]
        raise AssertionError(f"left behind: children {left}, by cmdline {ment}") from None


def reap_leftovers(out: Path) -> None:
    """Cleanup of last resort: SIGKILL the run's children still alive (by pid, checking their
    command line names this run's out dir so that a reused pid is never hit)."""
    for pid in spawned(events(out)).values():
        try:
            p = psutil.Process(pid)
            if str(out) in " ".join(p.cmdline()):
                p.kill()
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            pass


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def trajectory(out: Path) -> dict[str, np.ndarray]:
    with np.load(out / "trajectory.npz") as z:
        return {k: z[k] for k in z.files}


def ticks_for(duration: float) -> int:
    return int(round(duration / DT)) + 1


def assert_same_trajectory(a: Path, b: Path) -> None:
    ta, tb = trajectory(a), trajectory(b)
    for k in FIELDS:
        assert ta[k].shape == tb[k].shape, (k, ta[k].shape, tb[k].shape)
        assert np.array_equal(ta[k], tb[k]), f"{k} differs between {a.name} and {b.name}"


# ---- 1. processes == inprocess, bit for bit, over impaired links ---------------------------


def both_engines(tmp_path: Path, sets: list[str]) -> tuple[Path, Path]:
    """The same config run in process and as processes, both successfully, with the same
    trajectory bit for bit; returns their run directories (in-process first)."""
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, se
    code, so, se, out = run_up(tmp_path / "processes", sets)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert_same_trajectory(ref, out)
    return ref, out


@pytest.mark.slow
def test_lockstep_processes_equal_inprocess_with_impaired_links(tmp_path: Path) -> None:
    duration = 0.5
    ref, out = both_engines(tmp_path, [f"run.duration={duration}", "run.mode=lockstep",
                                       *IMPAIRED])
    s = summary(out)
    n = ticks_for(duration)
    assert s["engine"] == "processes"
    assert s["topology"] == "sparse"  # transport.topology = 'auto', every process spawned
    # every process's memory, as it measured itself at its end (it may be gone since)
    assert set(s["rss_mb"]) == set(s["peak_rss_mb"]) == set(s["pss_mb"]) == set(s["processes"])
    assert all(10 < s["rss_mb"][p] <= s["peak_rss_mb"][p] < 1000 for p in s["processes"])
    # forked from one server, they share its pages: each one's share is less than its RSS,
    # and their sum is what they take together
    assert all(0 < s["pss_mb"][p] < s["rss_mb"][p] for p in s["processes"])
    assert s["pss_mb_total"] == pytest.approx(sum(s["pss_mb"].values()))
    assert s["pss_mb_total"] < s["rss_mb_total"]
    assert s["ticks"] == n == s["ticks_expected"]
    assert s["monitor"]["ticks_checked"] == n
    assert s["collided"] is False and s["verdict"] == "safe"
    assert s["monitor"]["edge_alerts"] == 0
    # the impairments really were in force: every class dropped something
    links = s["links"]
    assert links["command"] and all(st["dropped"] > 0 for st in links["command"].values())
    assert links["sense"] and all(st["dropped"] > 0 for st in links["sense"].values())
    assert links["peer"] and all(st["dropped"] > 0 for st in links["peer"].values())
    assert s["config"]["links"]["peer"]["burst"]["p_good_to_bad"] == 0.05
    # and the link statistics agree with the reference engine's
    assert s["links"] == summary(ref)["links"]
    assert_no_leftovers(out, [s["run_id"], str(out)])


@pytest.mark.slow
def test_lockstep_processes_equal_inprocess_with_model_prediction(tmp_path: Path) -> None:
    """controller.predict = "model" over impaired links: each agent process's command history
    and predictions are the in-process engine's, bit for bit."""
    ref, out = both_engines(tmp_path, ["run.duration=0.5", "controller.predict=model",
                                       "controller.a_max=20", *IMPAIRED])
    assert summary(out)["ticks"] == ticks_for(0.5)
    assert summary(out)["links"] == summary(ref)["links"]


@pytest.mark.slow
def test_lockstep_processes_equal_inprocess_on_perfect_links(tmp_path: Path) -> None:
    """The paper's own links (no latency, no loss): every agent answers on its lane
    (AgentRole._lane) and the world takes the usual command's few lines; still bit for bit
    the in-process engine's run, with the same link statistics."""
    ref, out = both_engines(tmp_path, ["run.duration=0.5", "controller.a_max=2.0"])
    s = summary(out)
    assert s["ticks"] == s["monitor"]["ticks_checked"] == ticks_for(0.5)
    assert s["links"] == summary(ref)["links"]
    assert all(st["dropped"] == 0 and st["delivered"] == ticks_for(0.5)
               for st in s["links"]["sense"].values())
    assert_no_leftovers(out, [s["run_id"], str(out)])


# ---- 2. collision: the monitor's verdict, alerts, --fail-on-collision ----------------------


COLLIDE = ["run.duration=0.7", "controller.barrier=none"]  # edge 2-1 crosses d=0 at t=0.553 s


@pytest.mark.slow
def test_collision_detected_and_fail_on_collision_exit_code(tmp_path: Path) -> None:
    code, _, se, ref = run_up(tmp_path / "inprocess", COLLIDE, engine="inprocess")
    assert code == 0, se
    ref_mon = summary(ref)["monitor"]
    assert ref_mon["edge_alerts"], "the in-process reference no longer collides within 0.7 s"

    code, so, se, out = run_up(tmp_path / "fail", COLLIDE, ["--fail-on-collision"])
    assert code == EXIT_COLLISION, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    mon = s["monitor"]
    assert s["collided"] and s["verdict"] == "collided" and mon["edge_alerts"]
    assert mon["alerts"] > 0
    edges = [a for a in mon["first_alerts"] if a["kind"] == "edge"]
    assert edges, mon["first_alerts"]
    assert edges[0]["value"] <= 0
    assert "[monitor] ALERT" in se
    assert " edge " in se
    assert mon["first_alerts"] == ref_mon["first_alerts"]  # same tick, same value
    assert mon["ticks_checked"] == ticks_for(0.7)
    assert "COLLISION" in so

    code, so, se, out2 = run_up(tmp_path / "nofail", COLLIDE)
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert summary(out2)["collided"]
    assert "[monitor] ALERT" in se


# ---- 3. realtime -----------------------------------------------------------------------------


@pytest.mark.slow
def test_realtime_completes_with_timing_stats_and_figures(tmp_path: Path) -> None:
    code, so, se, out = run_up(tmp_path / "rt", ["run.duration=1.0"],
                               ["--mode", "realtime", "--plots"])
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    assert s["mode"] == "realtime"
    assert s["ticks"] == ticks_for(1.0)
    assert s["monitor"]["ticks_checked"] == ticks_for(1.0)
    assert set(s["lateness_s"]) >= {"p50", "p90", "p99"}
    assert all(np.isfinite(v) and v >= 0 for v in s["lateness_s"].values())
    assert s["ticks_per_second"] > 0
    for fig in ("trajectories.png", "distances.png", "errors.png"):
        assert (out / fig).is_file() and (out / fig).stat().st_size > 0, fig
    assert_no_leftovers(out, [s["run_id"], str(out)])
    cmd = s["links"]["command"]
    assert set(cmd) == {"1", "2", "3", "4"}
    for ident, st in cmd.items():
        # commands really flowed: the world received and applied some from every agent
        assert st["sent"] > 0 and st["delivered"] > 0, f"agent {ident}: no command: {cmd}"
        assert set(st["age_s"]) >= {"p50", "p90", "p99", "max"}
        # joined with what the agent said it sent: the world received nothing it did not
        arrival = st["arrival"]
        assert 0 < arrival["received"] <= arrival["sender_sent"], arrival
        assert arrival["lost_fraction"] == pytest.approx(
            1 - arrival["received"] / arrival["sender_sent"])
    u = trajectory(out)["u"]
    assert np.abs(u[:, 1:]).max() > 0, "no follower was ever commanded"
    # every process left at the stop: none waited for a second one until SIGTERM
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert [e for e in events if e["event"] == "signal"] == []




@pytest.mark.slow
def test_realtime_late_world_still_applies_commands(tmp_path: Path) -> None:
    """run.dt = 0.1 ms: no Python world keeps 10 kHz, so it is late on every tick. It must
    still take the commands that have arrived (realtime never waits for them, but must not
    ignore them either)."""
    code, so, se, out = run_up(tmp_path / "late", ["run.duration=0.3", "run.dt=0.0001"],
                               ["--mode", "realtime"])
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    assert s["late_ticks_fraction"] > 0.5  # the premise: the world is behind
    cmd = s["links"]["command"]
    assert all(st["sent"] > 0 for st in cmd.values()), cmd
    assert np.abs(trajectory(out)["u"][:, 1:]).max() > 0, "no follower was ever commanded"


# ---- 4. no process is left behind ------------------------------------------------------------


@pytest.mark.slow
def test_no_leftovers_after_normal_end(tmp_path: Path) -> None:
    code, so, se, out = run_up(tmp_path / "normal", ["run.duration=0.3"])
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    exited = {(e["role"], e["id"]): e["code"] for e in events(out) if e["event"] == "exited"}
    assert exited == {k: 0 for k in spawned(events(out))}
    assert_no_leftovers(out, [s["run_id"], str(out)])


@pytest.mark.slow
@pytest.mark.parametrize("how", ["sigint_group", "sigterm_group", "sigterm_supervisor"])
def test_interrupt_mid_run_leaves_trajectory_and_no_process(tmp_path: Path, how: str) -> None:
    out = tmp_path / how
    proc = start_up(out, ["run.duration=60"], ["--no-plots", "--no-live"])
    try:
        wait_started(out, proc)
        # mid-run: the world has published ticks (the journal has grown)
        wait_for(lambda: (out / "frames.msgpack").exists()
                 and (out / "frames.msgpack").stat().st_size > 0, 30, "the first frames")
        if how == "sigint_group":  # Ctrl-C in a terminal
            os.killpg(proc.pid, signal.SIGINT)
            expected = 128 + signal.SIGINT
        elif how == "sigterm_group":  # `timeout`, or a job control's kill %1
            os.killpg(proc.pid, signal.SIGTERM)
            expected = 128 + signal.SIGTERM
        else:
            proc.send_signal(signal.SIGTERM)
            expected = 128 + signal.SIGTERM
        proc.wait(timeout=deadline(60))
        so, se = outputs(out)
        assert proc.returncode == expected, f"stdout:\n{so}\nstderr:\n{se}"
        assert any(e["event"] == "interrupted" for e in events(out))
        t = trajectory(out)
        assert len(t["t"]) >= 1
        assert np.allclose(t["t"], np.arange(len(t["t"])) * DT)  # a prefix of ticks 0, 1, ..
        assert np.isfinite(t["p"]).all()
        s = summary(out)
        assert 1 <= s["ticks"] < ticks_for(60)
        assert_no_leftovers(out, [s["run_id"], str(out)])
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


@pytest.mark.slow
def test_agent_killed_mid_run_fails_the_run(tmp_path: Path) -> None:
    out = tmp_path / "agentkill"
    proc = start_up(out, ["run.duration=60"], ["--no-plots", "--no-live"])
    try:
        pids = spawned(wait_started(out, proc))
        victim = pids[("agent", 3)]
        os.kill(victim, signal.SIGKILL)
        proc.wait(timeout=deadline(60))
        so, se = outputs(out)
        assert proc.returncode == EXIT_FAILED, f"stdout:\n{so}\nstderr:\n{se}"
        assert "agent 3" in se and str(victim) in se and "SIGKILL" in se, se
        exits = [e for e in events(out) if e["event"] == "exited"
                 and e["role"] == "agent" and e["id"] == 3]
        assert len(exits) == 1 and exits[0]["pid"] == victim
        assert exits[0]["code"] == -signal.SIGKILL
        s = summary(out)
        assert s["processes"]["agent 3"]["exit_code"] == -signal.SIGKILL
        assert_no_leftovers(out, [s["run_id"], str(out)])
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


@pytest.mark.slow
def test_a_process_that_never_finishes_ends_the_run_after_end_timeout(tmp_path: Path) -> None:
    """A needed process that is still there but will never report its end (the monitor,
    stopped with SIGSTOP once the run started) does not hold the run forever: run.end_timeout
    s after the world's end the run ends with an error naming it, keeps what was recorded, and
    leaves no process behind. (The recorder, not stopped, must be done within the timeout:
    4 s on a quiet machine, scaled like every deadline.)"""
    out = tmp_path / "frozen"
    end = round(deadline(4.0), 1)
    proc = start_up(out, ["run.duration=2", f"run.end_timeout={end:g}"],
                    ["--no-plots", "--no-live"])
    try:
        monitor = spawned(wait_started(out, proc))[("monitor", 0)]
        os.kill(monitor, signal.SIGSTOP)
        proc.wait(timeout=deadline(120))
        so, se = outputs(out)
        assert proc.returncode == EXIT_FAILED, f"stdout:\n{so}\nstderr:\n{se}"
        assert f"no end-of-run report from monitor within run.end_timeout = {end:g} s" in se, se
        assert "Traceback" not in se
        s = summary(out)
        assert s["ticks"] == ticks_for(2.0)  # the recorder has every tick
        assert [e for e in events(out) if e["event"] == "timeout"]
        assert_no_leftovers(out, [s["run_id"], str(out)])
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


@pytest.mark.slow
def test_supervisor_killed_mid_run_children_follow(tmp_path: Path) -> None:
    out = tmp_path / "supkill"
    proc = start_up(out, ["run.duration=60"], ["--no-plots", "--no-live"])
    try:
        pids = spawned(wait_started(out, proc))
        assert len(pids) == 4 + 3
        assert all(_alive(p) for p in pids.values())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=deadline(10))
        assert proc.returncode == -signal.SIGKILL
        # no summary.json here: scan command lines for the out dir (the children's config path)
        assert_no_leftovers(out, [str(out)])
    finally:
        _kill_group(proc)  # the children share the group even after the supervisor died
        reap_leftovers(out)




@pytest.mark.slow
def test_repeated_ctrl_c_during_stop(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """A user hammering Ctrl-C: SIGINT to the group every 20 ms from mid-run until the end.
    No process may be left (this holds); the run must still end as an interrupted run: exit
    130 with its trajectory and summary written."""
    out = tmp_path / "hammer"
    proc = start_up(out, ["run.duration=60"], ["--no-plots", "--no-live"])
    try:
        wait_started(out, proc)
        wait_for(lambda: (out / "frames.msgpack").exists()
                 and (out / "frames.msgpack").stat().st_size > 0, 30, "the first frames")
        end = time.monotonic() + deadline(60)
        while proc.poll() is None and time.monotonic() < end:
            try:
                os.killpg(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                break
            time.sleep(0.02)  # the Ctrl-C rate, not synchronization
        proc.wait(timeout=deadline(30))
        assert_no_leftovers(out, [str(out)])
        so, se = outputs(out)
        assert (out / "trajectory.npz").is_file(), f"rc {proc.returncode}; stderr:\n{se}"
        assert (out / "summary.json").is_file()
        assert proc.returncode == 128 + signal.SIGINT, f"stdout:\n{so}\nstderr:\n{se}"
        assert len(trajectory(out)["t"]) >= 1
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


@pytest.mark.slow
def test_supervisor_killed_during_startup_children_follow(tmp_path: Path) -> None:
    out = tmp_path / "supkill-early"
    # agent 4 is to be started by hand and never is: the run cannot start, whatever the load
    proc = start_up(out, ["run.duration=60"], ["--no-plots", "--no-live", "--external",
                                               "agent:4"])
    try:
        wait_for(lambda: len(spawned(events(out))) == 6 and spawned(events(out)), 60,
                 "6 'spawned' lines", step=0.005)
        os.kill(proc.pid, signal.SIGKILL)  # before "started": booting, or waiting for agent 4
        proc.wait(timeout=deadline(10))
        assert not any(e["event"] == "started" for e in events(out))
        assert_no_leftovers(out, [str(out)])
    finally:
        _kill_group(proc)
        reap_leftovers(out)


# ---- 5. two runs at once do not interfere ---------------------------------------------------


@pytest.mark.slow
def test_two_concurrent_runs_do_not_interfere(tmp_path: Path) -> None:
    runs = {
        "a": ["run.duration=0.5", "run.seed=7", "links.sense.latency=0.002",
              "links.sense.dropout=0.1", "sensing.position_noise=0.001"],
        "b": ["run.duration=0.5", "run.seed=11", "links.command.latency=0.003",
              "links.command.jitter=0.002", "links.command.dropout=0.15",
              "links.command.model=reliable", "links.command.rto=0.01", "links.command.queue=1",
              "sensing.velocity_noise=0.002"],
    }
    procs = {name: start_up(tmp_path / f"proc-{name}", sets,
                            ["--engine", "processes", "--no-plots", "--no-live"])
             for name, sets in runs.items()}
    try:
        # both are truly concurrent: each one's run overlaps the other's
        with ThreadPoolExecutor(2) as pool:
            refs = list(pool.map(lambda kv: run_up(tmp_path / f"ref-{kv[0]}", kv[1],
                                                   engine="inprocess"), runs.items()))
        for code, _, se, _ in refs:
            assert code == 0, se
        for name, proc in procs.items():
            proc.wait(timeout=deadline(RUN_TIMEOUT))
            so, se = outputs(tmp_path / f"proc-{name}")
            assert proc.returncode == 0, f"{name}: stdout:\n{so}\nstderr:\n{se}"
        ids = set()
        for name in runs:
            out, ref = tmp_path / f"proc-{name}", tmp_path / f"ref-{name}"
            assert_same_trajectory(ref, out)
            s = summary(out)
            assert s["ticks"] == s["monitor"]["ticks_checked"] == ticks_for(0.5)
            assert s["links"] == summary(ref)["links"]
            ids.add(s["run_id"])
            assert_no_leftovers(out, [s["run_id"], str(out)])
        assert len(ids) == 2
        # the two runs' processes were alive at the same time (else this proves nothing)
        spans = []
        for name in runs:
            evs = events(tmp_path / f"proc-{name}")
            start = min(e["wall_time"] for e in evs if e["event"] == "spawned")
            end = max(e["wall_time"] for e in evs if e["event"] == "exited")
            spans.append((start, end))
        (s0, e0), (s1, e1) = spans
        assert s0 < e1 and s1 < e0, f"the two runs did not overlap in time: {spans}"
        # different runs really differ (the configs are different)
        assert not np.array_equal(trajectory(tmp_path / "proc-a")["p"],
                                  trajectory(tmp_path / "proc-b")["p"])
    finally:
        for name, proc in procs.items():
            if proc.poll() is None:
                _kill_group(proc)
            reap_leftovers(tmp_path / f"proc-{name}")
