"""The monitor role: on every tick, the safety rule (swarm.safety) over the world's frames.

:class:`swarm.safety.SafetyMonitor` is the rule, pure logic; :class:`MonitorRole` feeds it from
a bus's items (frames, the agents' reports and presence) and publishes its alerts; the monitor process
(swarm/roles/monitor/process.py) runs a MonitorRole on a Zenoh session and shows it live
(swarm/roles/monitor/live.py).
"""

from __future__ import annotations

import time
from typing import Callable

from swarm.safety import Alert, SafetyMonitor
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.bodies import report_body
from swarm.wire.codec import decode, end_tick, next_frames
from swarm.wire.messages import Report, WireError
from swarm.wire.protocol import LOSS_GRACE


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
        self.realtime = scenario.cfg["run"]["mode"] == "realtime"
        self.next_tick = 0  # the tick the next frame should have
        self.missing = 0  # ticks whose frames the world dropped (realtime only)
        self.ended_at: int | None = None  # the world's 'end' before the run's last tick
        self.suspects: dict[int, float] = {}  # agent id -> when its token vanished
        self.done_agents: set[int] = set()

    @property
    def done(self) -> bool:
        return self.next_tick >= (self.s.ticks if self.ended_at is None else self.ended_at)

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
            end = end_tick(payload)
            if end is not None:
                self.ended_at = end
                return
            batch = next_frames(payload, self.next_tick, self.s.n, gaps=self.realtime)
        except WireError as err:
            self.on_wire_error(err)
            return
        self.missing += batch.tick - self.next_tick
        self.next_tick = batch.tick + batch.count
        for alert in self.mon.check_frames(batch):
            self.on_alert(alert)

    def live(self) -> dict:
        """What this monitor saw (summary.json's ``monitor``)."""
        out = self.mon.live()
        out["frames_missing"] = self.missing
        if self.ended_at is not None:
            out["ended_at"] = self.ended_at
        return out

    def check_suspects(self) -> None:
        """Record as gone the agents whose token vanished LOSS_GRACE ago without 'done'."""
        for agent_id, since in list(self.suspects.items()):
            if self.clock() - since >= LOSS_GRACE:
                del self.suspects[agent_id]
                self._note(self.mon.agent_presence(agent_id, "delete"))

    def _note(self, rec: dict | None) -> None:
        if rec:
            self.on_presence(rec)
