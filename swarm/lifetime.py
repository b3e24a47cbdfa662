"""A process's lifetime tied to its parent's: the one request of it to the kernel."""

from __future__ import annotations

import signal
import sys


def signal_on_parent_death(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send ``sig`` to this process when its parent dies, even by SIGKILL
    (prctl PR_SET_PDEATHSIG); nothing elsewhere, nor where libc cannot be loaded."""
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(sig))  # PR_SET_PDEATHSIG
        except OSError:
            pass
