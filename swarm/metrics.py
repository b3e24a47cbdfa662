"""What a run's trajectory says: safety, tracking and set points, from arrays alone."""

from __future__ import annotations

import numpy as np

from swarm import safety, vectors
from swarm.scenario import Scenario


def edge_gaps(p: np.ndarray, v: np.ndarray, parent: np.ndarray, r: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """d_i = |e_i| - r (swarm.safety.edge_gaps) and the true divergent flow
    phi_i = g_i^T nu_i / d_i for agents 2..N.

    p, v: (..., N, 3). Returns (..., N-1) arrays; phi is inf/nan where d_i = 0."""
    e, nu = safety.edge_vectors(p, parent), safety.edge_vectors(v, parent)
    dist = vectors.length(e)
    d = dist - r  # safety.edge_gaps, from the lengths phi needs as well
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        phi = np.einsum("...k,...k->...", e, nu) / dist / d
    return d, phi


def between_ticks(t: np.ndarray, p: np.ndarray, parent: np.ndarray, r: float, dt: float
                  ) -> dict:
    """Edges whose straight path between two recorded ticks came inside r while both ticks
    kept d_i > 0: a collision the verdict, which checks the ticks (swarm.safety), cannot see
    (a run.dt too coarse for the speeds: a follower passed through its neighbour in one
    tick). {edge id: t of the first such tick}, {} if none. The path between ticks is the
    straight segment from e_i(t_k) to e_i(t_k+1), not the dynamics' own curve, and only
    between rows one tick ``dt`` apart (a realtime record misses the frames that never came:
    across such a gap the segment is no path). Computed over chunks of ticks (a long run of
    many agents: no array of the trajectory's size)."""
    out: dict[str, float] = {}
    if len(t) < 2 or p.shape[1] < 2:
        return out
    chunk = _chunk(p)
    for k in range(0, len(t) - 1, chunk):
        e = safety.edge_vectors(p[k:k + chunk + 1], parent)
        e0, step = e[:-1], np.diff(e, axis=0)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            s = np.clip(-np.einsum("...k,...k->...", e0, step)
                        / np.einsum("...k,...k->...", step, step), 0.0, 1.0)
            closest = vectors.length(e0 + np.nan_to_num(s)[..., None] * step)
        ends = vectors.length(e) - r
        hit = safety.inside(closest - r) & ~safety.inside(ends[:-1]) & ~safety.inside(ends[1:])
        hit &= (np.diff(t[k:k + chunk + 1]) <= 1.5 * dt)[:, None]
        for tick, j in zip(*np.nonzero(hit)):  # in tick order: the first of each edge
            out.setdefault(str(j + 2), float(t[k + tick]))
    return out


def _chunk(p: np.ndarray) -> int:
    """Ticks of a (T, N, 3) trajectory taken at once (swarm.safety.CHUNK_ELEMENTS)."""
    return max(1, safety.CHUNK_ELEMENTS // max(1, 3 * p.shape[1]))


def settling_time(t: np.ndarray, err: np.ndarray, tol: float) -> float | None:
    """The first time after which err stays below tol, or None if it ends above it."""
    above = np.nonzero(err >= tol)[0]
    if not len(above):
        return float(t[0])
    if above[-1] == len(err) - 1:
        return None
    return float(t[above[-1] + 1])


def set_points(scenario: Scenario, p: np.ndarray, t_end: float, tol: float) -> dict[str, str]:
    """Where each edge ended (Theorem 1, item 2): 'desired' (e~_i ~ 0), 'unstable' (e~_i ~
    -(r + c_i) g*_i, agent i stuck behind its neighbour at distance r) or 'moving'."""
    f = scenario.formation
    r = scenario.cfg["controller"]["r"]
    out = {}
    for i in range(1, scenario.n):
        e = p[i] - p[scenario.parent[i]]
        e_star = f.edge(i, t_end)
        g_star = e_star / f.c[i]
        if vectors.length(e - e_star) < tol:
            out[str(i + 1)] = "desired"
        elif vectors.length(e - e_star + (r + f.c[i]) * g_star) < tol:
            out[str(i + 1)] = "unstable"
        else:
            out[str(i + 1)] = "moving"
    return out


def summarize(scenario: Scenario, t: np.ndarray, p: np.ndarray, u: np.ndarray,
              p_star: np.ndarray) -> dict:
    """The tracking figures of summary.json from a trajectory (the safety ones are
    swarm.safety.verdict's)."""
    ids = [str(i + 1) for i in range(1, scenario.n)]
    tol = scenario.cfg["metrics"]["settle_tol"]
    worst, edges, peak = np.zeros(len(t)), np.zeros(len(t)), 0.0
    chunk = _chunk(p)
    for k in range(0, len(t), chunk) if scenario.n > 1 else ():
        c = slice(k, k + chunk)
        worst[c] = vectors.length(p[c, 1:] - p_star[c, 1:]).max(axis=1)
        # settling is the formation's: every edge e_i within tol of e*_i, as set_points judges
        # it (an agent's own error adds up its neighbours' along the chain)
        edges[c] = vectors.length(safety.edge_vectors(p[c], scenario.parent)
                                  - safety.edge_vectors(p_star[c], scenario.parent)).max(axis=1)
        peak = float(np.max([peak, vectors.length(u[c, 1:]).max()]))  # (NaN stays NaN)
    last = vectors.length(p[-1] - p_star[-1])
    return {
        "final_tracking_error": float(worst[-1]),
        "final_tracking_error_per_agent": {ids[j]: float(last[j + 1])
                                           for j in range(len(ids))},
        "settling_time": settling_time(t, edges, tol),
        "settle_tol": tol,
        "set_points": set_points(scenario, p[-1], float(t[-1]), tol),
        "peak_u": peak,
        "inside_r_between_ticks": between_ticks(t, p, scenario.parent,
                                                scenario.cfg["controller"]["r"], scenario.dt),
    }
