"""Fixtures shared across the suite's folders."""

from __future__ import annotations

import struct
from typing import Any, Callable

import pytest


@pytest.fixture(scope="session")
def fast() -> Any:
    """The C module (swarm._fast). `pip install -e .` compiles swarm/_fast.c where a C compiler
    is, and every machine of this project's kind has one: so here its absence is a failure
    (without it swarm runs the same paths in Python, slower, not wrong)."""
    try:
        from swarm import _fast
    except ImportError:
        pytest.fail("swarm._fast is not built: pip install -e . compiles swarm/_fast.c and "
                    "needs a C compiler (gcc) and the Python headers")
    return _fast


def _bits(x: Any) -> Any:
    if type(x) is float:
        return ("f", struct.pack("<d", x))
    if type(x) in (list, tuple):
        return (type(x).__name__, [_bits(y) for y in x])
    return (type(x).__name__, x)


@pytest.fixture(scope="session")
def bits() -> Callable[[Any], Any]:
    """bits(x): x with every float replaced by its 8 bytes and every value tagged with its type,
    so that comparing two results compares bits (-0.0 is not 0.0) and types (1 is not 1.0)."""
    return _bits
