"""children.check_exits: a child's done report and its exit travel apart, so a clean exit
seen before its report is not a failure unless the report stays away for LOST_GRACE."""

from __future__ import annotations

import types

import pytest

from swarm.engines import interrupts
from swarm.engines.processes import children
from swarm.engines.processes.children import Child


class _Proc:
    pid = 4242

    def __init__(self, code: int | None):
        self.returncode = code

    def poll(self) -> int | None:
        return self.returncode


@pytest.fixture
def clock(monkeypatch) -> list[float]:
    now = [100.0]
    monkeypatch.setattr(children, "time", types.SimpleNamespace(monotonic=lambda: now[0]))
    return now


def _events(*_args, **_kw) -> None:
    pass


def test_report_after_the_exit_is_not_a_failure(clock) -> None:
    c = Child("recorder", 0, _Proc(0))
    assert children.check_exits([c], _events) == []  # exited, report still on its way
    clock[0] += 0.5
    c.done = {"frames": 10}  # ... and here it is
    clock[0] += 10
    assert children.check_exits([c], _events) == []


def test_a_clean_exit_without_report_fails_after_the_grace(clock) -> None:
    c = Child("recorder", 0, _Proc(0))
    assert children.check_exits([c], _events) == []
    clock[0] += children.LOST_GRACE / 2
    assert children.check_exits([c], _events) == []
    clock[0] += children.LOST_GRACE
    assert children.check_exits([c], _events) == [c]
    assert "exited with code 0 without reporting" in children.describe(c)
    assert children.check_exits([c], _events) == []  # reported once


def test_a_failed_exit_waits_for_its_error_report_which_is_the_cause(clock) -> None:
    """A child that fails reports why, then exits 1; the report may come after the exit."""
    c = Child("agent", 3, _Proc(1))
    assert children.check_exits([c], _events) == []
    c.error = {"role": "agent", "id": 3, "type": "RunFailure", "traceback": "",
               "message": "agent 3's law (x.py:law) raised ZeroDivisionError at tick 9: boom"}
    assert children.check_exits([c], _events) == [c]
    assert children.describe(c) == c.error["message"]


def test_a_failed_exit_without_report_fails_after_the_grace(clock) -> None:
    c = Child("agent", 3, _Proc(1))
    assert children.check_exits([c], _events) == []
    clock[0] += children.LOST_GRACE * 1.5
    assert children.check_exits([c], _events) == [c]
    assert "exited with code 1" in children.describe(c)


def test_a_signal_death_is_a_failure_at_once(clock) -> None:
    c = Child("agent", 3, _Proc(-9))
    assert children.check_exits([c], _events) == [c]
    assert "was killed by SIGKILL" in children.describe(c)


def test_an_agent_that_died_in_its_law_is_named_with_its_tick(clock, tmp_path) -> None:
    """The agent's mark (swarm.law.Mark) says it was inside its law at tick 17 when its
    process ended: the law ended it (os._exit, a crash), whatever the exit code."""
    from swarm.law import Mark

    mark = Mark(tmp_path / "agent-2", create=True)
    mark.enter(17)
    c = Child("agent", 2, _Proc(0), mark=mark, law="/nowhere/mine.py:law")
    assert children.check_exits([c], _events) == [c]  # at once: no grace for a report
    assert children.describe(c) == ("agent 2's law (/nowhere/mine.py:law) ended its "
                                       "process at tick 17: exited with code 0")
    mark.close()


def test_a_law_call_past_the_limit_is_named(tmp_path) -> None:
    from swarm.law import Mark

    mark = Mark(tmp_path / "agent-2", create=True)

    class Running(_Proc):
        def poll(self) -> None:
            return None

    c = Child("agent", 2, Running(None), mark=mark, law="/nowhere/mine.py:law")
    assert children.slow_law([c], 1e9) == ""
    mark.enter(5)
    assert children.slow_law([c], 1e9) == ""
    assert children.slow_law([c], 0.0) == ("agent 2's law (/nowhere/mine.py:law) did not "
                                              "return within 0 s at tick 5")
    mark.close()


def test_a_signal_is_only_noted_and_acted_on_where_the_supervisor_checks() -> None:
    """The handler never raises (an exception from it could land in a write of summary.json);
    the run's loops call check(), which raises Interrupted with the first signal's number."""
    import signal

    signals = interrupts.Signals()
    signals.check()  # nothing came: nothing happens
    signals(signal.SIGINT, None)
    signals(signal.SIGTERM, None)
    assert signals.got == [signal.SIGINT, signal.SIGTERM]
    with pytest.raises(interrupts.Interrupted) as got:
        signals.check()
    assert got.value.signum == signal.SIGINT and str(got.value) == "SIGINT"
