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

from dataclasses import dataclass

import numpy as np

from swarm.native import accelerated
from swarm.vectors import cross, dot, norm

Array = np.ndarray

#: Floor on d_i in the divergent flow. The paper's law is undefined at d_i <= 0, which a
#: continuous closed loop never reaches but a sampled, delayed one can. Below the floor the flow
#: is computed with d_i = floor, so the barrier keeps braking instead of flipping sign. It is a
#: guard, not a tuning knob: a floor well above 0 lets a steady push creep through the barrier at
#: speed ~ alpha * floor / k_o (seen in configs/unstable.toml with a floor of k_o * dt).
D_FLOOR = 1e-6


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


def relative_state(e: Array, nu: Array, safety_distance: float,
                   d_dot: Array | None = None) -> RelativeState:
    """Build (e_i, nu_i, g_i, d_i, d_i') from a relative measurement; |e_i| must be non-zero.
    ``d_dot``: d_i' estimated otherwise (from range alone), instead of g_i^T nu_i."""
    e = np.asarray(e, dtype=float)
    nu = np.asarray(nu, dtype=float)
    dist = norm(e)
    g = e / dist[..., None]
    return RelativeState(e=e, nu=nu, g=g, d=dist - safety_distance,
                         d_dot=dot(g, nu) if d_dot is None else np.asarray(d_dot))


def divergent_flow(rel: RelativeState, d_floor: float = D_FLOOR) -> Array:
    """phi_i = g_i^T nu_i / d_i (eq. 4), with d_i floored at ``d_floor`` (see D_FLOOR)."""
    return rel.d_dot / np.maximum(rel.d, d_floor)


def barrier_term(rel: RelativeState, ko: Array, d_floor: float = D_FLOOR) -> Array:
    """The constructive barrier feedback -k_o g_i phi_i of eq. (3), (..., 3)."""
    return -np.asarray(ko)[..., None] * rel.g * divergent_flow(rel, d_floor)[..., None]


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
    e = np.asarray(e, dtype=float)
    nu = np.asarray(nu, dtype=float)
    e_tilde = e - e_star
    static = omega is None
    nu_tilde = nu if static else nu - cross(omega, e)
    hp = bounded_gain(dot(e_tilde, e_tilde), eta)
    hv = bounded_gain(norm(nu_tilde), eta)
    kp = np.asarray(kp)[..., None]
    kv = np.asarray(kv)[..., None]
    return (
        -kp * hp[..., None] * e_tilde
        - kv * hv[..., None] * nu_tilde
        + (0.0 if static else feedforward(omega, omega_dot, e))
        + u_neighbour
    )


@accelerated
def follower_input(e: Array, nu: Array, e_star: Array, omega: Array | None,
                   omega_dot: Array | None, u_neighbour: Array, kp: Array, kv: Array,
                   ko: Array, eta: float, safety_distance: float, d_floor: float,
                   a_max: float | None, d_dot: Array | None = None) -> tuple[Array, Array]:
    """One follower's input and flow, the paper's law (eq. 3) under an actuator box:
    (saturate(u^n_i - k_o g_i phi_i, a_max), phi_i). Arguments as in nominal() and
    relative_state(); ko = 0 leaves the nominal law alone (phi_i is still computed, for the
    record). Broadcasts over leading dimensions like every function here.

    Backend: swarm._fast computes a static edge (omega None) with the measured flow (d_dot
    None) on 3-vectors, the same IEEE operations in the same order (the same bits; tested)."""
    u = nominal(e, nu, e_star, omega, omega_dot, u_neighbour, kp, kv, eta)
    rel = relative_state(e, nu, safety_distance, d_dot)
    phi = divergent_flow(rel, d_floor)
    if np.any(ko):
        u = u + barrier_term(rel, ko, d_floor)
    return saturate(u, a_max), phi


@accelerated
def leader_input(
    p: Array, v: Array, p_ref: Array, v_ref: Array, a_ref: Array, kp: float, kv: float
) -> Array:
    """The leader's own tracking law u_1 = a*_1 - k_p (p_1 - p*_1) - k_v (v_1 - v*_1).

    Assumption 3 of the paper takes the leader as independently controlled; this PD law with
    feed-forward makes p_1 -> p*_1 exponentially and is exact (u_1 = u*_1) once on the reference.
    """
    return a_ref - kp * (np.asarray(p, dtype=float) - p_ref) - kv * (np.asarray(v, dtype=float)
                                                                     - v_ref)


@accelerated
def saturate(u: Array, a_max: float | None) -> Array:
    """Clip each component to [-a_max, a_max] (a box, as real actuators and the CBF-QP use)."""
    if a_max is None:
        return np.asarray(u, dtype=float)
    return np.minimum(np.maximum(u, -a_max), a_max)


def predict_constant_velocity(e: Array, nu: Array, age: Array) -> Array:
    """e_i carried forward by its age [s] at constant relative velocity: e_i + nu_i age."""
    return e + nu * np.asarray(age)[..., None]


def carried(e: Array, nu: Array, age: Array, constant_velocity: bool, history, t_m: Array,
            now: float, u_neighbour: Array) -> tuple[Array, Array]:
    """The measurement (e_i, nu_i) as the law takes it (``controller.predict``): carried
    forward by its ``age`` [s] at constant velocity (``constant_velocity``), else by the model
    (``history``, an agents.predict.InputHistory: "model") from its time t_m [s] to when the
    command made at run time ``now`` acts, u_neighbour held over the window; else as it came.
    The agent (3-vectors) and the batch engine ((B, 3) rows of B runs) both call it."""
    if constant_velocity:
        return predict_constant_velocity(np.asarray(e, dtype=float), nu, age), nu
    if history is not None:
        return history.predict(e, nu, t_m, now, np.asarray(u_neighbour, dtype=float))
    return e, nu


class RangeRate:
    """d_i' estimated from range alone, for ``controller.flow_source = "range"``: a first-order
    low-pass (time constant tau [s]) of the finite difference of successive measured d_i, over
    ``shape`` independent estimators (one agent: shape (), a batch of runs: (B,)). The first
    measurement gives 0; a repeated (held) one leaves the estimate as it was."""

    def __init__(self, shape: tuple[int, ...], tau: float, dt: float):
        self.tau, self.dt = tau, dt
        self.prev_tick = np.full(shape, -1, dtype=np.int64)
        self.prev_d = np.zeros(shape)
        self.d_hat = np.zeros(shape)

    def measure(self, tick: Array, e: Array, safety_distance: float,
                have: Array | bool = True) -> Array:
        """update() with the gap d_i = |e_i| - r of the relative position e_i measured at
        ``tick`` (the agent's and the batch engine's call)."""
        return self.update(tick, norm(np.asarray(e, dtype=float)) - safety_distance, have)

    def update(self, tick: Array, d: Array, have: Array | bool = True) -> Array:
        """The estimate after measurements of d taken at ``tick`` (where ``have``)."""
        tick = np.asarray(tick)
        first = have & (self.prev_tick < 0)
        newer = have & (self.prev_tick >= 0) & (tick > self.prev_tick)
        step = (tick - self.prev_tick) * self.dt
        raw = (d - self.prev_d) / np.where(newer, step, 1.0)
        w = step / (self.tau + step)
        self.d_hat = np.where(newer, self.d_hat + w * (raw - self.d_hat), self.d_hat)
        took = first | newer
        self.prev_tick = np.where(took, tick, self.prev_tick)
        self.prev_d = np.where(took, d, self.prev_d)
        return np.where(first, 0.0, self.d_hat)
