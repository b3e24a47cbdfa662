"""The agents' scalar paths (control.flow_barrier, follower_static_floats, saturate_floats) give
the same bits as the vectorized functions that the batch engine uses."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pathlib import Path

from agents import control
from agents.agent import Agent
from swarm import config
from swarm.messages import Peer, Sense
from swarm.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]

coord = st.floats(-50, 50, allow_nan=False)
vec = st.tuples(coord, coord, coord)


@settings(max_examples=300, deadline=None)
@given(e=vec, nu=vec, r=st.floats(0.01, 2.0), ko=st.floats(0.0, 20.0),
       floor=st.sampled_from([1e-6, 1e-3, 0.1]))
def test_scalar_path_equals_vectorized(e, nu, r, ko, floor) -> None:
    e, nu = np.array(e), np.array(nu)
    if np.linalg.norm(e) < 1e-6:
        return  # g is undefined at e = 0 in both forms
    term, phi = control.flow_barrier(e, nu, r, ko, floor)
    rel = control.relative_state(e, nu, r)
    assert phi == float(control.divergent_flow(rel, floor))
    assert np.array_equal(term, control.barrier_term(rel, ko, floor))
    batch = control.relative_state(np.stack([e, -e]), np.stack([nu, nu]), r)
    assert np.array_equal(control.barrier_term(batch, ko, floor)[0], term)


def test_values() -> None:
    # e along x at 1 m, closing at 0.5 m/s, r = 0.3: d = 0.7, phi = -0.5 / 0.7
    term, phi = control.flow_barrier(np.array([1.0, 0, 0]), np.array([-0.5, 0, 0]), 0.3, 7.0)
    assert np.isclose(phi, -0.5 / 0.7)
    assert np.allclose(term, [7.0 * 0.5 / 0.7, 0, 0])  # pushes the follower away: brakes


gain = st.floats(0.0, 30.0)


@settings(max_examples=300, deadline=None)
@given(e=vec, nu=vec, e_star=vec, u_nb=vec, kp=gain, kv=gain, eta=st.floats(0.1, 10.0),
       r=st.floats(0.01, 2.0), ko=st.sampled_from([0.0, 0, 7.0]) | st.floats(0.0, 20.0),
       floor=st.sampled_from([1e-6, 1e-3, 0.1]),
       a_max=st.one_of(st.none(), st.floats(0.01, 100.0), st.integers(1, 50)))
def test_static_follower_law_equals_vectorized(e, nu, e_star, u_nb, kp, kv, eta, r, ko, floor,
                                               a_max) -> None:
    """saturate(nominal + barrier), phi: the float form against the vectorized functions."""
    if np.linalg.norm(np.array(e)) < 1e-6:
        return  # g is undefined at e = 0 in both forms
    got, phi = control.follower_static_floats(e, nu, e_star, u_nb, kp, kv, eta, r, ko, floor,
                                              a_max)
    want = control.nominal(np.array(e), np.array(nu), np.array(e_star), None, None,
                           np.array(u_nb), kp, kv, eta)
    rel = control.relative_state(np.array(e), np.array(nu), r)
    if ko:
        want = want + control.barrier_term(rel, ko, floor)
    want = control.saturate(want, a_max)
    assert type(got) is list and all(type(x) is float for x in got)
    assert np.array(got).tobytes() == want.tobytes()
    assert type(phi) is float and phi == float(control.divergent_flow(rel, floor))
    batch = control.nominal(np.stack([np.array(e)] * 2), np.stack([np.array(nu)] * 2),
                            np.array(e_star), None, None, np.array(u_nb), kp, kv, eta)
    assert np.array_equal(batch[1], control.nominal(np.array(e), np.array(nu),
                                                    np.array(e_star), None, None,
                                                    np.array(u_nb), kp, kv, eta))


@settings(max_examples=200, deadline=None)
@given(u=st.tuples(*[st.floats(-1e3, 1e3)] * 3), a_max=st.one_of(st.none(),
                                                                  st.floats(0.01, 100.0)))
def test_float_saturation_equals_clip(u, a_max) -> None:
    got = control.saturate_floats(u, a_max)
    assert type(got) is list and all(type(x) is float for x in got)
    assert np.array(got).tobytes() == control.saturate(np.array(u), a_max).tobytes()


def test_float_saturation_of_an_integer_bound_gives_floats() -> None:
    # a_max = 3 in a config is an int: a saturated component must still travel as a float
    assert control.saturate_floats((5.0, -7.0, 1.0), 3) == [3.0, -3.0, 1.0]
    assert all(type(x) is float for x in control.saturate_floats((5.0, -7.0, 1.0), 3))


@settings(max_examples=150, deadline=None)
@given(e=vec, nu=vec, u_nb=vec, a_max=st.sampled_from(["", "controller.a_max=3.0"]),
       barrier=st.sampled_from(["divergent_flow", "none"]),
       nominal=st.sampled_from(["distributed", "communicated"]))
def test_an_agent_commands_the_same_bits_on_either_path(e, nu, u_nb, a_max, barrier, nominal
                                                        ) -> None:
    sets = [f"controller.barrier={barrier}", f"controller.nominal={nominal}"]
    s = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                         sets + ([a_max] if a_max else [])))
    if np.linalg.norm(e) < 1e-6:
        return
    fast, listed, slow = Agent(s, 2), Agent(s, 2), Agent(s, 2)
    slow.floats = False
    assert fast.floats and listed.floats
    for agent in (fast, listed, slow):
        # sense_rows(as_lists=True) hands the float path lists, anything else arrays
        a, b = (list(map(float, e)), list(map(float, nu))) if agent is listed else \
            (np.array(e), np.array(nu))
        agent.push_sense(Sense(3, 0, 0, 0.0, a, b))
        agent.push_peer(Peer(2, 0, 0, 0.0, np.array(u_nb)))  # used by the communicated law
    (cf, _), (cl, _), (cs, _) = fast.act(0), listed.act(0), slow.act(0)
    for c in (cf, cl):
        assert type(c.u) is list and all(type(x) is float for x in c.u)
        assert np.asarray(c.u).tobytes() == cs.u.tobytes() and c.phi == cs.phi  # bits


@settings(max_examples=300, deadline=None)
@given(p=vec, v=vec, pr=vec, vr=vec, ar=vec, kp=gain, kv=gain)
def test_leader_law_on_floats_equals_vectorized(p, v, pr, vr, ar, kp, kv) -> None:
    got = control.leader_input_floats(p, v, pr, vr, ar, kp, kv)
    want = control.leader_input(*map(np.array, (p, v, pr, vr, ar)), kp, kv)
    assert type(got) is list and np.array(got).tobytes() == want.tobytes()


LEADERS = {
    "static": [],
    "line": ["leader.trajectory=line", "leader.velocity=[0.3,-0.1,0.05]"],
    "helix": ["leader.trajectory=helix", "leader.center=[0.0,1.0,0.0]", "leader.radius=1.0",
              "leader.omega=0.4", "leader.phase=0.2", "leader.climb=0.1"],
}


@settings(max_examples=60, deadline=None)
@given(p=vec, v=vec, t=st.sampled_from([0.0, 0.001, 0.7, 13.25]),
       kind=st.sampled_from(sorted(LEADERS)), a_max=st.sampled_from(["", "controller.a_max=2.0"]))
def test_the_leader_commands_the_bits_of_the_vectorized_law(p, v, t, kind, a_max) -> None:
    """The leader's tick runs on floats, with p*_1, v*_1, a*_1 evaluated once when they are
    constant: its command has the bits of saturate(leader_input(...)) on arrays at every t."""
    s = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml",
                                         LEADERS[kind] + ([a_max] if a_max else [])))
    f = s.formation.leader
    assert f.constant == (kind == "static")
    want = control.saturate(control.leader_input(np.array(p), np.array(v), f.position(t),
                                                 f.velocity(t), f.acceleration(t), 4.0, 4.0),
                            s.cfg["controller"].get("a_max"))
    k = int(round(t / s.dt))
    for rows in ((list(map(float, p)), list(map(float, v))), (np.array(p), np.array(v))):
        leader = Agent(s, 0)
        leader.push_sense(Sense(1, k, k, t, *rows))
        cmd, _ = leader._act(leader.sense.take(k), k, k, t, t)
        assert type(cmd.u) is list and np.array(cmd.u).tobytes() == want.tobytes()
