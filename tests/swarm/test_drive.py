"""The lockstep loop of a process (swarm.runtime.drive.lockstep) on a scripted role and inbox."""

from __future__ import annotations

from collections import deque

import pytest

from swarm.runtime import drive


class ScriptedInbox:
    """Items in batches: get() hands out the next batch's first item (the rest of the batch
    is what get_nowait() finds behind it), like messages that arrived together."""

    def __init__(self, batches: list[list[tuple[str, bytes]]]):
        self.batches = deque(deque(b) for b in batches)
        self.gets = 0

    def get(self, timeout=None):
        self.gets += 1
        while self.batches and not self.batches[0]:
            self.batches.popleft()
        return self.batches[0].popleft() if self.batches else None

    def get_nowait(self):
        return self.batches[0].popleft() if self.batches and self.batches[0] else None


class CountingRole:
    """Advances one tick per message handled, as far as the messages allow."""

    def __init__(self, inbox: ScriptedInbox, ticks: int):
        self.inbox, self.ticks = inbox, ticks
        self.received = 0
        self.k = 0
        self.progress_calls = 0

    @property
    def done(self) -> bool:
        return self.k >= self.ticks

    def handle(self, key: str, payload: bytes) -> None:
        self.received += 1

    def progress(self) -> bool:
        self.progress_calls += 1
        moved = self.k < self.received
        self.k = max(self.k, min(self.received, self.ticks))
        return moved


class QuietNode:
    polls = 0

    def poll_control(self) -> None:
        self.polls += 1


def test_progress_runs_once_per_batch_of_messages_and_the_loop_ends_when_done():
    inbox = ScriptedInbox([[("k", b"1")], [("k", b"2"), ("k", b"3")], [("k", b"4")]])
    role = CountingRole(inbox, ticks=4)
    drive.lockstep(QuietNode(), role, stall_timeout=5.0)
    assert role.done and role.received == 4
    # once before the first message, then once after each of the three batches
    assert role.progress_calls == 4
    assert inbox.gets == 3  # no wait after the last tick


def test_a_role_that_gets_nothing_stalls_with_what_it_waits_for():
    role = CountingRole(ScriptedInbox([]), ticks=1)
    with pytest.raises(TimeoutError, match="waiting for the test's message"):
        drive.lockstep(QuietNode(), role, stall_timeout=0.0,
                       waiting=lambda: "the test's message")


class ResendingRole(CountingRole):
    """Its resend() stands for the copy that gets a lost message through: the message then
    arrives (a batch of one in the inbox)."""

    def __init__(self, inbox: ScriptedInbox, ticks: int):
        super().__init__(inbox, ticks)
        self.resends = 0

    def resend(self) -> None:
        self.resends += 1
        self.inbox.batches.append(deque([("k", b"copy")]))


class TimedInbox(ScriptedInbox):
    """Records the timeout of every get()."""

    def __init__(self, batches):
        super().__init__(batches)
        self.timeouts: list[float | None] = []

    def get(self, timeout=None):
        self.timeouts.append(timeout)
        return super().get(timeout)


def test_a_role_that_waited_resend_after_sends_its_last_messages_again():
    inbox = TimedInbox([])
    role = ResendingRole(inbox, ticks=3)
    drive.lockstep(QuietNode(), role, stall_timeout=60.0, resend_after=0.001)
    assert role.done and role.resends == 3
    assert all(t is not None and t <= 0.001 for t in inbox.timeouts)  # it wakes to resend


def test_without_resend_after_a_waiting_role_never_resends():
    role = ResendingRole(ScriptedInbox([]), ticks=1)
    with pytest.raises(TimeoutError):
        drive.lockstep(QuietNode(), role, stall_timeout=0.0)
    assert role.resends == 0
