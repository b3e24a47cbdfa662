"""Whole runs with the C backend (swarm._fast, see swarm.native) and without it give the same
trajectory, bit for bit: the paper's run, with saturation, without a barrier, over impaired
links, with latency-aware prediction and with the flow from range alone.

The backend is chosen at import, so the pure-Python side runs in a subprocess with
SWARM_PURE_PYTHON=1; the C side runs here. Messages cross the bus serialized, so the codec's C
paths run as well as the law's, the step's and the measurements'."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"

#: One run, the same source here and in the subprocess: simulate (serialized) and record.
RUN = """
import json, sys
from pathlib import Path

from swarm import config, native
from swarm.engines import inprocess
from swarm.roles.recorder.recorder import Recorder
from swarm.scenario import Scenario


def run(path, out, sets):
    scenario = Scenario.from_config(config.load(Path(path), sets))
    recorder = Recorder(scenario)
    Path(out).mkdir(parents=True)
    recorder.finish(Path(out), inprocess.simulate(scenario, recorder, serialize=True))
    return native.name()
"""


def _env(pure: bool) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "SWARM_PURE_PYTHON"}
    if pure:
        env["SWARM_PURE_PYTHON"] = "1"
    return env


def _python(code: str, *argv: str, pure: bool) -> str:
    done = subprocess.run([sys.executable, "-c", code, *argv], cwd=ROOT, env=_env(pure),
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def _read(out: Path) -> dict[str, Any]:
    """What a run left: every trajectory array's dtype, shape and bytes, and the link stats."""
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: (z[k].dtype.str, z[k].shape, z[k].tobytes()) for k in z.files}
    summary = json.loads((out / "summary.json").read_text())
    return {"arrays": arrays, "links": summary["links"], "ticks": summary["ticks"]}


def _same(c: dict[str, Any], python: dict[str, Any]) -> None:
    assert c["arrays"].keys() == python["arrays"].keys()
    for key in c["arrays"]:
        assert c["arrays"][key] == python["arrays"][key], key
    assert c["links"] == python["links"] and c["ticks"] == python["ticks"]


CASES = {
    "paper": [],
    "saturated": ["controller.a_max=2.0"],
    "no-barrier": ["controller.barrier=none"],
    "impaired": ["links.sense.latency=0.002", "links.command.dropout=0.2",
                 "links.sense.jitter=0.001", "links.command.latency=0.001"],
    "predict": ["controller.predict=constant_velocity", "links.sense.latency=0.003"],
    "range": ["controller.flow_source=range"],
}


@pytest.mark.parametrize("sets", [s if name == "paper" else pytest.param(s, marks=pytest.mark.slow)
                                  for name, s in CASES.items()], ids=CASES.keys())
def test_c_and_python_give_the_same_run(tmp_path: Path, sets: list[str], c_backend) -> None:
    sets = ["run.duration=1.0", "run.seed=5", *sets]
    scope: dict[str, Any] = {}
    exec(RUN, scope)
    assert scope["run"](PAPER, tmp_path / "c", sets) == "c"
    name = _python(RUN + "\nprint(run(*sys.argv[1:3], json.loads(sys.argv[3])))\n",
                   str(PAPER), str(tmp_path / "py"), json.dumps(sets), pure=True)
    assert name.split() == ["python"]
    c, python = _read(tmp_path / "c"), _read(tmp_path / "py")
    _same(c, python)
    # the case does what it says (else it would compare nothing new)
    u = np.frombuffer(c["arrays"]["u"][2])
    phi = np.frombuffer(c["arrays"]["phi"][2])
    assert c["ticks"] == 1001 and np.all(np.isfinite(u))
    if "controller.a_max=2.0" in sets:
        assert np.max(np.abs(u)) == 2.0
    else:
        assert np.max(np.abs(u)) > 2.0
    assert np.any(phi != 0.0)
    if "links.command.dropout=0.2" in sets:
        assert sum(s["dropped"] for s in c["links"]["command"].values()) > 0


def _up(out: Path, engine: str, pure: bool, *sets: str) -> None:
    args = ["-m", "swarm", "up", str(PAPER), "--engine", engine, "--out", str(out),
            "--no-plots", "--set", "run.duration=0.5", *[a for s in sets for a in ("--set", s)]]
    if engine == "processes":
        args.append("--no-live")
    done = subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(pure),
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.mark.slow
def test_swarm_up_in_process_gives_the_same_run_either_way(tmp_path: Path, c_backend) -> None:
    """The command line's in-process engine (messages as objects: the law, the step and the
    measurements are C's), as a user runs it."""
    _up(tmp_path / "c", "inprocess", False, "controller.a_max=3.0")
    _up(tmp_path / "py", "inprocess", True, "controller.a_max=3.0")
    _same(_read(tmp_path / "c"), _read(tmp_path / "py"))


@pytest.mark.slow
def test_the_processes_engine_gives_the_same_run_either_way(tmp_path: Path, c_backend) -> None:
    """One OS process per role over Zenoh, every role with or without the backend."""
    _up(tmp_path / "c", "processes", False)
    _up(tmp_path / "py", "processes", True)
    _same(_read(tmp_path / "c"), _read(tmp_path / "py"))
