"""The safety verdict: the one definition of "collided", used by every reader of a run.

The rule (docs/architecture.md, "The verdict"), inclusive on both kinds:

- an **edge** (agent i and its neighbour parent(i)) collides at a tick where
  d_i = |p_i - p_parent(i)| - r <= 0: what the paper guarantees against;
- two agents that are **not neighbours** are *inside r* at a tick where their distance - r <= 0:
  the paper does not cover it, and it is counted apart, never a collision.

:class:`SafetyMonitor` applies the rule to consecutive ticks (the live monitor's frames, a
batch, a whole trajectory in chunks) and keeps what every reading needs: the alerts (a tick
where an edge or a pair crosses into the inclusive set), each edge's and each pair's smallest
value. :func:`verdict` turns that, with how complete the checked data is and whether the run
diverged, into the fields of summary.json that the console, the exit code of
``--fail-on-collision``, ``results.csv``, the report, the margin search and the plots read.

The pair part of the check has two backends with one interface and the same readings (alerts,
closest pair, the pairs inside r), chosen by N in one place (:func:`pair_backend`):
:class:`AllPairs`, the reference, computes every pair's distance, vectorised over many ticks;
:class:`NearPairs` finds the few pairs near enough to matter with a k-d tree per tick, for
hundreds of agents. tests/swarm/test_safety_backends.py holds one to the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from swarm import vectors


def inside(gap: np.ndarray) -> np.ndarray:
    """The rule: a gap (d_i, or a pair's distance - r) of 0 or less is inside. NaN is not
    inside: a non-finite state is a verdict of its own (``diverged``), never read as safe
    because it is caught before any check (world.world, agents.agent)."""
    return gap <= 0


def edge_vectors(x: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """x_i - x_parent(i) for agents 2..N (e_i of positions, nu_i of velocities): x (..., N, 3)
    -> (..., N-1, 3)."""
    return x[..., 1:, :] - x[..., parent[1:], :]


def edge_lengths(p: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """|e_i|, e_i = p_i - p_parent(i), for agents 2..N: p (..., N, 3) -> (..., N-1)."""
    return vectors.length(edge_vectors(p, parent))


def edge_gaps(p: np.ndarray, parent: np.ndarray, r: float) -> np.ndarray:
    """d_i = |e_i| - r for agents 2..N: p (..., N, 3) -> (..., N-1)."""
    return edge_lengths(p, parent) - r


def pair_distances(p: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """|p_i - p_j| of the pairs (i, j): p (..., N, 3), i and j (K,) -> (..., K). Both pair
    backends take their distances from here, so that they read the same floats."""
    return vectors.length(p[..., i, :] - p[..., j, :])


@dataclass
class Alert:
    """An edge (``kind`` 'edge', ``ids`` [i, parent]) that reached d_i <= 0 (a collision, what
    the paper guarantees against), or two agents that are not neighbours ('pair', ``ids`` [i, j])
    that came within r of each other (which the paper does not cover)."""

    kind: str
    ids: list[int]
    t: float
    tick: int
    value: float  # d_i for an edge, distance - r for a pair [m]

    def as_dict(self) -> dict:
        return {"kind": self.kind, "ids": self.ids, "t": self.t, "tick": self.tick,
                "value": self.value}


#: A pair's new crossing into r: (frame of the call, i, j, distance - r), agents 0-based, i < j.
PairAlert = tuple[int, int, int, float]


class AllPairs:
    """The reference pair check: every pair's distance at every tick of a call, in one array
    (count, N(N-1)/2), so that the many ticks of a call (check_trajectory's chunks) cost one set
    of array operations. Keeps each pair's smallest distance and whether it is inside r now.

    ``min_pair``, ``min_pair_at`` (tick, t, ids): the smallest distance of any two agents
    (neighbours too) and where it was first reached: np.argmin over (tick, pair), the pairs in
    triu order."""

    name = "all"

    def __init__(self, parent: np.ndarray, r: float):
        n = len(parent)
        self.r = r
        self.iu, self.ju = np.triu_indices(n, 1)
        # the pairs that are no edge of the graph: a neighbour inside r is an edge alert
        parent = np.asarray(parent)
        self._non_neighbour = (parent[self.ju] != self.iu) & (parent[self.iu] != self.ju)
        self.min_pair = np.inf
        self.min_pair_at = (-1, 0.0, 0, 0)
        self.pair_min = np.full(len(self.iu), np.inf)  # each pair's smallest distance
        self._pair_in = np.zeros(len(self.iu), dtype=bool)  # currently inside

    def check(self, tick: int, t: Any, p: np.ndarray) -> list[PairAlert]:
        """The ticks tick, tick + 1, ... at times t (count,), positions p (count, N, 3): the
        non-neighbour pairs that came inside r, in tick order, then triu order."""
        dist = pair_distances(p, self.iu, self.ju)
        if dist.size:
            np.minimum(self.pair_min, dist.min(axis=0), out=self.pair_min)
            flat = int(np.argmin(dist))
            f, q = divmod(flat, dist.shape[1])
            if dist[f, q] < self.min_pair:
                self.min_pair = float(dist[f, q])
                self.min_pair_at = (tick + f, float(t[f]), int(self.iu[q]) + 1,
                                    int(self.ju[q]) + 1)
        pair_inside = inside(dist - self.r) & self._non_neighbour
        # a crossing: inside now, not inside at the tick before (the last call's for the first)
        pair_new = pair_inside & ~np.vstack([self._pair_in[None], pair_inside[:-1]])
        self._pair_in = pair_inside[-1]
        return [(int(f), int(self.iu[q]), int(self.ju[q]), float(dist[f, q] - self.r))
                for f, q in zip(*np.nonzero(pair_new))]

    def close(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The non-neighbour pairs that came within r of each other: (i, j, smallest distance),
        agents 0-based, in triu order."""
        q = np.nonzero(inside(self.pair_min - self.r) & self._non_neighbour)[0]
        return self.iu[q], self.ju[q], self.pair_min[q]

    def take_over(self, n: int, close: tuple[np.ndarray, np.ndarray, np.ndarray],
                  now: tuple[np.ndarray, np.ndarray], min_pair: float,
                  min_pair_at: tuple) -> None:
        """Carry on from another backend's readings: the pairs ever inside r with their minima
        (close()), the pairs inside r now (i, j), the closest pair. A pair never inside r
        keeps inf as its minimum: no reading tells it from its true one, which is above r."""
        i, j, low = close
        self.pair_min[_triu_index(n, i, j)] = low
        self._pair_in[_triu_index(n, *now)] = True
        self.min_pair, self.min_pair_at = min_pair, min_pair_at


def _triu_index(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The place of the pairs (i, j), i < j, in np.triu_indices(n, 1)."""
    return i * (2 * n - i - 1) // 2 + (j - i - 1)


#: The k-d tree's search radius is r stretched by this (and TREE_TINY [m]): its distances and
#: pair_distances' differ by a few ulps, so that no pair the reference finds inside r is missed;
#: each pair found is then judged on pair_distances, as the reference judges it.
TREE_SLACK = 1e-9
TREE_TINY = 1e-12
#: Positions the k-d tree is given are finite and below this in magnitude [m], so that its
#: squared distances neither overflow nor turn NaN; a tick with any other coordinate goes to
#: the reference (NearPairs.check).
TREE_BOUND = 1e150


class NearPairs:
    """The pair check of many agents, a tick at a time: a k-d tree (scipy's cKDTree) of the
    tick's positions gives the pairs within r (``query_pairs``) and the closest distance
    (``query`` of each agent's nearest other), and only those pairs are judged, with
    pair_distances and the rule, so that the readings are AllPairs's, bit for bit. It keeps the
    minima of the pairs ever inside r only, in sorted arrays, not N(N-1)/2 of them.

    A tick with a coordinate that is not finite (or beyond TREE_BOUND) hands that call and every
    later one to an AllPairs carrying on from the readings so far: what NaN and inf do to the
    readings is then the reference's own (such a run has diverged, and ends)."""

    name = "near"

    def __init__(self, parent: np.ndarray, r: float):
        from scipy.spatial import cKDTree  # only where there are many agents: not a small run's

        self._tree = cKDTree
        self.parent = np.asarray(parent)
        self.n = len(parent)
        self.r = r
        self._reach = r * (1 + TREE_SLACK) + TREE_TINY
        self.min_pair = np.inf
        self.min_pair_at = (-1, 0.0, 0, 0)
        # the non-neighbour pairs ever inside r as codes i * N + j (sorted: triu order), their
        # smallest distance, and the codes of those inside at the last tick checked
        self._codes = np.zeros(0, dtype=np.int64)
        self._mins = np.zeros(0)
        self._now = np.zeros(0, dtype=np.int64)
        self._reference: AllPairs | None = None

    def check(self, tick: int, t: Any, p: np.ndarray) -> list[PairAlert]:
        """AllPairs.check, a tick at a time."""
        if self._reference is None and not np.all(np.abs(p) < TREE_BOUND):
            reference = AllPairs(self.parent, self.r)
            reference.take_over(self.n, self.close(), self._split(self._now), self.min_pair,
                                self.min_pair_at)
            self._reference = reference
        if self._reference is not None:
            found = self._reference.check(tick, t, p)
            self.min_pair, self.min_pair_at = self._reference.min_pair, \
                self._reference.min_pair_at
            return found
        if self.n < 2:
            return []
        return [(f, i, j, gap) for f in range(len(p))
                for i, j, gap in self._tick(tick + f, float(t[f]), p[f])]

    def _tick(self, tick: int, t: float, x: np.ndarray) -> list[tuple[int, int, float]]:
        """One tick, positions x (N, 3): its new crossings (i, j, distance - r)."""
        tree = self._tree(x)
        codes, dist = self._within(tree, x, self._reach)
        # the closest pair: every pair within a hair of the tree's smallest distance, judged
        # on pair_distances; of equal ones the first in triu order, as np.argmin takes it
        low = float(tree.query(x, k=2)[0][:, 1].min())  # [:, 0] is each agent itself
        reach = low * (1 + TREE_SLACK) + TREE_TINY
        low_codes, low_dist = (codes, dist) if reach <= self._reach else \
            self._within(tree, x, reach)
        best = low_dist.min()
        if best < self.min_pair:
            i, j = divmod(int(low_codes[low_dist == best].min()), self.n)
            self.min_pair, self.min_pair_at = float(best), (tick, t, i + 1, j + 1)
        i, j = self._split(codes)
        keep = inside(dist - self.r) & (self.parent[j] != i) & (self.parent[i] != j)
        order = np.argsort(codes[keep])
        now, now_dist = codes[keep][order], dist[keep][order]
        new = np.isin(now, self._now, assume_unique=True, invert=True)
        if len(now):
            self._lower(now, now_dist)
        self._now = now
        return [(int(c // self.n), int(c % self.n), float(d - self.r))
                for c, d in zip(now[new], now_dist[new])]

    def _within(self, tree: Any, x: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The pairs the tree finds within ``reach``, as codes i * N + j (i < j), and their
        pair_distances."""
        pairs = np.asarray(tree.query_pairs(reach, output_type="ndarray"), dtype=np.int64)
        return pairs[:, 0] * self.n + pairs[:, 1], pair_distances(x, pairs[:, 0], pairs[:, 1])

    def _lower(self, codes: np.ndarray, dist: np.ndarray) -> None:
        """Each pair's smallest distance, with ``codes`` (sorted) at ``dist`` now."""
        merged = np.union1d(self._codes, codes)
        if len(merged) > len(self._codes):
            mins = np.full(len(merged), np.inf)
            mins[np.searchsorted(merged, self._codes)] = self._mins
            self._codes, self._mins = merged, mins
        at = np.searchsorted(self._codes, codes)
        self._mins[at] = np.minimum(self._mins[at], dist)

    def _split(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return codes // self.n, codes % self.n

    def close(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """AllPairs.close."""
        if self._reference is not None:
            return self._reference.close()
        return (*self._split(self._codes), self._mins.copy())


class PairCheck(Protocol):
    """What a pair backend is: AllPairs's interface."""

    name: str
    min_pair: float
    min_pair_at: tuple[int, float, int, int]

    def check(self, tick: int, t: Any, p: np.ndarray) -> list[PairAlert]: ...

    def close(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


#: The pair backends by name (SafetyMonitor's ``backend``).
PAIR_BACKENDS: dict[str, Callable[[np.ndarray, float], PairCheck]] = {"all": AllPairs,
                                                                      "near": NearPairs}

#: From this many agents on, the pair check is NearPairs's. benchmarks/bench_safety.py (2 cores,
#: ms per tick) puts the crossover near 70 agents, one tick per call and in check_trajectory's
#: chunks alike (64: all 0.08, near 0.09; 96: 0.15 and 0.11; 1000: 14 and 0.8); above it the
#: tree wins by more as N grows, below it the reference does, and a small run imports no scipy.
SPATIAL_FROM = 96


def pair_backend(n: int) -> str:
    """The pair backend for N agents: the one place it is chosen."""
    return "near" if n >= SPATIAL_FROM else "all"


@dataclass
class SafetyMonitor:
    """The rule over consecutive ticks. ``check_positions`` takes any number of ticks at once;
    the minima, alerts and the first tick of each edge's collision accumulate. ``backend``:
    the pair check's, 'all' or 'near' (PAIR_BACKENDS), None for pair_backend(N)'s; after
    construction, the name of the one that runs (``pairs``)."""

    parent: np.ndarray
    r: float
    ticks_checked: int = 0
    alerts: list[Alert] = field(default_factory=list)
    #: agents seen leaving (their liveliness token vanished) or coming back, with the last
    #: tick checked then: {"agent", "event": "gone" | "back", "after_tick"}
    presence: list[dict] = field(default_factory=list)
    backend: str | None = None

    def __post_init__(self) -> None:
        n = len(self.parent)
        self.n = n
        name = pair_backend(n) if self.backend is None else self.backend
        if name not in PAIR_BACKENDS:
            raise ValueError(f"backend: expected one of {', '.join(map(repr, PAIR_BACKENDS))} "
                             f"or None, got {name!r}")
        self.backend = name
        self.pairs: PairCheck = PAIR_BACKENDS[name](self.parent, self.r)
        self.min_d = np.full(n - 1, np.inf)
        self.last_d = np.full(n - 1, np.inf)
        self.first_collision: dict[int, tuple[int, float]] = {}  # edge j -> (tick, t)
        self._edge_in = np.zeros(n - 1, dtype=bool)  # currently inside
        self.last_tick = -1

    @property
    def min_pair(self) -> float:
        """The smallest distance of any two agents so far [m] (inf before any)."""
        return self.pairs.min_pair

    @property
    def min_pair_at(self) -> tuple[int, float, int, int]:
        """Where min_pair was first reached: (tick, t, id, id); tick -1 before any."""
        return self.pairs.min_pair_at

    def check(self, frame: Any) -> list[Alert]:
        """Check one tick (a Frame); returns the alerts it raised."""
        return self.check_positions(frame.tick, [frame.t], np.reshape(frame.p, (1, self.n, 3)))

    def check_frames(self, frames: Any) -> list[Alert]:
        """check() of every frame of a Frames batch (ticks in order, each N agents wide)."""
        return self.check_positions(frames.tick, frames.t,
                                    np.reshape(frames.p, (frames.count, self.n, 3)))

    def check_positions(self, tick: int, t: Any, p: np.ndarray) -> list[Alert]:
        """Check consecutive ticks tick, tick + 1, ... at times t (count,) with positions p
        (count, N, 3), in one set of array operations; returns the alerts they raised, in tick
        order, edges before pairs within a tick."""
        count = len(p)
        if not count:
            return []
        d = edge_gaps(p, self.parent, self.r)
        self.ticks_checked += count
        self.last_tick = max(self.last_tick, tick + count - 1)
        self.last_d = d[-1]
        np.minimum(self.min_d, d.min(axis=0), out=self.min_d)
        edge_inside = inside(d)
        # a crossing: inside now, not inside at the tick before (the last call's for the first)
        edge_new = edge_inside & ~np.vstack([self._edge_in[None], edge_inside[:-1]])
        self._edge_in = edge_inside[-1]
        # (frame, 0 edge / 1 pair, edge j or agent i, agent j, pair's distance - r)
        found = [(int(f), 0, int(j), 0, 0.0) for f, j in zip(*np.nonzero(edge_new))]
        found += [(f, 1, i, j, gap) for f, i, j, gap in self.pairs.check(tick, t, p)]
        new: list[Alert] = []
        for f, kind, i, j, gap in sorted(found):
            tf = float(t[f])
            if kind == 0:
                self.first_collision.setdefault(i, (tick + f, tf))
                new.append(Alert("edge", [i + 2, int(self.parent[i + 1]) + 1], tf, tick + f,
                                 float(d[f, i])))
            else:
                new.append(Alert("pair", [i + 1, j + 1], tf, tick + f, gap))
        self.alerts.extend(new)
        return new

    def agent_presence(self, agent_id: int, what: str) -> dict | None:
        """An agent's token vanished ('delete') or came back ('put', after a 'delete')."""
        last = next((p["event"] for p in reversed(self.presence) if p["agent"] == agent_id),
                    "back")
        gone = last == "gone"
        if what == "delete" and not gone:
            event = "gone"
        elif what == "put" and gone:
            event = "back"
        else:
            return None
        rec = {"agent": agent_id, "event": event, "after_tick": self.last_tick}
        self.presence.append(rec)
        return rec

    def alert_counts(self) -> tuple[int, int]:
        """The alerts so far of each kind: (edge collisions, non-neighbour pairs inside r)."""
        edges = sum(a.kind == "edge" for a in self.alerts)
        return edges, sum(a.kind == "pair" for a in self.alerts)

    def live(self, missing: int = 0, ended_at: int | None = None) -> dict:
        """What the live monitor saw (summary.json's ``monitor``): how many ticks it checked,
        the ticks it never got (``missing``: realtime drops them), its alerts, who left, and
        where the world ended the run early. The verdict itself is :func:`verdict`'s, from
        the same rule."""
        edges, pairs = self.alert_counts()
        out = {
            "agent_presence": self.presence,
            "ticks_checked": self.ticks_checked,
            "alerts": len(self.alerts),
            "edge_alerts": edges,
            "pair_alerts": pairs,
            "first_alerts": [a.as_dict() for a in self.alerts[:20]],
            "first_edge_alert": next((a.as_dict() for a in self.alerts if a.kind == "edge"),
                                     None),
            "frames_missing": missing,
        }
        if ended_at is not None:
            out["ended_at"] = ended_at
        return out


#: Ticks checked at once when a whole trajectory is judged (bounds the (ticks, pairs) arrays).
CHUNK_ELEMENTS = 4_000_000


def check_trajectory(parent: np.ndarray, r: float, t: np.ndarray, p: np.ndarray
                     ) -> SafetyMonitor:
    """A SafetyMonitor that has checked a whole trajectory p (T, N, 3) at times t (T,)."""
    mon = SafetyMonitor(parent, r)
    n = p.shape[1] if p.ndim == 3 else len(parent)
    chunk = max(1, CHUNK_ELEMENTS // max(1, n * (n - 1) // 2 * 3))
    for k in range(0, len(t), chunk):
        mon.check_positions(k, t[k:k + chunk], p[k:k + chunk])
    return mon


#: The outcomes of a run, in summary.json's ``verdict``.
OUTCOMES = ("safe", "collided", "diverged", "unknown")


def verdict(mon: SafetyMonitor, complete: bool, diverged: dict | None = None,
            live_collision: bool = False) -> dict:
    """The verdict of a run from the monitor that checked its recorded ticks.

    ``complete``: the checked ticks are every tick of the run (up to the divergence, if it
    diverged); ``diverged``: where a state, measurement or command stopped being finite
    ({agent, tick, t, quantity}); ``live_collision``: the live monitor saw an edge collide at a
    tick of the run (it counts even when the recorded trajectory misses that tick).

    - ``collided``: True if some edge reached d_i <= 0 in what was checked (or live); False only
      when every tick was checked, none collided and nothing diverged; None (unknown) otherwise;
    - ``verdict``: 'collided', else 'diverged', else 'safe' or 'unknown' (incomplete data).
    """
    ids = [str(j + 2) for j in range(mon.n - 1)]
    hit = sorted(mon.first_collision)
    collided: bool | None
    if hit or live_collision:
        collided = True
    elif complete and diverged is None:
        collided = False
    else:
        collided = None
    outcome = ("collided" if collided else "diverged" if diverged is not None
               else "safe" if collided is False else "unknown")
    close_i, close_j, close_min = mon.pairs.close()
    tick, t, a, b = mon.min_pair_at
    checked = mon.ticks_checked > 0
    return {
        "verdict": outcome,
        "collided": collided,
        "complete": bool(complete),
        "diverged": diverged,
        "collided_edges": [ids[j] for j in hit],
        "first_collision_time": {ids[j]: mon.first_collision[j][1] for j in hit},
        "min_d": {ids[j]: float(mon.min_d[j]) for j in range(mon.n - 1)} if checked else {},
        "min_pair_distance": mon.min_pair if checked and np.isfinite(mon.min_pair) else None,
        "min_pair": {"ids": [a, b], "t": t if tick >= 0 else None,
                     "inside_r": bool(tick >= 0 and inside(mon.min_pair - mon.r))},
        # two agents that are no edge of the graph but came within r: the paper's guarantee
        # covers neighbours only (an edge inside r is a collision, collided_edges)
        "non_neighbour_pairs_inside_r": {
            "count": int(len(close_i)),
            "pairs": [[int(i) + 1, int(j) + 1] for i, j in zip(close_i[:20], close_j[:20])],
            "min_distance": float(close_min.min()) if len(close_min) else None},
    }
