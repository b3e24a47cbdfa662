"""The CBF-QP baseline the paper argues against: the decentralized double-integrator safety
filter of Wang, Ames and Egerstedt (IEEE T-RO 2017), as docs/baselines.md writes it.

For robots with p'' = u and |u|_inf <= a_max, a pair with dp = p_i - p_j, dv = v_i - v_j and
safety distance Ds (our r) has the braking-distance barrier

    h = sqrt(4 a_max (|dp| - Ds)) + dp.dv / |dp|,

and requiring dh/dt >= -gamma h^3, multiplied by |dp|, is linear in du = u_i - u_j:

    -dp^T du <= b,   b = gamma h^3 |dp| - (dv.dp)^2 / |dp|^2 + |dv|^2
                          + 2 a_max (dv.dp) / sqrt(4 a_max (|dp| - Ds)).

Follower i filters its nominal input: minimize |u_i - u_nom|^2 subject to
-dp^T u_i <= b - dp^T u_j and |u_i|_inf <= a_max, with j its neighbour and u_j the neighbour's
input as the nominal law knows it (its actual input for `communicated`, u*_j for
`distributed`). In the leader-follower chain the neighbour does not react to i, so i takes the
whole constraint (share 1, not the reciprocal 1/2). The barrier's braking budget is, as
written, that of two robots braking (4 a_max under the root); ``controller.cbf_braking =
"follower"`` uses the budget of the follower alone (2 a_max), which is what the chain gives it.
The QP is solved by DAQP (dual active set;
about 9 us per solve here, against 22 us for quadprog, see docs/baselines.md and
benchmarks/bench_control.py). When it is infeasible (|dp| <= Ds, or the box cannot satisfy the
constraint) the filter falls back to the box vertex that pushes hardest away from the
neighbour, u = a_max sign(dp), and counts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_H = np.eye(3)
_EXIT_OPTIMAL = (1, 2)  # DAQP: 1 optimal, 2 soft optimal


def barrier(dp: np.ndarray, dv: np.ndarray, ds: float, a_max: float,
            brake: float | None = None) -> float:
    """h_ij, the braking-distance barrier; nan when |dp| <= Ds (already inside). ``brake`` is
    the relative deceleration the pair can muster: 2 a_max when both robots brake (the
    default, Wang et al.'s reciprocal case), a_max when only the follower does."""
    s = math.sqrt(float(dp @ dp))
    if s <= ds:
        return math.nan
    brake = 2.0 * a_max if brake is None else brake
    return math.sqrt(2.0 * brake * (s - ds)) + float(dp @ dv) / s


def constraint(dp: np.ndarray, dv: np.ndarray, ds: float, a_max: float, gamma: float,
               brake: float | None = None) -> tuple[np.ndarray, float]:
    """(a, b) of the constraint a^T du <= b with a = -dp (see the module docstring; with
    brake = 2 a_max it is exactly the formula there)."""
    brake = 2.0 * a_max if brake is None else brake
    s2 = float(dp @ dp)
    s = math.sqrt(s2)
    root = math.sqrt(2.0 * brake * (s - ds))
    pv = float(dp @ dv)
    h = root + pv / s
    b = gamma * h**3 * s - pv * pv / s2 + float(dv @ dv) + brake * pv / root
    return -dp, b


@dataclass
class SafetyFilter:
    """The per-follower QP; ``solves`` counts QPs attempted, ``infeasible`` fallbacks, and
    ``active`` the steps where the safety constraint binds (the nominal input violates it;
    clipping to the box alone is not counted)."""

    ds: float
    a_max: float
    gamma: float
    brake: float | None = None
    solves: int = 0
    infeasible: int = 0
    active: int = 0

    def filter(self, u_nom: np.ndarray, dp: np.ndarray, dv: np.ndarray,
               u_neighbour: np.ndarray) -> np.ndarray:
        self.solves += 1
        s = math.sqrt(float(dp @ dp))
        if s <= self.ds:
            return self._fallback(dp)
        a, b = constraint(dp, dv, self.ds, self.a_max, self.gamma, self.brake)
        rhs = b + float(a @ u_neighbour)  # -dp.u_i <= b - dp.u_j
        if float(a @ u_nom) > rhs:
            self.active += 1  # the filter changes the nominal input
        import daqp  # here, not at import: only CBF-QP agents need the solver in memory

        bound = np.full(3, self.a_max)
        x, _, flag, _ = daqp.solve(_H, -u_nom, a.reshape(1, 3),
                                   np.concatenate([bound, [rhs]]),
                                   np.concatenate([-bound, [-1e30]]),
                                   np.zeros(4, dtype=np.int32))
        if flag not in _EXIT_OPTIMAL:
            return self._fallback(dp)
        return np.asarray(x, dtype=float)

    def _fallback(self, dp: np.ndarray) -> np.ndarray:
        self.infeasible += 1
        return self.a_max * np.sign(dp)
