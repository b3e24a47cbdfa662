"""Tests of agents/cbf.py, the CBF-QP baseline of docs/baselines.md (Wang, Ames, Egerstedt 2017).

* ``constraint()``: its right-hand side b is checked against the exact time derivative of
  ``barrier()`` along the motion p(t) = p + v t + u t^2 / 2 of both robots, taken by a central
  finite difference, never against the formula it implements: b - a^T du = |dp| (dh/dt + gamma h^3),
  so dh/dt >= -gamma h^3 holds iff a^T du <= b.
* ``SafetyFilter.filter``: the output is the Euclidean projection of u_nom onto
  {u : a^T (u - u_j) <= b, |u|_inf <= a_max}, computed here independently from the KKT
  conditions (u = clip(u_nom - lambda a), lambda >= 0 found by bisection) and, on a few cases,
  by scipy's SLSQP; the fallback a_max sign(dp) and the counters.
* End to end through the in-process engine, and the config rule that cbf_qp needs a_max.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.cbf import SafetyFilter, barrier, constraint

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = settings(max_examples=300, deadline=None, database=None)

UNIT = arrays(np.float64, (3,), elements=st.floats(-1.0, 1.0))
VEL = arrays(np.float64, (3,), elements=st.floats(-5.0, 5.0))
DS = st.floats(0.05, 1.0)
GAP = st.floats(0.02, 5.0)  # |dp| - Ds, kept away from 0 so the finite difference stays outside
A_MAX = st.floats(0.5, 50.0)
GAMMA = st.floats(0.01, 10.0)


def direction(u: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(u))
    assume(n > 1e-2)
    return u / n


def box(scale: float):
    return arrays(np.float64, (3,), elements=st.floats(-scale, scale))


def fd_hdot(dp, dv, u_i, u_j, v_j, ds, a_max, step=1e-6) -> float:
    """dh/dt at t = 0 by a central difference of barrier() along both robots' motion."""
    p_j0, p_i0 = np.zeros(3), np.asarray(dp, float)
    v_j0, v_i0 = np.asarray(v_j, float), np.asarray(v_j, float) + dv

    def h(t: float) -> float:
        p_i = p_i0 + v_i0 * t + 0.5 * u_i * t * t
        p_j = p_j0 + v_j0 * t + 0.5 * u_j * t * t
        v_i = v_i0 + u_i * t
        v_j_t = v_j0 + u_j * t
        return barrier(p_i - p_j, v_i - v_j_t, ds, a_max)

    return (h(step) - h(-step)) / (2.0 * step)


# ---- constraint() ----------------------------------------------------------------------------


def test_constraint_by_hand_1d():
    # dp = (1,0,0), dv = (-1,0,0), Ds = 0.5, a_max = 2, gamma = 1: sqrt(4*2*0.5) = 2, h = 2 - 1 = 1,
    # b = 1*1*1 - 1 + 1 + 2*2*(-1)/2 = -1.
    dp, dv = np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])
    assert barrier(dp, dv, 0.5, 2.0) == pytest.approx(1.0)
    a, b = constraint(dp, dv, 0.5, 2.0, 1.0)
    np.testing.assert_array_equal(a, -dp)
    assert b == pytest.approx(-1.0)


def test_barrier_nan_inside():
    assert math.isnan(barrier(np.array([0.3, 0, 0]), np.zeros(3), 0.3, 1.0))
    assert math.isnan(barrier(np.array([0.1, 0.1, 0]), np.zeros(3), 0.3, 1.0))


@SETTINGS
@given(UNIT, GAP, DS, VEL, VEL, box(20.0), box(20.0), A_MAX, GAMMA)
def test_constraint_b_is_the_derivative_of_h(d, gap, ds, dv, v_j, u_i, u_j, a_max, gamma):
    dp = direction(d) * (ds + gap)
    s = float(np.linalg.norm(dp))
    a, b = constraint(dp, dv, ds, a_max, gamma)
    np.testing.assert_allclose(a, -dp, rtol=0, atol=0)
    du = u_i - u_j
    h = barrier(dp, dv, ds, a_max)
    hdot = fd_hdot(dp, dv, u_i, u_j, v_j, ds, a_max)
    lhs = b - float(a @ du)
    rhs = s * (hdot + gamma * h**3)
    scale = 1.0 + abs(b) + abs(float(a @ du)) + abs(s * gamma * h**3)
    assert abs(lhs - rhs) <= 1e-5 * scale, (lhs, rhs, scale)
    # Hence: dh/dt >= -gamma h^3 iff a^T du <= b (away from the boundary).
    tol = 1e-4 * scale
    if abs(lhs) > tol:
        assert (hdot >= -gamma * h**3) == (float(a @ du) <= b)


@SETTINGS
@given(UNIT, GAP, DS, VEL, A_MAX, GAMMA)
def test_constraint_b_independent_of_frame_velocity(d, gap, ds, dv, a_max, gamma):
    """Only relative quantities matter: a common velocity and acceleration of both robots
    leave dh/dt unchanged, and b is the value of |dp| (dh/dt + gamma h^3) at du = 0."""
    dp = direction(d) * (ds + gap)
    s = float(np.linalg.norm(dp))
    common_u = np.array([3.0, -2.0, 1.0])
    _, b = constraint(dp, dv, ds, a_max, gamma)
    h = barrier(dp, dv, ds, a_max)
    for v_j in (np.zeros(3), np.array([4.0, -1.0, 2.5])):
        hdot = fd_hdot(dp, dv, common_u, common_u, v_j, ds, a_max)
        assert b == pytest.approx(s * (hdot + gamma * h**3), rel=1e-5, abs=1e-5)


# ---- SafetyFilter.filter ---------------------------------------------------------------------


def project(u_nom: np.ndarray, a: np.ndarray, rhs: float, a_max: float) -> np.ndarray:
    """argmin |u - u_nom|^2 s.t. a^T u <= rhs, |u|_inf <= a_max, from the KKT conditions:
    u(lambda) = clip(u_nom - lambda a), a^T u(lambda) is non-increasing in lambda >= 0."""
    def u_of(lam: float) -> np.ndarray:
        return np.clip(u_nom - lam * a, -a_max, a_max)

    if float(a @ u_of(0.0)) <= rhs:
        return u_of(0.0)
    lo, hi = 0.0, 1.0
    while float(a @ u_of(hi)) > rhs:
        hi *= 2.0
        assert hi < 1e30, "infeasible"
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(a @ u_of(mid)) > rhs:
            lo = mid
        else:
            hi = mid
    return u_of(hi)


def random_case(d, gap, ds, dv, a_max, gamma, u_nom_scaled, u_j_scaled):
    dp = direction(d) * (ds + gap)
    u_nom = u_nom_scaled * a_max
    u_j = u_j_scaled * a_max
    a, b = constraint(dp, dv, ds, a_max, gamma)
    rhs = b + float(a @ u_j)
    return dp, u_nom, u_j, a, b, rhs


SCALED3 = arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0))
SCALED1 = arrays(np.float64, (3,), elements=st.floats(-1.0, 1.0))


@SETTINGS
@given(UNIT, GAP, DS, VEL, A_MAX, GAMMA, SCALED3, SCALED1)
def test_filter_is_the_projection_when_feasible(d, gap, ds, dv, a_max, gamma, un, uj):
    dp, u_nom, u_j, a, b, rhs = random_case(d, gap, ds, dv, a_max, gamma, un, uj)
    best = -a_max * float(np.abs(dp).sum())  # min over the box of a^T u
    scale = 1.0 + abs(rhs) + a_max * float(np.abs(dp).sum())
    assume(rhs >= best + 1e-6 * scale)  # strictly feasible
    f = SafetyFilter(ds, a_max, gamma)
    u = f.filter(u_nom, dp, dv, u_j)
    assert f.infeasible == 0 and f.solves == 1
    assert u.shape == (3,)
    assert float(a @ (u - u_j)) <= b + 1e-7 * scale
    assert float(np.max(np.abs(u))) <= a_max * (1 + 1e-12)
    ref = project(u_nom, a, rhs, a_max)
    np.testing.assert_allclose(u, ref, atol=1e-6 * (1.0 + a_max), rtol=0)
    assert f.active == (1 if float(a @ u_nom) > rhs else 0)


@SETTINGS
@given(UNIT, GAP, DS, VEL, A_MAX, GAMMA, SCALED1, SCALED1)
def test_filter_returns_u_nom_when_it_is_feasible(d, gap, ds, dv, a_max, gamma, un, uj):
    dp, u_nom, u_j, a, b, rhs = random_case(d, gap, ds, dv, a_max, gamma, un, uj)
    assume(float(a @ u_nom) <= rhs - 1e-9 * (1 + abs(rhs)))
    f = SafetyFilter(ds, a_max, gamma)
    u = f.filter(u_nom, dp, dv, u_j)
    np.testing.assert_allclose(u, u_nom, atol=1e-9 * (1 + a_max), rtol=0)
    assert (f.solves, f.active, f.infeasible) == (1, 0, 0)


def test_filter_matches_slsqp():
    from scipy.optimize import minimize

    rng = np.random.default_rng(5)
    checked = 0
    while checked < 25:
        ds, a_max, gamma = rng.uniform(0.1, 0.5), rng.uniform(1, 20), rng.uniform(0.1, 5)
        d = rng.normal(size=3)
        dp = d / np.linalg.norm(d) * (ds + rng.uniform(0.05, 2.0))
        dv = rng.uniform(-3, 3, 3)
        u_nom, u_j = rng.uniform(-2, 2, 3) * a_max, rng.uniform(-1, 1, 3) * a_max
        a, b = constraint(dp, dv, ds, a_max, gamma)
        rhs = b + float(a @ u_j)
        if not rhs > -a_max * np.abs(dp).sum() + 1e-3:
            continue  # infeasible: the fallback case, tested below
        res = minimize(lambda x: float((x - u_nom) @ (x - u_nom)), np.zeros(3),
                       jac=lambda x: 2 * (x - u_nom), method="SLSQP",
                       bounds=[(-a_max, a_max)] * 3,
                       constraints=[{"type": "ineq", "fun": lambda x: rhs - float(a @ x),
                                     "jac": lambda x: -a}],
                       options={"ftol": 1e-14, "maxiter": 500})
        assert res.success, res.message
        u = SafetyFilter(ds, a_max, gamma).filter(u_nom, dp, dv, u_j)
        np.testing.assert_allclose(u, res.x, atol=1e-5 * (1 + a_max))
        checked += 1


# ---- fallback and counters -------------------------------------------------------------------


@settings(max_examples=100, deadline=None, database=None)
@given(UNIT, st.floats(0.0, 0.999), DS, VEL, A_MAX, GAMMA, SCALED3, SCALED1)
def test_fallback_inside_the_safety_distance(d, frac, ds, dv, a_max, gamma, un, uj):
    # frac stops short of 1: direction(d) * ds can round to a norm one ulp above ds, which is
    # outside; the boundary itself is the exact case below
    dp = direction(d) * ds * frac
    f = SafetyFilter(ds, a_max, gamma)
    u = f.filter(un * a_max, dp, dv, uj * a_max)
    np.testing.assert_array_equal(u, a_max * np.sign(dp))
    assert (f.solves, f.infeasible, f.active) == (1, 1, 0)


def test_fallback_exactly_at_the_safety_distance():
    f = SafetyFilter(0.3, 2.0, 1.0)
    u = f.filter(np.zeros(3), np.array([0.0, -0.3, 0.0]), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(u, [0.0, -2.0, 0.0])
    assert (f.solves, f.infeasible) == (1, 1)


def test_fallback_when_the_box_cannot_satisfy_the_constraint():
    # Closing at 10 m/s from 0.5 m outside Ds with a_max = 1: h = sqrt(2) - 10 < 0 and
    # b ~ -647, i.e. u_x >= 647 would be needed; the box gives at most 1.
    ds, a_max, gamma = 0.5, 1.0, 1.0
    dp, dv, u_j = np.array([1.0, 0.0, 0.0]), np.array([-10.0, 0.0, 0.0]), np.zeros(3)
    a, b = constraint(dp, dv, ds, a_max, gamma)
    assert b + float(a @ u_j) < -a_max * np.abs(dp).sum()  # really infeasible
    f = SafetyFilter(ds, a_max, gamma)
    u = f.filter(np.array([0.3, 0.2, -0.1]), dp, dv, u_j)
    np.testing.assert_array_equal(u, [1.0, 0.0, 0.0])
    assert (f.solves, f.infeasible, f.active) == (1, 1, 1)
    # The fallback is the box point that comes closest to satisfying the constraint.
    assert float(a @ u) == pytest.approx(-a_max * np.abs(dp).sum())


@settings(max_examples=100, deadline=None, database=None)
@given(UNIT, st.floats(0.02, 1.0), DS, st.floats(8.0, 30.0), box(1.0), st.floats(0.5, 5.0),
       GAMMA, SCALED3, SCALED1)
def test_infeasible_box_always_falls_back(d, gap, ds, closing, side, a_max, gamma, un, uj):
    """Closing fast on the neighbour with a small box: no admissible input, so the fallback."""
    g = direction(d)
    dp = g * (ds + gap)
    dv = -closing * g + side
    u_nom, u_j = un * a_max, uj * a_max
    a, b = constraint(dp, dv, ds, a_max, gamma)
    rhs = b + float(a @ u_j)
    assume(rhs < -a_max * float(np.abs(dp).sum()) - 1e-6 * (1 + abs(rhs)))
    f = SafetyFilter(ds, a_max, gamma)
    u = f.filter(u_nom, dp, dv, u_j)
    np.testing.assert_array_equal(u, a_max * np.sign(dp))
    assert (f.solves, f.infeasible, f.active) == (1, 1, 1)


def test_counters_over_a_sequence():
    rng = np.random.default_rng(11)
    ds, a_max, gamma = 0.3, 5.0, 1.0
    f = SafetyFilter(ds, a_max, gamma)
    want_inf = want_act = 0
    n = 400
    for k in range(n):
        d = rng.normal(size=3)
        dist = rng.choice([rng.uniform(0.0, ds), ds + rng.uniform(0.01, 2.0)], p=[0.15, 0.85])
        dp = d / np.linalg.norm(d) * dist
        dv = rng.uniform(-6, 6, 3)
        u_nom, u_j = rng.uniform(-8, 8, 3), rng.uniform(-a_max, a_max, 3)
        u = f.filter(u_nom, dp, dv, u_j)
        if dist <= ds:
            want_inf += 1
            continue
        a, b = constraint(dp, dv, ds, a_max, gamma)
        rhs = b + float(a @ u_j)
        if float(a @ u_nom) > rhs:
            want_act += 1
        if rhs < -a_max * np.abs(dp).sum():
            want_inf += 1
            np.testing.assert_array_equal(u, a_max * np.sign(dp))
    assert f.solves == n
    assert f.infeasible == want_inf and 0 < want_inf < n
    assert f.active == want_act and 0 < want_act < n


# ---- end to end ------------------------------------------------------------------------------


@pytest.mark.slow
def test_paper_with_cbf_qp_in_process(tmp_path):
    from swarm import config
    from swarm.engines import inprocess

    cfg = config.load(ROOT / "configs" / "paper.toml",
                      ["controller.barrier=cbf_qp", "controller.a_max=20", "run.duration=6"])
    summary = inprocess.run(cfg, tmp_path)
    ctl = summary["controller"]
    assert sorted(ctl) == ["2", "3", "4"]  # the leader runs no filter
    for agent in ("2", "3", "4"):
        st_ = ctl[agent]
        assert st_["qp_solves"] > 0
        assert 0 <= st_["qp_infeasible"] <= st_["qp_solves"]
        assert 0 <= st_["qp_active"] <= st_["qp_solves"]
    assert set(summary["min_d"]) == {"2", "3", "4"}
    # Known to be tight (agent 4 comes within a fraction of a millimetre): assert > 0 only.
    for agent, d in summary["min_d"].items():
        assert d > 0, (agent, d)
    assert summary["collided"] is False
    assert summary["peak_u"] <= 20.0 * math.sqrt(3) + 1e-9


def test_cbf_qp_without_a_max_is_a_config_error():
    from swarm import config

    with pytest.raises(config.ConfigError) as exc:
        config.load(ROOT / "configs" / "paper.toml", ["controller.barrier=cbf_qp"])
    assert exc.value.path == "controller.a_max"
    assert "controller.a_max" in str(exc.value)
