"""Shared helpers of the end-to-end tests (real `swarm up` processes)."""

from __future__ import annotations

import json
from pathlib import Path


def read_events(out: Path) -> list[dict]:
    """The run's events.jsonl so far (complete lines only)."""
    path = out / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
