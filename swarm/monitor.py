"""The monitor's checks: on every tick, d_i > 0 for every edge and every pair's distance > r.

:class:`SafetyMonitor` is pure logic over frames; the monitor process (``swarm.roles.monitor``)
feeds it from the bus, shows it live and publishes its alerts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.messages import Frame


@dataclass
class Alert:
    """An edge (``kind`` 'edge', ``ids`` [i, parent]) or a pair ('pair') that crossed r."""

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
    parent: np.ndarray
    r: float
    ticks_checked: int = 0
    alerts: list[Alert] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.parent)
        self.n = n
        self.iu, self.ju = np.triu_indices(n, 1)
        self.min_d = np.full(n - 1, np.inf)
        self.last_d = np.full(n - 1, np.inf)
        self.min_pair = np.inf
        self._edge_in = np.zeros(n - 1, dtype=bool)  # currently at or below r
        self._pair_in = np.zeros(len(self.iu), dtype=bool)
        self.last_tick = -1

    def check(self, frame: Frame) -> list[Alert]:
        """Check one tick; returns the alerts it raised (a crossing into d <= 0 or dist <= r)."""
        p = np.reshape(frame.p, (self.n, 3))
        self.ticks_checked += 1
        self.last_tick = max(self.last_tick, frame.tick)
        d = np.linalg.norm(p[1:] - p[self.parent[1:]], axis=1) - self.r
        self.last_d = d
        np.minimum(self.min_d, d, out=self.min_d)
        dist = np.linalg.norm(p[self.iu] - p[self.ju], axis=1)
        self.min_pair = min(self.min_pair, float(dist.min()))
        new: list[Alert] = []
        inside = d <= 0
        for j in np.nonzero(inside & ~self._edge_in)[0]:
            new.append(Alert("edge", [int(j) + 2, int(self.parent[j + 1]) + 1], frame.t,
                             frame.tick, float(d[j])))
        self._edge_in = inside
        pair_inside = dist <= self.r
        for q in np.nonzero(pair_inside & ~self._pair_in)[0]:
            new.append(Alert("pair", [int(self.iu[q]) + 1, int(self.ju[q]) + 1], frame.t,
                             frame.tick, float(dist[q] - self.r)))
        self._pair_in = pair_inside
        self.alerts.extend(new)
        return new

    def verdict(self) -> dict:
        return {
            "ticks_checked": self.ticks_checked,
            "collided": bool(np.any(self.min_d <= 0)),
            "min_d": {str(j + 2): float(self.min_d[j]) for j in range(self.n - 1)},
            "min_pair_distance": float(self.min_pair),
            "pair_below_r": bool(self.min_pair <= self.r),
            "alerts": len(self.alerts),
            "first_alerts": [a.as_dict() for a in self.alerts[:20]],
        }
