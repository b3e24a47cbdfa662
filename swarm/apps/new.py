"""`swarm new`: write a valid config for a formation of N agents in a named shape.

The desired formation is the shape's points q_1 = 0 (the leader) .. q_N, spaced ``spacing``
apart. Topology ``chain``: agent i follows i-1 (the paper's); ``tree``: agent i follows the
nearest agent before it (shorter edges, a directed spanning tree). Each follower's desired edge
is e*_i = q_i - q_parent(i) = c_i g*_i. Starts are the desired points moved at random by up to
``scatter`` x spacing (seeded), redrawn until every pair is more than r + margin apart (margin:
0.05 m, or r / 6 for a smaller r), so that no d_i(0) <= 0 and no pair starts inside r.
"""

from __future__ import annotations

import math

import numpy as np

from swarm.config import clip

SHAPES = ("line", "v", "grid", "helix", "sphere")
TOPOLOGIES = ("chain", "tree")

#: The bounds of swarm new's arguments: a config it writes is one the engines can hold (the
#: in-process engine runs 1000 agents; the processes engine is tested up to 64, see checks.py).
MAX_AGENTS = 1000
MAX_SPACING = 1e4  # m
MAX_R = 1e3  # m
MAX_SCATTER = 10.0  # spacings
MAX_SEED = 2**63 - 1  # run.seed's bound
MAX_DURATION = 1e5  # s: 1e8 steps of the 1 ms step, run.dt's bound
DT = 0.001


def _number(option: str, value: float, low: float, high: float, low_open: bool = True) -> None:
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        raise ValueError(f"{option} {value:g}: expected a number {'>' if low_open else '>='} "
                         f"{low:g} and <= {high:g}")


def check_args(n: int, shape: str, topology: str = "chain", spacing: float = 1.0,
               r: float = 0.3, scatter: float = 0.35, seed: int = 1,
               duration: float = 20.0) -> None:
    """ValueError naming the argument and its bound, for any argument out of its range."""
    if not 2 <= n <= MAX_AGENTS:
        raise ValueError(f"--agents {n if abs(n) < 10**30 else 'a huge integer'}: expected "
                         f"an integer from 2 (a leader and a follower) to {MAX_AGENTS}")
    if shape not in SHAPES:
        raise ValueError(f"--shape {clip(repr(shape))}: expected one of {', '.join(SHAPES)}")
    if topology not in TOPOLOGIES:
        raise ValueError(f"--topology {clip(repr(topology))}: expected chain or tree")
    _number("--r", r, 0.0, MAX_R)
    _number("--spacing", spacing, 0.0, MAX_SPACING)
    if spacing <= r:
        raise ValueError(f"--spacing {spacing:g}: expected more than r = {r:g}")
    _number("--scatter", scatter, 0.0, MAX_SCATTER, low_open=False)
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"--seed {seed if abs(seed) < 10**30 else 'a huge integer'}: "
                         f"expected an integer from 0 to 2**63 - 1")
    _number("--duration", duration, DT, MAX_DURATION, low_open=False)


def shape_points(shape: str, n: int, spacing: float) -> np.ndarray:
    """(n, 3) desired positions, the leader's first at the origin."""
    i = np.arange(n, dtype=float)
    if shape == "line":
        return np.stack([-i * spacing, 0 * i, 0 * i], axis=1)
    if shape == "v":
        k = np.ceil(i / 2)
        side = np.where(i % 2 == 1, 1.0, -1.0)
        a = math.radians(35)
        return np.stack([-k * spacing * math.cos(a), side * k * spacing * math.sin(a), 0 * i], 1)
    if shape == "grid":
        cols = math.ceil(math.sqrt(n))
        row, col = np.divmod(np.arange(n), cols)
        col = np.where(row % 2 == 1, cols - 1 - col, col)  # snake: neighbours stay adjacent
        return np.stack([-row * spacing, col * spacing, 0 * i], axis=1)
    if shape == "helix":
        step = math.pi / 4
        radius = spacing / (2 * math.sin(step / 2))
        a = i * step
        return np.stack([radius * (np.cos(a) - 1), radius * np.sin(a), -0.3 * spacing * i], 1)
    if shape == "sphere":
        radius = spacing * max(1.0, 1.1 * math.sqrt(n / (4 * math.pi)))
        z = 1 - 2 * (i + 0.5) / n
        phi = i * math.pi * (3 - math.sqrt(5))
        pts = radius * np.stack([np.sqrt(1 - z * z) * np.cos(phi),
                                 np.sqrt(1 - z * z) * np.sin(phi), z], 1)
        return pts - pts[0]
    raise ValueError(f"--shape {clip(repr(shape))}: expected one of {', '.join(SHAPES)}")


def parents(points: np.ndarray, topology: str) -> list[int]:
    """0-based parent index of each agent (-1 for the leader)."""
    if topology == "chain":
        return [-1] + list(range(len(points) - 1))
    out = [-1]
    for k in range(1, len(points)):
        dist = np.linalg.norm(points[:k] - points[k], axis=1)
        out.append(int(np.argmin(dist)))
    return out


def start_margin(r: float) -> float:
    """How far past r [m] every pair of a new swarm starts: 0.05 m, or r / 6 where that is
    less (a swarm of millimetres)."""
    return 0.05 if r >= 0.3 else r / 6


def make(n: int, shape: str, topology: str = "chain", spacing: float = 1.0, r: float = 0.3,
         scatter: float = 0.35, seed: int = 1, duration: float = 20.0, dt: float = DT,
         margin: float | None = None) -> dict:
    """A raw config document (validate it before use); ValueError for an argument out of its
    bounds (:func:`check_args`). ``margin``: how far past r every pair starts (default
    :func:`start_margin`)."""
    check_args(n, shape, topology, spacing, r, scatter, seed, duration)
    margin = start_margin(r) if margin is None else margin
    q = shape_points(shape, n, spacing)
    par = parents(q, topology)
    edges = [q[k] - q[par[k]] for k in range(1, n)]
    short = min(float(np.linalg.norm(e)) for e in edges)
    if short <= r:
        raise ValueError(f"shape {shape!r} with {n} agents has an edge of {short:.3g} m <= "
                         f"r = {r:g}: use a larger --spacing")
    iu, ju = np.triu_indices(n, 1)
    closest = float(np.linalg.norm(q[iu] - q[ju], axis=1).min())
    if closest <= r + margin:  # (no scatter could part them: every draw starts there)
        raise ValueError(f"shape {shape!r} with {n} agents puts two of them {closest:.3g} m "
                         f"apart, within r + {margin:.3g} m = {r + margin:.3g} m: use a larger "
                         f"--spacing")
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        start = q + rng.uniform(-scatter, scatter, q.shape) * spacing
        start[0] = q[0]
        gaps = np.linalg.norm(start[iu] - start[ju], axis=1)
        if gaps.min() > r + margin:
            break
    else:
        raise ValueError("could not draw starts with every pair apart by more than r: "
                         "lower --scatter")
    agents: list[dict] = [{"p0": [0.0, 0.0, 0.0], "gains": {"kp": 4.0, "kv": 4.0}}]
    for k in range(1, n):
        e = edges[k - 1]
        c = float(np.linalg.norm(e))
        agent = {"p0": [round(float(x), 6) for x in start[k]],
                 "edge": {"c": round(c, 9), "g": [float(x) for x in e / c]},
                 "gains": {"kp": 10.0, "kv": 7.0, "ko": 7.0}}
        if par[k] != k - 1:
            agent["parent"] = par[k] + 1
        agents.append(agent)
    return {
        "run": {"name": f"{shape}-{n}", "duration": duration, "dt": dt, "seed": seed,
                "mode": "lockstep"},
        "controller": {"nominal": "distributed", "barrier": "divergent_flow", "r": r},
        "leader": {"trajectory": "static"},
        "agents": agents,
    }
