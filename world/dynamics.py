"""Dynamics: every agent a 3D double integrator p' = v, v' = u (eq. 1)."""

from __future__ import annotations

import numpy as np

from swarm.native import accelerated


@accelerated
def step(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact integration over one step under zero-order hold of u.

    p, v, u: (..., N, 3) positions [m], velocities [m/s], inputs [m/s^2], world frame (a
    leading axis of runs for the batch engine). Returns (p + v dt + u dt^2 / 2, v + u dt).
    """
    return p + v * dt + u * (0.5 * dt * dt), v + u * dt
