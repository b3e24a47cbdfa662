"""The batch engine computes exactly what the in-process engine computes: trajectories, link
statistics and monitor verdicts, bit for bit, for every feature it batches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm import config
from swarm.engines import batch
from swarm.engines import inprocess
from swarm.apps import sweep as sweep_mod

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"

CASES = {
    "perfect": [],
    "latency-jitter-dropout": ["links.sense.latency=0.003", "links.sense.jitter=0.004",
                               "links.sense.dropout=0.2", "links.command.latency=0.002",
                               "links.command.dropout=0.1", "links.command.jitter=0.002",
                               "links.command.jitter_dist=exponential"],
    "communicated-burst": ["controller.nominal=communicated", "links.peer.latency=0.001",
                           "links.peer.dropout=0.3",
                           "links.peer.burst={p_good_to_bad=0.05,p_bad_to_good=0.3}"],
    "noise": ["sensing.position_noise=0.01", "sensing.velocity_noise=0.02"],
    "control-period": ["run.control_dt=0.002", "links.sense.latency=0.005"],
    "range-flow": ["controller.flow_source=range", "sensing.position_noise=0.002"],
    "predict": ["controller.predict=constant_velocity", "links.sense.latency=0.02"],
    "model": ["controller.predict=model", "links.sense.latency=0.02", "links.sense.dropout=0.3",
              "links.sense.jitter=0.003", "links.command.latency=0.01", "controller.a_max=20"],
    "model-communicated": ["controller.predict=model", "controller.nominal=communicated",
                           "links.peer.latency=0.005", "links.command.latency=0.003",
                           "links.command.jitter=0.002", "links.command.dropout=0.2",
                           "controller.barrier=none"],
    "reliable": ["links.sense.model=reliable", "links.sense.dropout=0.2", "links.sense.rto=0.01",
                 "links.command.model=reliable", "links.command.jitter=0.002",
                 "links.command.dropout=0.1", "links.command.rto=0.005",
                 "links.command.fast_share=0.6", "links.command.fast_retransmit=0.002",
                 "links.command.queue=2"],
    "saturated": ["controller.a_max=5"],
    "no-barrier": ["controller.barrier=none"],
    "rotating-tree": None,  # configs/rotating.toml
}


def _compare(cfgs: list[dict], tmp: Path) -> None:
    assert len({batch.group_key(c) for c in cfgs}) == 1
    outs = [tmp / f"b{i}" for i in range(len(cfgs))]
    for o in outs:
        o.mkdir()
    got = batch.run(cfgs, outs)
    for i, cfg in enumerate(cfgs):
        ref_dir = tmp / f"i{i}"
        ref_dir.mkdir()
        ref = inprocess.run(cfg, ref_dir)
        a, b = np.load(outs[i] / "trajectory.npz"), np.load(ref_dir / "trajectory.npz")
        for key in ("t", "p", "v", "u", "d"):
            assert np.array_equal(a[key], b[key]), (i, key)
        assert got[i]["links"] == ref["links"], i
        assert got[i]["monitor"] == ref["monitor"], i
        for key in ("collided", "min_d", "min_pair_distance", "settling_time", "set_points"):
            assert got[i][key] == ref[key], (i, key)


#: The longer cases: the whole suite's, not the fast tier's.
SLOW_CASES = {"rotating-tree", "model", "range-flow", "communicated-burst", "noise", "predict",
              "model-communicated",
              "saturated", "no-barrier", "control-period"}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW_CASES
                                  else c for c in CASES])
def test_batch_equals_inprocess(case: str, tmp_path: Path) -> None:
    path = ROOT / "configs" / "rotating.toml" if CASES[case] is None else PAPER
    sets = CASES[case] or []
    cfgs = [config.load(path, ["run.duration=0.6", *sets, f"run.seed={s}"]) for s in (1, 2, 3)]
    _compare(cfgs, tmp_path)


@pytest.mark.slow
def test_random_starts_share_a_batch(tmp_path: Path) -> None:
    sw = sweep_mod.load(ROOT / "configs" / "sweeps" / "monte-carlo.toml")
    cfgs = [sweep_mod.resolve(sw, r) for r in sw.runs[:3]]
    cfgs = [config.validate({**c, "run": {**c["run"], "duration": 0.6}}) for c in cfgs]
    assert len({tuple(map(tuple, (a["p0"] for a in c["agents"]))) for c in cfgs}) == 3
    _compare(cfgs, tmp_path)


def test_what_cannot_be_batched() -> None:
    cbf = config.load(PAPER, ["controller.barrier=cbf_qp", "controller.a_max=20"])
    assert batch.group_key(cbf) is None
    a = config.load(PAPER, [])
    b = config.load(PAPER, ["agents[1].gains.kp=11.0"])
    assert batch.group_key(a) != batch.group_key(b)  # different controllers, different batches
    # model prediction: runs batch over sense links, not over command delays (shared times)
    m = ["controller.predict=model"]
    assert batch.group_key(config.load(PAPER, m + ["links.sense.latency=0.1"])) == \
        batch.group_key(config.load(PAPER, m + ["links.sense.latency=0.02"]))
    assert batch.group_key(config.load(PAPER, m + ["links.command.latency=0.1"])) != \
        batch.group_key(config.load(PAPER, m))


@pytest.mark.slow
def test_model_prediction_batches_over_sense_latency(tmp_path: Path) -> None:
    """Runs of different sense latencies (so different memory bounds) in one batch, each
    equal to its in-process run: a run's answers do not depend on its batch mates."""
    sets = ["run.duration=0.6", "controller.predict=model", "links.sense.dropout=0.3",
            "controller.a_max=20", "links.command.latency=0.004"]
    cfgs = [config.load(PAPER, [*sets, f"links.sense.latency={lat}", "run.seed=2"])
            for lat in (0.0, 0.03, 0.12)]
    _compare(cfgs, tmp_path)


def test_the_ring_of_messages_is_no_longer_than_the_run() -> None:
    """Its slots covered the longest delay: an hour at a 1 us step was a ring of 3.6e9
    messages (MemoryError); no delay needs more slots than the run has messages."""
    cfgs = [config.load(PAPER, ["run.duration=0.005", "run.dt=1e-6", f"run.seed={seed}",
                                "links.sense.latency=3600", "links.command.jitter=3600"])
            for seed in (1, 2)]
    b = batch.Batch(cfgs)
    assert b.M == 5001 and b.W <= b.M
