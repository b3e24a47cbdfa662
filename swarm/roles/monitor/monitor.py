"""The monitor role: on every tick, the safety rule (swarm.safety) over the world's frames.

:class:`swarm.safety.SafetyMonitor` is the rule, pure logic; :class:`MonitorRole` feeds it from
a bus's items (frames, the agents' reports and presence) and publishes its alerts; the monitor process
(swarm/roles/monitor/process.py) runs a MonitorRole on a Zenoh session and shows it live
(swarm/roles/monitor/live.py).
"""

from __future__ import annotations

import json
import time
from typing import Callable

from swarm.bus import Bus
from swarm.runtime.drive import Acks
from swarm.safety import Alert, SafetyMonitor
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.bodies import report_body
from swarm.wire.codec import end_tick, next_frames, receive
from swarm.wire.messages import Payload, Report, WireError
from swarm.wire.protocol import LOSS_GRACE


class MonitorRole:
    """A SafetyMonitor fed from a bus: the world's frames, the agents' reports and their
    liveliness; its alerts go out on the alerts key. An agent whose token vanishes is gone
    unless its 'done' report shows up within LOSS_GRACE (presence and reports travel apart; in
    lockstep agents leave at the end). ``on_alert`` receives every alert too, ``on_presence``
    every gone/back record, ``on_wire_error`` every message dropped; ``acks``: it acknowledges
    the frames it took (lockstep over Zenoh, drive.Acks); ``safety``: the SafetyMonitor to
    keep (default a fresh one)."""

    def __init__(self, scenario: Scenario, bus: Bus, run_id: str,
                 on_alert: Callable[[Alert], None] = lambda alert: None,
                 on_presence: Callable[[dict], None] = lambda rec: None,
                 on_wire_error: Callable[[WireError], None] = lambda err: None,
                 acks: bool = False, clock: Callable[[], float] = time.monotonic,
                 safety: SafetyMonitor | None = None):
        self.s = scenario
        self.mon = safety or SafetyMonitor(scenario.parent, scenario.cfg["controller"]["r"])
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
        self.inbox = bus.inbox([self.frame_key, keys.report(run_id, "agent", "*")])
        # The agents' presence is watched from the first moment: an agent that dies in the
        # run's first moments is seen going.
        bus.watch(keys.alive(run_id, "agent", "*"), self.inbox)
        self.pub_alert = bus.publisher(keys.alerts(run_id))
        self.acks = Acks(bus, run_id, "monitor", acks and not self.realtime)

    @property
    def done(self) -> bool:
        return self.next_tick >= (self.s.ticks if self.ended_at is None else self.ended_at)

    def handle(self, key: str, payload: Payload) -> None:
        """One inbox item: a liveliness event (payload 'put' / 'delete'), a report or frames."""
        if isinstance(payload, str):
            self.presence(key, payload)
        elif key.startswith(self.report_prefix):
            self._report(key, payload)
        elif key == self.frame_key:
            self._frames(payload)
        else:
            self.on_wire_error(WireError("unexpected_key", key))

    def presence(self, key: str, what: str) -> None:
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
            rep = receive(payload, Report)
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
            self.pub_alert(json.dumps(alert.as_dict()).encode())
            self.on_alert(alert)

    def progress(self) -> bool:
        """Acknowledge the frames taken; record the agents gone (check_suspects)."""
        self.acks(self.next_tick)
        self.check_suspects()
        return False

    def stats(self) -> dict:
        return {"monitor": self.live()}

    def live(self) -> dict:
        """What this monitor saw (summary.json's ``monitor``)."""
        return self.mon.live(self.missing, self.ended_at)

    def check_suspects(self) -> None:
        """Record as gone the agents whose token vanished LOSS_GRACE ago without 'done'."""
        for agent_id, since in list(self.suspects.items()):
            if self.clock() - since >= LOSS_GRACE:
                del self.suspects[agent_id]
                self._note(self.mon.agent_presence(agent_id, "delete"))

    def _note(self, rec: dict | None) -> None:
        if rec:
            self.on_presence(rec)
