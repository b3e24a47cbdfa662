"""docs/architecture.md's recipes, tried: a role and an engine of a user's own, added the way
the recipes say, run beside the project's."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from swarm import config as config_mod
from swarm import engines
from swarm.apps import new
from swarm.engines import inprocess
from swarm.roles.recorder.recorder import Recorder
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import end_tick, next_frames


def small(duration: float = 0.2, **run) -> dict:
    cfg = new.make(3, "line", duration=duration)
    cfg["run"].update(run)
    return config_mod.validate(cfg)


class FrameCounter:
    """A role of a user's own: counts the ticks it sees and the distance its leader flew."""

    def __init__(self, scenario: Scenario, bus, run_id: str):
        self.s = scenario
        self.inbox = bus.inbox([keys.frame(run_id)])
        self.ticks = 0
        self.ended_at: int | None = None
        self.flown = 0.0
        self.last = None

    @property
    def done(self) -> bool:
        return self.ticks >= (self.s.ticks if self.ended_at is None else self.ended_at)

    def handle(self, key: str, payload) -> None:
        end = end_tick(payload)
        if end is not None:
            self.ended_at = end
            return
        frames = next_frames(payload, self.ticks, self.s.n)
        leader = np.reshape(frames.p, (frames.count, self.s.n, 3))[:, 0]
        path = leader if self.last is None else np.vstack([self.last, leader])
        self.flown += float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        self.last = leader[-1:]
        self.ticks = frames.tick + frames.count

    def progress(self) -> bool:
        return False

    def stats(self) -> dict:
        return {"ticks": self.ticks, "flown": self.flown}


def test_a_role_of_ones_own_runs_in_process_beside_the_five() -> None:
    cfg = small()
    scenario = Scenario.from_config(cfg)
    recorder = Recorder(scenario)
    mine: list[FrameCounter] = []

    def make(bus):
        mine.append(FrameCounter(scenario, bus, "inprocess"))
        return mine[-1]

    inprocess.simulate(scenario, recorder, roles=[make])
    (role,) = mine
    assert role.done and role.ticks == scenario.ticks == recorder.recorded
    p = recorder.arrays()["p"][:, 0]
    assert role.flown == pytest.approx(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()))


THROWAWAY = '''
from swarm.engines.base import Capabilities, Engine, Outcome
from swarm.roles.recorder.recorder import Recorder
from swarm.scenario import Scenario


class Still(Engine):
    """Every agent stays where it starts: a throwaway engine."""

    name = "still"
    summary = "nobody moves"
    capabilities = Capabilities(frozenset({"lockstep"}), max_agents=5,
                                why_max="; it is a throwaway")

    def _run(self, cfg, out, options):
        s = Scenario.from_config(cfg)
        rec = Recorder(s)
        rec.t[:] = [k * s.dt for k in range(s.ticks)]
        rec.p[:] = [a["p0"] for a in cfg["agents"]]
        rec.seen[:] = True
        return Outcome(rec.finish(out, {"engine": self.name}))


ENGINE = Still()
'''


@pytest.fixture
def still(tmp_path, monkeypatch):
    (tmp_path / "still_engine.py").write_text(THROWAWAY)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(engines._MODULES, "still", "still_engine")
    yield engines.get("still")
    sys.modules.pop("still_engine", None)


def test_an_engine_of_ones_own_is_registered_checked_and_run(tmp_path, still) -> None:
    assert still.name == "still"
    outcome = still.run(small(), tmp_path / "run")
    assert outcome.code == engines.DONE and outcome.summary["engine"] == "still"
    assert outcome.summary["verdict"] == "safe"  # the starts keep every d_i > 0
    assert (tmp_path / "run" / "config.toml").is_file()
    with pytest.raises(engines.Refused, match="run.mode = 'realtime' needs the processes "
                                              "engine \\(the still engine runs lockstep only"):
        still.run(small(mode="realtime"), tmp_path / "rt")
    with pytest.raises(engines.Refused, match="--external needs the processes engine"):
        still.check(small(), engines.RunOptions(external=("agent:2",)))
    big = config_mod.validate(new.make(6, "line", duration=0.02))
    with pytest.raises(engines.Refused, match="agents: 6 agents is more than the still engine "
                                              "is tested with \\(at most 5\\); it is a throwaway"):
        still.check(big)
    assert not (tmp_path / "rt").exists()


def test_a_sweep_runs_an_engine_of_ones_own(tmp_path, still) -> None:
    from swarm.apps import sweep as sweep_mod

    base = tmp_path / "base.toml"
    base.write_text(config_mod.dumps(small(0.05)))
    (tmp_path / "sweep.toml").write_text(f'base = "{base}"\n[grid]\n"run.seed" = [1, 2]\n')
    sw = sweep_mod.load(tmp_path / "sweep.toml")
    ran, skipped, failed = sweep_mod.execute(sw, tmp_path / "out", jobs=1, engine="still",
                                             progress=False)
    assert (ran, skipped, failed) == (2, 0, 0)
    rows = (tmp_path / "out" / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and all(",safe," in row for row in rows[1:]), rows
