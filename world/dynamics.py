"""Dynamics: every agent a 3D double integrator p' = v, v' = u (eq. 1)."""

from __future__ import annotations

import numpy as np


def step(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact integration over one step under zero-order hold of u.

    p, v, u: (N, 3) positions [m], velocities [m/s], inputs [m/s^2], world frame.
    Returns (p + v dt + u dt^2 / 2, v + u dt).
    """
    return p + v * dt + u * (0.5 * dt * dt), v + u * dt


def step_floats(p: list[float], v: list[float], u: list[float], dt: float
                ) -> tuple[list[float], list[float]]:
    """step() on flat lists of floats: the same operations in the same order, so the same bits
    (numpy's float64 add and multiply are IEEE, element by element)."""
    c = 0.5 * dt * dt
    return ([pj + vj * dt + uj * c for pj, vj, uj in zip(p, v, u)],
            [vj + uj * dt for vj, uj in zip(v, u)])
