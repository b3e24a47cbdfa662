"""An interrupt inside the in-process engine's run writes the ticks recorded so far."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from swarm import config
from swarm.engines import inprocess
from swarm.errors import RunInterrupted

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"


@pytest.mark.parametrize("at", [0, 1, 700])
def test_an_interrupt_at_a_tick_writes_the_ticks_before_it(tmp_path, monkeypatch, at):
    """KeyboardInterrupt raised while tick ``at`` is being made (where Ctrl-C can land):
    ticks 0 .. at-1 are written (the frames not yet sent are flushed to the recorder and the
    monitor), marked interrupted, and on_interrupt ran first."""
    from world.world import World

    step = World.step

    def step_until(self, k, *args, **kwargs):
        if k == at:
            raise KeyboardInterrupt
        return step(self, k, *args, **kwargs)

    monkeypatch.setattr(World, "step", step_until)
    calls = []
    cfg = config.load(PAPER, ["run.duration=1.0"])
    with pytest.raises(RunInterrupted) as stop:
        inprocess.run(cfg, tmp_path, on_interrupt=lambda: calls.append("on_interrupt"))
    assert calls == ["on_interrupt"]
    s = stop.value.summary
    assert s == json.loads((tmp_path / "summary.json").read_text())
    assert s["interrupted"] is True and s["ticks"] == at and s["ticks_expected"] == 1001
    assert s["monitor"]["ticks_checked"] == at  # the monitor saw every frame recorded
    with np.load(tmp_path / "trajectory.npz") as z:
        assert z["p"].shape == (at, 4, 3)
    if at:  # the same ticks as a run that was not interrupted
        whole = tmp_path / "whole"
        whole.mkdir()
        monkeypatch.setattr(World, "step", step)
        inprocess.run(cfg, whole)
        with np.load(tmp_path / "trajectory.npz") as z, np.load(whole / "trajectory.npz") as w:
            np.testing.assert_array_equal(z["p"], w["p"][:at])


def test_a_run_that_is_not_interrupted_is_not_marked(tmp_path):
    s = inprocess.run(config.load(PAPER, ["run.duration=0.05"]), tmp_path)
    assert "interrupted" not in s and s["ticks"] == s["ticks_expected"] == 51
