"""The environment of the Rerun processes that the tests, benchmarks/bench_view.py and
docs/make_viewer_screenshot.py start: their anonymous usage reports off (the viewers swarm
starts for a user follow the user's own setting)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from swarm.apps.view import rerun_binary


def analytics_off(folder: Path) -> dict[str, str]:
    """An environment in which the Rerun processes started with it keep their anonymous usage
    reports off: a Rerun config folder of their own (XDG_CONFIG_HOME=folder) where
    ``rerun analytics disable`` was run."""
    env = {**os.environ, "XDG_CONFIG_HOME": str(folder)}
    folder.mkdir(parents=True, exist_ok=True)
    subprocess.run([*rerun_binary(), "analytics", "disable"], env=env, check=True,
                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=60)
    return env
