"""Unit tests of agents/control.py against the paper's equations (Sections III-IV).

Every expected value here is written again by hand from the paper (or from numpy primitives),
never by calling the function under test, so a sign or a factor slipped into control.py fails.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents import control
from swarm.vectors import cross, norm, skew

FINITE = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
VEC = arrays(np.float64, (3,), elements=FINITE)
GAIN = st.floats(0.1, 30.0)
ETA = st.floats(0.1, 5.0)
R = st.floats(0.05, 1.0)
SETTINGS = settings(max_examples=150, deadline=None, database=None)


def nonzero(v: np.ndarray, at_least: float = 1e-3) -> bool:
    return float(np.linalg.norm(v)) > at_least


def skew_by_hand(w: np.ndarray) -> np.ndarray:
    """[w]_x written out element by element, independent of swarm.vectors.skew."""
    return np.array([[0.0, -w[2], w[1]],
                     [w[2], 0.0, -w[0]],
                     [-w[1], w[0], 0.0]])


def h_by_hand(s: float, eta: float) -> float:
    return eta / np.sqrt(1.0 + s)


def nominal_by_hand(e, nu, e_star, omega, omega_dot, u_nb, kp, kv, eta):
    """Eq. (u_n): -k_p h(|e~|^2) e~ - k_v h(|nu~|) nu~ + (dOmega + Omega^2) e + u_{i-1}."""
    W = skew_by_hand(omega)
    Wd = skew_by_hand(omega_dot)
    e_t = e - e_star
    nu_t = nu - W @ e
    return (-kp * h_by_hand(e_t @ e_t, eta) * e_t
            - kv * h_by_hand(np.sqrt(nu_t @ nu_t), eta) * nu_t
            + (Wd + W @ W) @ e
            + u_nb)


# ---- cross, skew ----------------------------------------------------------------------------


@SETTINGS
@given(VEC, VEC)
def test_cross_equals_numpy_cross(a, b):
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), rtol=1e-12, atol=1e-12)


def test_cross_broadcasts_like_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 4, 3))
    b = rng.normal(size=(4, 3))
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cross(a[0, 0], b), np.cross(a[0, 0], b), atol=1e-12)


@SETTINGS
@given(VEC, VEC)
def test_skew_is_the_cross_product_matrix(w, y):
    S = skew(w)
    np.testing.assert_allclose(S, skew_by_hand(w), atol=0)
    np.testing.assert_allclose(S @ y, np.cross(w, y), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(S.T, -S, atol=0)  # so(3)


# ---- relative state, divergent flow ----------------------------------------------------------


@SETTINGS
@given(VEC, VEC, R)
def test_relative_state_definitions(e, nu, r):
    assume(nonzero(e))
    rel = control.relative_state(e, nu, r)
    dist = np.sqrt(e @ e)
    np.testing.assert_allclose(np.linalg.norm(rel.g), 1.0, rtol=1e-12)
    np.testing.assert_allclose(rel.g * dist, e, rtol=1e-12, atol=1e-12)  # g = e/|e|
    np.testing.assert_allclose(rel.d, dist - r, rtol=1e-12, atol=1e-12)  # d = |e| - r
    np.testing.assert_allclose(rel.d_dot, (e @ nu) / dist, rtol=1e-9, atol=1e-9)  # g^T nu
    np.testing.assert_array_equal(rel.e, e)
    np.testing.assert_array_equal(rel.nu, nu)


@settings(max_examples=60, deadline=None, database=None)
@given(VEC, VEC, R)
def test_d_dot_is_the_time_derivative_of_d(e0, nu, r):
    """The paper's 'straightforward computation' d_i' = g_i^T nu_i, checked by differentiating
    d(t) = |e0 + nu t| - r numerically (central difference, exact up to O(eps^2))."""
    assume(np.linalg.norm(e0) >= 0.5)
    eps = 1e-6
    d = lambda t: np.linalg.norm(e0 + nu * t) - r  # noqa: E731
    numeric = (d(eps) - d(-eps)) / (2 * eps)
    rel = control.relative_state(e0, nu, r)
    assert rel.d_dot == pytest.approx(numeric, rel=1e-5, abs=1e-5)


@SETTINGS
@given(VEC, VEC, R)
def test_divergent_flow_is_d_dot_over_d(e, nu, r):
    assume(np.linalg.norm(e) >= r + 1e-3)
    rel = control.relative_state(e, nu, r)
    dist = np.linalg.norm(e)
    expected = (e @ nu / dist) / (dist - r)  # eq. (4)
    np.testing.assert_allclose(control.divergent_flow(rel), expected, rtol=1e-9, atol=1e-12)


def test_divergent_flow_floor_keeps_braking_sign():
    """Below the floor (d <= 0 included) phi uses d = floor: same sign as d', finite."""
    r = 0.3
    floor = 1e-3
    for dist in (0.3, 0.2999, 0.1, 0.3 + 0.5 * floor):
        e = np.array([dist, 0.0, 0.0])
        rel = control.relative_state(e, np.array([-2.0, 0.0, 0.0]), r)
        phi = control.divergent_flow(rel, d_floor=floor)
        assert np.isfinite(phi)
        assert phi == pytest.approx(-2.0 / floor)
    # above the floor, the floor has no effect
    rel = control.relative_state(np.array([1.0, 0, 0]), np.array([-2.0, 0, 0]), r)
    assert control.divergent_flow(rel, d_floor=floor) == pytest.approx(-2.0 / 0.7)


@SETTINGS
@given(VEC, VEC, R, GAIN)
def test_barrier_term_is_minus_ko_g_phi(e, nu, r, ko):
    assume(np.linalg.norm(e) >= r + 1e-2)
    rel = control.relative_state(e, nu, r)
    dist = np.linalg.norm(e)
    g = e / dist
    phi = (g @ nu) / (dist - r)
    np.testing.assert_allclose(control.barrier_term(rel, ko), -ko * g * phi,
                               rtol=1e-9, atol=1e-9)
    # it acts along g only, and it brakes: g^T barrier = -k_o d'/d has the sign opposite to d'
    b = control.barrier_term(rel, ko)
    assert np.linalg.norm(b - (g @ b) * g) <= 1e-9 * (1 + np.linalg.norm(b))
    assert (g @ b) * (g @ nu) <= 0


# ---- bounded gain ----------------------------------------------------------------------------


@SETTINGS
@given(st.floats(0.0, 1e6), st.floats(0.0, 1e6), ETA)
def test_bounded_gain_bounds_and_monotone(s1, s2, eta):
    h1 = float(control.bounded_gain(s1, eta))
    h2 = float(control.bounded_gain(s2, eta))
    assert 0.0 < h1 <= eta
    assert h1 == pytest.approx(h_by_hand(s1, eta), rel=1e-12)
    if s1 < s2:
        assert h1 >= h2
    if s2 - s1 > 1e-6 * (1 + s1):
        assert h1 > h2  # strictly decreasing


def test_bounded_gain_value_at_zero_and_derivative_bound():
    eta = 1.7
    assert control.bounded_gain(0.0, eta) == eta  # h(0) = eta: the sup of (eq. hs)
    s = np.linspace(0.0, 100.0, 100001)
    h = control.bounded_gain(s, eta)
    dh = np.diff(h) / np.diff(s)
    assert np.all(dh < 0)
    assert np.all(np.abs(dh) <= eta / 2 + 1e-9)  # |h'| <= beta = eta / 2 (at s = 0)
    np.testing.assert_allclose(h, eta / np.sqrt(1 + s), rtol=1e-14)


# ---- feed-forward ----------------------------------------------------------------------------


@SETTINGS
@given(VEC, VEC)
def test_feedforward_constant_omega_is_omega_squared_e(w, e):
    W = skew_by_hand(w)
    np.testing.assert_allclose(control.feedforward(w, np.zeros(3), e), W @ W @ e,
                               rtol=1e-9, atol=1e-8)


@SETTINGS
@given(VEC, VEC, VEC)
def test_feedforward_with_omega_dot(w, wd, e):
    W, Wd = skew_by_hand(w), skew_by_hand(wd)
    np.testing.assert_allclose(control.feedforward(w, wd, e), (Wd + W @ W) @ e,
                               rtol=1e-9, atol=1e-8)


def test_feedforward_is_centripetal_for_planar_rotation():
    """For omega = w z and e in the plane, Omega^2 e = -w^2 e (centripetal acceleration)."""
    w = 0.7
    e = np.array([1.2, -0.4, 0.0])
    np.testing.assert_allclose(control.feedforward(np.array([0, 0, w]), np.zeros(3), e),
                               -w * w * e, atol=1e-12)


# ---- nominal law -----------------------------------------------------------------------------


@SETTINGS
@given(VEC, VEC, VEC, VEC, VEC, VEC, GAIN, GAIN, ETA)
def test_nominal_equals_hand_written_formula(e, nu, e_star, w, wd, u_nb, kp, kv, eta):
    got = control.nominal(e, nu, e_star, w, wd, u_nb, kp, kv, eta)
    want = nominal_by_hand(e, nu, e_star, w, wd, u_nb, kp, kv, eta)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-8)


@SETTINGS
@given(VEC, VEC, VEC, VEC, GAIN, GAIN, ETA)
def test_nominal_static_equals_zero_rotation(e, nu, e_star, u_nb, kp, kv, eta):
    static = control.nominal(e, nu, e_star, None, None, u_nb, kp, kv, eta)
    zero = control.nominal(e, nu, e_star, np.zeros(3), np.zeros(3), u_nb, kp, kv, eta)
    np.testing.assert_allclose(static, zero, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(static, nominal_by_hand(e, nu, e_star, np.zeros(3), np.zeros(3),
                                                       u_nb, kp, kv, eta),
                               rtol=1e-9, atol=1e-9)


def test_nominal_vanishes_on_the_desired_motion():
    """At (e~, nu~) = (0, 0) the nominal input is exactly the feed-forward plus u_{i-1}: the
    desired relative motion is an equilibrium of the tracking error (eq. states_cl)."""
    w = np.array([0.1, -0.3, 0.5])
    e_star = np.array([0.8, 0.2, -0.1])
    nu = np.cross(w, e_star)  # nu*_i = Omega*_i e_i
    u_nb = np.array([0.3, -1.0, 2.0])
    got = control.nominal(e_star, nu, e_star, w, np.zeros(3), u_nb, 10.0, 7.0, 1.0)
    W = skew_by_hand(w)
    np.testing.assert_allclose(got, W @ W @ e_star + u_nb, atol=1e-12)


@settings(max_examples=100, deadline=None, database=None)
@given(VEC, VEC, VEC, VEC, GAIN, GAIN, GAIN, ETA, R)
def test_lyapunov_derivative_identity_of_lemma_2(e, nu, e_star_dir, w, kp, kv, ko, eta, r):
    """Lemma 2: with L = k_p/2 int_0^{|e~|^2} h + |nu~|^2/2 and the closed loop u_2 = u^n +
    barrier, u_1 = u*_1 (leader on its reference, constant Omega*), the code's law gives
    L' = -k_v h_v |nu~|^2 - k_o d'^2/d <= 0 (the paper's eq. dot L2, with its h_v factor)."""
    c = r + 0.5
    assume(np.linalg.norm(e) >= r + 1e-2 and nonzero(e_star_dir, 1e-2))
    e_star = c * e_star_dir / np.linalg.norm(e_star_dir)
    u1 = np.array([0.2, -0.1, 0.4])  # u_1 = u*_1
    W = skew_by_hand(w)
    rel = control.relative_state(e, nu, r)
    u2 = (control.nominal(e, nu, e_star, w, np.zeros(3), u1, kp, kv, eta)
          + control.barrier_term(rel, ko))
    e_t = e - e_star
    nu_t = nu - W @ e
    de_t = W @ e_t + nu_t  # e~' = Omega e~ + nu~
    dnu_t = -W @ nu_t + (u2 - u1) - W @ W @ e  # nu~' = -Omega nu~ + u_2 - u_1 - u*_e(e)
    dL = kp * h_by_hand(e_t @ e_t, eta) * (e_t @ de_t) + nu_t @ dnu_t
    dist = np.linalg.norm(e)
    d, d_dot = dist - r, (e @ nu) / dist
    expected = -kv * h_by_hand(np.linalg.norm(nu_t), eta) * (nu_t @ nu_t) - ko * d_dot ** 2 / d
    scale = 1.0 + abs(expected) + kp * (e_t @ e_t) + nu_t @ nu_t + np.abs(W).max() ** 2 * (
        e @ e + nu_t @ nu_t)
    assert dL == pytest.approx(expected, abs=1e-9 * scale)
    assert dL <= 1e-9 * scale


@pytest.mark.slow
@settings(max_examples=60, deadline=None, database=None)
@given(VEC, VEC, VEC, GAIN, GAIN, GAIN, R)
def test_d_double_dot_matches_eq_ddot_d(e, nu, e_star, kp, kv, ko, r):
    """Eq. (ddot_d): d'' = -k_o d'/d - alpha, checked against a numerical second derivative of
    d(t) = |e(t)| - r under the relative acceleration u_i - u_{i-1} the code's law produces.

    Differentiating d' = g^T nu gives alpha = -|pi_g nu|^2/(d + r) - g^T(u^n - u_{i-1}); the
    paper prints '+ g^T(u^n - u_{i-1})', a sign slip (its own eq. ddot_d21, alpha'_2 =
    g^T(k_p h e~ - Omega^2 e) - ..., agrees with the minus sign used here)."""
    assume(np.linalg.norm(e) >= r + 0.2)
    u_prev = np.array([0.1, 0.2, -0.3])
    un = control.nominal(e, nu, e_star, None, None, u_prev, kp, kv, 1.0)
    rel = control.relative_state(e, nu, r)
    ui = un + control.barrier_term(rel, ko)
    a = ui - u_prev
    eps = 1e-4
    d = lambda t: np.linalg.norm(e + nu * t + 0.5 * a * t * t) - r  # noqa: E731
    numeric = (d(eps) - 2 * d(0.0) + d(-eps)) / eps ** 2
    dist = np.linalg.norm(e)
    g = e / dist
    pi_nu = nu - (g @ nu) * g
    alpha = -(pi_nu @ pi_nu) / dist - g @ (un - u_prev)
    formula = -ko * (g @ nu) / (dist - r) - alpha
    assert formula == pytest.approx(numeric, rel=1e-4, abs=1e-4 * (1 + np.abs(a).max()
                                                                  + nu @ nu))


# ---- leader, saturation ----------------------------------------------------------------------


@SETTINGS
@given(VEC, VEC, VEC, VEC, VEC, GAIN, GAIN)
def test_leader_input_formula(p, v, pr, vr, ar, kp, kv):
    got = control.leader_input(p, v, pr, vr, ar, kp, kv)
    np.testing.assert_allclose(got, ar - kp * (p - pr) - kv * (v - vr), rtol=1e-12, atol=1e-10)
    # on the reference the leader applies exactly u_1 = u*_1 = p*_1'' (Assumption 3)
    np.testing.assert_allclose(control.leader_input(pr, vr, pr, vr, ar, kp, kv), ar, atol=0)


def test_leader_input_converges_on_a_double_integrator():
    """The leader's PD law with feed-forward makes p_1 -> p*_1 (exact ZOH integration)."""
    kp, kv, dt = 4.0, 4.0, 1e-3
    p, v = np.array([1.0, -2.0, 0.5]), np.array([0.0, 1.0, 0.0])
    for k in range(10000):
        t = k * dt
        pr = np.array([np.cos(t), np.sin(t), 0.0])
        vr = np.array([-np.sin(t), np.cos(t), 0.0])
        ar = -pr
        # (the C backend returns a list of the same floats)
        u = np.asarray(control.leader_input(p, v, pr, vr, ar, kp, kv))
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
    t = 10000 * dt
    assert np.linalg.norm(p - [np.cos(t), np.sin(t), 0.0]) < 1e-2


@SETTINGS
@given(arrays(np.float64, (4, 3), elements=st.floats(-100, 100)), st.floats(0.01, 50.0))
def test_saturate_is_a_componentwise_box(u, a_max):
    s = control.saturate(u, a_max)
    assert np.all(np.abs(s) <= a_max)
    inside = np.abs(u) <= a_max
    np.testing.assert_array_equal(s[inside], u[inside])
    np.testing.assert_array_equal(s[~inside], np.sign(u[~inside]) * a_max)
    assert control.saturate(u, None) is u


# ---- broadcasting ----------------------------------------------------------------------------


@pytest.mark.parametrize("rotating", [False, True])
def test_batch_equals_per_row(rotating):
    rng = np.random.default_rng(42)
    B, r, eta = 7, 0.3, 1.3
    e = rng.normal(size=(B, 3)) * 2
    e[np.linalg.norm(e, axis=1) < r + 0.05] += 1.0
    nu = rng.normal(size=(B, 3))
    e_star = rng.normal(size=(B, 3))
    u_nb = rng.normal(size=(B, 3))
    kp = rng.uniform(1, 20, size=B)
    kv = rng.uniform(1, 20, size=B)
    ko = rng.uniform(1, 20, size=B)
    w = rng.normal(size=(B, 3)) if rotating else None
    wd = rng.normal(size=(B, 3)) if rotating else None
    rel = control.relative_state(e, nu, r)
    batch_nom = control.nominal(e, nu, e_star, w, wd, u_nb, kp, kv, eta)
    batch_bar = control.barrier_term(rel, ko)
    batch_phi = control.divergent_flow(rel)
    batch_ff = control.feedforward(w, wd, e) if rotating else None
    assert batch_nom.shape == (B, 3) and batch_bar.shape == (B, 3) and batch_phi.shape == (B,)
    for b in range(B):
        wb = None if w is None else w[b]
        wdb = None if wd is None else wd[b]
        rb = control.relative_state(e[b], nu[b], r)
        np.testing.assert_allclose(batch_nom[b], control.nominal(
            e[b], nu[b], e_star[b], wb, wdb, u_nb[b], kp[b], kv[b], eta), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(batch_nom[b], nominal_by_hand(
            e[b], nu[b], e_star[b], np.zeros(3) if wb is None else wb,
            np.zeros(3) if wdb is None else wdb, u_nb[b], kp[b], kv[b], eta),
            rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(batch_bar[b], control.barrier_term(rb, ko[b]), rtol=1e-13)
        np.testing.assert_allclose(batch_phi[b], control.divergent_flow(rb), rtol=1e-13)
        np.testing.assert_allclose(rel.d[b], rb.d, rtol=1e-13)
        np.testing.assert_allclose(rel.g[b], rb.g, rtol=1e-13)
        if rotating:
            np.testing.assert_allclose(batch_ff[b], control.feedforward(wb, wdb, e[b]),
                                       rtol=1e-13, atol=1e-13)
    u = rng.normal(size=(B, 3)) * 5
    np.testing.assert_array_equal(control.saturate(u, 2.0),
                                  np.stack([control.saturate(x, 2.0) for x in u]))


def test_scalar_gains_broadcast_over_a_batch():
    rng = np.random.default_rng(3)
    e, nu, e_star, u_nb = (rng.normal(size=(5, 3)) for _ in range(4))
    scalar = control.nominal(e, nu, e_star, None, None, u_nb, 3.0, 2.0, 1.0)
    vector = control.nominal(e, nu, e_star, None, None, u_nb, np.full(5, 3.0), np.full(5, 2.0),
                             1.0)
    np.testing.assert_allclose(scalar, vector, rtol=1e-14)


def test_carried_is_the_prediction_stage_of_every_mode() -> None:
    """control.carried, the stage the agent and the batch engine put in front of the law:
    constant velocity carries e_i by its age, the model asks the history, "none" hands the
    measurement on as it came; one agent's 3-vectors and a batch's rows alike."""
    from agents.predict import InputHistory

    e, nu, u_nb = np.array([1.0, 0.5, 0.0]), np.array([-0.2, 0.1, 0.3]), np.ones(3)
    got_e, got_nu = control.carried(e, nu, 0.004, True, None, 0.0, 0.004, u_nb)
    assert np.array_equal(got_e, e + nu * 0.004) and got_nu is nu
    hist = InputHistory((), 0.002, 10)
    hist.record(0.0, np.array([0.5, -1.0, 2.0]))
    assert all(np.array_equal(a, b) for a, b in zip(
        control.carried(e, nu, 0.004, False, hist, 0.0, 0.004, u_nb),
        hist.predict(e, nu, 0.0, 0.004, u_nb)))
    same = control.carried(e, nu, 0.004, False, None, 0.0, 0.004, u_nb)
    assert same[0] is e and same[1] is nu
    rows = np.stack([e, 2 * e]), np.stack([nu, nu])
    batch_e, _ = control.carried(*rows, np.array([0.004, 0.0]), True, None, 0.0, 0.004, u_nb)
    assert np.array_equal(batch_e, np.stack([e + nu * 0.004, 2 * e]))


def test_range_rate_measures_the_gap_of_a_relative_position() -> None:
    """RangeRate.measure(tick, e, r) is update(tick, |e| - r): the first measurement gives 0,
    the next the filtered finite difference of the gaps."""
    a, b = control.RangeRate((), 0.01, 0.001), control.RangeRate((), 0.01, 0.001)
    for tick, e in enumerate([[1.0, 0.0, 0.0], [0.99, 0.0, 0.0], [0.97, 0.02, 0.0]]):
        e = np.array(e)
        assert a.measure(tick, e, 0.3) == b.update(tick, norm(e) - 0.3)
    assert a.d_hat != 0.0
