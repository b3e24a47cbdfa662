"""The CLI as a user meets it, for the tests: ``swarm(...)`` runs ``python -m swarm`` in a fresh
interpreter, ``one_line(...)`` checks the contract of a failure (its exit code, one ``error:``
line on stderr, no traceback)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def swarm(*args, cwd: Path = ROOT, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=120, **kwargs)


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
