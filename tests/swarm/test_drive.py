"""The lockstep loop of a process (swarm.runtime.drive.lockstep) on a scripted role and inbox."""

from __future__ import annotations

from collections import deque
from types import SimpleNamespace

import pytest

from agents.process import HOSTING as AGENTS
from swarm.runtime import drive
from swarm.runtime.node import Stop
from world.process import HOSTING as WORLD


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
    """Records when (on ``clock``) it was asked to send its last messages again."""

    def __init__(self, inbox, ticks: int, clock):
        super().__init__(inbox, ticks)
        self.clock = clock
        self.resent: list[float] = []

    def resend(self) -> None:
        self.resent.append(round(self.clock(), 9))


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class WaitingInbox(ScriptedInbox):
    """get(timeout) with nothing scripted waits the whole timeout on the fake clock; with
    ``copies``, a peer's copy arrives at each get instead, 1 ms later (it moves nothing)."""

    def __init__(self, clock: FakeClock, batches=(), copies: bool = False):
        super().__init__(list(batches))
        self.clock, self.copies = clock, copies

    def get(self, timeout=None):
        assert self.gets < 10_000, "the loop never ended"  # (a failure, not a hang)
        item = super().get(timeout)
        if item is not None:
            return item
        if self.copies:
            self.clock.t += 0.001
            return ("k", b"copy")
        self.clock.t += timeout
        return None


class CopyIgnoringRole(ResendingRole):
    def handle(self, key: str, payload: bytes) -> None:
        if payload != b"copy":
            self.received += 1


def test_a_waiting_role_resends_after_resend_after_then_twice_as_long_each_time():
    clock = FakeClock()
    role = ResendingRole(WaitingInbox(clock), ticks=1, clock=clock)
    with pytest.raises(TimeoutError):
        drive.lockstep(QuietNode(), role, stall_timeout=0.2, resend_after=0.001, clock=clock)
    # 1, 2, 4 ... ms apart, then at most RESEND_CAP: a long wait is not a loss
    assert role.resent == [0.001, 0.003, 0.007, 0.015, 0.031, 0.063, 0.113, 0.163, 0.213]


def test_a_role_that_moves_waits_resend_after_again_and_copies_are_not_moves():
    clock = FakeClock()
    inbox = WaitingInbox(clock, copies=True)
    role = CopyIgnoringRole(inbox, ticks=2, clock=clock)
    with pytest.raises(TimeoutError):  # copies arrive all the time: still a stall
        drive.lockstep(QuietNode(), role, stall_timeout=0.05, resend_after=0.004, clock=clock)
    assert role.resent[:3] == [0.004, 0.012, 0.028] and role.k == 0
    assert 0.05 < clock.t <= 0.052  # named at the stall timeout, not reset by the copies
    clock = FakeClock()
    inbox = WaitingInbox(clock)
    role = ResendingRole(inbox, ticks=2, clock=clock)
    wait = inbox.get

    def get(timeout=None):  # the first message, at the first get from 6 ms on: it moves
        if clock.t >= 0.006 and role.received == 0:
            return ("k", b"1")
        return wait(timeout)
    inbox.get = get
    with pytest.raises(TimeoutError):
        drive.lockstep(QuietNode(), role, stall_timeout=0.05, resend_after=0.004, clock=clock)
    # 4, 12 ms; moved at 12 ms: 4 ms later, then 8
    assert role.k == 1 and role.resent[:4] == [0.004, 0.012, 0.016, 0.024]


def test_without_resend_after_a_waiting_role_never_resends():
    clock = FakeClock()
    role = ResendingRole(WaitingInbox(clock), ticks=1, clock=clock)
    with pytest.raises(TimeoutError):
        drive.lockstep(QuietNode(), role, stall_timeout=0.2, clock=clock)
    assert role.resent == []


class SlowRole(CopyIgnoringRole):
    """Its progress takes 3 ms (of the fake clock): what it sends goes out at its end."""

    def progress(self) -> bool:
        moved = super().progress()
        if moved:
            self.clock.t += 0.003
        return moved


def test_the_copies_count_from_the_end_of_the_move_that_sent_the_messages():
    clock = FakeClock()
    inbox = WaitingInbox(clock, batches=[[("k", b"1")], [("k", b"copy")]])
    role = SlowRole(inbox, ticks=2, clock=clock)
    with pytest.raises(TimeoutError):
        drive.lockstep(QuietNode(), role, stall_timeout=0.02, resend_after=0.001, clock=clock)
    # it moved from 0 to 3 ms, a peer's copy came at once: its own 1 ms after, then 2 more
    assert role.resent[:2] == [0.004, 0.006]


def test_a_resend_after_longer_than_the_cap_keeps_its_own_pace():
    clock = FakeClock()
    role = ResendingRole(WaitingInbox(clock), ticks=1, clock=clock)
    with pytest.raises(TimeoutError):
        drive.lockstep(QuietNode(), role, stall_timeout=0.7, resend_after=0.2, clock=clock)
    assert role.resent == [0.2, 0.4, 0.6]  # (then the stall, at 0.75 s)


class StopAfter(QuietNode):
    """A node whose stop message comes at its ``n``-th look at the control inbox."""

    def __init__(self, n: int):
        self.n = n

    def poll_control(self) -> None:
        super().poll_control()
        if self.polls >= self.n:
            raise Stop("end of run")


@pytest.mark.parametrize("hosting", [AGENTS, WORLD], ids=["agent", "world"])
def test_a_done_process_stays_until_the_stop_and_takes_what_still_comes(hosting) -> None:
    """After its 'done' report a process closes its session only at the stop: a lockstep
    agent that left after its last command had it lost on a lossy link (its socket reset
    while TCP still retransmitted it) and the world took it for gone."""
    inbox = ScriptedInbox([[("k", b"late copy")], [], [("k", b"another")]])
    role = CountingRole(inbox, ticks=0)  # done from the start
    node = StopAfter(4)
    hosting.linger(SimpleNamespace(node=node, realtime=False), role)
    assert node.polls == 4 and role.received == 2 and inbox.gets >= 3


def test_a_stop_that_came_already_ends_the_lingering_at_once() -> None:
    """A realtime agent's run ends at the stop: lingering after it waited for a second one,
    and every agent of every realtime run was ended by SIGTERM after the grace. A Node stays
    stopped once a stop came."""
    from pathlib import Path

    from swarm import config
    from swarm.bus.memory import MemoryBus, MemoryNetwork
    from swarm.runtime.node import Node
    from swarm.wire import keys
    from swarm.wire.codec import encode
    from swarm.wire.messages import Control

    cfg = config.load(Path(__file__).resolve().parents[2] / "configs" / "paper.toml")
    net = MemoryNetwork(objects=False)
    node = Node(MemoryBus(net), "r", "agent", 2, cfg)
    MemoryBus(net).publisher(keys.control("r"))(encode(Control("stop", "end of run")))
    with pytest.raises(Stop, match="end of run"):
        node.poll_control()  # (where a realtime agent's run ends)
    inbox = ScriptedInbox([[("k", b"late")]])
    drive.linger(node, CountingRole(inbox, ticks=0))
    assert inbox.gets == 0 and node.stopped == "end of run"
    with pytest.raises(Stop, match="end of run"):
        node.poll_control()
