"""How a command ends on a signal: SIGTERM as Ctrl-C (the same cleanup, the same line, exit
143 rather than 130), interrupts ignored once only reporting is left, and an exit that a
late Ctrl-C cannot turn into a death by SIGINT."""

from __future__ import annotations

import os
import signal
import sys

#: The SIGTERMs this process got (on_sigterm): an interrupt then exits 143, not 130.
terminated: list[int] = []


def on_sigterm(signum: int, _frame: object) -> None:
    """SIGTERM ends a command as Ctrl-C does (the same cleanup, the same line), with 143."""
    terminated.append(signum)
    raise KeyboardInterrupt


def took(code: int) -> None:
    """An engine noted the signal itself and ended its run with ``code``: 143 (TERMINATED)
    means SIGTERM, which the command's own exit code then says too."""
    if code == 128 + signal.SIGTERM:
        terminated.append(signal.SIGTERM)


def ignore_interrupts() -> None:
    """From now on Ctrl-C and SIGTERM cannot cut what is left (reporting, cleanup)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def exit_quietly(code: int) -> None:
    """Exit with ``code`` even if Ctrl-C keeps coming while the interpreter shuts down (it
    restores the default SIGINT action then, which would turn the exit code into -2).

    After an interrupt (130, or 143 for SIGTERM) the process leaves with os._exit, past the
    interpreter's own exit: a KeyboardInterrupt that passed through an ``exec()`` of source
    text on its way to main() (dataclasses, namedtuples and our generated codecs make functions
    that way) can mark it "unhandled" in CPython, and ``python -m`` then ends the process by
    SIGINT (-2) although main() caught it (seen with strace: SIG_DFL, then kill(self, SIGINT),
    in 1 of about 6 interrupted sweeps). Everything a command writes is closed by then (with
    blocks), and its child processes are reaped."""
    ignore_interrupts()
    sys.stdout.flush()
    sys.stderr.flush()
    if code in (130, 128 + signal.SIGTERM):
        os._exit(code)
    sys.exit(code)


def interrupted_code() -> int:
    """The exit code of a command interrupted: 143 if SIGTERM did it, 130 (Ctrl-C) else."""
    return 128 + signal.SIGTERM if terminated else 130
