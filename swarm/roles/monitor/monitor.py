"""The monitor's checks: on every tick, d_i > 0 for every edge and every pair's distance > r.

:class:`SafetyMonitor` is pure logic over frames; :class:`MonitorRole` feeds it from a bus's
items (frames, the agents' reports and presence) and publishes its alerts; the monitor process
(swarm/roles/monitor/process.py) runs a MonitorRole on a Zenoh session and shows it live
(swarm/roles/monitor/live.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.bodies import report_body
from swarm.wire.codec import decode, next_frames
from swarm.wire.messages import Frame, Frames, Report, WireError
from swarm.wire.protocol import LOSS_GRACE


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
        self._edge_in = np.zeros(n - 1, dtype=bool)  # currently at or below r
        self._pair_in = np.zeros(len(self.iu), dtype=bool)
        self.last_tick = -1

    def check(self, frame: Frame) -> list[Alert]:
        """Check one tick; returns the alerts it raised (a crossing into d <= 0 or dist <= r)."""
        return self.check_positions(frame.tick, [frame.t], np.reshape(frame.p, (1, self.n, 3)))

    def check_frames(self, frames: Frames) -> list[Alert]:
        """check() of every frame of a batch (ticks in order, each N agents wide)."""
        return self.check_positions(frames.tick, frames.t,
                                    np.reshape(frames.p, (frames.count, self.n, 3)))

    def check_positions(self, tick: int, t: np.ndarray, p: np.ndarray) -> list[Alert]:
        """Check consecutive ticks tick, tick + 1, ... at times t (count,) with positions p
        (count, N, 3), in one set of array operations; returns the alerts they raised, in tick
        order, edges before pairs within a tick."""
        count = len(p)
        d = np.linalg.norm(p[:, 1:] - p[:, self.parent[1:]], axis=2) - self.r
        dist = np.linalg.norm(p[:, self.iu] - p[:, self.ju], axis=2)
        self.ticks_checked += count
        self.last_tick = max(self.last_tick, tick + count - 1)
        self.last_d = d[-1]
        np.minimum(self.min_d, d.min(axis=0), out=self.min_d)
        if dist.size:
            self.min_pair = min(self.min_pair, float(dist.min()))
        inside, pair_inside = d <= 0, (dist <= self.r) & self._non_neighbour
        # a crossing: inside now, not inside at the tick before (the last call's for the first)
        edge_new = inside & ~np.vstack([self._edge_in[None], inside[:-1]])
        pair_new = pair_inside & ~np.vstack([self._pair_in[None], pair_inside[:-1]])
        self._edge_in, self._pair_in = inside[-1], pair_inside[-1]
        found = []  # (frame, 0 edge / 1 pair, index)
        found += [(int(f), 0, int(j)) for f, j in zip(*np.nonzero(edge_new))]
        found += [(int(f), 1, int(q)) for f, q in zip(*np.nonzero(pair_new))]
        new: list[Alert] = []
        for f, kind, j in sorted(found):
            tf = float(t[f])
            if kind == 0:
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

    def verdict(self) -> dict:
        return {
            "agent_presence": self.presence,
            "ticks_checked": self.ticks_checked,
            "collided": bool(np.any(self.min_d <= 0)),
            "min_d": {str(j + 2): float(self.min_d[j]) for j in range(self.n - 1)},
            "min_pair_distance": float(self.min_pair),
            "pair_below_r": bool(self.min_pair <= self.r),
            "alerts": len(self.alerts),
            "edge_alerts": sum(a.kind == "edge" for a in self.alerts),
            "pair_alerts": sum(a.kind == "pair" for a in self.alerts),
            "first_alerts": [a.as_dict() for a in self.alerts[:20]],
        }


class MonitorRole:
    """A SafetyMonitor fed from a bus's items: the world's frames, the agents' reports and their
    liveliness. An agent whose token vanishes is gone unless its 'done' report shows up within
    LOSS_GRACE (presence and reports travel apart; in lockstep agents leave at the end).
    ``on_alert`` receives every alert, ``on_presence`` every gone/back record, ``on_wire_error``
    every message dropped."""

    def __init__(self, scenario: Scenario, run_id: str,
                 on_alert: Callable[[Alert], None],
                 on_presence: Callable[[dict], None],
                 on_wire_error: Callable[[WireError], None],
                 clock: Callable[[], float] = time.monotonic):
        self.s = scenario
        self.mon = SafetyMonitor(scenario.parent, scenario.cfg["controller"]["r"])
        self.on_alert, self.on_presence, self.on_wire_error = on_alert, on_presence, \
            on_wire_error
        self.clock = clock
        self.frame_key = keys.frame(run_id)
        self.report_prefix = keys.report(run_id, "agent", "")
        self.alive_prefix = keys.alive(run_id, "agent", "")
        self.suspects: dict[int, float] = {}  # agent id -> when its token vanished
        self.done_agents: set[int] = set()

    @property
    def done(self) -> bool:
        return self.mon.ticks_checked >= self.s.ticks

    def handle(self, key: str, payload: bytes | str) -> None:
        """One inbox item: a liveliness event (payload 'put' / 'delete'), a report or frames."""
        if isinstance(payload, str):
            self._presence(key, payload)
        elif key.startswith(self.report_prefix):
            self._report(key, payload)
        elif key == self.frame_key:
            self._frames(payload)
        else:
            self.on_wire_error(WireError("unexpected_key", key))

    def _presence(self, key: str, what: str) -> None:
        ident = key[len(self.alive_prefix):] if key.startswith(self.alive_prefix) else ""
        if not ident.isdigit() or not 1 <= int(ident) <= self.s.n:
            return  # not an agent of this run
        agent_id = int(ident)
        if agent_id in self.done_agents:
            return
        if what == "delete":
            self.suspects[agent_id] = self.clock()
        elif not self.suspects.pop(agent_id, None):
            self._note(self.mon.agent_presence(agent_id, what))

    def _report(self, key: str, payload: bytes) -> None:
        """An agent's report: a 'done' means its token may vanish (it finished). A report
        that is not an agent's of this run, comes on another agent's key, or whose body does
        not follow its schema (swarm.wire.bodies), is dropped and counted."""
        try:
            rep = decode(payload, Report)
            if rep.role != "agent" or not 1 <= rep.ident <= self.s.n \
                    or key != self.report_prefix + str(rep.ident):
                raise WireError("wrong_sender", f"a report of {rep.role[:40]} {rep.ident} on "
                                                f"{key[:80]}")
            report_body(rep)
        except WireError as err:
            self.on_wire_error(err)
            return
        if rep.what == "done":
            self.done_agents.add(rep.ident)
            self.suspects.pop(rep.ident, None)

    def _frames(self, payload: bytes) -> None:
        try:
            batch = next_frames(payload, self.mon.ticks_checked, self.s.n)
        except WireError as err:
            self.on_wire_error(err)
            return
        for alert in self.mon.check_frames(batch):
            self.on_alert(alert)

    def check_suspects(self) -> None:
        """Record as gone the agents whose token vanished LOSS_GRACE ago without 'done'."""
        for agent_id, since in list(self.suspects.items()):
            if self.clock() - since >= LOSS_GRACE:
                del self.suspects[agent_id]
                self._note(self.mon.agent_presence(agent_id, "delete"))

    def _note(self, rec: dict | None) -> None:
        if rec:
            self.on_presence(rec)
