"""One verdict: the inclusive rule, one ``collided`` in summary.json, strict JSON, and a run
whose numbers stop being finite ending with the verdict 'diverged' in every engine."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from swarm import config, safety, strict_json
from swarm.apps import plot, sweep
from swarm.engines import inprocess
from tests.cli_checks import run_main

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"

LAWS = '''
def huge(x):
    return [1.7e308, 0.0, 0.0]

def infinite(x):
    return [float("inf"), 0.0, 0.0] if x.tick >= 50 else [0.0, 0.0, 0.0]

def coasting(x):  # no thrust, and no number where the gap is gone (as log(d_i) has none)
    import math
    return [0.0 if math.hypot(*x.e) > x.r else float("nan"), 0.0, 0.0]

def nan_at_300(x):
    return [float("nan"), 0.0, 0.0] if x.tick >= 300 and x.agent == 3 else [0.0, 0.0, 0.0]
'''

#: A follower 1 m behind its leader at 1 m/s, dt = 0.5 s, no barrier: at tick 2 it is on it.
ONTO = """
[run]
duration = 2.0
dt = 0.5
[controller]
r = 0.3
barrier = "none"
law = "{law}"
[[agents]]
p0 = [0.0, 0.0, 0.0]
gains = {{ kp = 1.0, kv = 1.0 }}
[[agents]]
p0 = [-1.0, 0.0, 0.0]
v0 = [1.0, 0.0, 0.0]
edge = {{ c = 1.0, g = [-1.0, 0.0, 0.0] }}
gains = {{ kp = 1.0, kv = 1.0, ko = 0.0 }}
"""


def strict(path: Path) -> dict:
    """summary.json parsed as RFC 8259 JSON: NaN, Infinity and -Infinity are refused."""
    def refuse(word: str) -> None:
        raise AssertionError(f"{path} holds {word}: not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def run(tmp_path: Path, sets: list[str], name: str = "run") -> dict:
    cfg = config.load(PAPER, sets)
    out = tmp_path / name
    out.mkdir()
    inprocess.run(cfg, out)
    return strict(out / "summary.json")


# ---- the rule --------------------------------------------------------------------------------


def test_the_rule_is_inclusive_for_edges_and_pairs() -> None:
    """d_i = 0 exactly is a collision; two non-neighbours exactly r apart are inside r."""
    r = 0.5
    parent = np.array([-1, 0, 0])  # 2 and 3 follow 1: the pair 2-3 is no edge
    p = np.array([[[0.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]],     # all apart
                  [[0.0, 0, 0], [0.5, 0, 0], [-1.0, 0, 0]],     # edge 2-1: d = 0 exactly
                  [[0.0, 0, 0], [2.0, 0, 0], [2.0, 0.5, 0]]])   # pair 2-3: distance = r
    mon = safety.check_trajectory(parent, r, np.arange(3) * 0.1, p)
    assert [(a.kind, a.ids, a.tick) for a in mon.alerts] == [("edge", [2, 1], 1),
                                                             ("pair", [2, 3], 2)]
    v = safety.verdict(mon, complete=True)
    assert v["verdict"] == "collided" and v["collided"] is True
    assert v["collided_edges"] == ["2"] and v["first_collision_time"] == {"2": 0.1}
    assert v["non_neighbour_pairs_inside_r"]["count"] == 1
    assert v["min_pair"]["inside_r"] is True


def test_incomplete_data_gives_no_verdict_unless_it_collided() -> None:
    parent = np.array([-1, 0])
    apart = np.array([[[0.0, 0, 0], [1.0, 0, 0]]])
    mon = safety.check_trajectory(parent, 0.3, np.zeros(1), apart)
    assert safety.verdict(mon, complete=False)["verdict"] == "unknown"
    assert safety.verdict(mon, complete=False)["collided"] is None
    assert safety.verdict(mon, complete=False, live_collision=True)["collided"] is True
    assert safety.verdict(mon, complete=True)["verdict"] == "safe"


def test_plots_read_the_summary_and_else_the_same_rule(tmp_path: Path) -> None:
    """A run directory without summary.json: the figures' "(collided)" comes from the rule, so
    a gap of exactly 0 counts."""
    d = np.array([[0.5], [0.0], [0.5]])
    t = np.arange(3) * 0.1
    p = np.zeros((3, 2, 3))
    np.savez(tmp_path / "trajectory.npz", t=t, p=p, v=p, u=p, d=d, phi=d, p_star=p,
             parent=np.array([-1, 0]), r=np.array(0.3))
    assert plot.load_run(tmp_path).collided is True


# ---- one collided, strict JSON ----------------------------------------------------------------


def test_summary_has_one_collided_and_is_strict_json(tmp_path: Path) -> None:
    s = run(tmp_path, ["run.duration=0.3"])
    assert s["verdict"] == "safe" and s["collided"] is False and s["complete"] is True
    assert "collided" not in s["monitor"] and "min_d" not in s["monitor"]


def test_strict_json_turns_non_finite_numbers_into_null() -> None:
    text = strict_json.dumps({"a": float("inf"), "b": [np.float64("nan"), 1.0],
                              "c": np.array([-np.inf, 2.0])})
    assert json.loads(text) == {"a": None, "b": [None, 1.0], "c": [None, 2.0]}


# ---- diverged ------------------------------------------------------------------------------


#: A formation spinning at the bound of its rates, 1000 rad/s, a radian a step: the sampled
#: feed-forward grows without bound and agent 4's command is not finite at tick 1491 (noise of
#: 1e308 m did it at tick 0; it is past sensing.position_noise's bound now).
SPINNING = ["run.duration=2", "formation.omega=[1e3, -1e3, 1e3]"]


@pytest.mark.slow
def test_a_run_past_float_range_diverges_and_never_reads_safe(tmp_path: Path) -> None:
    s = run(tmp_path, SPINNING)
    assert s["verdict"] == "diverged" and s["collided"] is None
    assert s["diverged"] == {"agent": 4, "tick": 1491, "t": 1.491, "quantity": "command"}
    assert s["ticks"] == 1491


@pytest.mark.slow
def test_a_law_past_float_range_diverges_where_the_state_does(tmp_path: Path) -> None:
    """u = 1.7e308 is finite; the velocity it builds is not after 1058 ticks. What came before
    is recorded and judged (the agents' positions lose their offsets to rounding: a real
    collision of the float64 state), and nothing after."""
    law = tmp_path / "laws.py"
    law.write_text(LAWS)
    s = run(tmp_path, ["run.duration=2", f"controller.law={law}:huge"])
    assert s["diverged"] == {"agent": 2, "tick": 1058, "t": 1.058, "quantity": "velocity"}
    assert s["ticks"] == 1058 and s["complete"] is True
    assert s["verdict"] == "collided"
    traj = np.load(tmp_path / "run" / "trajectory.npz")
    assert len(traj["t"]) == 1058 and np.isfinite(traj["v"]).all()


@pytest.mark.slow
def test_a_law_returning_inf_diverges_at_its_tick(tmp_path: Path) -> None:
    law = tmp_path / "laws.py"
    law.write_text(LAWS)
    s = run(tmp_path, ["run.duration=0.5", f"controller.law={law}:infinite"])
    assert s["diverged"] == {"agent": 2, "tick": 50, "t": 0.05, "quantity": "command"}
    assert s["verdict"] == "diverged" and s["ticks"] == 50


@pytest.mark.slow
@pytest.mark.parametrize("law", ["builtin", "coasting"])
def test_a_law_with_no_number_where_the_state_collided_collided(tmp_path: Path, law: str
                                                                ) -> None:
    """The state at the tick whose command is not finite is judged: a follower landed on its
    neighbour (phi_i has no value there), or a law with no number past d_i = 0, was read
    'diverged, no collision there'."""
    laws = tmp_path / "laws.py"
    laws.write_text(LAWS)
    path = tmp_path / "onto.toml"
    path.write_text(ONTO.format(law="builtin" if law == "builtin" else f"{laws}:{law}"))
    cfg = config.load(path, ["controller.a_max=1e-300"] if law == "builtin" else [])
    out = tmp_path / "run"
    out.mkdir()
    s = inprocess.run(cfg, out)
    assert s["diverged"] == {"agent": 2, "tick": 2, "t": 1.0, "quantity": "command"}
    assert s["verdict"] == "collided" and s["collided_edges"] == ["2"]
    assert s["min_d"] == {"2": pytest.approx(-0.3)} and s["last_tick_judged"] == 2
    assert s["ticks"] == 2  # (the record: the state at tick 2 has no command)


@pytest.mark.slow
def test_a_divergence_behind_a_sense_latency_ends_at_its_tick(tmp_path: Path) -> None:
    """A law computes tick 300's command from a measurement sent 50 ticks before: the world
    stopped where it learnt of it (tick 255, judged 'up to tick 300'); it now steps every tick
    before the divergence, and judges the state at 300."""
    law = tmp_path / "laws.py"
    law.write_text(LAWS)
    s = run(tmp_path, ["run.duration=0.5", "links.sense.latency=0.05",
                       f"controller.law={law}:nan_at_300"])
    assert s["diverged"] == {"agent": 3, "tick": 300, "t": 0.3, "quantity": "command"}
    assert s["ticks"] == 300 and s["complete"] is True and s["last_tick_judged"] == 300
    assert s["verdict"] == "diverged"


@pytest.mark.slow
def test_fail_on_collision_refuses_a_diverged_run(tmp_path: Path) -> None:
    got = run_main(["up", PAPER, "--engine", "inprocess", "--out", tmp_path / "run",
                    "--no-plots", *[a for item in SPINNING for a in ("--set", item)],
                    "--fail-on-collision"])
    assert got.returncode == 3, got.stderr
    assert "DIVERGED" in got.stdout and "not finite at tick 1491" in got.stdout
    assert "no collision:" not in got.stdout


SWEEP = """
base = "{base}"
duration = 2.0
[grid]
"formation.omega" = [[0.0, 0.0, 0.0], [1e3, -1e3, 1e3]]
"""
STILL, SPUN = "[0.0, 0.0, 0.0]", "[1000.0, -1000.0, 1000.0]"  # as results.csv has them


@pytest.mark.slow  # three runs of 2 s
def test_the_batch_engine_gives_the_in_process_verdict(tmp_path: Path) -> None:
    """A batch with a diverging run: that run is the in-process engine's, verdict included, and
    results.csv says diverged, collided unknown."""
    spec = tmp_path / "sweep.toml"
    spec.write_text(SWEEP.format(base=PAPER))
    out = tmp_path / "sweep"
    sweep.execute(sweep.load(spec), out, jobs=1, engine="batch")
    with open(out / "results.csv") as f:
        rows = {r["formation.omega"]: r for r in csv.DictReader(f)}
    assert rows[STILL]["verdict"] == "safe" and rows[STILL]["collided"] == "False"
    assert rows[SPUN]["verdict"] == "diverged" and rows[SPUN]["collided"] == ""
    ref = run(tmp_path, SPINNING, "ref")
    got = strict(out / "runs" / rows[SPUN]["run"] / "summary.json")
    assert got["diverged"] == ref["diverged"] and got["ticks"] == ref["ticks"]


def test_finite_positions_give_finite_gaps_and_distances_however_far_apart() -> None:
    """|e_i| past 1.3e154 overflowed its sum of squares: d_i = inf from finite positions, and
    a run whose follower flew off (a law of 1e160) read as safe from inf. Now the lengths are
    finite where the positions are; only an infinite position gives an infinite one."""
    parent = np.array([-1, 0, 1])
    p = np.array([[0.0, 0.0, 0.0], [2e158, 0.0, 0.0], [2e158, 1.0, 0.0]])
    assert safety.edge_gaps(p, parent, 0.3).tolist() == [2e158 - 0.3, 1.0 - 0.3]
    assert safety.pair_distances(p, np.array([0]), np.array([2])).tolist() == [2e158]
    far = np.array([[0.0, 0.0, 0.0], [1e300, 1e300, 1e300], [np.inf, 0.0, 0.0]])
    assert np.isclose(safety.edge_lengths(far, parent)[0], np.sqrt(3) * 1e300)
    assert np.isinf(safety.edge_lengths(far, parent)[1])
    assert np.isnan(safety.edge_lengths(np.array([[0.0, 0, 0], [np.nan, 0, 0]]),
                                        np.array([-1, 0]))[0])


def test_tiny_vectors_have_their_length() -> None:
    """The sum of squares underflowed: |u| = 1e-300 read 0 (peak_u 0.0 of a run that pushed)."""
    from swarm import vectors

    assert vectors.length([1e-300, 0.0, 0.0]) == 1e-300
    assert vectors.length([3e-200, 4e-200, 0.0]) == pytest.approx(5e-200, rel=1e-15)
    assert vectors.length([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]]).tolist() == [0.0, 3.0]
