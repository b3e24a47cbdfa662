"""The exceptions that cross layers."""

from __future__ import annotations


class RunFailure(RuntimeError):
    """An expected way for a run to fail (not a bug): reported in one line, no traceback."""
