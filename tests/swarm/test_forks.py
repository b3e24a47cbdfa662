"""The fork server (swarm.engines.processes.forks): children forked from one interpreter that
imported the role modules, with what the supervisor uses of subprocess.Popen: their exit
codes, -N for signal N, a wait that times out, and nothing left once the server stops or its
supervisor dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import psutil
import pytest
from deadlines import deadline, wait_for

from swarm.engines.processes import forks
from swarm.engines.processes.children import ROLE_THREADS

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]  # real processes


def _env() -> dict[str, str]:
    return {**ROLE_THREADS, **os.environ, "SWARM_SUPERVISOR_PID": str(os.getpid())}


def _waiting_agent(tmp_path: Path) -> list[str]:
    """An agent's arguments that keep it waiting for a run (no one else is there)."""
    return [str(ROOT / "configs" / "paper.toml"), "--run-id", "forks-test", "--id", "2",
            "--supervised"]


def test_a_child_s_exit_code_signal_and_wait(tmp_path: Path) -> None:
    try:
        args = [str(tmp_path / "none.toml"), "--run-id", "x"]
        bad = forks.fork("world", args, _env())
        fresh = subprocess.run([sys.executable, "-m", "swarm.engines.processes.child", "world",
                                *args], cwd=ROOT, capture_output=True, timeout=deadline(60))
        assert fresh.returncode != 0
        assert bad.wait(timeout=deadline(60)) == fresh.returncode  # as a fresh interpreter's
        assert bad.poll() == bad.returncode == fresh.returncode
        waiting = forks.fork("agent", _waiting_agent(tmp_path), _env())
        assert waiting.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            waiting.wait(timeout=0.2)
        assert psutil.Process(waiting.pid).ppid() == forks._server[0].proc.pid
        waiting.kill()
        assert waiting.wait(timeout=deadline(30)) == -signal.SIGKILL
        waiting.kill()  # after its exit: nothing (its pid may be reused)
    finally:
        server = forks._server[0].proc.pid if forks._server else None
        forks.stop()
    assert not forks._server and server is not None and not psutil.pid_exists(server)


def test_many_children_ending_at_once_are_all_reported(tmp_path: Path) -> None:
    """Children that end together (a run's end) each get their exit status reported, and
    the server lives on (its answers are written outside any signal handler)."""
    try:
        args = [str(tmp_path / "none.toml"), "--run-id", "x"]
        children = [forks.fork("world", args, _env()) for _ in range(40)]
        codes = {c.wait(timeout=deadline(60)) for c in children}
        assert len(codes) == 1 and codes != {0}, codes
        assert forks._server[0].proc.poll() is None
        assert forks.fork("world", args, _env()).wait(timeout=deadline(60)) in codes
    finally:
        forks.stop()


def test_the_children_end_with_their_supervisor(tmp_path: Path) -> None:
    """A supervisor SIGKILLed: its fork server ends, and the children it forked with it."""
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(ROOT / "tests")!r})
        from swarm.engines.processes import forks
        from swarm.engines.processes.children import ROLE_THREADS
        env = {{**ROLE_THREADS, **os.environ, "SWARM_SUPERVISOR_PID": str(os.getpid())}}
        child = forks.fork("agent", {_waiting_agent(tmp_path)!r}, env)
        print(forks._server[0].proc.pid, child.pid, flush=True)
        sys.stdin.read()
    """)
    sup = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        server, child = (int(x) for x in sup.stdout.readline().split())
        assert psutil.Process(child).ppid() == server
        sup.kill()
        sup.wait()
        wait_for(lambda: not psutil.pid_exists(server) and not psutil.pid_exists(child),
                 deadline(30), "the fork server and its child to end", step=0.05)
    finally:
        if sup.poll() is None:
            sup.kill()
            sup.wait()


def test_forked_and_fresh_children_run_the_same(tmp_path: Path) -> None:
    """SWARM_SPAWN=exec (every child a fresh interpreter) and the fork server: one run."""
    import numpy as np

    runs = {}
    for spawn in ("fork", "exec"):
        out = tmp_path / spawn
        done = subprocess.run(
            [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"),
             "--out", str(out), "--no-plots", "--no-live", "--set", "run.duration=0.2",
             "--set", "links.command.dropout=0.2"], cwd=ROOT, capture_output=True, text=True,
            env={**os.environ, "SWARM_SPAWN": spawn}, timeout=deadline(120))
        assert done.returncode == 0, done.stderr
        runs[spawn] = np.load(out / "trajectory.npz")
    assert all(np.array_equal(runs["fork"][k], runs["exec"][k]) for k in ("t", "p", "v", "u"))



def test_the_server_imports_its_own_modules_compiled_elsewhere(tmp_path: Path) -> None:
    """Where Python may not write bytecode, the server's own modules are compiled by a
    throwaway child into a directory of the server's, and the server loads them from there
    as bytecode (the compiler's leftovers stay out of every forked child); nothing is left
    beside the sources or in the temporary directory."""
    package = tmp_path / "src" / "probe_pkg"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "mod.py").write_text("VALUE = 42\n")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    code = ("import sys; from swarm.engines.processes import forks; "
            "forks._preload(['probe_pkg.mod'], ('probe_pkg',)); "
            "import probe_pkg.mod as m; assert m.VALUE == 42; "
            "assert sys.pycache_prefix is None, sys.pycache_prefix")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "src"), str(ROOT)]),
           "TMPDIR": str(scratch), "PYTHONVERBOSE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=deadline(60))
    assert done.returncode == 0, done.stderr[-3000:]
    # ("# code object from '<x>.pyc'" for bytecode read; unquoted, the source, for a compile)
    loaded = [line for line in done.stderr.splitlines()
              if line.startswith(f"# code object from '{scratch}") and "probe_pkg" in line
              and line.endswith("mod.cpython-%d%d.pyc'" % sys.version_info[:2])]
    assert loaded, done.stderr[-3000:]  # the server's: the throwaway child compiled it
    assert list(scratch.iterdir()) == []
    assert not (package / "__pycache__").exists()
