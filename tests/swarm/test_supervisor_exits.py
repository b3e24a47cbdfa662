"""supervisor._check_exits: a child's done report and its exit travel apart, so a clean exit
seen before its report is not a failure unless the report stays away for LOST_GRACE."""

from __future__ import annotations

import types

import pytest

from swarm.engines.processes import supervisor
from swarm.engines.processes.supervisor import Child


class _Proc:
    pid = 4242

    def __init__(self, code: int | None):
        self.returncode = code

    def poll(self) -> int | None:
        return self.returncode


@pytest.fixture
def clock(monkeypatch) -> list[float]:
    now = [100.0]
    monkeypatch.setattr(supervisor, "time", types.SimpleNamespace(monotonic=lambda: now[0]))
    return now


def _events(*_args, **_kw) -> None:
    pass


def test_report_after_the_exit_is_not_a_failure(clock) -> None:
    c = Child("recorder", 0, _Proc(0))
    assert supervisor._check_exits([c], _events) == []  # exited, report still on its way
    clock[0] += 0.5
    c.done = {"frames": 10}  # ... and here it is
    clock[0] += 10
    assert supervisor._check_exits([c], _events) == []


def test_a_clean_exit_without_report_fails_after_the_grace(clock) -> None:
    c = Child("recorder", 0, _Proc(0))
    assert supervisor._check_exits([c], _events) == []
    clock[0] += supervisor.LOST_GRACE / 2
    assert supervisor._check_exits([c], _events) == []
    clock[0] += supervisor.LOST_GRACE
    assert supervisor._check_exits([c], _events) == [c]
    assert "exited with code 0 without reporting" in supervisor._describe(c)
    assert supervisor._check_exits([c], _events) == []  # reported once


def test_a_failed_exit_is_a_failure_at_once(clock) -> None:
    c = Child("agent", 3, _Proc(1))
    assert supervisor._check_exits([c], _events) == [c]
    assert "exited with code 1" in supervisor._describe(c)


def test_a_signal_is_only_noted_and_acted_on_where_the_supervisor_checks() -> None:
    """The handler never raises (an exception from it could land in a write of summary.json);
    the run's loops call check(), which raises Interrupted with the first signal's number."""
    import signal

    signals = supervisor.Signals()
    signals.check()  # nothing came: nothing happens
    signals(signal.SIGINT, None)
    signals(signal.SIGTERM, None)
    assert signals.got == [signal.SIGINT, signal.SIGTERM]
    with pytest.raises(supervisor.Interrupted) as got:
        signals.check()
    assert got.value.signum == signal.SIGINT and str(got.value) == "SIGINT"
