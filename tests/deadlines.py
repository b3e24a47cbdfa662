"""How long a test waits: every deadline of the suite is a time on a quiet machine times the
machine's slowdown, so that the suite passes on a busy machine (other work beside it, a second
xdist worker) the way it passes on a quiet one. A deadline only bounds a failure: tests wait
on events (a file, a line, a report, an exit) and go on as soon as they happen.

The slowdown is ``SWARM_TEST_SLOWDOWN`` when set (a number >= 1), else measured when a
deadline is set: the 1-minute load average over the number of cores (at least 1, at most
MAX_SLOWDOWN); each test's pytest-timeout is scaled the same way (tests/conftest.py)."""

from __future__ import annotations

import os
import time
from typing import Any, Callable, TypeVar

#: the most the measured slowdown scales a deadline by (SWARM_TEST_SLOWDOWN may say more)
MAX_SLOWDOWN = 10.0
ENV = "SWARM_TEST_SLOWDOWN"

T = TypeVar("T")


def slowdown() -> float:
    """How many times slower than a quiet machine this one runs now (see the module)."""
    text = os.environ.get(ENV, "").strip()
    if text:
        try:
            factor = float(text)
        except ValueError:
            factor = float("nan")
        if not factor >= 1.0 or factor == float("inf"):
            raise ValueError(f"{ENV}: expected a number >= 1, got {text!r}")
        return factor
    try:
        load = os.getloadavg()[0]
    except OSError:  # no load average here: assume a quiet machine
        return 1.0
    return min(MAX_SLOWDOWN, max(1.0, load / (os.cpu_count() or 1)))


def deadline(seconds: float) -> float:
    """The time to allow for what takes at most ``seconds`` on a quiet machine."""
    return seconds * slowdown()


def wait_for(pred: Callable[[], T], seconds: float, what: str, step: float = 0.05) -> T:
    """Poll ``pred`` every ``step`` s until it returns something true, and return that; fail
    naming ``what`` after deadline(seconds). ``pred`` may itself fail at once, saying why
    (the process that should make it happen is gone)."""
    limit = deadline(seconds)
    end = time.monotonic() + limit
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {limit:.0f} s waiting for {what}")
        time.sleep(step)  # the poll period, not a synchronization


def scale_timeout(item: Any) -> float | None:
    """Put a pytest-timeout mark on the test ``item`` ahead of its own: the time its mark (or
    else pytest-timeout's setting: --timeout, PYTEST_TIMEOUT, the ini's ``timeout``) gives,
    scaled by deadline(); returns that time (None where the test has no timeout)."""
    import pytest

    marker = item.get_closest_marker("timeout")
    args, kwargs = (list(marker.args), dict(marker.kwargs)) if marker else ([], {})
    base = args.pop(0) if args else kwargs.pop("timeout", None)
    if base is None:
        base = getattr(item.config, "_env_timeout", None) or item.config.getini("timeout")
    if not base or float(base) <= 0:
        return None
    scaled = deadline(float(base))
    item.add_marker(pytest.mark.timeout(scaled, *args, **kwargs), append=False)
    return scaled
