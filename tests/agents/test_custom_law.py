"""controller.law: a user's control law through swarm.law's interface.

* examples/custom_law.py (the paper's divergent flow written as a user's law) gives the
  built-in law's trajectory to 1e-12 m: in process here, and through `swarm up` in both the
  processes and the in-process engine (slow).
* A bad path, a missing function, a module that fails to import: a ConfigError naming
  controller.law, before anything runs (through the CLI: exit 2, one line).
* A law that raises or returns a non-finite value ends the run naming the agent and the tick,
  with what was recorded up to there written (through the CLI: exit 4, one line).
* A sweep varies it like any key; the batch engine runs those points in process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarm import config
from swarm.config import ConfigError
from swarm.engines import inprocess
from swarm.errors import RunFailure

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
EXAMPLE = "examples/custom_law.py:law"


def run(tmp_path: Path, name: str, *overrides: str) -> np.lib.npyio.NpzFile:
    cfg = config.load(PAPER, ["run.duration=1.0", *overrides])
    out = tmp_path / name
    out.mkdir()
    inprocess.run(cfg, out)
    return np.load(out / "trajectory.npz")


@pytest.mark.slow
def test_example_equals_the_builtin_law(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    ref = run(tmp_path, "ref")
    mine = run(tmp_path, "mine", f"controller.law={EXAMPLE}")
    assert len(mine["p"]) == len(ref["p"])
    assert np.max(np.abs(mine["p"] - ref["p"])) <= 1e-12
    assert np.any(ref["d"] < 0.5)  # the barrier was at work, not idle


@pytest.mark.slow
def test_example_with_latency_and_a_box(tmp_path, monkeypatch):
    """The law sees the measurement's age and the box is applied after it, as for the
    built-in law (sense latency, dropout, a_max)."""
    monkeypatch.chdir(ROOT)
    extra = ["links.sense.latency=0.01", "links.sense.dropout=0.2", "controller.a_max=20"]
    ref = run(tmp_path, "ref", *extra)
    mine = run(tmp_path, "mine", *extra, f"controller.law={EXAMPLE}")
    assert np.max(np.abs(mine["p"] - ref["p"])) <= 1e-12


@pytest.mark.slow
def test_relative_path_is_made_absolute(monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = config.load(PAPER, [f"controller.law={EXAMPLE}"])
    assert cfg["controller"]["law"] == f"{ROOT / 'examples' / 'custom_law.py'}:law"
    assert config.load(PAPER)["controller"]["law"] == "builtin"


def test_module_form(tmp_path, monkeypatch):
    (tmp_path / "my_barrier.py").write_text("def law(x):\n    return [0.0, 0.0, 0.0]\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = config.load(PAPER, ["controller.law=my_barrier:law"])
    assert cfg["controller"]["law"] == "my_barrier:law"


@pytest.mark.slow
@pytest.mark.parametrize("spec, fragment", [
    ("nowhere/missing.py:law", "no such file"),
    ("examples/custom_law.py:nolaw", "has no function 'nolaw'"),
    ("examples/custom_law.py", "expected 'path/to/file.py:function'"),
    ("no_such_module_xyz:law", "cannot import no_such_module_xyz"),
    ("broken.py:law", "importing"),
    ("broken.py:law raise ValueError('mine')", "failed: ValueError: mine"),
    ("broken.py:law raise KeyboardInterrupt", "failed: KeyboardInterrupt"),
    ("broken.py:law import sys; sys.exit(0)", "failed: SystemExit: 0"),
    ("broken.py:law import os; os._exit(0)", "ended its process: exited with code 0"),
])
def test_bad_law_is_a_config_error(tmp_path, monkeypatch, spec, fragment):
    """A module that raises (KeyboardInterrupt, SystemExit included) or ends its process
    while it is imported is a config error: it used to end swarm up with exit 0, or as if
    interrupted."""
    monkeypatch.chdir(ROOT)
    if spec.startswith("broken"):
        monkeypatch.chdir(tmp_path)
        spec, _, body = spec.partition(" ")
        (tmp_path / "broken.py").write_text((body or "raise RuntimeError('at import')") + "\n")
    with pytest.raises(ConfigError) as err:
        config.load(PAPER, [f"controller.law={spec}"])
    assert str(err.value).startswith("controller.law:"), str(err.value)
    assert fragment in str(err.value)
    assert "\n" not in str(err.value)


def test_custom_law_with_cbf_qp_is_a_config_error(monkeypatch):
    monkeypatch.chdir(ROOT)
    with pytest.raises(ConfigError, match="controller.law: .*'cbf_qp'"):
        config.load(PAPER, [f"controller.law={EXAMPLE}", "controller.barrier=cbf_qp",
                            "controller.a_max=20"])


FAILING = """
import ctypes, math, os, signal, sys, time
class Unfloatable:
    def __float__(self):
        raise RuntimeError("no float for you")
def law(x):
    if x.tick >= 30:
        {what}
    return [0.0, 0.0, 0.0]
"""

# (what the law does at tick 30, the line's text after "agent 2's law (SPEC) ")
FAILURES = [
    ("raise ZeroDivisionError('my bad')", "raised ZeroDivisionError at tick 30: my bad"),
    ("sys.exit(0)", "called sys.exit(0) at tick 30"),
    ("raise KeyboardInterrupt", "raised KeyboardInterrupt at tick 30"),
    ("os._exit(0)", "ended its process at tick 30: exited with code 0"),
    # (a SIGKILL may come from outside: the law was in its call, no more is known)
    ("os.kill(os.getpid(), signal.SIGKILL)", "was in its call at tick 30: its process was "
                                             "killed by SIGKILL (by the law, or from outside)"),
    ("ctypes.string_at(0)", "ended its process at tick 30: killed by SIGSEGV"),
    ("while True: pass", "did not return within 1 s at tick 30"),
    ("return [Unfloatable(), 0.0, 0.0]",
     "returned list at tick 30: expected 3 numbers (RuntimeError: no float for you)"),
    ("return ['a', 'b', 'c']", "returned ['a', 'b', 'c'] at tick 30: expected 3 numbers"),
    ("return [1.0, 2.0]", "returned [1.0, 2.0] at tick 30: expected 3 numbers"),
]


@pytest.mark.slow
@pytest.mark.parametrize("what, fragment", FAILURES, ids=[w[:24] for w, _ in FAILURES])
def test_failing_law_ends_the_run_keeping_the_record(tmp_path, monkeypatch, what, fragment):
    """However a law fails (a raise, an exit, a crash of its process, a call past the limit, a
    result that is no 3 numbers), the in-process run ends with one line naming the agent, the
    tick and the cause, and keeps the 30 ticks before, marked failed."""
    monkeypatch.setenv("SWARM_LAW_TIMEOUT", "1")
    law = tmp_path / "failing.py"
    law.write_text(FAILING.format(what=what))
    cfg = config.load(PAPER, ["run.duration=0.1", f"controller.law={law}:law"])
    out = tmp_path / "run"
    out.mkdir()
    with pytest.raises(RunFailure) as err:
        inprocess.run(cfg, out)
    message = str(err.value)
    assert message.startswith(f"agent 2's law ({law}:law) {fragment}"), message
    assert "\n" not in message
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failure"] == message
    assert summary["ticks"] == 30  # what ran before it is kept
    assert len(np.load(out / "trajectory.npz")["t"]) == 30


@pytest.mark.slow
def test_a_real_interrupt_inside_a_law_interrupts_the_run(tmp_path):
    """Ctrl-C while the law computes (here: waits) is the user's interrupt, not the law's
    failure: the run is interrupted as any other, keeping its ticks."""
    import signal
    import threading
    import time

    from swarm.errors import RunInterrupted

    inside = tmp_path / "inside"
    law = tmp_path / "slow.py"
    law.write_text(FAILING.format(what=f"open({str(inside)!r}, 'w').close(); time.sleep(60)"))
    cfg = config.load(PAPER, ["run.duration=0.1", f"controller.law={law}:law"])
    out = tmp_path / "run"
    out.mkdir()

    def interrupt() -> None:
        deadline = time.monotonic() + 60
        while not inside.exists() and time.monotonic() < deadline:
            time.sleep(0.01)  # polling for the law's file, not a synchronization by delay
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    with pytest.raises(RunInterrupted) as got:
        inprocess.run(cfg, out)
    assert got.value.summary["interrupted"] is True
    assert got.value.summary["ticks"] == 30


DIRECT = """
import os, signal
def own(x):
    raise KeyboardInterrupt
def real(x):
    os.kill(os.getpid(), signal.SIGINT)
    return [0.0, 0.0, 0.0]
def swallowed(x):
    try:
        os.kill(os.getpid(), signal.SIGINT)
    except KeyboardInterrupt:
        pass
    return [0.0, 0.0, 0.0]
def exits(x):
    raise SystemExit(3)
def marked(x):
    from swarm.law import Mark
    tick, since = Mark(os.environ["MARK"]).read()
    return [float(tick), since, 0.0]
"""


def _input(tick: int = 7):
    from swarm.law import LawInput

    z = np.zeros(3)
    return LawInput(2, tick, 0.007, z, z, 0.0, z, None, z, 1.0, 1.0, 1.0, 1.0, 0.3, 1e-6, None,
                    0.001, None)


@pytest.mark.slow
@pytest.mark.parametrize("name, interrupts", [("own", False), ("real", True),
                                              ("swallowed", True), ("exits", False)])
def test_direct_law_tells_its_own_interrupt_from_a_real_one(tmp_path, name, interrupts):
    """In an agent process (swarm.law.Direct) a law raising KeyboardInterrupt or SystemExit
    fails; a SIGINT that arrives during the call interrupts, even if the law caught it."""
    from swarm import law as user_law

    (tmp_path / "direct.py").write_text(DIRECT)
    d = user_law.Direct(f"{tmp_path / 'direct.py'}:{name}", 2)
    try:
        if interrupts:
            with pytest.raises(KeyboardInterrupt):
                d(_input())
        else:
            with pytest.raises(user_law.LawError):
                d(_input())
    finally:
        d.close()


@pytest.mark.slow
def test_direct_law_notes_where_it_is_in_its_mark(tmp_path, monkeypatch):
    from swarm import law as user_law

    (tmp_path / "direct.py").write_text(DIRECT)
    mark = user_law.Mark(tmp_path / "mark", create=True)
    monkeypatch.setenv("MARK", str(mark.path))
    d = user_law.Direct(f"{tmp_path / 'direct.py'}:marked", 2, str(mark.path))
    try:
        u = d(_input(tick=41))
    finally:
        d.close()
    assert u[0] == 41 and 0 <= u[1] < 60  # inside the call: the tick, the time in it
    assert mark.read() is None  # after it: not in the law
    mark.close()


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["processes", "inprocess"])
def test_swarm_up_with_the_example_law(tmp_path, engine):
    """The README's command: the custom law's run equals the built-in law's to 1e-12 m (5 s of
    the paper's run: the followers' closing and passing, where the barrier acts, is over by 3 s)."""
    short = ("--set", "run.duration=5")
    ref = cli("up", str(PAPER), "--engine", "inprocess", "--out", str(tmp_path / "ref"),
              "--no-plots", "--no-live", *short)
    assert ref.returncode == 0, ref.stderr
    mine = cli("up", str(PAPER), "--set", f"controller.law={EXAMPLE}", "--engine", engine,
               "--out", str(tmp_path / "mine"), "--no-plots", "--no-live", *short)
    assert mine.returncode == 0, mine.stderr
    p_ref = np.load(tmp_path / "ref" / "trajectory.npz")["p"]
    p = np.load(tmp_path / "mine" / "trajectory.npz")["p"]
    assert p.shape == p_ref.shape == (5001, 4, 3)
    assert np.max(np.abs(p - p_ref)) <= 1e-12


UP_FAILURES = [FAILURES[0], FAILURES[1], FAILURES[3], FAILURES[5], FAILURES[6], FAILURES[7]]


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["processes", "inprocess"])
@pytest.mark.parametrize("what, fragment", UP_FAILURES, ids=[w[:16] for w, _ in UP_FAILURES])
def test_swarm_up_failing_law_exits_4(tmp_path, engine, what, fragment):
    """Through `swarm up`, in both engines: exit 4, the last error line is the law's (agent,
    tick, cause; it was "agent 2 (pid ...) exited with code 1" under processes), no verdict
    in the final lines but the ticks recorded, and the record kept, marked failed."""
    law = tmp_path / "failing.py"
    law.write_text(FAILING.format(what=what))
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "swarm", "up", str(PAPER), "--set", f"controller.law={law}:law",
         "--set", "run.duration=0.2", "--engine", engine, "--out", str(out), "--no-plots",
         "--no-live"], capture_output=True, text=True, cwd=ROOT, timeout=300,
        env={**os.environ, "SWARM_LAW_TIMEOUT": "1", "COLUMNS": "200"})
    assert proc.returncode == 4, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    errors = [x for x in proc.stderr.splitlines() if x.startswith("error: ")]
    # every follower fails at tick 30: in processes the first to report is named
    agent = errors[-1][len("error: agent "):][:1] if errors else "?"
    line = f"agent {agent}'s law ({law}:law) {fragment}"
    assert agent in "234" and errors[-1].startswith(f"error: {line}"), proc.stderr
    assert "collision" not in proc.stdout and "speed unknown" not in proc.stdout, proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failure"].startswith(line), summary["failure"]
    ticks = len(np.load(out / "trajectory.npz")["t"])
    assert ticks == summary["ticks"] <= 30
    if engine == "processes":  # the final lines: it failed, and what was recorded
        assert f"FAILED: the run did not finish, {ticks} of 201 ticks recorded" in proc.stdout
    else:
        assert errors[-1].endswith(f"({ticks} of 201 ticks recorded in {out})"), errors[-1]


@pytest.mark.slow
def test_swarm_up_missing_function_exits_2(tmp_path):
    proc = cli("up", str(PAPER), "--set", "controller.law=examples/custom_law.py:nolaw",
               "--out", str(tmp_path / "run"), "--no-plots", "--no-live")
    assert proc.returncode == 2, proc.stderr
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: controller.law:"), proc.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_sweep_varies_the_law(tmp_path):
    sweep = tmp_path / "law.toml"
    sweep.write_text(f'base = "{PAPER.as_posix()}"\nrepeats = 1\nduration = 1.0\n'
                     f'[grid]\n"controller.law" = ["builtin", "{EXAMPLE}"]\n')
    proc = cli("sweep", str(sweep), "--out", str(tmp_path / "out"), "--engine", "batch")
    assert proc.returncode == 0, proc.stderr
    runs = sorted((tmp_path / "out" / "runs").iterdir())
    engines = sorted(json.loads((r / "summary.json").read_text())["engine"] for r in runs)
    assert engines == ["batch", "inprocess"]  # the custom law falls back to in process
    p = [np.load(r / "trajectory.npz")["p"] for r in runs]
    assert np.max(np.abs(p[0] - p[1])) <= 1e-12


@pytest.mark.slow
def test_sigterm_to_the_whole_group_while_a_law_computes_is_an_interrupt(tmp_path):
    """timeout, systemd and kill -- -PGID signal the whole process group, the law's helper
    with it: the run is interrupted (143, what was recorded kept), not failed, and the
    helper says nothing on the user's terminal."""
    import signal
    import time

    inside = tmp_path / "inside"
    law = tmp_path / "slow.py"
    law.write_text(FAILING.format(what=f"open({str(inside)!r}, 'w').close(); time.sleep(60)"))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                             "--engine", "inprocess", "--no-plots", "--set", "run.duration=1",
                             "--set", f"controller.law={law}:law"],
                            cwd=PAPER.parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not inside.exists():  # polling for the law's file, not a wait by delay
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the law was not called within 60 s"
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 143, err
    assert [line for line in err.splitlines() if line.strip()] == ["error: interrupted"], err
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["ticks"] == 30 and "failure" not in s


@pytest.mark.slow
def test_a_law_still_in_its_call_when_a_realtime_run_ends_is_said(tmp_path):
    """Realtime does not wait for a slow law: a call that outlasts the run (within the call
    limit) leaves its agent without commands from that tick on, and the run says so."""
    law = tmp_path / "stuck.py"
    law.write_text("import threading\n\ndef law(x):\n"
                   "    if x.agent == 2:  # from its first call (however late it comes)\n"
                   "        threading.Event().wait()  # until the stop\n"
                   "    return [0.0, 0.0, 0.0]\n")
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "swarm", "up", str(PAPER), "--set", f"controller.law={law}:law",
         "--set", "run.duration=2", "--mode", "realtime", "--out", str(out), "--no-plots",
         "--no-live"], capture_output=True, text=True, cwd=ROOT, timeout=300,
        env={**os.environ, "SWARM_LAW_TIMEOUT": "120"})
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    [stuck] = summary["laws_unfinished"]
    assert stuck["agent"] == 2 and stuck["in_law_s"] > 0.1
    assert (f"warning: agent 2's law had not returned when the run ended (its call at tick "
            f"{stuck['tick']}, ") in proc.stderr, proc.stderr


STATEFUL = """
calls = 0
def law(x):
    global calls
    calls += 1
    return [float("nan"), 0.0, 0.0] if calls > {after} else [0.0, 0.0, 0.0]
"""


@pytest.mark.slow
def test_each_agent_has_the_law_module_to_itself(tmp_path, monkeypatch):
    """A law that keeps state in its module's globals: one process per agent gave each agent
    its own; in process the followers shared one (it diverged at tick 500 for three
    followers' 1,500 calls, the processes engine read 'no collision')."""
    from swarm import law as user_law

    (tmp_path / "counting.py").write_text(STATEFUL.format(after=1500))
    monkeypatch.syspath_prepend(str(tmp_path))
    for spec in (f"{tmp_path / 'counting.py'}:law", "counting:law"):
        two, three = user_law.load(spec, 2), user_law.load(spec, 3)
        assert two is user_law.load(spec, 2) and two is not three
        assert two.__globals__ is not three.__globals__
    cfg = config.load(PAPER, ["run.duration=2", f"controller.law={tmp_path / 'counting.py'}:law"])
    out = tmp_path / "run"
    out.mkdir()
    s = inprocess.run(cfg, out)
    assert s["diverged"] == {"agent": 2, "tick": 1500, "t": 1.5, "quantity": "command"}


@pytest.mark.slow
def test_a_law_that_keeps_state_gives_one_verdict_in_both_engines(tmp_path):
    (tmp_path / "counting.py").write_text(STATEFUL.format(after=150))
    law = ("--set", f"controller.law={tmp_path / 'counting.py'}:law", "--set",
           "run.duration=0.3")
    said = {}
    for engine in ("processes", "inprocess"):
        got = cli("up", str(PAPER), "--engine", engine, "--out", str(tmp_path / engine),
                  "--no-plots", "--no-live", *law)
        assert got.returncode == 0, got.stderr
        said[engine] = json.loads((tmp_path / engine / "summary.json").read_text())
    assert said["processes"]["diverged"] == said["inprocess"]["diverged"] == {
        "agent": 2, "tick": 150, "t": 0.15, "quantity": "command"}


@pytest.mark.slow
def test_the_helper_loads_each_agent_s_module_before_the_run(tmp_path):
    """Each follower's module was imported at its first call, under the call's limit (20 s)
    rather than the start's: a law that loads data at import could fail its first call."""
    from swarm import law as user_law
    from swarm.law_helper import Hosted

    marks = tmp_path / "imports.txt"
    (tmp_path / "loading.py").write_text(
        f"open({str(marks)!r}, 'a').write('imported\\n')\n"
        "def law(x):\n    return [0.0, 0.0, 0.0]\n")
    hosted = Hosted(f"{tmp_path / 'loading.py'}:law", agents=[2, 3])
    try:
        assert marks.read_text().count("imported") == 3  # its check, then agents 2 and 3
        x = user_law.LawInput(agent=2, tick=0, t=0.0, e=np.zeros(3), nu=np.zeros(3), age=0.0,
                              e_star=np.zeros(3), omega=None, u_neighbour=np.zeros(3),
                              kp=1.0, kv=1.0, ko=1.0, eta=1.0, r=0.3, d_floor=1e-3,
                              a_max=None, dt=0.001, d_dot=None)
        hosted(x)
        assert marks.read_text().count("imported") == 3
    finally:
        hosted.close()
