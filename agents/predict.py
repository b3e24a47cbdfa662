"""Model-based prediction (``controller.predict = "model"``): a stage in front of any law.

A follower's measurement (e_i, nu_i) was taken at time t_m; the command it computes now, at t,
acts from T = t + L on (L the command link's delay). The relative state obeys the double
integrator e_i'' = u_i - u_{i-1}, and over [t_m, T] the follower knows its own input exactly
(its past commands, each acting L after it was sent) and its neighbour's input as the nominal
variant knows it (u_{i-1} received on the peer link, or u*_{i-1}), which it holds constant over
the window. Integrating the model over the window carries the measurement to T:

    tau   = T - t_m
    nu(T) = nu_m + int_{t_m}^{T} u_i(s) ds - u_{i-1} tau
    e(T)  = e_m + nu_m tau + int_{t_m}^{T} (T - s) u_i(s) ds - u_{i-1} tau^2 / 2

and the law is evaluated at (e(T), nu(T)): the predictor feedback of Smith (1957) and of
Krstic (2009) for input delay, and the predictor Molnar, Kiss, Ames and Orosz (arXiv 2112.08445)
put in front of a CBF (docs/prediction.md). For the leader the same model with u_{i-1} = 0
carries (p_1, v_1) forward.

The follower's own input is piecewise constant: command c, sent at s_c, acts from a_c = s_c + L
until the next one acts. :class:`InputHistory` keeps, for each command it remembers, a_c, u_c and
the integrals S0(a_c) = int_0^{a_c} u, S1(a_c) = int_0^{a_c} s u(s) ds, so that both integrals
over any window cost two look-ups (O(1) whatever the latency). Before the first command the
input is 0 (the world starts with u = 0). It remembers ``capacity`` commands (the longest window
the links give, see capacity()); a window reaching further back takes the oldest command it
remembers as the input before it.

Every function broadcasts over leading dimensions like agents.control: one agent has shape (),
the batch engine (B,) runs that send at the same times (their start times are shared).
"""

from __future__ import annotations

import math

import numpy as np

from swarm.config import link_params
from swarm.wire.links import delay_ticks
from swarm.wire.protocol import longest_delay

Array = np.ndarray


def _at(x: Array, floor: Array, starts: Array, inputs: Array, s0: Array, s1: Array
        ) -> tuple[Array, Array]:
    """(S0(x), S1(x)): the integrals of the input from 0 to x, (..., 3) each, from the newest
    entry starting at or before x, but not below entry ``floor`` (the oldest remembered)."""
    idx = np.maximum(np.searchsorted(starts, x, side="right") - 1, floor)
    pick = idx if inputs.ndim == 2 else (np.arange(len(inputs)), idx)  # one agent | (B,) runs
    a = starts[idx]
    u = inputs[pick]
    h = (x - a)[..., None]
    mid = (0.5 * (x + a))[..., None]
    return s0[pick] + u * h, s1[pick] + u * (h * mid)


def predict_model(e: Array, nu: Array, t_m: Array, t_end: float, u_nb: Array, floor: Array,
                  starts: Array, inputs: Array, s0: Array, s1: Array) -> tuple[Array, Array]:
    """(e(T), nu(T)) from the measurement (e, nu) taken at t_m [s], T = ``t_end``, the own
    input history (starts (S,) sorted, inputs, s0, s1 (S, 3) or (B, S, 3), as InputHistory
    keeps them, entries below ``floor`` forgotten) and the neighbour's input u_nb held over
    the window. Rows whose window is empty (T == t_m) are returned as they came, bit for
    bit."""
    e = np.asarray(e, dtype=float)
    nu = np.asarray(nu, dtype=float)
    tau = np.asarray(t_end - t_m)
    if not np.any(tau):
        return e, nu
    f0_end, f1_end = _at(np.asarray(t_end), floor, starts, inputs, s0, s1)
    f0_m, f1_m = _at(np.asarray(t_m), floor, starts, inputs, s0, s1)
    i0 = f0_end - f0_m  # int u ds over the window
    j = t_end * i0 - (f1_end - f1_m)  # int (T - s) u ds
    tt = tau[..., None]
    e_p = e + nu * tt + j - u_nb * (0.5 * tt * tt)
    nu_p = nu + i0 - u_nb * tt
    empty = (tau == 0)[..., None]
    if np.any(empty):
        e_p = np.where(empty, e, e_p)
        nu_p = np.where(empty, nu, nu_p)
    return e_p, nu_p


class InputHistory:
    """The commands an agent (or the same agent of B runs, ``shape`` (B,)) sent, as the input
    the world applies: command c acts from ``sent + delay``. It remembers the newest
    ``capacity`` entries (an int, or one per run): a look-up never goes below those, whatever
    more the storage (at most twice the largest capacity) still holds, so that one run's
    answers do not depend on the runs it is batched with."""

    def __init__(self, shape: tuple[int, ...], delay: float, capacity: int | Array):
        self.delay = delay
        self.capacity = np.maximum(np.asarray(capacity), 2)
        keep = int(np.max(self.capacity))
        self._keep = keep
        size = 2 * keep + 1
        self.starts = np.zeros(size)
        self.inputs = np.zeros(shape + (size, 3))
        self.s0 = np.zeros(shape + (size, 3))
        self.s1 = np.zeros(shape + (size, 3))
        self.n = 1  # entry 0: no input (u = 0) from time 0 until the first command acts
        self._floor = np.zeros(shape, dtype=np.int64) if shape else 0

    def record(self, sent: float, u: Array) -> None:
        """Command ``u`` (..., 3) was sent at run time ``sent`` [s]."""
        n = self.n
        if n == len(self.starts):  # full: forget the oldest, keep the newest ``capacity``
            keep = self._keep
            self.starts[:keep] = self.starts[n - keep:n].copy()
            for arr in (self.inputs, self.s0, self.s1):
                arr[..., :keep, :] = arr[..., n - keep:n, :].copy()
            n = self.n = keep
        a = sent + self.delay
        prev = self.starts[n - 1]
        a = max(a, prev)  # (realtime: a later send can never act before an earlier one)
        h = a - prev
        u_prev = self.inputs[..., n - 1, :]
        self.starts[n] = a
        self.s0[..., n, :] = self.s0[..., n - 1, :] + u_prev * h
        self.s1[..., n, :] = self.s1[..., n - 1, :] + u_prev * (h * (0.5 * (a + prev)))
        self.inputs[..., n, :] = u
        self.n = n + 1
        # the oldest entry remembered, in storage: the newest ``capacity`` ones
        self._floor = np.maximum(self.n - self.capacity, 0)

    def predict(self, e: Array, nu: Array, t_m: Array, now: float, u_nb: Array
                ) -> tuple[Array, Array]:
        """(e, nu) measured at t_m carried to now + delay (see predict_model)."""
        n = self.n
        return predict_model(e, nu, t_m, now + self.delay, u_nb, self._floor, self.starts[:n],
                             self.inputs[..., :n, :], self.s0[..., :n, :], self.s1[..., :n, :])


def expected_delay(link: dict, dt: float | None) -> float:
    """The delay [s] a command is expected to take on a link: its latency plus its mean
    jitter; in lockstep (dt given) rounded up to whole ticks as the link rounds it."""
    jitter = link["jitter"] * (1.0 if link["jitter_dist"] == "exponential" else 0.5)
    delay = link["latency"] + jitter
    if dt is None:
        return delay
    return delay_ticks(delay, dt) * dt


def capacity(longest_window: float, control_dt: float, commands: int | None = None) -> int:
    """Commands to remember for windows up to ``longest_window`` [s], with room for 64 control
    periods of held (dropped) measurements on top; never more than ``commands``, all that a
    run sends (a window longer than the run, an hour of latency, needs no more)."""
    periods = math.ceil(longest_window / control_dt)
    return int(periods if commands is None else min(periods, commands)) + 66


def parameters(cfg: dict, i: int, realtime: bool = False) -> tuple[float, int]:
    """(delay [s], capacity) of agent index i's InputHistory: its command link's expected
    delay, and commands enough for its longest sense delay plus that delay."""
    dt = cfg["run"]["dt"]
    delay = expected_delay(link_params(cfg, "command", i), None if realtime else dt)
    sense = link_params(cfg, "sense", i)
    window = longest_delay(sense["latency"], sense["jitter"], sense["jitter_dist"]) + delay
    run = cfg["run"]
    commands = int(round(run["duration"] / run["control_dt"])) + 1
    return delay, capacity(window, run["control_dt"], commands)


def history(cfg: dict, i: int, realtime: bool = False) -> InputHistory:
    """The InputHistory of agent index i."""
    delay, cap = parameters(cfg, i, realtime)
    return InputHistory((), delay, cap)


def batch_history(cfgs: list[dict], i: int) -> InputHistory:
    """Agent index i's InputHistory in a batch of lockstep runs (their command delays equal:
    swarm.engines.batch.group_key keeps them apart otherwise), each run its own capacity."""
    params = [parameters(c, i) for c in cfgs]
    assert len({d for d, _ in params}) == 1, "runs of a batch share their command delays"
    return InputHistory((len(cfgs),), params[0][0], np.array([c for _, c in params]))
