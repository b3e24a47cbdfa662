"""Which publishers of the world and of an agent wait for a congested link and which drop,
per run mode: lockstep loses nothing (every put waits), realtime never waits on its data keys
(measurements, commands, the peer link), whose receivers see a dropped message as a gap in
the seqs; what a process reports and the world's frames (which realtime sends from a thread of
their own) still wait, and so do the wiring's probes on the data keys (a publisher of their
own). Over real Zenoh sessions on loopback, without processes."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from agents.process import HOSTING as AGENT
from swarm import config
from swarm.bus.zenoh_bus import ZenohBus
from swarm.runtime.node import Node
from swarm.runtime.process import Context, RoleArgs
from swarm.scenario import Scenario
from swarm.wire import keys
from world.process import HOSTING as WORLD

ROOT = Path(__file__).resolve().parents[2]
RUN = "r"
DROP, BLOCK = "drop", "block"
_NAMES = {int(zenoh.CongestionControl.DROP): DROP, int(zenoh.CongestionControl.BLOCK): BLOCK}


def _modes(hosting, role: str, ident: int, mode: str) -> dict[str, set[str]]:
    """key -> what its publishers do when a link is congested."""
    cfg = config.load(ROOT / "configs" / "paper.toml",
                      ["run.duration=0.05", f"run.mode={mode}",
                       "controller.nominal=communicated"])
    with ZenohBus() as bus:
        node = Node(bus, RUN, role, ident, cfg)
        ctx = Context(RoleArgs(role, ROOT / "configs" / "paper.toml", RUN, ident), cfg,
                      Scenario.from_config(cfg), bus, node)
        made = hosting.open(ctx)[0]
        sender = getattr(made, "sender", None)
        if sender is not None:
            sender.close(b"")
        modes: dict[str, set[str]] = {}
        for (key, _), pub in bus._publishers.items():
            modes.setdefault(key, set()).add(_NAMES[int(pub.congestion_control)])
        return modes


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_world_drops_its_measurements_in_realtime_only(mode: str) -> None:
    modes = _modes(WORLD, "world", 0, mode)
    assert modes[keys.sense(RUN)] == ({DROP, BLOCK} if mode == "realtime" else {BLOCK})
    assert modes[keys.frame(RUN)] == {BLOCK}
    assert modes[keys.report(RUN, "world", 0)] == {BLOCK}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_an_agent_drops_its_commands_in_realtime_only(mode: str) -> None:
    modes = _modes(AGENT, "agent", 2, mode)  # agent 2 talks to agent 3 on its peer link
    data = {DROP, BLOCK} if mode == "realtime" else {BLOCK}  # (the probes block)
    assert modes[keys.cmd(RUN, 2)] == data
    assert modes[keys.peer(RUN, 2)] == data
    assert modes[keys.report(RUN, "agent", 2)] == {BLOCK}
