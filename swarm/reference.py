"""Desired trajectories: the leader's reference p*_1(t) and the desired formation e*_i(t).

The leader's reference is chosen by name (``static``, ``line``, ``circle``, ``helix``); every
trajectory answers position, velocity and acceleration at a time t (a float or an array of
times; vectors come back as (..., 3)).

The desired edges follow Assumption 2 of the paper: e*_i(t) = c_i g*_i(t) with |g*_i| = 1 and
g*_i(t) = exp(t Omega*_i) g*_i(0) for a constant angular velocity omega_i (Omega*_i =
skew(omega_i)), so dOmega*_i/dt = 0, nu*_i = Omega*_i e*_i and u*_{e_i} = Omega*_i^2 e*_i.
omega_i = 0 is a static formation; the same omega for every edge is a rigid rotation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from swarm.vectors import cross

Array = np.ndarray


def rotate(axis_angle: Array, x: Array) -> Array:
    """exp(skew(w)) x by Rodrigues' formula; w (..., 3) [rad], x (..., 3)."""
    w = np.asarray(axis_angle, dtype=float)
    x = np.asarray(x, dtype=float)
    theta = np.sqrt(np.einsum("...k,...k->...", w, w))[..., None]
    safe = np.where(theta > 0, theta, 1.0)
    k = w / safe
    kx = cross(k, x)
    kdotx = np.einsum("...k,...k->...", k, x)[..., None]
    cos = np.cos(theta)
    rotated = x * cos + kx * np.sin(theta) + k * kdotx * (1 - cos)
    return np.where(theta > 0, rotated, x)


@dataclass(frozen=True)
class Trajectory:
    """A smooth reference: position [m], velocity [m/s], acceleration [m/s^2] at time t [s]."""

    position: Callable[[Array], Array]
    velocity: Callable[[Array], Array]
    acceleration: Callable[[Array], Array]
    #: The acceleration is the same bits at every run time t >= 0 (a static point, a line):
    #: callers may evaluate it once.
    constant_acceleration: bool = False
    #: Position, velocity and acceleration are the same bits at every t >= 0 (a static point).
    constant: bool = False


def _t(t: Array) -> Array:
    return np.asarray(t, dtype=float)[..., None]


def static(point: Array) -> Trajectory:
    point = np.asarray(point, dtype=float)
    zero = np.zeros(3)

    def const(value: Array) -> Callable[[Array], Array]:
        # A scalar t (the agents' hot path) gets the constant itself; arrays broadcast.
        return lambda t: value if np.ndim(t) == 0 else value + 0.0 * _t(t)

    return Trajectory(position=const(point), velocity=const(zero), acceleration=const(zero),
                      constant_acceleration=True, constant=True)


def line(start: Array, velocity: Array) -> Trajectory:
    start = np.asarray(start, dtype=float)
    vel = np.asarray(velocity, dtype=float)
    return Trajectory(
        position=lambda t: start + vel * _t(t),
        velocity=lambda t: vel + 0.0 * _t(t),
        acceleration=lambda t: 0.0 * vel + 0.0 * _t(t),
        constant_acceleration=True,
    )


def helix(center: Array, radius: float, omega: float, climb: float, phase: float) -> Trajectory:
    """A circle of ``radius`` about ``center`` in the horizontal plane at angular rate ``omega``
    [rad/s], rising at ``climb`` [m/s] (climb = 0 is the circle)."""
    c = np.asarray(center, dtype=float)

    def position(t: Array) -> Array:
        a = omega * _t(t) + phase
        z = np.zeros_like(a)
        return c + np.concatenate([radius * np.cos(a), radius * np.sin(a), climb * _t(t) + z], -1)

    def velocity(t: Array) -> Array:
        a = omega * _t(t) + phase
        return np.concatenate(
            [-radius * omega * np.sin(a), radius * omega * np.cos(a), climb + 0.0 * a], -1
        )

    def acceleration(t: Array) -> Array:
        a = omega * _t(t) + phase
        w2 = radius * omega**2
        return np.concatenate([-w2 * np.cos(a), -w2 * np.sin(a), 0.0 * a], -1)

    return Trajectory(position, velocity, acceleration)


def leader_trajectory(spec: dict, leader_p0: Array) -> Trajectory:
    """Build the leader's reference from the validated ``[leader]`` table."""
    kind = spec["trajectory"]
    origin = np.asarray(spec.get("start", leader_p0), dtype=float)
    if kind == "static":
        return static(origin)
    if kind == "line":
        return line(origin, spec["velocity"])
    center = np.asarray(spec["center"], dtype=float)
    climb = spec["climb"] if kind == "helix" else 0.0
    return helix(center, spec["radius"], spec["omega"], climb, spec["phase"])


@dataclass(frozen=True)
class Formation:
    """The desired formation: a directed spanning tree with desired edges e*_i(t) = c_i g*_i(t).

    Agents are indexed 0..N-1 for ids 1..N. parent[i] is the index of agent i's neighbour
    (-1 for the leader); c (N,), g0 (N, 3) unit, omega (N, 3); row 0 is unused.
    """

    parent: tuple[int, ...]
    c: Array
    g0: Array
    omega: Array
    leader: Trajectory

    @property
    def n(self) -> int:
        return len(self.parent)

    def path(self, i: int) -> list[int]:
        """Indices from the leader's first follower down to i (i included)."""
        out = []
        while i > 0:
            out.append(i)
            i = self.parent[i]
        return out[::-1]

    def __post_init__(self) -> None:
        object.__setattr__(self, "_rotating", tuple(bool(np.any(w)) for w in self.omega))

    def rotating(self, i: int) -> bool:
        return self._rotating[i]  # type: ignore[attr-defined]

    def edge(self, i: int, t: Array) -> Array:
        """e*_i(t) = c_i exp(t Omega*_i) g*_i(0) [m]."""
        if not self.rotating(i):
            fixed = self.c[i] * self.g0[i]
            return fixed if np.ndim(t) == 0 else fixed + 0.0 * _t(t)
        tt = np.asarray(t, dtype=float)[..., None]
        return self.c[i] * rotate(self.omega[i] * tt, self.g0[i])

    def edge_velocity(self, i: int, t: Array) -> Array:
        """nu*_i(t) = Omega*_i e*_i(t) [m/s]."""
        return cross(self.omega[i], self.edge(i, t))

    def edge_acceleration(self, i: int, t: Array) -> Array:
        """u*_{e_i}(e*_i) = Omega*_i^2 e*_i(t) [m/s^2]."""
        return cross(self.omega[i], self.edge_velocity(i, t))

    def constant_input(self, i: int) -> bool:
        """Whether u*_i is the same at every run time t >= 0: a leader of constant
        acceleration and no rotating edge from it down to i."""
        return self.leader.constant_acceleration and not any(self.rotating(j)
                                                             for j in self.path(i))

    def desired_input(self, i: int, t: Array) -> Array:
        """u*_i = u*_{parent} + u*_{e_i}(e*_i), u*_1 = p*_1'' (the recursion below eq. u_nd)."""
        u = self.leader.acceleration(t)
        for j in self.path(i):
            if self.rotating(j):
                u = u + self.edge_acceleration(j, t)
        return u

    def desired_positions(self, t: Array) -> Array:
        """p*_i(t) for every agent (eq. 6 along the tree), shape t.shape + (N, 3)."""
        p = [self.leader.position(t)]
        for i in range(1, self.n):
            p.append(p[self.parent[i]] + self.edge(i, t))
        return np.stack(p, axis=-2)
