"""Fixtures shared across the suite's folders."""

from __future__ import annotations

import dataclasses
import os
import struct
from typing import Any, Callable

import deadlines
import numpy as np
import pytest


@pytest.fixture(scope="session")
def fast() -> Any:
    """The C backend (swarm._fast), which `pip install -e .` compiles where a C compiler is.
    Where it is not built, the tests that need it skip, saying why; with SWARM_REQUIRE_C=1 (as
    .ci/run sets: every machine of this project's kind has gcc) its absence fails them."""
    try:
        from swarm import _fast
    except ImportError:
        why = ("swarm._fast is not built: pip install -e . compiles swarm/_fast.c and needs a "
               "C compiler (gcc) and the Python headers")
        if os.environ.get("SWARM_REQUIRE_C") == "1":
            pytest.fail(why)
        pytest.skip(why)
    return _fast


@pytest.fixture(autouse=True)
def _signal_handlers_kept() -> Any:
    """A test leaves SIGINT and SIGTERM as it found them: a process that ignores SIGINT passes
    that on to every process it starts later, so a later test's Ctrl-C would reach nothing
    (with two xdist workers, any test may come later). A test that changed them fails, and
    they are put back."""
    import signal

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    changed = [sig.name for sig, handler in before.items() if signal.getsignal(sig) != handler]
    for sig, handler in before.items():
        signal.signal(sig, handler)
    assert not changed, f"the test left its own handler for {', '.join(changed)}"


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


@pytest.fixture(scope="session")
def c_backend(fast: Any) -> Any:
    """The C module, bound in place of the references (swarm.native.ENABLED): a test that
    compares the bound functions with their references, or counts what C hands back, needs the
    C functions to be the ones bound. SWARM_PURE_PYTHON=1 switches them off on purpose."""
    from swarm import native

    if not native.ENABLED:
        pytest.skip("SWARM_PURE_PYTHON=1: the C backend is switched off")
    return fast


def _values(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return ("floats" if x.dtype == np.float64 else x.dtype.str, x.shape, x.tobytes())
    if type(x) is list and all(type(y) is float for y in x):
        # what the C backend returns where its reference returns a float64 vector
        return ("floats", (len(x),), struct.pack(f"<{len(x)}d", *x))
    if isinstance(x, float):  # float and numpy's float64
        return ("float", struct.pack("<d", x))
    if type(x) in (list, tuple):
        return (type(x).__name__, [_values(y) for y in x])
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return (type(x).__name__, [(f.name, _values(getattr(x, f.name)))
                                   for f in dataclasses.fields(x)])
    return (type(x).__name__, x)


@pytest.fixture(scope="session")
def values() -> Callable[[Any], Any]:
    """values(x): what the backend contract holds equal, comparable with ==: every float as its
    8 bytes (-0.0 is not 0.0, a NaN is its bits), a float64 array and a list of floats of the
    same values alike (the C results are lists where the references give arrays), any other
    array by dtype, shape and bytes, ints as ints (1 is not 1.0), tuples, lists and messages
    (dataclasses) field by field."""
    return _values


def _desired_velocities(formation: Any, t: Any) -> np.ndarray:
    """v*_i(t) for every agent of a swarm.reference.Formation: the leader's reference velocity
    plus nu*_i along the tree, shape t.shape + (N, 3)."""
    v = [formation.leader.velocity(t)]
    for i in range(1, formation.n):
        v.append(v[formation.parent[i]] + formation.edge_velocity(i, t))
    return np.stack(v, axis=-2)


@pytest.fixture(scope="session")
def desired_velocities() -> Callable[[Any, Any], np.ndarray]:
    """desired_velocities(formation, t): the desired velocities of a formation's agents (what
    Formation.desired_positions is to positions; only tests need them)."""
    return _desired_velocities


#: Examples per property-based test in the fast tier (`python -m pytest -m "not slow"`); the
#: whole suite runs each with the number its test asks for.
FAST_EXAMPLES = 10

def pytest_configure(config: pytest.Config) -> None:
    _sigint_reaches_children()
    _rerun_analytics_off(config)
    try:
        deadlines.slowdown()
    except ValueError as err:
        raise pytest.UsageError(str(err)) from None


def pytest_report_header(config: pytest.Config) -> str:
    how = (f"{deadlines.ENV}" if os.environ.get(deadlines.ENV, "").strip()
           else "load average / cores, now")
    return f"swarm: deadlines x{deadlines.slowdown():.2f} ({how}; tests/deadlines.py)"


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item) -> Any:
    """Each test's pytest-timeout is a time on a quiet machine: scaled by the slowdown when
    the test starts, like every deadline of the suite (before pytest-timeout reads it)."""
    deadlines.scale_timeout(item)
    yield


def _sigint_reaches_children() -> None:
    """Tests interrupt the processes they start with SIGINT, as Ctrl-C would. A shell starts a
    background job (``python -m pytest &``, a CI runner's) with SIGINT ignored, and an ignored
    signal stays ignored across exec, so every child would ignore it too. The suite's own
    process takes SIGINT back (Python's usual handler); its children then start with the
    default, which exec leaves to the child."""
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _rerun_analytics_off(config: pytest.Config) -> None:
    """Rerun's viewer sends anonymous usage reports unless told not to; every Rerun process the
    suite starts (directly or through swarm) reads its setting from XDG_CONFIG_HOME, so the
    session gets a config folder of its own with them off (nothing leaves loopback)."""
    import importlib.util
    import shutil
    import tempfile

    if importlib.util.find_spec("rerun_cli") is None or "XDG_CONFIG_HOME_SWARM_TESTS" in os.environ:
        return
    from pathlib import Path

    from rerun_env import analytics_off  # tests/rerun_env.py

    folder = Path(tempfile.mkdtemp(prefix="swarm-tests-xdg-"))
    env = analytics_off(folder)
    os.environ["XDG_CONFIG_HOME"] = env["XDG_CONFIG_HOME"]
    os.environ["XDG_CONFIG_HOME_SWARM_TESTS"] = str(folder)  # one folder for the whole session
    config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """In the fast tier, run every property-based test with at most FAST_EXAMPLES examples."""
    if (config.option.markexpr or "").strip() != "not slow":
        return
    from hypothesis import settings

    for item in items:
        test = getattr(item, "obj", None)
        current = getattr(test, "_hypothesis_internal_use_settings", None)
        if current is not None and current.max_examples > FAST_EXAMPLES:
            # (hypothesis refuses a second @settings; the attribute is where it keeps them)
            test._hypothesis_internal_use_settings = settings(current,
                                                              max_examples=FAST_EXAMPLES)
