"""The sensor model: what each agent measures of the ground truth."""

from __future__ import annotations

import numpy as np


def relative_measurements(p: np.ndarray, v: np.ndarray, parent: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(e, nu) for every agent: e_i = p_i - p_parent(i), nu_i = v_i - v_parent(i), (N, 3).

    Row 0 (the leader, parent -1) holds its own absolute state (p_1, v_1) instead.
    """
    e = p - p[parent]
    nu = v - v[parent]
    e[0], nu[0] = p[0], v[0]
    return e, nu


def relative_measurements_floats(p: list[float], v: list[float], edges: list[tuple[int, int]]
                                 ) -> tuple[list[float], list[float]]:
    """relative_measurements() on flat lists of floats (agent id order, x y z each), the same
    subtractions so the same bits; ``edges``: (3 i, 3 parent(i)) for every follower i."""
    e, nu = p[:3], v[:3]  # the leader measures its own state
    for i, j in edges:
        e += (p[i] - p[j], p[i + 1] - p[j + 1], p[i + 2] - p[j + 2])
        nu += (v[i] - v[j], v[i + 1] - v[j + 1], v[i + 2] - v[j + 2])
    return e, nu


class Sensor:
    """Noisy measurements: additive Gaussian noise with standard deviations position_noise [m]
    and velocity_noise [m/s] on every component, drawn from the run's seeded stream."""

    def __init__(self, parent: np.ndarray, position_noise: float, velocity_noise: float,
                 rng: np.random.Generator):
        self.parent = parent
        self.sp = position_noise
        self.sv = velocity_noise
        self.rng = rng

    def measure(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e, nu = relative_measurements(p, v, self.parent)
        if self.sp > 0 or self.sv > 0:
            noise = self.rng.standard_normal((2,) + e.shape)
            e = e + self.sp * noise[0]
            nu = nu + self.sv * noise[1]
        return e, nu
