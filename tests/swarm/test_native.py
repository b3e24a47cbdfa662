"""The C paths (swarm/_fast.c, see swarm.native) against pure Python over whole runs: the
same trajectory, bit for bit, with the paper's links and with impaired ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm import config, inprocess, native
from swarm.recorder import Recorder
from swarm.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]


def _run(tmp: Path, name: str, sets: list[str], pure: bool,
         monkeypatch: pytest.MonkeyPatch) -> dict:
    if pure:
        monkeypatch.setenv("SWARM_PURE_PYTHON", "1")
    else:
        monkeypatch.delenv("SWARM_PURE_PYTHON", raising=False)
    assert (native.native() is None) == pure
    out = tmp / name
    out.mkdir()
    scenario = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                                ["run.duration=3", "run.seed=5", *sets]))
    recorder = Recorder(scenario)
    # serialized: the messages cross the bus as bytes, so the agents' lane and the world's
    # command reading run (on objects only the step and the measurements are C's)
    summary = recorder.finish(out, inprocess.simulate(scenario, recorder, serialize=True))
    with np.load(out / "trajectory.npz") as z:
        return {"links": summary["links"], **{k: z[k].tobytes() for k in z.files}}


@pytest.mark.parametrize("sets", [
    [], ["controller.a_max=2.0"], ["controller.barrier=none"],
    ["links.sense.latency=0.002", "links.command.dropout=0.2", "links.sense.jitter=0.001"],
], ids=["paper", "saturated", "no-barrier", "impaired"])
def test_c_and_python_give_the_same_trajectory(tmp_path: Path, sets: list[str],
                                               monkeypatch: pytest.MonkeyPatch, fast) -> None:
    with_c = _run(tmp_path, "c", sets, False, monkeypatch)
    python = _run(tmp_path, "py", sets, True, monkeypatch)
    assert with_c.keys() == python.keys()
    for key in with_c:
        assert with_c[key] == python[key], key


def test_the_switch_is_read_when_asked(monkeypatch: pytest.MonkeyPatch, fast) -> None:
    monkeypatch.setenv("SWARM_PURE_PYTHON", "1")
    assert native.native() is None
    monkeypatch.setenv("SWARM_PURE_PYTHON", "0")
    assert native.native() is fast
