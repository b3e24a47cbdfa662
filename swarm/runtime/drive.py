"""How a role runs inside its own process: lockstep (advance as messages allow) or realtime
(on the wall clock). Both loops only move messages between the bus and the role objects."""

from __future__ import annotations

import time
from typing import Any, Callable, Protocol

from swarm.errors import Diverged
from swarm.runtime.node import POLL, Node, Stop
from swarm.wire import codec, keys
from swarm.wire.codec import encode
from swarm.wire.protocol import FLUSH_GRACE


class Role(Protocol):
    """What every role is to the runtime (world, agent, monitor, recorder, viewer): an inbox
    its bus fills, what it does with each message, a step that advances it as far as its
    messages allow, when it is done, and what it reports at its end."""

    inbox: Any

    @property
    def done(self) -> bool: ...

    def handle(self, key: str, payload: Any) -> None: ...

    def progress(self) -> bool:
        """Advance as far as the messages so far allow; True if it moved (a consumer: True
        if it has more to do before its next message)."""

    def stats(self) -> dict:
        """What it reports at its end (its 'done' report, its part of summary.json)."""


def handle_items(role: Role, items: list) -> None:
    for item in items:
        dispatch(role, item)


def dispatch(role: Role, item: tuple) -> None:
    """One inbox item to the role: data to handle(), liveliness events to presence()."""
    key, payload = item
    if isinstance(payload, str):
        presence(role, key, payload)
    else:  # bytes over Zenoh, a Message over the in-memory bus
        role.handle(key, payload)


def drain(role: Role, item: tuple | None) -> bool:
    """Dispatch ``item`` and everything already waiting behind it; True if there was any."""
    got = item is not None
    while item is not None:
        dispatch(role, item)
        item = role.inbox.get_nowait()
    return got


def presence(role: Role, key: str, what: str) -> None:
    """A liveliness event ('put' / 'delete' of a token) for roles that watch their peers."""
    on = getattr(role, "presence", None)
    if on is not None:
        on(key, what)


#: Seconds between two looks at the control inbox in the lockstep loop (a few microseconds
#: each, on a loop that turns several times per tick).
CONTROL_PERIOD = 0.005


#: The longest [s] a waiting lockstep role lets pass between two of its copies: from
#: resend_after, each wait doubles up to this (a long wait is a slow peer, not a loss).
RESEND_CAP = 0.05


def lockstep(node: Node, role: Role, stall_timeout: float, waiting: Any = None,
             resend_after: float = 0.0, clock: Callable[[], float] = time.monotonic) -> None:
    """Advance the role until done; raise TimeoutError if it does not move for stall_timeout
    s (a lost process or message), naming what it waits for.

    progress() advances as far as the messages allow, so after it only a new message can move
    the role: the loop then blocks for one (get() returns at once if one is waiting), and
    progress() runs once per batch of messages.

    With ``resend_after`` > 0, a role that has not moved for that long sends its last
    messages again (``role.resend()``, if it has one), then again after twice as long, and so
    on up to RESEND_CAP (or resend_after, if longer), counted from its last move. Over TCP, a
    lost segment with nothing behind it waits for a retransmission timeout, and a copy
    behind it has it sent again on the copy's acknowledgement instead (network.resend_after,
    docs/network.md). Receivers take a copy for what it is. Only the role's own progress
    counts as moving: a message that moves nothing, a copy of a peer's, resets neither the
    copies' wait nor the stall timeout."""
    get = role.inbox.get
    now = last = next_poll = clock()
    resend = getattr(role, "resend", None) if resend_after > 0 else None
    gap = resend_after
    due = now + gap  # the next copy
    while True:
        if role.progress():  # (what it sent, it sent now: the copies count from here)
            now = clock()
            last, gap = now, resend_after
            due = now + gap
        if role.done:
            return
        drain(role, get(timeout=POLL if resend is None else min(POLL, max(0.0, due - now))))
        now = clock()
        if now >= next_poll:  # not on every message: a stop may wait CONTROL_PERIOD more
            node.poll_control()
            next_poll = now + CONTROL_PERIOD
        if resend is not None and now >= due:
            resend()
            gap = max(resend_after, min(2 * gap, RESEND_CAP))
            due = now + gap
        if now - last > stall_timeout:
            what = waiting() if waiting else "its inputs"
            raise TimeoutError(f"stalled for {stall_timeout:g} s waiting for {what}")


def linger(node: Node, role: Role) -> None:
    """After a role's 'done' report: stay until the stop, taking what still comes. Closing the
    session now could lose what the process sent last: Zenoh may still queue it, or TCP
    retransmit it (a lost segment), and a socket closed with unread data behind it is reset,
    its unsent data dropped. A lockstep agent that left after its last command was then taken
    for gone before that command arrived; an agent, like the world, never leaves first. A
    stop that came already ends it at once (Node.poll_control)."""
    try:
        while True:
            node.poll_control()
            drain(role, role.inbox.get(timeout=POLL))
    except Stop:
        pass


class RunClock:
    """Run time in realtime mode: seconds since the start epoch the coordinator announced
    (t0, a time.time() value so that processes on several machines agree if their clocks do),
    read on the monotonic clock."""

    def __init__(self, t0: float):
        self.origin = time.monotonic() + (t0 - time.time())

    def now(self) -> float:
        return time.monotonic() - self.origin

    def wait_until(self, node: Node, role: Role, t: float, wake_on_message: bool = False
                   ) -> None:
        """Serve the role's inbox until run time t (messages are handled as they come); with
        wake_on_message, return as soon as a message was handled."""
        while True:
            left = t - self.now()
            # When late, still take what has arrived: a late world must apply fresh commands.
            item = role.inbox.get(timeout=min(left, POLL)) if left > 0 else \
                role.inbox.get_nowait()
            got = drain(role, item)
            node.poll_control()
            if left <= 0 or (got and wake_on_message):
                break


def consume(node: Node, role: Role, on_turn: Any = None) -> str | None:
    """A frame consumer's loop (monitor, recorder, viewer): take its messages and progress
    until done. A stop (a failure elsewhere, an interrupt) is not the end of what the world
    computed: it flushes its frames, then its 'end', which the consumer takes for FLUSH_GRACE
    more. ``on_turn`` runs once per turn (the monitor's live view). Returns why it was
    stopped, or None."""
    busy = False
    try:
        while not role.done:
            drain(role, role.inbox.get_nowait() if busy else role.inbox.get(timeout=POLL))
            busy = role.progress()
            node.poll_control()
            if on_turn is not None:
                on_turn()
        return None
    except Stop as why:
        deadline = time.monotonic() + FLUSH_GRACE
        while not role.done and time.monotonic() < deadline:
            drain(role, role.inbox.get(timeout=POLL))
            role.progress()
        return str(why)


class Acks:
    """A frame consumer's acknowledgements in lockstep (swarm.wire.protocol.frame_window): the
    world runs at most a window ahead of the last tick acked. ``on`` False (realtime, where
    the world never waits, or in process, where one scheduler runs every role): none."""

    def __init__(self, bus: Any, run_id: str, role: str, on: bool):
        self.put = bus.publisher(keys.ack(run_id, role)) if on else None
        self.sent = 0

    def __call__(self, tick: int) -> None:
        """The consumer has taken the frames of ticks 0 .. tick - 1."""
        if self.put is not None and tick > self.sent:
            self.put(encode(codec.ack(tick)))
            self.sent = tick


def together(roles: list, on_diverged: Any = None, check: Any = None) -> None:
    """Every role in this one thread (the in-process engine, over the memory bus): hand each
    its messages and let it advance, in turn, until none can move. A role whose progress
    raises Diverged (the world's) goes to ``on_diverged(role, exc)`` and advances no more.
    ``check()`` runs before each round, between two roles' turns, never inside one (a role
    may check inside its own turn, as a user's law awaited does): what it raises
    (swarm.engines.interrupts.Signals.check) ends the loop there."""
    active = list(roles)
    moved = True
    while moved:
        if check is not None:
            check()
        moved = False
        for role in active:
            get = role.inbox.get_nowait
            while (item := get()) is not None:
                dispatch(role, item)
                moved = True
            try:
                moved = role.progress() or moved
            except Diverged as exc:
                if on_diverged is None:
                    raise
                on_diverged(role, exc)
                active.remove(role)
                moved = True
                break
