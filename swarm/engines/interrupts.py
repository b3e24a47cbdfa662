"""Ctrl-C and SIGTERM during a run: noted by the handler, acted on where the run's loops look.

An exception raised from a signal handler lands wherever the main thread happens to be: inside
a role's handling of one message (the monitor then skips part of a batch of frames the recorder
keeps), inside a write of summary.json, inside a cleanup. Both engines therefore only note the
signal and end the run at the next turn of their loop, where every role has finished what it
was doing."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator


class Interrupted(KeyboardInterrupt):
    """A run's loop found a signal noted: ``signum`` is the first one's number. It is an
    interrupt to any code it passes through (none takes it for an error of its own)."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


class Signals:
    """The handler of SIGINT and SIGTERM during a run: it only notes them. The run's loops end
    the run at their next turn (``check``); once only its reporting is left, signals are only
    noted, so that whenever one comes the run directory is written in full, and the first one
    gives the exit code (128 + its number). Nothing is raised from the handler."""

    def __init__(self) -> None:
        self.got: list[int] = []

    def __call__(self, signum: int, _frame: object) -> None:
        self.got.append(signum)

    def check(self) -> None:
        """Raise Interrupted if a signal came."""
        if self.got:
            raise Interrupted(self.got[0])

    @contextmanager
    def installed(self) -> Iterator["Signals"]:
        """This handler for SIGINT and SIGTERM inside the block, the caller's again after it
        however the block ends, unless the block set one of its own (the CLI ignores them
        once only its reporting is left). A signal the caller ignores stays ignored (a sweep's
        pool worker leaves Ctrl-C to its parent), and one handled in C is left alone. Signals
        reach the main thread only: from another thread (a Dask worker's) nothing is
        installed and ``check`` never raises."""
        main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)
               if signal.getsignal(s) not in (signal.SIG_IGN, None)} if main else {}
        try:
            yield self
        finally:
            for s, h in old.items():
                if signal.getsignal(s) is self:  # not if the block set another (SIG_IGN)
                    signal.signal(s, h)
