"""The paper's claims, checked on the emulator (in-process engine, perfect links).

Tang, Cunha, Hamel, Silvestre, "Constructive barrier feedback for collision avoidance in
leader-follower formation control": Lemma 1 / Theorem 1 / Proposition 1 (d_i > 0, convergence
to the desired formation or to the unstable set point), the simulation of Section IV
(collision without the barrier, none with it), and agreement of the sampled engine with an
independent high-accuracy integration of the continuous closed loop.

Run with ``-s`` to see the convergence-order table of the sampled engine.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, assume, given, settings, target
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from swarm import config
from swarm.engines import inprocess
from swarm import safety
from swarm.safety import SafetyMonitor
from swarm.roles.recorder.recorder import Recorder
from swarm.scenario import Scenario

pytestmark = pytest.mark.slow  # whole closed-loop runs of the paper's scenarios: not the fast tier

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


# ---- helpers ---------------------------------------------------------------------------------

#: Each example is a whole simulation, so a failure is reported as found rather than shrunk
#: (shrinking would rerun the simulation hundreds of times).
NO_SHRINK = [Phase.explicit, Phase.generate, Phase.target]


def simulate(cfg: dict) -> tuple[Scenario, dict, dict]:
    """Run a validated config in process without writing files: (scenario, arrays, verdict)."""
    scenario = Scenario.from_config(cfg)
    recorder = Recorder(scenario)
    monitor = SafetyMonitor(scenario.parent, cfg["controller"]["r"])
    inprocess.simulate(scenario, recorder, monitor)
    return scenario, recorder.arrays(), safety.verdict(monitor, complete=True)


def unit(x) -> list[float]:
    x = np.asarray(x, dtype=float)
    return list(x / np.linalg.norm(x))


def vec(lo: float, hi: float):
    return st.tuples(*[st.floats(lo, hi, allow_nan=False, allow_infinity=False)] * 3).map(
        np.array)


def direction():
    """A unit vector, drawn from a non-degenerate box (rejects near-zero draws)."""
    return vec(-1.0, 1.0).filter(lambda v: np.linalg.norm(v) > 0.2).map(
        lambda v: v / np.linalg.norm(v))


def tracking_errors(arrays: dict) -> np.ndarray:
    """|p_i - p*_i| for every follower and tick, (T, N-1)."""
    return np.linalg.norm(arrays["p"] - arrays["p_star"], axis=-1)[:, 1:]


# ---- a. Lemma 1 / Theorem 1 item 1 / Proposition 1 item 1: d_i stays positive -----------------


@st.composite
def safety_case(draw):
    """A chain of 2-4 agents, static leader, random formation (static or rotating, |omega| <= 1
    rad/s per axis), random start with every d_i(0) > 0: each follower is placed at a random gap
    from its neighbour (down to 1 cm), often closing on it at up to 2 m/s, and in half the cases
    its desired place is on the far side of the neighbour, so the nominal law pushes it through.
    With k_o as low as 1 this drives d_i down to ~1e-4 m (checked against an independent
    integration of the continuous loop while writing this test), far into the barrier."""
    n = draw(st.integers(2, 4))
    r = draw(st.floats(0.1, 0.5))
    dt = draw(st.sampled_from([5e-4, 1e-3]))
    nominal = draw(st.sampled_from(["distributed", "communicated"]))
    rotating = draw(st.booleans())
    omega = draw(vec(-1.0, 1.0)) if rotating else np.zeros(3)
    agents = [{"p0": [0.0, 0.0, 0.0], "v0": [0.0, 0.0, 0.0]}]
    p_prev, v_prev = np.zeros(3), np.zeros(3)
    for _ in range(1, n):
        b = draw(direction())
        e0 = (r + draw(st.floats(0.01, 1.2))) * b + draw(vec(-0.05, 0.05))
        d0 = float(np.linalg.norm(e0)) - r
        assume(d0 > 0.005)  # d_i(0) > 0 (the jitter can break it), phi_i(0) bounded
        g0 = e0 / np.linalg.norm(e0)
        nu0 = -draw(st.floats(0.0, 2.0)) * g0 + draw(vec(-0.3, 0.3))
        through = draw(st.booleans())
        g_star = unit(-g0 + draw(vec(-0.2, 0.2))) if through else list(draw(direction()))
        p, v = p_prev + e0, v_prev + nu0
        agents.append({
            "p0": list(p), "v0": list(v),
            "edge": {"c": r + draw(st.floats(0.3, 1.5)), "g": g_star},
            "gains": {"kp": draw(st.floats(2.0, 20.0)), "kv": draw(st.floats(1.0, 15.0)),
                      "ko": draw(st.floats(1.0, 15.0))},
        })
        p_prev, v_prev = p, v
    raw = {"run": {"duration": 1.0, "dt": dt},
           "controller": {"r": r, "nominal": nominal, "barrier": "divergent_flow"},
           "formation": {"omega": list(omega)},
           "agents": agents}
    return config.validate(raw)


@settings(max_examples=15, deadline=None, database=None, phases=NO_SHRINK, print_blob=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(safety_case())
def test_gaps_stay_positive_for_random_starts(cfg):
    scenario, a, verdict = simulate(cfg)
    assert np.all(a["d"][0] > 0)
    min_d = a["d"].min(axis=0)
    target(-math.log(max(float(min_d.min()), 1e-12)), label="-log min d")
    assert np.all(min_d > 0), f"d_i crossed zero: min d = {min_d}"
    assert not verdict["collided"]
    # phi_i and u_i stay bounded (finite, and no blow-up) along the run
    assert np.all(np.isfinite(a["phi"])) and np.all(np.isfinite(a["u"]))
    assert np.all(np.isfinite(a["p"]))


@st.composite
def converging_case(draw):
    """2-3 agents, none starting behind its neighbour (g_i(0)^T g*_i > -0.5), gains chosen so
    that the linearization at the desired equilibrium is fast: with h ~ eta = 1 there, the
    transverse error obeys e'' = -k_p e - k_v e', and the radial one e'' = -k_p e - (k_v + k_o /
    (c - r)) e' (the barrier adds damping k_o/d along g). Slowest rate >= k_p / b >= 1.2 /s, so
    after 12 s a unit-size error is down by e^-8 or more beyond the transient."""
    n = draw(st.integers(2, 3))
    r = draw(st.floats(0.1, 0.4))
    nominal = draw(st.sampled_from(["distributed", "communicated"]))
    agents = [{"p0": [0.0, 0.0, 0.0], "v0": [0.0, 0.0, 0.0]}]
    p_prev, v_prev = np.zeros(3), np.zeros(3)
    for _ in range(1, n):
        g_star = draw(direction())
        c = r + draw(st.floats(0.4, 1.2))
        b = draw(direction())
        assume(float(b @ g_star) > -0.5)
        e0 = (r + draw(st.floats(0.1, 1.2))) * b
        kp = draw(st.floats(6.0, 16.0))
        kv = 2.0 * draw(st.floats(0.7, 1.0)) * math.sqrt(kp)
        ko = draw(st.floats(0.2, 1.0)) * (kp / 1.2 - kv) * (c - r)
        p, v = p_prev + e0, v_prev + draw(vec(-0.3, 0.3))
        agents.append({"p0": list(p), "v0": list(v),
                       "edge": {"c": c, "g": list(g_star)},
                       "gains": {"kp": kp, "kv": kv, "ko": ko}})
        p_prev, v_prev = p, v
    raw = {"run": {"duration": 12.0, "dt": 2e-3},
           "controller": {"r": r, "nominal": nominal, "barrier": "divergent_flow"},
           "agents": agents}
    return config.validate(raw)


@settings(max_examples=5, deadline=None, database=None, phases=NO_SHRINK, print_blob=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(converging_case())
def test_random_starts_not_behind_converge_to_the_desired_formation(desired_velocities, cfg):
    scenario, a, verdict = simulate(cfg)
    assert np.all(a["d"].min(axis=0) > 0)
    err = tracking_errors(a)
    assert err[-1].max() < 0.01, f"final tracking errors {err[-1]}"
    assert np.linalg.norm(a["v"][-1] - desired_velocities(scenario.formation, a["t"][-1]),
                          axis=-1).max() < 0.05


# ---- b. Section IV: collision without the barrier, none with it --------------------------------


def _load_run(out: Path) -> tuple[dict, dict]:
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return summary, arrays


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory) -> dict[str, tuple[dict, dict]]:
    """configs/paper.toml with the barrier off (through the real CLI) and on (in process)."""
    out_none = tmp_path_factory.mktemp("paper_none")
    proc = subprocess.run(
        [sys.executable, "-m", "swarm", "up", str(CONFIGS / "paper.toml"), "--engine",
         "inprocess", "--out", str(out_none), "--no-plots", "--set", "controller.barrier=none"],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    out_df = tmp_path_factory.mktemp("paper_df")
    inprocess.run(config.load(CONFIGS / "paper.toml"), out_df)
    return {"none": _load_run(out_none), "divergent_flow": _load_run(out_df)}


def test_paper_nominal_law_alone_collides(paper_runs):
    summary, a = paper_runs["none"]
    assert summary["config"]["controller"]["barrier"] == "none"
    assert summary["collided"] is True
    assert any(v < 0 for v in summary["min_d"].values())
    assert a["d"].min() < 0  # the trajectory itself, not only the summary
    assert summary["verdict"] == "collided" and summary["monitor"]["edge_alerts"] > 0


def test_paper_barrier_prevents_collision_and_converges(paper_runs):
    summary, a = paper_runs["divergent_flow"]
    assert summary["config"]["controller"]["barrier"] == "divergent_flow"
    assert summary["collided"] is False
    assert all(v > 0 for v in summary["min_d"].values())
    assert np.all(a["d"] > 0)
    assert summary["set_points"] == {"2": "desired", "3": "desired", "4": "desired"}
    assert summary["final_tracking_error"] < 0.01
    # the same start: both runs begin from the paper's initial velocities
    v0 = np.array([[0, 0, 0], [0.2, 0, 0], [-0.2, 0, 0], [0, -1, 0]], dtype=float)
    np.testing.assert_array_equal(a["v"][0], v0)
    np.testing.assert_array_equal(paper_runs["none"][1]["p"][0], a["p"][0])


def test_paper_barrier_does_not_alter_the_nominal_limit(paper_runs):
    """'without altering the performance of the nominal controller': both runs end at the same
    (desired) formation."""
    p_none = paper_runs["none"][1]["p"][-1]
    p_df = paper_runs["divergent_flow"][1]["p"][-1]
    p_star = paper_runs["divergent_flow"][1]["p_star"][-1]
    assert np.abs(p_none - p_star).max() < 0.01
    assert np.abs(p_df - p_star).max() < 0.01


# ---- c. the unstable set point (Lemma 2 item 2) -------------------------------------------------


@pytest.fixture(scope="module")
def unstable_runs(tmp_path_factory) -> dict[str, tuple[dict, dict]]:
    out = {}
    for name, overrides in [("exact", []),
                            ("perturbed", ["agents[1].p0=[-0.5, 0.001, 0.0]"])]:
        d = tmp_path_factory.mktemp(f"unstable_{name}")
        inprocess.run(config.load(CONFIGS / "unstable.toml", overrides), d)
        out[name] = _load_run(d)
    return out


def test_exact_collinear_start_stays_at_the_unstable_set_point(unstable_runs):
    summary, a = unstable_runs["exact"]
    assert summary["set_points"] == {"2": "unstable"}
    assert summary["collided"] is False
    assert np.all(a["d"] > 0)
    cfg = summary["config"]
    r, c = cfg["controller"]["r"], cfg["agents"][1]["edge"]["c"]
    g_star = np.array(cfg["agents"][1]["edge"]["g"])
    e_end = a["p"][-1, 1] - a["p"][-1, 0]
    e_tilde = e_end - c * g_star
    # e~_2 -> -(r + c_2) g*_2: agent 2 ends at distance ~r behind its neighbour
    assert np.linalg.norm(e_tilde + (r + c) * g_star) < 0.05
    assert np.linalg.norm(e_end) - r < 0.05


def test_divergent_flow_tends_to_minus_alpha0_over_ko_at_the_set_point(unstable_runs):
    """Lemma 1 item 3 / Lemma 2 proof: if d -> 0 with alpha -> alpha0 > 0, then d'/d -> -alpha0
    / k_o. At the set point g_2 = -g*_2, e~_2 = -(r + c) g*_2, so alpha0 = k_p h(|e~|^2)(r + c).
    Checked on the approach, while the sampled barrier still resolves d (d > 2 k_o dt)."""
    summary, a = unstable_runs["exact"]
    cfg = summary["config"]
    r, c = cfg["controller"]["r"], cfg["agents"][1]["edge"]["c"]
    eta, dt = cfg["controller"]["eta"], cfg["run"]["dt"]
    kp, ko = cfg["agents"][1]["gains"]["kp"], cfg["agents"][1]["gains"]["ko"]
    alpha0 = kp * eta / math.sqrt(1 + (r + c) ** 2) * (r + c)
    d, phi = a["d"][:, 0], a["phi"][:, 0]
    resolved = np.nonzero(d > 2 * ko * dt)[0]
    k = resolved[-1]
    assert d[k] < 0.05  # d really did approach 0
    assert phi[k] == pytest.approx(-alpha0 / ko, rel=0.03)
    assert np.all(phi[: k + 1] < 0.05)  # the gap closes monotonically on the way


@pytest.mark.xfail(strict=True, reason=(
    "sampled-data artefact: once d_2 < k_o dt / 2 the zero-order-hold barrier -k_o g d'/d "
    "overshoots each step (|1 - k_o dt / d| > 1), so near the unstable set point the follower "
    "chatters at ~5 m/s with |u_2| ~ 1e4 m/s^2 instead of coming to rest with bounded u "
    "(Lemma 2 items 1-2)"))
def test_unstable_set_point_is_reached_at_rest_with_bounded_input(unstable_runs):
    summary, a = unstable_runs["exact"]
    t = a["t"]
    last = t > t[-1] - 5.0
    assert np.linalg.norm(a["v"][last, 1], axis=-1).max() < 0.05  # nu~_2 -> 0
    assert np.linalg.norm(a["u"][:, 1], axis=-1).max() < 100.0  # u_2 bounded


def test_perturbed_start_leaves_the_unstable_set_point(unstable_runs):
    summary, a = unstable_runs["perturbed"]
    np.testing.assert_array_equal(a["p"][0, 1], [-0.5, 0.001, 0.0])
    assert summary["set_points"] == {"2": "desired"}
    assert summary["collided"] is False
    assert np.all(a["d"] > 0)
    assert summary["final_tracking_error"] < 0.01


# ---- d. agreement with an independent integration of the continuous closed loop ---------------


def paper_closed_loop(raw: dict, nominal: str):
    """The right-hand side of the paper's closed loop for a chain with a static formation and a
    leader holding its start, written from eqs. (1), (3), (4), (u_n)/(u_nd), (7) alone."""
    agents = raw["agents"]
    n = len(agents)
    r = raw["controller"]["r"]
    eta = raw["controller"].get("eta", 1.0)
    p1_star = np.array(agents[0]["p0"], dtype=float)
    kp = [a["gains"]["kp"] for a in agents]
    kv = [a["gains"]["kv"] for a in agents]
    ko = [a["gains"].get("ko", 0.0) for a in agents]
    e_star = [None] + [a["edge"]["c"] * np.array(a["edge"]["g"], dtype=float)
                       / np.linalg.norm(a["edge"]["g"]) for a in agents[1:]]

    def rhs(t, y):
        p = y[: 3 * n].reshape(n, 3)
        v = y[3 * n:].reshape(n, 3)
        u = np.zeros((n, 3))
        u[0] = -kp[0] * (p[0] - p1_star) - kv[0] * v[0]  # leader: PD on p*_1, p*_1'' = 0
        for i in range(1, n):
            e = p[i] - p[i - 1]
            nu = v[i] - v[i - 1]
            e_t = e - e_star[i]
            dist = math.sqrt(e @ e)
            g = e / dist
            phi = (g @ nu) / (dist - r)
            u_prev = u[i - 1] if nominal == "communicated" else np.zeros(3)  # u*_{i-1} = 0
            u_n = (-kp[i] * eta / math.sqrt(1 + e_t @ e_t) * e_t
                   - kv[i] * eta / math.sqrt(1 + math.sqrt(nu @ nu)) * nu + u_prev)
            u[i] = u_n - ko[i] * g * phi
        return np.concatenate([v.ravel(), u.ravel()])

    y0 = np.concatenate([np.ravel([a["p0"] for a in agents]),
                         np.ravel([a.get("v0", [0.0, 0.0, 0.0]) for a in agents])]).astype(float)
    return rhs, y0


@pytest.mark.parametrize("nominal", ["distributed", "communicated"])
def test_engine_converges_to_the_continuous_closed_loop_at_first_order(nominal):
    raw = tomllib.loads((CONFIGS / "paper.toml").read_text())
    assert raw["leader"]["trajectory"] == "static" and "formation" not in raw
    horizon = 3.0
    grid = np.round(np.arange(0.0, horizon + 1e-9, 0.02), 12)  # on every dt grid
    rhs, y0 = paper_closed_loop(raw, nominal)
    n = len(raw["agents"])
    sol = solve_ivp(rhs, (0.0, horizon), y0, method="DOP853", rtol=1e-10, atol=1e-12,
                    t_eval=grid)
    assert sol.success
    ref = sol.y[: 3 * n].T.reshape(len(grid), n, 3)
    # the reference itself is far more accurate than any engine error below
    check = solve_ivp(rhs, (0.0, horizon), y0, method="Radau", rtol=1e-9, atol=1e-11,
                      t_eval=grid)
    ref_err = np.abs(check.y[: 3 * n].T.reshape(len(grid), n, 3) - ref).max()

    dts = [4e-3, 2e-3, 1e-3, 5e-4]
    errors = []
    for dt in dts:
        doc = tomllib.loads((CONFIGS / "paper.toml").read_text())
        doc["run"]["duration"] = horizon
        doc["run"]["dt"] = dt
        doc["controller"]["nominal"] = nominal
        _, a, _ = simulate(config.validate(doc))
        idx = np.round(grid / dt).astype(int)
        np.testing.assert_allclose(a["t"][idx], grid, atol=1e-12)
        assert np.all(a["d"] > 0)
        errors.append(float(np.abs(a["p"][idx] - ref).max()))
    errors = np.array(errors)
    orders = np.log2(errors[:-1] / errors[1:])
    print(f"\n[{nominal}] max |p_engine - p_ref| over t in [0, {horizon}] s "
          f"(reference self-check {ref_err:.1e} m)")
    for dt, err in zip(dts, errors):
        print(f"  dt = {dt:.0e} s: {err:.4e} m   err/dt = {err / dt:.4f} m/s")
    print("  observed orders:", ", ".join(f"{o:.3f}" for o in orders))
    assert ref_err < 1e-2 * errors.min()
    assert np.all(np.diff(errors) < 0), errors
    assert np.all((orders > 0.8) & (orders < 2.2)), orders
    assert errors[-1] < 5e-3  # at dt = 5e-4 the engine is within 5 mm of the continuous loop


# ---- e. a rotating formation ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def rotating_run(tmp_path_factory) -> tuple[dict, dict]:
    d = tmp_path_factory.mktemp("rotating")
    inprocess.run(config.load(CONFIGS / "rotating.toml"), d)
    return _load_run(d)


def test_rotating_formation_converges_without_collision(rotating_run):
    summary, a = rotating_run
    assert summary["collided"] is False
    assert np.all(a["d"] > 0)
    assert summary["set_points"] == {"2": "desired", "3": "desired", "4": "desired"}
    assert summary["final_tracking_error"] < 0.01


def test_rotating_formation_edges_match_a_hand_computed_rotation(rotating_run):
    """e*_i(t) = c_i exp(t Omega*) g*_i(0): with omega = w z this is a rotation about z by w t,
    computed here without swarm.reference. The formation really turns (by w T rad), and the
    followers' relative positions follow it; the leader is on its circle."""
    summary, a = rotating_run
    cfg = summary["config"]
    w = cfg["formation"]["omega"]
    assert w[0] == 0 and w[1] == 0 and w[2] != 0
    T = a["t"][-1]
    angle = w[2] * T
    Rz = np.array([[math.cos(angle), -math.sin(angle), 0.0],
                   [math.sin(angle), math.cos(angle), 0.0],
                   [0.0, 0.0, 1.0]])
    p = a["p"][-1]
    for i, agent in enumerate(cfg["agents"][1:], start=1):
        parent = agent["parent"] - 1
        c, g0 = agent["edge"]["c"], np.array(agent["edge"]["g"])
        e_star = c * Rz @ g0
        e = p[i] - p[parent]
        assert np.linalg.norm(e - e_star) < 0.01, (i + 1, e, e_star)
        if abs(g0[2]) < 0.99:  # an edge not along the axis really moved
            assert np.linalg.norm(e - c * g0) > 0.1
        # relative velocity nu_i -> Omega* e*_i
        nu = a["v"][-1, i] - a["v"][-1, parent]
        assert np.linalg.norm(nu - np.cross(w, e_star)) < 0.01
    lead = cfg["leader"]
    phase = lead["omega"] * T + lead["phase"]
    on_circle = np.array(lead["center"]) + lead["radius"] * np.array(
        [math.cos(phase), math.sin(phase), 0.0])
    assert np.linalg.norm(p[0] - on_circle) < 1e-3
