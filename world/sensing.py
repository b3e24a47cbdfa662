"""The sensor model: what each agent measures of the ground truth."""

from __future__ import annotations

import numpy as np

from swarm.native import accelerated


@accelerated
def relative_measurements(p: np.ndarray, v: np.ndarray, parent: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(e, nu) for every agent: e_i = p_i - p_parent(i), nu_i = v_i - v_parent(i), (..., N, 3)
    (a leading axis of runs for the batch engine).

    Row 0 (the leader, parent -1) holds its own absolute state (p_1, v_1) instead.
    """
    e = p - p[..., parent, :]
    nu = v - v[..., parent, :]
    e[..., 0, :], nu[..., 0, :] = p[..., 0, :], v[..., 0, :]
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
        return self.add_noise(*relative_measurements(p, v, self.parent))

    def add_noise(self, e: np.ndarray, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The measurements (N, 3) with this sensor's noise added (the next draws)."""
        if self.sp > 0 or self.sv > 0:
            noise = self.rng.standard_normal((2,) + e.shape)
            e = e + self.sp * noise[0]
            nu = nu + self.sv * noise[1]
        return e, nu
