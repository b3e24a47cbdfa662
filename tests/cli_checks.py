"""The CLI as a user meets it, for the tests: ``swarm(...)`` runs ``python -m swarm`` in a fresh
interpreter, ``run_main(...)`` the console entry in the test's process, ``one_line(...)`` checks
the contract of a failure (its exit code, one ``error:`` line on stderr, no traceback)."""

from __future__ import annotations

import contextlib
import io
import signal
import subprocess
import sys
from pathlib import Path

from deadlines import deadline

ROOT = Path(__file__).resolve().parents[1]


def swarm(*args, cwd: Path = ROOT, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=deadline(120), **kwargs)


def run_main(args: list[str]) -> subprocess.CompletedProcess:
    """``swarm ARGS`` through the console entry (``swarm.apps.cli.main``) in this process: its
    exit code and what it wrote. main() sets signal handlers and ignores interrupts on its way
    out; they are put back after it (a test process left ignoring SIGINT passes that on to
    every process it starts later)."""
    from swarm.apps import cli

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    stdout, stderr = io.StringIO(), io.StringIO()
    argv = sys.argv
    sys.argv = ["swarm", *map(str, args)]
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                cli.main()
                code = 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return subprocess.CompletedProcess(["swarm", *args], code, stdout.getvalue(),
                                       stderr.getvalue())


def one_line(proc: subprocess.CompletedProcess, code: int, *fragments: str,
             alerts: bool = False) -> str:
    """Exit ``code``, one line on stderr starting ``error: `` and holding every fragment, no
    traceback (with ``alerts``, besides the monitor's alert lines of a run that went on)."""
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()
             and not (alerts and line.startswith(("[monitor] ALERT", "[monitor] tick")))]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def group_alive(pgid: int, session: bool = False) -> list[str]:
    """Live (non-zombie) processes of a process group (or, with ``session``, of the group or
    the session ``pgid``), from /proc: "pid (name)" each."""
    alive = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and (int(fields[2]) == pgid
                                 or (session and int(fields[3]) == pgid)):
            alive.append(stat[:stat.rindex(")") + 1])
    return alive
