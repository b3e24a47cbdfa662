"""What an error message echoes of a value: cut to a bound, so that a 100 KB value is not
printed back whole."""

from __future__ import annotations

from typing import Any

#: What an error message echoes of a value, at most (longer values are cut, with "...").
ECHO_MAX = 80


def clip(text: str, limit: int = ECHO_MAX) -> str:
    """``text`` cut to ``limit`` characters with an ellipsis: every value an error echoes goes
    through it, so that a 100 KB --set value is not printed back whole."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def clip_path(path: Any, limit: int = 2 * ECHO_MAX) -> str:
    """A path as an error echoes it: its end (the file's name) kept if it is too long."""
    text = str(path)
    return text if len(text) <= limit else "..." + text[-(limit - 3):]
