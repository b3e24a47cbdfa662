"""The hot paths in C: ``swarm._fast``, compiled from swarm/_fast.c by ``pip install`` where a C
compiler is (setup.py; the extension is optional).

It holds the agents' lane (a SenseAll row read, the follower's law, a Command packed) and the
world's tick (a Command read, the dynamics stepped, the measurements taken). Each function
gives exactly what the Python it stands in for gives (tests/agents/test_lane_c.py,
tests/world/test_fast_c.py), or None, which hands the case back to that Python. Without the
extension, or with SWARM_PURE_PYTHON=1 in the environment, everything runs in Python: the same
results, slower (the README's Performance section has both)."""

from __future__ import annotations

import os
from typing import Any

try:
    from swarm import _fast
except ImportError:  # no C compiler at install time
    _fast = None


def native() -> Any:
    """The C module, or None: not built, or switched off with SWARM_PURE_PYTHON=1 (to compare
    with, or to rule it out). Asked when a role is built, not on every tick."""
    return None if os.environ.get("SWARM_PURE_PYTHON") == "1" else _fast


def declined(*args: Any) -> None:
    """What a C function answers when it leaves the case to Python; stands in for the C
    functions where there is no C module, so that a hot path is written once."""
    return None
