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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


def inside(gap: np.ndarray) -> np.ndarray:
    """The rule: a gap (d_i, or a pair's distance - r) of 0 or less is inside. NaN is not
    inside: a non-finite state is a verdict of its own (``diverged``), never read as safe
    because it is caught before any check (world.world, agents.agent)."""
    return gap <= 0


def edge_lengths(p: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """|e_i|, e_i = p_i - p_parent(i), for agents 2..N: p (..., N, 3) -> (..., N-1)."""
    return np.linalg.norm(p[..., 1:, :] - p[..., parent[1:], :], axis=-1)


def edge_gaps(p: np.ndarray, parent: np.ndarray, r: float) -> np.ndarray:
    """d_i = |e_i| - r for agents 2..N: p (..., N, 3) -> (..., N-1)."""
    return edge_lengths(p, parent) - r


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


@dataclass
class SafetyMonitor:
    """The rule over consecutive ticks. ``check_positions`` takes any number of ticks at once;
    the minima, alerts and the first tick of each edge's collision accumulate."""

    parent: np.ndarray
    r: float
    ticks_checked: int = 0
    alerts: list[Alert] = field(default_factory=list)
    #: agents seen leaving (their liveliness token vanished) or coming back, with the last
    #: tick checked then: {"agent", "event": "gone" | "back", "after_tick"}
    presence: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.parent)
        self.n = n
        self.iu, self.ju = np.triu_indices(n, 1)
        # the pairs that are no edge of the graph: a neighbour inside r is an edge alert
        parent = np.asarray(self.parent)
        self._non_neighbour = (parent[self.ju] != self.iu) & (parent[self.iu] != self.ju)
        self.min_d = np.full(n - 1, np.inf)
        self.last_d = np.full(n - 1, np.inf)
        self.min_pair = np.inf
        self.min_pair_at = (-1, 0.0, 0, 0)  # tick, t, ids of the smallest pair distance
        self.pair_min = np.full(len(self.iu), np.inf)  # each pair's smallest distance
        self.first_collision: dict[int, tuple[int, float]] = {}  # edge j -> (tick, t)
        self._edge_in = np.zeros(n - 1, dtype=bool)  # currently inside
        self._pair_in = np.zeros(len(self.iu), dtype=bool)
        self.last_tick = -1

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
        dist = np.linalg.norm(p[:, self.iu] - p[:, self.ju], axis=2)
        self.ticks_checked += count
        self.last_tick = max(self.last_tick, tick + count - 1)
        self.last_d = d[-1]
        np.minimum(self.min_d, d.min(axis=0), out=self.min_d)
        if dist.size:
            np.minimum(self.pair_min, dist.min(axis=0), out=self.pair_min)
            flat = int(np.argmin(dist))
            f, q = divmod(flat, dist.shape[1])
            if dist[f, q] < self.min_pair:
                self.min_pair = float(dist[f, q])
                self.min_pair_at = (tick + f, float(t[f]), int(self.iu[q]) + 1,
                                    int(self.ju[q]) + 1)
        edge_inside = inside(d)
        pair_inside = inside(dist - self.r) & self._non_neighbour
        # a crossing: inside now, not inside at the tick before (the last call's for the first)
        edge_new = edge_inside & ~np.vstack([self._edge_in[None], edge_inside[:-1]])
        pair_new = pair_inside & ~np.vstack([self._pair_in[None], pair_inside[:-1]])
        self._edge_in, self._pair_in = edge_inside[-1], pair_inside[-1]
        found = []  # (frame, 0 edge / 1 pair, index)
        found += [(int(f), 0, int(j)) for f, j in zip(*np.nonzero(edge_new))]
        found += [(int(f), 1, int(q)) for f, q in zip(*np.nonzero(pair_new))]
        new: list[Alert] = []
        for f, kind, j in sorted(found):
            tf = float(t[f])
            if kind == 0:
                self.first_collision.setdefault(j, (tick + f, tf))
                new.append(Alert("edge", [j + 2, int(self.parent[j + 1]) + 1], tf, tick + f,
                                 float(d[f, j])))
            else:
                new.append(Alert("pair", [int(self.iu[j]) + 1, int(self.ju[j]) + 1], tf,
                                 tick + f, float(dist[f, j] - self.r)))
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

    def live(self, missing: int = 0, ended_at: int | None = None) -> dict:
        """What the live monitor saw (summary.json's ``monitor``): how many ticks it checked,
        the ticks it never got (``missing``: realtime drops them), its alerts, who left, and
        where the world ended the run early. The verdict itself is :func:`verdict`'s, from
        the same rule."""
        out = {
            "agent_presence": self.presence,
            "ticks_checked": self.ticks_checked,
            "alerts": len(self.alerts),
            "edge_alerts": sum(a.kind == "edge" for a in self.alerts),
            "pair_alerts": sum(a.kind == "pair" for a in self.alerts),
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
    close = np.nonzero(inside(mon.pair_min - mon.r) & mon._non_neighbour)[0]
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
            "count": int(len(close)),
            "pairs": [[int(mon.iu[q]) + 1, int(mon.ju[q]) + 1] for q in close[:20]],
            "min_distance": float(mon.pair_min[close].min()) if len(close) else None},
    }
