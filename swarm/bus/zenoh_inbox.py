"""The inbox of a Zenoh bus (swarm.bus.zenoh_bus): one FIFO that the pump threads of one or
more subscriptions feed, read by the role's thread with a timed get that returns within its
timeout whatever CPython 3.11's queue and the signals do meanwhile."""

from __future__ import annotations

import queue
import signal
from typing import Any

from swarm.bus import Inbox
from swarm.native import accelerated


class _Closed:
    """Sentinel put into an inbox when its bus closes, so that a blocked get() wakes up."""


CLOSED = _Closed()


class ZenohInbox(Inbox):
    """One FIFO (a ``queue.SimpleQueue``) that pump threads of one or more subscriptions feed.

    ``SimpleQueue`` because it is the cheapest thread-safe FIFO with a blocking, timed get()
    (implemented in C, re-entrant, unbounded: a pump never blocks on it)."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._put = self._q.put

    def get(self, timeout: float | None = None) -> tuple[str, bytes | str] | None:
        """The next item, waiting up to ``timeout`` seconds (None: forever); None on timeout,
        and None at once after the bus that made this inbox was closed and it ran dry.

        A timed wait starts with a get_nowait() when the queue looks empty. CPython 3.11's
        ``SimpleQueue.get(timeout=t)`` (seen with 3.11.7; CPython's main branch has rewritten
        it since) can otherwise wait until the next put instead of t: when it finds its lock
        free (an item was put while no one waited, and taken without waiting) it takes the
        lock, recomputes what is left of t, and if that is already below -1 us (a tiny t, or
        the thread preempted in between) it waits with a negative timeout, which means
        forever. A realtime world waiting out the last microseconds of a tick hung there for
        good (reproduced, see tests/bus/test_inbox_timeout.py). A get_nowait() that finds the
        queue empty leaves the lock taken, so the timed get that follows waits on it for at
        most t.

        The same wait forever follows a signal that interrupts the timed wait, when its
        handler returns (the supervisor's only notes Ctrl-C) and what is left of t has run
        out by then: CPython takes the interrupted wait for an acquired lock and waits again
        with the negative rest. A supervisor that got Ctrl-C near the end of a 50 ms wait
        slept until the world's end-of-run report, and its run was not stopped. So the timed
        wait runs with the signals a process catches blocked in this thread (``quiet_get``):
        the kernel hands them to another thread, and the main thread's handlers run when the
        wait is over, within t."""
        q = self._q
        try:
            if timeout is None:
                item = q.get()
            elif q.empty():
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    item = quiet_get(q, max(0.0, timeout))
            else:
                item = q.get_nowait()
        except queue.Empty:
            return None
        if item is CLOSED:
            self._put(CLOSED)  # keep waking every other waiter, and every later call
            return None
        return item

    def get_nowait(self) -> tuple[str, bytes | str] | None:
        """The next item if one is already there, else None."""
        if self._q.empty():  # not raising Empty: the usual case, once per batch of messages
            return None
        try:
            item = self._q.get_nowait()
        except queue.Empty:
            return None
        if item is CLOSED:
            self._put(CLOSED)
            return None
        return item


#: The signals a process of a run may catch (a handler in Python or C): SIGINT, SIGTERM, the
#: fork server's SIGCHLD, and those a user's code may take (faulthandler's SIGUSR1, ...).
#: ``quiet_get`` blocks them during a timed wait.
CAUGHT = frozenset({signal.SIGINT, signal.SIGTERM, signal.SIGCHLD, signal.SIGHUP,
                    signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2, signal.SIGALRM})


@accelerated
def quiet_get(q: queue.SimpleQueue, timeout: float) -> Any:
    """q.get(timeout=timeout) with CAUGHT blocked in this thread (see ZenohInbox.get); the
    C backend's adds 0.45 us to the get, this one 4.7 us (pthread_sigmask converts its sets
    on every call)."""
    before = signal.pthread_sigmask(signal.SIG_BLOCK, ())  # (the mask, unchanged)
    try:  # (a handler may run, and raise, as the mask changes: it is restored all the same)
        signal.pthread_sigmask(signal.SIG_BLOCK, CAUGHT)
        return q.get(timeout=timeout)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)
