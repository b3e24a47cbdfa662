"""How a role runs inside its own process: lockstep (advance as messages allow) or realtime
(on the wall clock). Both loops only move messages between the bus and the role objects."""

from __future__ import annotations

import time
from typing import Any, Protocol

from swarm.runtime.node import POLL, Node


class Role(Protocol):
    inbox: Any

    @property
    def done(self) -> bool: ...

    def handle(self, key: str, payload: bytes) -> None: ...

    def progress(self) -> bool: ...


def handle_items(role: Role, items: list) -> None:
    for item in items:
        dispatch(role, item)


def dispatch(role: Role, item: tuple) -> None:
    """One inbox item to the role: data to handle(), liveliness events to presence()."""
    key, payload = item
    if isinstance(payload, bytes):
        role.handle(key, payload)
    else:
        presence(role, key, payload)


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


def lockstep(node: Node, role: Role, stall_timeout: float, waiting: Any = None) -> None:
    """Advance the role until done; raise TimeoutError if nothing moves for stall_timeout s
    (a lost process or message), naming what it waits for.

    progress() advances as far as the messages allow, so after it only a new message can move
    the role: the loop then blocks for one (get() returns at once if one is waiting), and
    progress() runs once per batch of messages."""
    get = role.inbox.get
    monotonic = time.monotonic
    last = monotonic()
    next_poll = last
    while True:
        moved = role.progress()
        if role.done:
            return
        moved = drain(role, get(timeout=POLL)) or moved
        now = monotonic()
        if now >= next_poll:  # not on every message: a stop may wait CONTROL_PERIOD more
            node.poll_control()
            next_poll = now + CONTROL_PERIOD
        if moved:
            last = now
        elif now - last > stall_timeout:
            what = waiting() if waiting else "its inputs"
            raise TimeoutError(f"stalled for {stall_timeout:g} s waiting for {what}")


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
