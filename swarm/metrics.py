"""What a run's trajectory says: safety, tracking and set points, from arrays alone."""

from __future__ import annotations

import numpy as np

from swarm.scenario import Scenario


def edge_gaps(p: np.ndarray, v: np.ndarray, parent: np.ndarray, r: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """d_i = |e_i| - r and the true divergent flow phi_i = g_i^T nu_i / d_i for agents 2..N.

    p, v: (..., N, 3). Returns (..., N-1) arrays; phi is inf/nan where d_i = 0."""
    e = p[..., 1:, :] - p[..., parent[1:], :]
    nu = v[..., 1:, :] - v[..., parent[1:], :]
    dist = np.linalg.norm(e, axis=-1)
    d = dist - r
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.einsum("...k,...k->...", e, nu) / dist / d
    return d, phi


def min_pair_distance(p: np.ndarray, chunk: int = 4096, per_pair: np.ndarray | None = None
                      ) -> tuple[float, int, int, int]:
    """The smallest distance between any two agents over a trajectory p (T, N, 3), with its
    tick and the pair of ids. Vectorized in chunks of ticks to bound memory at large N.
    ``per_pair`` (N (N - 1) / 2,), if given, receives each pair's smallest distance, pairs in
    np.triu_indices(N, 1) order."""
    n = p.shape[1]
    iu, ju = np.triu_indices(n, 1)
    best = (np.inf, -1, 0, 0)
    if per_pair is not None:
        per_pair.fill(np.inf)
    for start in range(0, p.shape[0], chunk):
        block = p[start:start + chunk]
        dist = np.linalg.norm(block[:, iu] - block[:, ju], axis=-1)
        if per_pair is not None and len(dist):
            np.minimum(per_pair, dist.min(axis=0), out=per_pair)
        flat = int(np.argmin(dist))
        tick, pair = divmod(flat, dist.shape[1])
        if dist[tick, pair] < best[0]:
            best = (float(dist[tick, pair]), start + tick, int(iu[pair]) + 1, int(ju[pair]) + 1)
    return best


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
        if np.linalg.norm(e - e_star) < tol:
            out[str(i + 1)] = "desired"
        elif np.linalg.norm(e - e_star + (r + f.c[i]) * g_star) < tol:
            out[str(i + 1)] = "unstable"
        else:
            out[str(i + 1)] = "moving"
    return out


def summarize(scenario: Scenario, t: np.ndarray, p: np.ndarray, v: np.ndarray, u: np.ndarray,
              d: np.ndarray, p_star: np.ndarray) -> dict:
    """The safety and tracking figures of summary.json from a trajectory."""
    ids = [str(i + 1) for i in range(1, scenario.n)]
    tol = scenario.cfg["metrics"]["settle_tol"]
    r = scenario.cfg["controller"]["r"]
    err = np.linalg.norm(p - p_star, axis=-1)  # (T, N)
    worst = err[:, 1:].max(axis=1)
    n = p.shape[1]
    per_pair = np.empty(n * (n - 1) // 2)
    dmin, tick, a, b = min_pair_distance(p, per_pair=per_pair)
    iu, ju = np.triu_indices(n, 1)
    parent = scenario.parent
    inside = (per_pair <= r) & (parent[ju] != iu) & (parent[iu] != ju)
    close = [[int(iu[q]) + 1, int(ju[q]) + 1] for q in np.nonzero(inside)[0]]
    collided_edges = [ids[j] for j in range(d.shape[1]) if np.any(d[:, j] <= 0)]
    first = {}
    for j in range(d.shape[1]):
        hit = np.nonzero(d[:, j] <= 0)[0]
        if len(hit):
            first[ids[j]] = float(t[hit[0]])
    return {
        "collided": bool(collided_edges),
        "collided_edges": collided_edges,
        "first_collision_time": first,
        "min_d": {ids[j]: float(d[:, j].min()) for j in range(d.shape[1])},
        "min_pair_distance": dmin,
        "min_pair": {"ids": [a, b], "t": float(t[tick]) if tick >= 0 else None,
                     "below_r": bool(dmin < r)},
        # two agents that are no edge of the graph but came within r: the paper's guarantee
        # covers neighbours only (an edge inside r is a collision, collided_edges)
        "non_neighbour_pairs_inside_r": {
            "count": len(close), "pairs": close[:20],
            "min_distance": float(per_pair[inside].min()) if close else None},
        "final_tracking_error": float(worst[-1]),
        "final_tracking_error_per_agent": {ids[j]: float(err[-1, j + 1])
                                           for j in range(len(ids))},
        "settling_time": settling_time(t, worst, tol),
        "settle_tol": tol,
        "set_points": set_points(scenario, p[-1], float(t[-1]), tol),
        "peak_u": float(np.linalg.norm(u[:, 1:], axis=-1).max()),
    }
