"""The monitor's record of agents leaving and coming back (their liveliness tokens)."""

from __future__ import annotations

import numpy as np

from swarm.safety import SafetyMonitor


def test_an_agent_that_leaves_and_comes_back_twice_is_recorded_each_time() -> None:
    mon = SafetyMonitor(np.array([-1, 0, 1]), 0.3)
    got = [mon.agent_presence(3, what) for what in
           ("put", "delete", "delete", "put", "put", "delete", "put")]
    assert [g and g["event"] for g in got] == [None, "gone", None, "back", None, "gone",
                                               "back"]
    assert mon.agent_presence(2, "put") is None  # never gone: not "back"
    assert [(p["agent"], p["event"]) for p in mon.live()["agent_presence"]] == \
        [(3, "gone"), (3, "back"), (3, "gone"), (3, "back")]
