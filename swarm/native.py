"""The one switch between the reference computations and their C backend.

Every computation on the hot path (the follower's and the leader's law, saturation, a
Command's encoding and decoding, an agent's row of a SenseAll) has one reference definition in
Python, where it belongs (``agents.control``, ``swarm.wire.codec``). ``swarm._fast``, compiled
from swarm/_fast.c by ``pip install`` where a C compiler is, may hold a function of the same
name and signature. :func:`accelerated` is applied to each reference where it is defined: it
returns the C function, which computes the usual case and calls the reference for anything it
does not cover (so callers never know which ran), or the reference itself when the backend is
not built or is switched off. The choice is made once, at import, here.

``SWARM_PURE_PYTHON=1`` in the environment switches the backend off (to compare, or to rule it
out). Results are the same bits either way (tests/test_native.py holds every C function to its
reference); only the speed differs.
"""

from __future__ import annotations

import os
from typing import Any, Callable, TypeVar

try:
    from swarm import _fast
except ImportError:  # no C compiler at install time
    _fast = None

F = TypeVar("F", bound=Callable[..., Any])

#: Whether the C backend runs (built, and not switched off).
ENABLED = _fast is not None and os.environ.get("SWARM_PURE_PYTHON") != "1"

#: Every reference that has a backend, by name: what tests compare the backend with.
REFERENCES: dict[str, Callable[..., Any]] = {}


def accelerated(reference: F) -> F:
    """The backend's function named like ``reference``, which falls back to ``reference``, or
    ``reference`` itself if the backend is off."""
    name = reference.__name__
    REFERENCES[name] = reference
    if not ENABLED:
        return reference
    _fast.fallback(name, reference)
    return getattr(_fast, name)


def bind(**objects: Any) -> None:
    """Hand the backend Python objects it builds or recognises (the message classes)."""
    if ENABLED:
        _fast.bind(**objects)


def name() -> str:
    """'c' or 'python': which backend runs."""
    return "c" if ENABLED else "python"
