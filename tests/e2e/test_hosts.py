"""Agent hosts (run.agents_per_process = K, swarm agents --ids): K agents in one process, each
still its own participant of the run. In lockstep a run equals the in-process one bit for bit
whatever K, over impaired links; a host that dies loses its K agents and the restart policy
brings each back; nothing is left after an interrupt or the supervisor's death; a host started
by hand joins a run as its agents."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
from deadlines import deadline, wait_for
from test_processes import (IMPAIRED, PAPER, ROOT, _kill_group, assert_no_leftovers,
                            assert_same_trajectory, events, outputs, reap_leftovers, run_up,
                            spawned, start_up, summary, ticks_for, wait_started)

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def _hosts(out: Path) -> dict[int, list[int]]:
    """pid -> the agents spawned in that process (their first incarnation)."""
    found: dict[int, list[int]] = {}
    for e in events(out):
        if e["event"] == "spawned" and e["role"] == "agent" and "restart" not in e:
            found.setdefault(e["pid"], []).append(e["id"])
    return found


@pytest.mark.parametrize("k, expected", [(1, [[1], [2], [3], [4]]), (3, [[1, 2, 3], [4]]),
                                         (4, [[1, 2, 3, 4]])])
def test_hosts_equal_inprocess_with_impaired_links(tmp_path: Path, k: int,
                                                   expected: list[list[int]]) -> None:
    sets = ["run.duration=0.5", *IMPAIRED]
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, se
    code, so, se, out = run_up(tmp_path / f"k{k}", sets, ["--agents-per-process", str(k)])
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert_same_trajectory(ref, out)
    s = summary(out)
    assert s["config"]["run"]["agents_per_process"] == k
    assert s["topology"] == ("sparse" if k == 1 else "mesh")
    assert sorted(_hosts(out).values()) == expected
    assert s["process_count"] == 3 + len(expected)  # world, monitor, recorder, the hosts
    assert 10 * s["process_count"] < s["rss_mb_total"] < 1000 * s["process_count"]
    assert s["ticks"] == s["monitor"]["ticks_checked"] == ticks_for(0.5)
    assert s["links"] == summary(ref)["links"]  # each agent's own links, in its host
    assert all(st["dropped"] > 0 for cls in ("sense", "peer") for st in s["links"][cls].values())
    assert set(s["processes"]) >= {f"agent {i}" for i in range(1, 5)}
    assert all(s["processes"][f"agent {i}"]["exit_code"] == 0 for i in range(1, 5))
    assert_no_leftovers(out, [s["run_id"], str(out)])


def test_a_realtime_host_wires_and_delivers_every_agents_commands(tmp_path: Path) -> None:
    """In realtime a host's agents answer the same measurement back to back, on publishers
    that drop when a link is congested: the wiring's probes must all arrive (they hung the
    start), and each agent's commands must get through, not only the first two of a burst."""
    sets = ["run.mode=realtime", "run.dt=0.01", "run.duration=1"]
    code, so, se, out = run_up(tmp_path / "rt", sets, ["--agents-per-process", "4"])
    assert code == 0, f"stdout:\n{so}\nstderr:\n{se}"
    s = summary(out)
    assert s["process_count"] == 4
    delivered = {i: st["delivered"] for i, st in s["links"]["command"].items()}
    assert min(delivered.values()) >= 0.5 * max(delivered.values()) > 0, delivered
    assert_no_leftovers(out, [s["run_id"], str(out)])


def test_a_host_killed_mid_run_restarts_each_agent_and_equals_inprocess(tmp_path: Path) -> None:
    """Agents 3 and 4 share a process; it is SIGKILLed mid-run: each of them is restarted in
    a process of its own and rejoins, and the run still equals the in-process one."""
    sets = ["run.duration=3", "run.restart=on-failure", "run.restart_backoff=0.2"]
    out = tmp_path / "hosts"
    proc = start_up(out, sets, ["--agents-per-process", "2", "--no-plots", "--no-live"])
    try:
        wait_started(out, proc)
        journal = out / "frames.msgpack"
        wait_for(lambda: journal.exists() and journal.stat().st_size > 20000, 90,
                 "frames being recorded", step=0.02)
        host = next(pid for pid, ids in _hosts(out).items() if ids == [3, 4])
        os.kill(host, signal.SIGKILL)
        proc.wait(timeout=deadline(150))
    finally:
        if proc.poll() is None:
            _kill_group(proc)
    so, se = outputs(out)
    assert proc.returncode == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert "agent 3" in se and "agent 4" in se and "restarting it" in se
    s = summary(out)
    ev = s["agent_events"]
    assert (ev["down"], ev["rejoined"], ev["lost"], ev["restarts"]) == (2, 2, 0, 2), ev
    assert s["processes"]["agent 3"]["restarts"] == s["processes"]["agent 4"]["restarts"] == 1
    again = [e for e in events(out) if e["event"] == "spawned" and "restart" in e]
    assert sorted(e["id"] for e in again) == [3, 4]
    assert len({e["pid"] for e in again}) == 2  # a process of its own each
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, se
    assert_same_trajectory(ref, out)
    assert_no_leftovers(out, [s["run_id"], str(out)])


@pytest.mark.parametrize("how", ["ctrl_c", "sigkill_supervisor"])
def test_nothing_is_left_after_ctrl_c_or_the_supervisors_death(tmp_path: Path, how: str) -> None:
    out = tmp_path / how
    proc = start_up(out, ["run.duration=60"], ["--agents-per-process", "2", "--no-plots",
                                               "--no-live"])
    try:
        pids = spawned(wait_started(out, proc))
        assert len(set(pids.values())) == 3 + 2  # world, monitor, recorder and two hosts
        if how == "ctrl_c":
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=deadline(60))
            assert proc.returncode == 128 + signal.SIGINT, outputs(out)
            assert summary(out)["interrupted"] is True
        else:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=deadline(10))
        assert_no_leftovers(out, [str(out)])
    finally:
        if proc.poll() is None:
            _kill_group(proc)
        reap_leftovers(out)


def test_a_host_started_by_hand_joins_the_run_as_its_agents(tmp_path: Path) -> None:
    """swarm up --external agent:3-4 waits for them; swarm agents --ids 3-4, started by hand,
    is both; the run equals the in-process one."""
    from swarm.bus.zenoh_bus import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    sets = ["run.duration=0.5"]
    out = tmp_path / "hand"
    proc = start_up(out, [*sets, "run.agents_per_process=2"],
                    ["--listen", hub, "--external", "agent:3-4", "--run-id", "byhand",
                     "--no-plots", "--no-live"])
    host = None
    try:
        wait_for(lambda: {e.get("id") for e in events(out) if e["event"] == "external"}
                 == {3, 4}, 90, "the supervisor to wait for agents 3 and 4")
        host = subprocess.Popen([sys.executable, "-m", "swarm", "agents", str(PAPER), "--ids",
                                 "3-4", "--run-id", "byhand", "--connect", hub,
                                 *(a for s in sets for a in ("--set", s))],
                                cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        proc.wait(timeout=deadline(150))
        _, host_err = host.communicate(timeout=deadline(30))
    finally:
        for p in (proc, host):
            if p is not None and p.poll() is None:
                p.kill() if p is host else _kill_group(p)
    so, se = outputs(out)
    assert proc.returncode == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert host.returncode == 0, host_err
    s = summary(out)
    assert s["processes"]["agent 3"]["external"] and s["processes"]["agent 4"]["external"]
    assert sorted(_hosts(out).values()) == [[1, 2]]
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, se
    assert_same_trajectory(ref, out)
    assert not psutil.pid_exists(host.pid) or psutil.Process(host.pid).status() == \
        psutil.STATUS_ZOMBIE


def test_a_host_of_another_config_is_refused_and_the_run_waits_for_one(tmp_path: Path
                                                                      ) -> None:
    """A host started by hand with other --set overrides ended the run that waited for it
    ('agent 4 failed: ConfigMismatch ...; ending the run', the host's exit 1): it is refused
    before the start (exit 2), the run says so and starts when a host of its config joins."""
    from swarm.bus.zenoh_bus import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    sets = ["run.duration=0.5"]
    out = tmp_path / "hand"
    proc = start_up(out, sets, ["--listen", hub, "--external", "agent:3-4", "--run-id",
                                "mixed", "--no-plots", "--no-live"])
    hosts = []

    def host(*more: str) -> subprocess.Popen:
        hosts.append(subprocess.Popen(
            [sys.executable, "-m", "swarm", "agents", str(PAPER), "--ids", "3-4", "--run-id",
             "mixed", "--connect", hub, *(a for s in [*sets, *more] for a in ("--set", s))],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True))
        return hosts[-1]

    try:
        wait_for(lambda: {e.get("id") for e in events(out) if e["event"] == "external"}
                 == {3, 4}, 90, "the supervisor to wait for agents 3 and 4")
        wrong = host("controller.eta=0.5")
        _, wrong_err = wrong.communicate(timeout=deadline(60))
        assert wrong.returncode == 2, wrong_err
        assert wrong_err.splitlines()[-1].startswith(
            "error: agent 3 refused: this process's resolved config differs from the "
            "supervisor's"), wrong_err
        wait_for(lambda: {e.get("id") for e in events(out) if e["event"] == "refused"}
                 == {3, 4}, 60, "the supervisor to refuse agents 3 and 4")
        right = host()
        proc.wait(timeout=deadline(150))
        _, right_err = right.communicate(timeout=deadline(30))
    finally:
        for p in (proc, *hosts):
            if p.poll() is None:
                p.kill() if p in hosts else _kill_group(p)
    so, se = outputs(out)
    assert proc.returncode == 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert right.returncode == 0, right_err
    assert "warning: agent 3, started by hand, was refused: its resolved config is not this " \
           "run's (the same config file and --set overrides are needed); waiting for agent 3 " \
           "again" in se.splitlines()
    code, _, se, ref = run_up(tmp_path / "inprocess", sets, engine="inprocess")
    assert code == 0, se
    assert_same_trajectory(ref, out)


def test_a_host_started_by_hand_without_its_options_is_told_which_help_to_read() -> None:
    from cli_checks import one_line

    for argv, fragment in ((["agents", str(PAPER), "--run-id", "x"],
                            "required: --ids (see 'swarm agents --help')"),
                           (["agents", str(PAPER), "--run-id", "x", "--id", "3"],
                            "required: --ids"),  # (--id was taken for --ids, abbreviated)
                           (["agents", str(PAPER), "--ids", "1-4"],
                            "--run-id (see 'swarm agents --help')"),
                           (["agent", str(PAPER), "--id", "1"],
                            "--run-id (see 'swarm agent --help')"),
                           (["agents", str(PAPER), "--ids", "3-4", "--run-id", "x"],
                            "expected --connect HUB"),  # (it waited, for nothing, silently)
                           (["world", str(PAPER), "--run-id", "x", "--listen",
                             "tcp/127.0.0.1:0"], "nothing could reach this process"),
                           (["agents", str(PAPER), "--ids", "", "--run-id", "x"],
                            "--ids '': expected agent ids and ranges"),  # (it said --id 0)
                           (["agents", str(PAPER), "--ids", "0", "--run-id", "x"],
                            "--ids '0': expected agent ids from 1")):
        proc = subprocess.run([sys.executable, "-m", "swarm", *argv], capture_output=True,
                              text=True, cwd=ROOT)
        one_line(proc, 2, fragment)
    shown = subprocess.run([sys.executable, "-m", "swarm", "agents", "--help"],
                           capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert shown.startswith("usage: swarm agents ") and "--ids IDS" in shown \
        and "--id ID" not in shown, shown
