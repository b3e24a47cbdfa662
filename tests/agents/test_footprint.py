"""What an agent process loads: numpy.random and OpenSSL (about 4 MB of RSS together) only
when one of its links has jitter or loss. The README's agent RSS figures rest on this."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PROBE = """
import sys
from pathlib import Path
from agents import process
from agents.agent import AgentRole
from swarm import config
from swarm.engines.processes import child
from swarm.bus import security
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.scenario import Scenario
cfg = config.load(Path("configs/paper.toml"), sys.argv[1:])
security.zenoh_settings(cfg, "agent", 2)
role = AgentRole(Scenario.from_config(cfg), 1, MemoryBus(MemoryNetwork()), "r")
role.agent.sense.waiting_for(5)
print(sorted(m for m in ("numpy.random", "_hashlib", "secrets") if m in sys.modules))
"""


def _loaded(*sets: str) -> str:
    out = subprocess.run([sys.executable, "-c", PROBE, *sets], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.slow
def test_an_agent_on_fixed_links_loads_neither_numpy_random_nor_openssl() -> None:
    assert _loaded("links.sense.latency=0.002", "links.command.latency=0.002") == "[]"


@pytest.mark.slow
def test_an_agent_on_a_lossy_link_loads_numpy_random() -> None:
    assert "numpy.random" in _loaded("links.sense.dropout=0.1")
