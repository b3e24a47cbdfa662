"""The follower's and the leader's law as their references define them (agents.control): the
follower's input is saturate(nominal + barrier_term) with the divergent flow beside it, bit for
bit, on whatever the agents hand it (lists, tuples, arrays, int gains, a batch); its values on
cases worked by hand; and an Agent commands exactly what the law gives.

The references are native.REFERENCES' (the bound names may be C's: tests/test_native.py holds
those to these)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import control
from agents.agent import Agent
from swarm import config, native
from swarm.scenario import Scenario
from swarm.wire.messages import Peer, Sense

ROOT = Path(__file__).resolve().parents[2]
FOLLOWER = native.REFERENCES["follower_input"]
LEADER = native.REFERENCES["leader_input"]
SATURATE = native.REFERENCES["saturate"]
SETTINGS = settings(max_examples=200, deadline=None, derandomize=True, database=None)

coord = st.floats(-50, 50, allow_nan=False)
#: a 3-vector as the agents hold one: a list or a tuple of floats, or a float64 array
vec = st.tuples(coord, coord, coord).flatmap(
    lambda xs: st.sampled_from([list(xs), tuple(xs), np.array(xs)]))
gain = st.floats(0.0, 30.0) | st.integers(0, 30)
eta = st.floats(0.1, 10.0) | st.integers(1, 10)
ko = st.sampled_from([0.0, 0, 7.0, 7]) | st.floats(0.0, 20.0)
floor = st.sampled_from([control.D_FLOOR, 1e-3, 0.1])
a_max = st.none() | st.floats(0.01, 100.0) | st.integers(1, 50)


def _bits(x) -> bytes:
    return np.asarray(x, dtype=float).tobytes()


def _composed(e, nu, e_star, omega, omega_dot, u_nb, kp, kv, k_o, eta_, r, d_floor, a_max_,
              d_dot=None):
    """saturate(nominal + barrier_term) and divergent_flow, each the reference's."""
    u = control.nominal(e, nu, e_star, omega, omega_dot, u_nb, kp, kv, eta_)
    rel = control.relative_state(e, nu, r, d_dot)
    if np.any(k_o):
        u = u + control.barrier_term(rel, k_o, d_floor)
    return SATURATE(u, a_max_), control.divergent_flow(rel, d_floor)


def _nonzero(e) -> bool:
    return math.sqrt(sum(float(x) * float(x) for x in e)) > 0.0


@SETTINGS
@given(e=vec, nu=vec, e_star=vec, u_nb=vec, kp=gain, kv=gain, ko=ko, eta=eta,
       r=st.floats(0.01, 2.0), floor=floor, a_max=a_max,
       omega=st.none() | st.tuples(coord, coord, coord).map(np.array),
       d_dot=st.none() | st.floats(-10.0, 10.0))
def test_the_follower_law_is_saturated_nominal_plus_barrier(e, nu, e_star, u_nb, kp, kv, ko,
                                                           eta, r, floor, a_max, omega, d_dot
                                                           ) -> None:
    """The reference follower_input is the composition of its parts, bit for bit: static and
    rotating edges, the measured flow and one estimated otherwise (d_dot)."""
    if not _nonzero(e):
        return  # g is undefined at e = 0 (test_native holds the decline there)
    omega_dot = None if omega is None else np.zeros(3)
    got_u, got_phi = FOLLOWER(e, nu, e_star, omega, omega_dot, u_nb, kp, kv, ko, eta, r, floor,
                              a_max, d_dot)
    want_u, want_phi = _composed(e, nu, e_star, omega, omega_dot, u_nb, kp, kv, ko, eta, r,
                                 floor, a_max, d_dot)
    assert np.shape(got_u) == (3,) and _bits(got_u) == _bits(want_u)
    assert np.shape(got_phi) == () and _bits(got_phi) == _bits(want_phi)
    if a_max is not None:
        assert np.all(np.abs(np.asarray(got_u)) <= a_max)


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(rows=st.lists(st.tuples(*[st.tuples(coord, coord, coord)] * 4, st.floats(0.0, 20.0),
                               st.floats(0.0, 30.0)), min_size=1, max_size=5),
       eta=st.floats(0.1, 10.0), r=st.floats(0.01, 2.0), floor=floor, a_max=a_max)
def test_a_batch_of_followers_is_each_follower(rows, eta, r, floor, a_max) -> None:
    """(B, 3) inputs with (B,) gains (the batch engine's call): row j is the law on row j."""
    if not all(_nonzero(row[0]) for row in rows):
        return
    e, nu, e_star, u_nb = (np.array([row[j] for row in rows]) for j in range(4))
    ko_b, kp_b = np.array([row[4] for row in rows]), np.array([row[5] for row in rows])
    u, phi = FOLLOWER(e, nu, e_star, None, None, u_nb, kp_b, 7.0, ko_b, eta, r, floor, a_max)
    assert np.shape(u) == (len(rows), 3) and np.shape(phi) == (len(rows),)
    for j in range(len(rows)):
        one_u, one_phi = FOLLOWER(e[j], nu[j], e_star[j], None, None, u_nb[j], kp_b[j], 7.0,
                                  ko_b[j], eta, r, floor, a_max)
        assert _bits(u[j]) == _bits(one_u) and _bits(phi[j]) == _bits(one_phi), j


ZERO = (0.0, 0.0, 0.0)


def test_values() -> None:
    # e along x at 1 m, closing at 0.5 m/s, r = 0.3: d = 0.7, phi = -0.5 / 0.7, and the barrier
    # alone (kp = kv = 0) pushes the follower away (+x): it brakes
    u, phi = FOLLOWER([1.0, 0.0, 0.0], [-0.5, 0.0, 0.0], ZERO, None, None, ZERO, 0.0, 0.0, 7.0,
                      1.0, 0.3, control.D_FLOOR, None)
    assert np.isclose(phi, -0.5 / 0.7)
    assert np.allclose(u, [7.0 * 0.5 / 0.7, 0.0, 0.0])
    # opening at the same speed: the same flow with the other sign, no push away
    u, phi = FOLLOWER([1.0, 0.0, 0.0], [0.5, 0.0, 0.0], ZERO, None, None, ZERO, 0.0, 0.0, 7.0,
                      1.0, 0.3, control.D_FLOOR, None)
    assert np.isclose(phi, 0.5 / 0.7) and np.allclose(u, [-7.0 * 0.5 / 0.7, 0.0, 0.0])


def test_the_nominal_law_by_hand() -> None:
    # e~ = (1, 0, 0): -kp h(1) e~ = -2 / sqrt(2) along x; nu = (0, 3, 0): -kv h(3) nu =
    # -1 * (1 / 2) * 3 along y; plus u_{i-1} = (0, 0, 0.25); no barrier (ko = 0)
    u, phi = FOLLOWER([2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [1.0, 0.0, 0.0], None, None,
                      [0.0, 0.0, 0.25], 2.0, 1.0, 0.0, 1.0, 0.3, control.D_FLOOR, None)
    assert np.allclose(u, [-2.0 / np.sqrt(2.0), -1.5, 0.25], rtol=0, atol=1e-15)
    assert phi == 0.0  # nu is orthogonal to g: no flow (still computed with ko = 0)


def test_ko_zero_leaves_the_nominal_law_but_still_gives_phi() -> None:
    args = ([1.0, 0.2, 0.0], [-0.5, 0.1, 0.0], [1.0, 0.0, 0.0], None, None, ZERO, 3.0, 2.0)
    u0, phi0 = FOLLOWER(*args, 0.0, 1.0, 0.3, control.D_FLOOR, None)
    assert _bits(u0) == _bits(control.nominal(*args, 1.0))
    u7, phi7 = FOLLOWER(*args, 7.0, 1.0, 0.3, control.D_FLOOR, None)
    assert _bits(phi0) == _bits(phi7) and phi0 < 0
    assert not np.array_equal(np.asarray(u0), np.asarray(u7))


def test_below_the_safety_distance_the_flow_uses_the_floor() -> None:
    # |e| = 0.2 < r = 0.3: d = -0.1, floored at 0.05, so phi = g.nu / 0.05 keeps its sign
    # (the barrier keeps braking instead of flipping)
    u, phi = FOLLOWER([0.2, 0.0, 0.0], [-0.5, 0.0, 0.0], ZERO, None, None, ZERO, 0.0, 0.0, 1.0,
                      1.0, 0.3, 0.05, None)
    assert phi == -0.5 / 0.05
    assert np.allclose(u, [0.5 / 0.05, 0.0, 0.0])


def test_the_flow_from_an_estimated_range_rate() -> None:
    # d_dot given: phi = d_dot / d whatever nu says
    u, phi = FOLLOWER([1.0, 0.0, 0.0], [5.0, 5.0, 5.0], ZERO, None, None, ZERO, 0.0, 0.0, 0.0,
                      1.0, 0.5, control.D_FLOOR, None, -0.25)
    assert phi == -0.25 / 0.5


def test_saturation_of_an_integer_bound_gives_floats() -> None:
    # a_max = 3 in a config is an int: a saturated component must still travel as a float
    u, _ = FOLLOWER([1.0, 0.0, 0.0], [-0.5, 0.0, 0.0], ZERO, None, None, [5.0, -7.0, 1.0], 0.0,
                    0.0, 0.0, 1.0, 0.3, control.D_FLOOR, 3)
    assert list(u) == [3.0, -3.0, 1.0] and all(isinstance(x, float) for x in u)
    s = SATURATE((5.0, -7.0, 1.0), 3)
    assert s.dtype == np.float64 and s.tolist() == [3.0, -3.0, 1.0]
    assert SATURATE((5.0, -7.0, 1.0), None).tolist() == [5.0, -7.0, 1.0]


# ---- the leader ------------------------------------------------------------------------------


@SETTINGS
@given(p=vec, v=vec, pr=vec, vr=vec, ar=vec, kp=gain, kv=gain)
def test_the_leader_law_component_by_component(p, v, pr, vr, ar, kp, kv) -> None:
    """u_1 = a*_1 - k_p (p_1 - p*_1) - k_v (v_1 - v*_1), written out on Python floats: the
    same IEEE operations, so the same bits."""
    got = LEADER(p, v, pr, vr, ar, kp, kv)
    want = [float(ar[j]) - kp * (float(p[j]) - float(pr[j])) - kv * (float(v[j]) - float(vr[j]))
            for j in range(3)]
    assert np.shape(got) == (3,) and _bits(got) == _bits(want)


def test_the_leader_on_its_reference_gets_the_feed_forward() -> None:
    ar = [0.5, -1.25, 3.0]
    got = LEADER([1.0, 2.0, 3.0], [0.1, 0.2, 0.3], [1.0, 2.0, 3.0], [0.1, 0.2, 0.3], ar, 4.0, 4.0)
    assert _bits(got) == _bits(ar)
    got = LEADER([2.0, 0.0, 0.0], ZERO, ZERO, [0.0, 1.0, 0.0], ZERO, 4.0, 3.0)
    assert _bits(got) == _bits([-8.0, 3.0, 0.0])


# ---- an agent commands what the law gives ----------------------------------------------------


def _scenario(sets: list[str]) -> Scenario:
    return Scenario.from_config(config.load(ROOT / "configs" / "paper.toml", sets))


@pytest.mark.parametrize("sets", [[], ["controller.a_max=3.0"], ["controller.barrier=none"],
                                  ["controller.nominal=communicated"]],
                         ids=lambda s: ",".join(s) or "paper")
@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(e=st.tuples(coord, coord, coord), nu=st.tuples(coord, coord, coord),
       u_nb=st.tuples(coord, coord, coord), as_list=st.booleans())
def test_a_follower_commands_the_law(sets, e, nu, u_nb, as_list) -> None:
    if not _nonzero(e):
        return
    s = _scenario(sets)
    agent = Agent(s, 2)
    a, b = (list(e), list(nu)) if as_list else (np.array(e), np.array(nu))
    agent.push_sense(Sense(3, 0, 0, 0.0, a, b))
    agent.push_peer(Peer(2, 0, 0, 0.0, np.array(u_nb)))  # used by the communicated law
    cmd, _ = agent.act(0)
    ctl, gains = s.cfg["controller"], s.cfg["agents"][2]["gains"]
    communicated = ctl["nominal"] == "communicated"
    want_u, want_phi = FOLLOWER(
        np.array(e), np.array(nu), s.formation.edge(2, 0.0), None, None,
        np.array(u_nb) if communicated else s.formation.desired_input(1, 0.0),
        gains["kp"], gains["kv"], gains["ko"] if ctl["barrier"] == "divergent_flow" else 0.0,
        ctl["eta"], ctl["r"], ctl["d_floor"], ctl.get("a_max"))
    assert _bits(cmd.u) == _bits(want_u) and type(cmd.phi) is float
    assert _bits(cmd.phi) == _bits(want_phi)


LEADERS = {
    "static": [],
    "line": ["leader.trajectory=line", "leader.velocity=[0.3,-0.1,0.05]"],
    "helix": ["leader.trajectory=helix", "leader.center=[0.0,1.0,0.0]", "leader.radius=1.0",
              "leader.omega=0.4", "leader.phase=0.2", "leader.climb=0.1"],
}


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(p=st.tuples(coord, coord, coord), v=st.tuples(coord, coord, coord),
       t=st.sampled_from([0.0, 0.001, 0.7, 13.25]), kind=st.sampled_from(sorted(LEADERS)),
       a_max_set=st.sampled_from(["", "controller.a_max=2.0"]))
def test_the_leader_commands_the_law(p, v, t, kind, a_max_set) -> None:
    """The leader's command has the bits of saturate(leader_input(...)) at every t, with p*_1,
    v*_1, a*_1 evaluated once when they are constant."""
    s = _scenario(LEADERS[kind] + ([a_max_set] if a_max_set else []))
    f = s.formation.leader
    assert f.constant == (kind == "static")
    want = SATURATE(LEADER(np.array(p), np.array(v), f.position(t), f.velocity(t),
                           f.acceleration(t), 4.0, 4.0), s.cfg["controller"].get("a_max"))
    k = int(round(t / s.dt))
    for rows in ((list(p), list(v)), (np.array(p), np.array(v))):
        leader = Agent(s, 0)
        leader.push_sense(Sense(1, k, k, t, *rows))
        cmd, _ = leader._act(leader.sense.take(k), k, k, t, t)
        assert _bits(cmd.u) == _bits(want) and cmd.phi == 0.0
