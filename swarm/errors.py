"""The exceptions that cross layers."""

from __future__ import annotations


class RunFailure(RuntimeError):
    """An expected way for a run to fail (not a bug): reported in one line, no traceback."""


class RunInterrupted(KeyboardInterrupt):
    """A run cut short by an interrupt (Ctrl-C, or SIGTERM where it is made one) after what it
    had recorded was written: ``summary`` is its summary.json."""

    def __init__(self, summary: dict):
        super().__init__("interrupted")
        self.summary = summary
