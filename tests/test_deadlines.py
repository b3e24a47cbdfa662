"""The suite's deadlines (tests/deadlines.py): a quiet machine's time times the slowdown,
SWARM_TEST_SLOWDOWN or the load average over the cores; each test's pytest-timeout scaled
the same way."""

from __future__ import annotations

import types

import deadlines
import pytest


@pytest.fixture
def load(monkeypatch) -> list[float]:
    """A fake 1-minute load average on 2 cores, and no SWARM_TEST_SLOWDOWN."""
    now = [0.0]
    monkeypatch.delenv(deadlines.ENV, raising=False)
    monkeypatch.setattr(deadlines.os, "getloadavg", lambda: (now[0], 0.0, 0.0))
    monkeypatch.setattr(deadlines.os, "cpu_count", lambda: 2)
    return now


@pytest.mark.parametrize("avg, factor", [(0.0, 1.0), (1.9, 1.0), (5.0, 2.5), (12.0, 6.0),
                                         (50.0, deadlines.MAX_SLOWDOWN)])
def test_the_measured_slowdown_is_the_load_per_core(load, avg: float, factor: float) -> None:
    load[0] = avg
    assert deadlines.slowdown() == factor
    assert deadlines.deadline(60) == 60 * factor


def test_the_environment_says_the_slowdown(load, monkeypatch) -> None:
    load[0] = 50.0
    monkeypatch.setenv(deadlines.ENV, "25")
    assert deadlines.slowdown() == 25.0 and deadlines.deadline(2) == 50.0


@pytest.mark.parametrize("text", ["0.5", "0", "-3", "x", "nan", "inf"])
def test_a_bad_slowdown_in_the_environment_is_refused(monkeypatch, text: str) -> None:
    monkeypatch.setenv(deadlines.ENV, text)
    with pytest.raises(ValueError, match=f"{deadlines.ENV}: expected a number >= 1, got"):
        deadlines.slowdown()


def test_wait_for_returns_what_came_and_names_what_did_not(load) -> None:
    seen = iter([None, 0, "here"])
    assert deadlines.wait_for(lambda: next(seen), 60, "a value", step=0.001) == "here"
    with pytest.raises(AssertionError, match="timed out after 0 s waiting for nothing"):
        deadlines.wait_for(lambda: None, 0.01, "nothing", step=0.001)


class _Item:
    """What scale_timeout reads of a test item: its closest timeout mark and the config."""

    def __init__(self, marker=None, ini: str = "300") -> None:
        self.marks = [marker] if marker else []
        self.config = types.SimpleNamespace(_env_timeout=float(ini) if ini else None,
                                            getini=lambda name: ini)

    def get_closest_marker(self, name: str):
        return next((m for m in self.marks if m.name == name), None)

    def add_marker(self, marker, append: bool = True) -> None:
        mark = getattr(marker, "mark", marker)
        self.marks.insert(len(self.marks) if append else 0, mark)


@pytest.mark.parametrize("marker, ini, expected", [
    (None, "300", 900.0),  # the ini's (pyproject.toml) 300 s
    (pytest.mark.timeout(240).mark, "300", 720.0),  # the test's own mark
    (pytest.mark.timeout(timeout=60, method="thread").mark, "300", 180.0),
    (None, "", None),  # no timeout at all: none added
    (pytest.mark.timeout(0).mark, "300", None),  # timeout off for this test
])
def test_each_test_s_timeout_is_scaled(load, marker, ini: str, expected) -> None:
    load[0] = 6.0  # 3 times slower
    item = _Item(marker, ini)
    assert deadlines.scale_timeout(item) == expected
    closest = item.get_closest_marker("timeout")
    if expected is None:
        assert closest is marker
    else:
        assert closest.args == (expected,)
        assert closest.kwargs == {k: v for k, v in (marker.kwargs if marker else {}).items()
                                  if k != "timeout"}


def test_the_running_test_s_timeout_was_scaled(request) -> None:
    """This test's own: the ini's 300 s, times the slowdown when it started (at least 1)."""
    closest = request.node.get_closest_marker("timeout")
    assert closest is not None and closest.args[0] >= 300
