"""The paper's control law as pure functions over numpy arrays.

Symbols follow Tang, Cunha, Hamel, Silvestre, "Constructive barrier feedback for collision
avoidance in leader-follower formation control", Sections III-IV. Every function broadcasts over
leading dimensions: vectors are ``(..., 3)`` arrays [world frame], scalars are ``(...)`` arrays,
so one call can serve one agent or a batch of agents.

- e_i = p_i - p_{i-1}                    relative position [m]                      (eq. 2)
- nu_i = v_i - v_{i-1}                   relative velocity [m/s]
- g_i = e_i / |e_i|                      bearing of i seen from its neighbour
- d_i = |e_i| - r                        gap to the safety distance r [m]
- phi_i = g_i^T nu_i / d_i               divergent flow [1/s]                       (eq. 4)
- h(s) = eta / sqrt(1 + s)               bounded gain                               (eq. 7)
- e~_i = e_i - e*_i, nu~_i = nu_i - Omega*_i e_i                   tracking errors
- u*_{e_i}(e_i) = (dOmega*_i/dt + Omega*_i^2) e_i                  feed-forward
- u^n_i = -k_p h(|e~_i|^2) e~_i - k_v h(|nu~_i|) nu~_i + u*_{e_i}(e_i) + u_{i-1}     (eq. u_n)
  where u_{i-1} is the neighbour's actual input (`communicated`) or its desired input
  u*_{i-1} (`distributed`, eq. u_nd)
- u_i = u^n_i - k_o g_i phi_i                                                       (eq. 3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray

#: Floor on d_i in the divergent flow. The paper's law is undefined at d_i <= 0, which a
#: continuous closed loop never reaches but a sampled, delayed one can. Below the floor the flow
#: is computed with d_i = floor, so the barrier keeps braking instead of flipping sign. It is a
#: guard, not a tuning knob: a floor well above 0 lets a steady push creep through the barrier at
#: speed ~ alpha * floor / k_o (seen in configs/unstable.toml with a floor of k_o * dt).
D_FLOOR = 1e-6


def _dot(a: Array, b: Array) -> Array:
    # Summed left to right, as the scalar path of flow_barrier() does, so that both give the
    # same bits (np.einsum sums in another order).
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _norm(a: Array) -> Array:
    return np.sqrt(_dot(a, a))


def cross(a: Array, b: Array) -> Array:
    """a x b over (..., 3); numpy's np.cross costs ~50 us per call on 3-vectors, this ~5 us."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def skew(w: Array) -> Array:
    """z_x, the skew-symmetric matrix with z_x y = z cross y; w is (..., 3), result (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def bounded_gain(s: Array, eta: float) -> Array:
    """h(s) = eta / sqrt(1 + s), smooth, in (0, eta] for s >= 0 (eq. 7 and the paper's example)."""
    return eta / np.sqrt(1.0 + s)


@dataclass(frozen=True)
class RelativeState:
    """Relative quantities of a follower and its neighbour (all world frame).

    e: relative position e_i [m]; nu: relative velocity nu_i [m/s]; g: unit bearing g_i;
    d: gap d_i = |e_i| - r [m]; d_dot: g_i^T nu_i [m/s].
    """

    e: Array
    nu: Array
    g: Array
    d: Array
    d_dot: Array


def relative_state(e: Array, nu: Array, safety_distance: float) -> RelativeState:
    """Build (e_i, nu_i, g_i, d_i, d_i') from a relative measurement; |e_i| must be non-zero."""
    e = np.asarray(e, dtype=float)
    nu = np.asarray(nu, dtype=float)
    dist = _norm(e)
    g = e / dist[..., None]
    return RelativeState(e=e, nu=nu, g=g, d=dist - safety_distance, d_dot=_dot(g, nu))


def divergent_flow(rel: RelativeState, d_floor: float = D_FLOOR) -> Array:
    """phi_i = g_i^T nu_i / d_i (eq. 4), with d_i floored at ``d_floor`` (see D_FLOOR)."""
    return rel.d_dot / np.maximum(rel.d, d_floor)


def barrier_term(rel: RelativeState, ko: Array, d_floor: float = D_FLOOR) -> Array:
    """The constructive barrier feedback -k_o g_i phi_i of eq. (3), (..., 3)."""
    return -np.asarray(ko)[..., None] * rel.g * divergent_flow(rel, d_floor)[..., None]


def flow_barrier(e: Array, nu: Array, safety_distance: float, ko: float,
                 d_floor: float = D_FLOOR) -> tuple[Array, float]:
    """(-k_o g_i phi_i, phi_i) for one follower: relative_state, divergent_flow and
    barrier_term in one pass over plain floats. The barrier is a dozen flops; numpy's per-call
    overhead on 3-vectors would cost ten times the arithmetic. The operations are the same
    IEEE operations in the same order as the vectorized functions, so the results are the same
    bits (tests check it)."""
    e = e.tolist() if isinstance(e, np.ndarray) else e
    nu = nu.tolist() if isinstance(nu, np.ndarray) else nu
    t0, t1, t2, phi = flow_barrier_floats(e, nu, safety_distance, ko, d_floor)
    return np.array([t0, t1, t2]), phi


def flow_barrier_floats(e, nu, safety_distance: float, ko: float, d_floor: float = D_FLOOR
                        ) -> tuple[float, float, float, float]:
    """flow_barrier() on sequences of three floats: the barrier's components and phi_i."""
    e0, e1, e2 = e
    n0, n1, n2 = nu
    dist = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    g0, g1, g2 = e0 / dist, e1 / dist, e2 / dist
    d = dist - safety_distance
    phi = (g0 * n0 + g1 * n1 + g2 * n2) / max(d, d_floor)
    k = -ko
    return k * g0 * phi, k * g1 * phi, k * g2 * phi, phi


def feedforward(omega: Array, omega_dot: Array, e: Array) -> Array:
    """u*_{e_i}(e_i) = (dOmega*/dt + Omega*^2) e_i for Omega* = skew(omega), vectors (..., 3)."""
    return cross(omega_dot, e) + cross(omega, cross(omega, e))


def nominal(
    e: Array,
    nu: Array,
    e_star: Array,
    omega: Array | None,
    omega_dot: Array | None,
    u_neighbour: Array,
    kp: Array,
    kv: Array,
    eta: float,
) -> Array:
    """The PD-like nominal input u^n_i (eq. u_n / u_nd), (..., 3).

    omega, omega_dot: angular velocity of the desired edge, Omega*_i = skew(omega) [rad/s], and
    its derivative [rad/s^2], or None for a static edge (Omega*_i = 0). u_neighbour: u_{i-1}
    (communicated) or u*_{i-1} (distributed) [m/s^2]. kp, kv: gains, scalars or (...) arrays.
    """
    e_tilde = e - e_star
    static = omega is None
    nu_tilde = nu if static else nu - cross(omega, e)
    hp = bounded_gain(_dot(e_tilde, e_tilde), eta)
    hv = bounded_gain(_norm(nu_tilde), eta)
    kp = np.asarray(kp)[..., None]
    kv = np.asarray(kv)[..., None]
    return (
        -kp * hp[..., None] * e_tilde
        - kv * hv[..., None] * nu_tilde
        + (0.0 if static else feedforward(omega, omega_dot, e))
        + u_neighbour
    )


def follower_static_floats(e, nu, e_star, u_neighbour, kp: float, kv: float, eta: float,
                           safety_distance: float, ko: float, d_floor: float,
                           a_max: float | None) -> tuple[list[float], float]:
    """One follower's whole law on a static edge (omega None) with the measured flow, on
    sequences of three floats: saturate(nominal() + (barrier if ko)), and phi_i.

    An agent runs this every tick, where numpy's per-call overhead on 3-vectors costs several
    times the arithmetic, and in the processes every function call costs several times more
    than in a hot loop (each wake finds the caches cold): so nominal(), flow_barrier_floats()
    and saturate_floats() are written out here, the same IEEE operations in the same order, so
    the results are the same bits (tests check it)."""
    e0, e1, e2 = e
    n0, n1, n2 = nu
    t0, t1, t2 = e0 - e_star[0], e1 - e_star[1], e2 - e_star[2]
    hp = eta / math.sqrt(1.0 + (t0 * t0 + t1 * t1 + t2 * t2))
    hv = eta / math.sqrt(1.0 + math.sqrt(n0 * n0 + n1 * n1 + n2 * n2))
    a = -kp * hp
    b = kv * hv
    u0, u1, u2 = u_neighbour
    u0, u1, u2 = a * t0 - b * n0 + 0.0 + u0, a * t1 - b * n1 + 0.0 + u1, a * t2 - b * n2 + 0.0 + u2
    # flow_barrier_floats()
    dist = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    g0, g1, g2 = e0 / dist, e1 / dist, e2 / dist
    d = dist - safety_distance
    phi = (g0 * n0 + g1 * n1 + g2 * n2) / max(d, d_floor)
    if ko:
        k = -ko
        u0, u1, u2 = u0 + k * g0 * phi, u1 + k * g1 * phi, u2 + k * g2 * phi
    # saturate_floats()
    if a_max is None:
        return [float(u0), float(u1), float(u2)], phi
    hi = float(a_max)
    lo = -hi
    return [min(max(u0, lo), hi), min(max(u1, lo), hi), min(max(u2, lo), hi)], phi


def leader_input(
    p: Array, v: Array, p_ref: Array, v_ref: Array, a_ref: Array, kp: float, kv: float
) -> Array:
    """The leader's own tracking law u_1 = a*_1 - k_p (p_1 - p*_1) - k_v (v_1 - v*_1).

    Assumption 3 of the paper takes the leader as independently controlled; this PD law with
    feed-forward makes p_1 -> p*_1 exponentially and is exact (u_1 = u*_1) once on the reference.
    """
    return a_ref - kp * (p - p_ref) - kv * (v - v_ref)


def leader_input_floats(p, v, p_ref, v_ref, a_ref, kp: float, kv: float) -> list[float]:
    """leader_input() on sequences of three floats, in the same IEEE operations and order
    (the same bits; tested), for the leader's tick."""
    return [a - kp * (x - xr) - kv * (w - wr)
            for x, w, xr, wr, a in zip(p, v, p_ref, v_ref, a_ref)]


def saturate(u: Array, a_max: float | None) -> Array:
    """Clip each component to [-a_max, a_max] (a box, as real actuators and the CBF-QP use)."""
    if a_max is None:
        return u
    return np.clip(u, -a_max, a_max)


def saturate_floats(u, a_max: float | None) -> list[float]:
    """saturate() of three floats, as the list of floats of the array it would return
    (np.clip's min-max order); the agents' hot path keeps it a list, as it travels."""
    if a_max is None:
        return [float(x) for x in u]
    hi = float(a_max)
    lo = -hi
    return [min(max(x, lo), hi) for x in u]
