"""ZenohInbox.get(timeout) returns within its timeout, also in the state that makes CPython
3.11's SimpleQueue.get(timeout) wait until the next put: the queue empty and its lock free
(an item was put while no one waited and taken without waiting), and a timeout so short that
it has run out by the time the queue looks at it again. A realtime world that waited out the
last microseconds of a tick that way hung for good (no put was coming). And a signal whose
handler returns, landing in the wait when little of it is left, did the same to a supervisor
that got Ctrl-C: it slept until the world's end-of-run report."""

from __future__ import annotations

import queue
import signal
import threading
import time

import pytest
from deadlines import deadline

from swarm.bus.zenoh_bus import ZenohInbox

#: A get that takes this long waited for the rescuer's put, not for its own timeout (a 1 s
#: pause of the test process itself, on a quiet machine, would be needed to count a working
#: get; tests/deadlines.py).
STUCK = deadline(1.0)


def _stuck_gets(get_item, put, take_nowait, seconds: float, timeout: float) -> list[float]:
    """Repeat (put, take without waiting, timed get on the empty queue) for ``seconds``; a
    rescuer thread puts an item whenever a get has been waiting for STUCK s, so that a stuck
    get ends. Returns how long each stuck get took."""
    waiting_since = [None]
    done = threading.Event()

    def rescuer() -> None:
        while not done.wait(STUCK / 4):
            since = waiting_since[0]
            if since is not None and time.perf_counter() - since > STUCK:
                put(("rescue", b""))

    helper = threading.Thread(target=rescuer, daemon=True)
    helper.start()
    stuck: list[float] = []
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end and len(stuck) < 3:
            put(("k", b"x"))
            take_nowait()
            waiting_since[0] = t0 = time.perf_counter()
            get_item(timeout)
            waiting_since[0] = None
            took = time.perf_counter() - t0
            if took > STUCK:
                stuck.append(took)
                take_nowait()  # a rescue that came late
    finally:
        done.set()
        helper.join()
    return stuck


@pytest.mark.slow
def test_timed_get_returns_within_its_timeout_from_a_free_lock_and_an_empty_queue() -> None:
    box = ZenohInbox()
    stuck = _stuck_gets(box.get, box._put, box.get_nowait, seconds=3.0, timeout=2e-6)
    assert not stuck, f"get(timeout=2e-6) waited {stuck} s"


@pytest.mark.slow
def test_a_signal_during_a_timed_get_does_not_make_it_wait_for_the_next_put() -> None:
    """SIGUSR1 again and again at this thread, with a handler that returns after longer than
    the gets' timeout (what the supervisor's does when the machine is loaded): every get
    still returns within its timeout, the handlers run after it."""
    box = ZenohInbox()
    handled = []

    def slow(_signum: int, _frame: object) -> None:
        t = time.perf_counter()
        while time.perf_counter() - t < 0.003:
            pass
        handled.append(t)

    old = signal.signal(signal.SIGUSR1, slow)
    main = threading.get_ident()
    stop = threading.Event()

    def poke() -> None:
        while not stop.wait(0.0005):
            signal.pthread_kill(main, signal.SIGUSR1)

    poker = threading.Thread(target=poke, daemon=True)
    poker.start()
    try:
        stuck = _stuck_gets(box.get, box._put, box.get_nowait, seconds=1.0, timeout=0.002)
    finally:
        stop.set()
        poker.join()
        signal.signal(signal.SIGUSR1, old)
    assert handled  # the signals came, and were handled
    assert not stuck, f"get(timeout=0.002) waited {stuck} s"


def test_timed_get_still_returns_what_was_put_and_none_on_timeout() -> None:
    box = ZenohInbox()
    box._put(("a", b"1"))
    assert box.get(timeout=0.5) == ("a", b"1")  # an item there: at once
    assert box.get(timeout=1e-4) is None  # nothing: None after the timeout
    box._put(("b", b"2"))
    box._put(("c", b"3"))
    assert box.get_nowait() == ("b", b"2")  # (lock free, one item left)
    assert box.get(timeout=1e-4) == ("c", b"3")
    late = threading.Timer(0.05, box._put, args=(("d", b"4"),))
    late.start()
    assert box.get(timeout=10.0) == ("d", b"4")  # a put during the wait ends it
    late.join()


class Model311:
    """CPython 3.11's SimpleQueue as far as its lock goes (Modules/_queuemodule.c): put()
    releases the lock if a get() had taken it; a get() that finds the queue empty takes the
    lock if it is free and then computes its timeout again. That second computation is the
    one that can come out negative (a wait forever) for a timed get; the model records every
    timed get that reaches it."""

    def __init__(self) -> None:
        self.items: list = []
        self.locked = False  # 'self->locked': a get() holds the lock, a put() will release it
        self.risky: list[float] = []

    def put(self, item) -> None:
        self.items.append(item)
        self.locked = False

    def empty(self) -> bool:
        return not self.items

    def get(self, block: bool = True, timeout: float | None = None):
        if self.items:
            return self.items.pop(0)
        if not self.locked:  # the free lock is taken at once ...
            self.locked = True
            if block and timeout is not None and timeout > 0:
                self.risky.append(timeout)  # ... and the timeout computed again
        raise queue.Empty  # (the model never waits: nothing is put meanwhile)

    def get_nowait(self):
        return self.get(block=False)


def test_a_timed_get_never_reaches_the_recomputed_timeout_of_a_free_lock() -> None:
    """Whatever was put and taken before, ZenohInbox never asks the queue for a timed get
    while the queue is empty and its lock free (deterministic, on the model)."""
    box = ZenohInbox()
    model = box._q = Model311()
    box._put = model.put
    for step in ["get", "put", "nowait", "get", "put", "get", "put", "put", "nowait", "get",
                 "get", "put", "get", "nowait", "nowait", "get"]:
        if step == "put":
            box._put(("k", b"x"))
        elif step == "nowait":
            box.get_nowait()
        else:
            box.get(timeout=1e-6)
    assert model.risky == []
