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


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_in_the_middle_of_a_message_is_acted_on_between_turns(tmp_path, monkeypatch,
                                                                        sig):
    """A real signal that comes while the monitor checks a batch of frames: the run ends at
    the next turn of the loop, so the monitor finishes that batch and checks every tick the
    recorder keeps; the outcome's code says which signal it was."""
    import os
    import signal

    from swarm.engines.base import INTERRUPTED, TERMINATED
    from swarm.roles.monitor.monitor import MonitorRole

    frames = MonitorRole._frames
    seen = []

    def frames_then_signal(self, payload):
        seen.append(1)
        if len(seen) == 3:
            os.kill(os.getpid(), getattr(signal, sig))  # handled here, mid-message
        return frames(self, payload)

    monkeypatch.setattr(MonitorRole, "_frames", frames_then_signal)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    cfg = config.load(PAPER, ["run.duration=5"])
    outcome = inprocess.ENGINE.run(cfg, tmp_path)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert outcome.code == (TERMINATED if sig == "SIGTERM" else INTERRUPTED)
    s = outcome.summary
    assert s["interrupted"] is True and 0 < s["ticks"] < s["ticks_expected"]
    assert s["monitor"]["ticks_checked"] == s["ticks"]


def test_an_interrupt_before_the_engine_notes_signals_leaves_a_summary(tmp_path, monkeypatch):
    """Between config.toml and the engine's first steps an interrupt is still a
    KeyboardInterrupt: the run directory gets the summary of a run with nothing recorded."""
    from swarm.engines.base import INTERRUPTED, RunOptions

    def cut(cfg, out, view_url=None, on_interrupt=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(inprocess, "run", cut)
    calls = []
    options = RunOptions(on_interrupt=lambda: calls.append(1))
    outcome = inprocess.ENGINE.run(config.load(PAPER), tmp_path, options)
    assert outcome.code == INTERRUPTED and calls == [1]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s == outcome.summary
    assert s["interrupted"] is True and s["ticks"] == 0 and s["verdict"] == "unknown"


def test_an_interrupt_after_the_summary_is_written_keeps_it(tmp_path, monkeypatch):
    """One that escapes after the engine wrote summary.json changes nothing in it."""
    def written_then_cut(cfg, out, view_url=None, on_interrupt=None):
        (out / "summary.json").write_text('{"ticks": 7}')
        raise KeyboardInterrupt

    monkeypatch.setattr(inprocess, "run", written_then_cut)
    with pytest.raises(KeyboardInterrupt):
        inprocess.ENGINE.run(config.load(PAPER), tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text()) == {"ticks": 7}
