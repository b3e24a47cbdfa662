"""control.flow_barrier (the agents' scalar path) gives the same bits as the vectorized
relative_state / divergent_flow / barrier_term that the batch engine uses."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import control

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
