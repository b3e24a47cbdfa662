"""The world's side of agent loss and rejoin: which agents of the run are still here.

An agent whose liveliness token vanishes is first a *suspect*: presence and data travel apart,
so an agent that sent its last command and left can be seen leaving before that command
arrives, and it has LOSS_GRACE seconds to show it; a token that comes back within them (a
route that closed while another stayed up) clears the suspicion. A suspect that did not
finish is then, with ``run.restart = 'on-failure'``, *down*: the world waits for it (lockstep)
or applies the policy for the time being (realtime) until it asks to rejoin or
``run.rejoin_timeout`` has passed. Only then is it *lost*, and ``run.on_agent_loss`` applies
(abort, hold its last command, or zero); at once when it goes down once more than
``run.max_restarts`` (the supervisor, which counts the same deaths, starts it no more). A
restarted agent asks to rejoin with a Control 'rejoin' on its command key; the answer is a
Resume on its resume key, with the measurements it must see again (lockstep).

:class:`Membership` keeps that state for a :class:`world.world.World`; the world role feeds it
presence events, rejoin requests and the first command of each new incarnation.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from swarm.bus import Bus
from swarm.errors import RunFailure
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import control_of, encode
from swarm.wire.messages import Control, Payload, Resume, SenseAll, WireError
from swarm.wire.protocol import HISTORY, LOSS_GRACE


class AgentLost(RunFailure):
    """An agent died and the run's policy is to abort."""


class Membership:
    """Suspects, agents down, rejoins and losses of one run, as the world sees them.

    ``world`` is the run's World (its command links, ``lose`` and ``finished``); ``clock`` the
    wall clock of the loss grace (None: a vanished agent is lost at once, without restarts);
    ``probe`` publishes a probe on the measurement key (a rejoining agent's route exists once
    it hears one). Every method that records an event takes ``k``, the world's tick then."""

    def __init__(self, scenario: Scenario, world, bus: Bus, run_id: str,
                 clock: Callable[[], float] | None, probe: Callable[[bytes], None],
                 on_wire_error: Callable[[WireError], None] | None = None):
        self.s = scenario
        self.world = world
        self.clock = clock
        self.probe = probe
        self.on_wire_error = on_wire_error
        run = scenario.cfg["run"]
        self.policy = run["on_agent_loss"]
        self.restart = run["restart"] == "on-failure" and clock is not None
        self.rejoin_timeout = run["rejoin_timeout"]
        self.max_restarts = run["max_restarts"]
        self.downs: dict[int, int] = {}  # agent id -> times it went down
        self._lost_why: dict[int, str] = {}  # agent id -> why it was lost (a refusal says it)
        self.suspects: dict[int, float] = {}  # agent id -> wall time its token vanished
        self.down: dict[int, float] = {}  # agent id -> wall time it went down
        self.rejoining: dict[int, int] = {}  # agent id -> first seq of its new incarnation
        self.losses: list[dict] = []
        self.events: list[dict] = []  # agent_down, agent_rejoined, agent_lost, as they happen
        self.on_event: Callable[[dict], None] | None = None
        #: the measurements sent lately, for a rejoining agent (lockstep with restarts only)
        self.history: deque[SenseAll] | None = (deque(maxlen=HISTORY)
                                                if self.restart and not world.realtime
                                                else None)
        self._tokens = {keys.alive(run_id, "agent", i): i for i in range(1, scenario.n + 1)}
        self._bus, self._run_id = bus, run_id
        self._resume_pubs: dict[int, Callable[[bytes], None]] = {}

    @property
    def watching(self) -> bool:
        """Whether some agent is suspected gone or down (check() has work)."""
        return bool(self.suspects or self.down)

    def remember(self, sense: SenseAll) -> None:
        if self.history is not None:
            self.history.append(sense)

    def presence(self, key: str, what: str, k: int) -> None:
        """An agent's liveliness token came or vanished (``alive/agent/<id>``)."""
        agent_id = self._tokens.get(key)
        if agent_id is None:  # a token under alive/agent/ of no agent of this run
            if self.on_wire_error is not None:
                name = "/".join(key.split("/")[-2:])[:80]
                self.on_wire_error(WireError("wrong_sender", f"a liveliness token {name}: no "
                                                             f"agent of this run"))
            return
        if what == "put":  # back within the grace: it was a route, not the agent, that went
            self.suspects.pop(agent_id, None)  # (a transport Zenoh closed, another still up)
            return
        if what != "delete" or k >= self.s.ticks or agent_id in self.down \
                or self.world.commands[agent_id - 1].lost:
            return
        self.suspects[agent_id] = self.clock() if self.clock else -LOSS_GRACE
        self.check(k)

    def check(self, k: int) -> None:
        """Apply run.on_agent_loss to agents gone for LOSS_GRACE without their last command
        (with restarts: mark them down, and lose those down for run.rejoin_timeout)."""
        for agent_id, since in list(self.suspects.items()):
            if self.world.finished(agent_id):
                del self.suspects[agent_id]  # it sent its last command and left: not a loss
            elif not self.clock or self.clock() - since >= LOSS_GRACE:
                del self.suspects[agent_id]
                if self.restart:
                    self._go_down(agent_id, k)
                else:
                    self._lose(agent_id, k)
        for agent_id, since in list(self.down.items()):
            if self.clock() - since >= self.rejoin_timeout:
                del self.down[agent_id]
                self._lose(agent_id, k, f"not back within run.rejoin_timeout = "
                                        f"{self.rejoin_timeout:g} s")

    def commanded(self, agent_id: int, seq: int, k: int) -> bool:
        """A command of ``agent_id`` arrived: True if it is the first of a rejoined agent's new
        incarnation (the agent_rejoined event)."""
        first = self.rejoining.get(agent_id)
        if first is None or seq < first:
            return False
        del self.rejoining[agent_id]
        self._event("agent_rejoined", agent_id, k, seq=seq)
        return True

    def rejoin_request(self, key: str, payload: Payload, k: int) -> bool:
        """A restarted agent asks to rejoin (a Control 'rejoin' on its command key): answer
        with a Resume on its resume key. True if the payload was such a request."""
        ctl = control_of(payload, "rejoin")
        if ctl is None:
            return False
        parts = key.split("/")
        agent_id = int(parts[-2]) if parts[-2].isdigit() else 0
        if not 1 <= agent_id <= self.s.n or ctl.info != f"agent/{agent_id}":
            raise WireError("wrong_sender", f"rejoin request {ctl.info!r} on {key}")
        rx = self.world.commands[agent_id - 1]
        empty = np.zeros(0)
        if not self.restart or (rx.lost and agent_id not in self.down):
            lost = self._lost_why.get(agent_id, "run.rejoin_timeout")
            why = ("run.restart is 'never'" if not self.restart else
                   f"it was declared lost ({lost})")
            self._resume_pub(agent_id)(encode(Resume(agent_id, -1, k, 0, 0, empty, empty,
                                                     empty, why)))
            return True
        if agent_id not in self.rejoining:
            self.down.pop(agent_id, None)
            self.suspects.pop(agent_id, None)
            if self.world.realtime:
                rx.restore()
            first = -1 if self.world.realtime else rx.newest_seq + 1
            self.rejoining[agent_id] = first
        first = self.rejoining[agent_id]
        rows = self._missed(agent_id, first)
        mine = [m.row(agent_id) for m in rows]
        t = np.array([m.t for m in rows])
        a = np.concatenate([m.a for m in mine]) if rows else empty
        b = np.concatenate([m.b for m in mine]) if rows else empty
        self._resume_pub(agent_id)(encode(Resume(agent_id, first, k,
                                                 rows[0].seq if rows else 0, len(rows), t, a,
                                                 b, "")))
        # A probe on the measurement key: once the agent hears it, its route exists.
        self.probe(encode(Control("probe", "world/0")))
        return True

    def _missed(self, agent_id: int, first: int) -> list[SenseAll]:
        """Lockstep: the measurements a restarted agent needs again to compute the commands
        from seq ``first`` on (the freshest one its sense link delivers by then, and later)."""
        if first < 0 or not self.history:
            return []
        probe = self.s.receiver("sense", agent_id - 1)
        lo = max(0, probe.due_at(first * self.s.period))
        return [m for m in self.history if m.seq >= lo]

    def _resume_pub(self, agent_id: int) -> Callable[[bytes], None]:
        if agent_id not in self._resume_pubs:
            self._resume_pubs[agent_id] = self._bus.publisher(keys.resume(self._run_id,
                                                                          agent_id))
        return self._resume_pubs[agent_id]

    def _event(self, kind: str, agent_id: int, k: int, **info) -> dict:
        rec = {"event": kind, "agent": agent_id, "tick": k, "t": k * self.s.dt, **info}
        self.events.append(rec)
        if self.on_event is not None:
            self.on_event(rec)
        return rec

    def _go_down(self, agent_id: int, k: int) -> None:
        self.downs[agent_id] = self.downs.get(agent_id, 0) + 1
        if self.downs[agent_id] > self.max_restarts:  # the supervisor restarts it no more
            self._lose(agent_id, k, f"its run.max_restarts = {self.max_restarts} restarts are "
                                    f"used")
            return
        self.rejoining.pop(agent_id, None)
        self.down[agent_id] = self.clock()
        interim = "wait"
        if self.world.realtime:  # the world cannot wait: hold or zero until it is back
            interim = "zero" if self.policy == "zero" else "hold"
            self.world.lose(agent_id, k, interim)
        self._event("agent_down", agent_id, k, meanwhile=interim)

    def _lose(self, agent_id: int, k: int, why: str = "") -> None:
        self._lost_why[agent_id] = why or "its token vanished"
        if self.policy == "abort":
            raise AgentLost(f"agent {agent_id} is gone at tick {k} "
                            f"(run.on_agent_loss = 'abort'{'; ' + why if why else ''})")
        loss = self.world.lose(agent_id, k, self.policy)
        self.losses.append(loss)
        self._event("agent_lost", agent_id, k, policy=self.policy, **({"why": why} if why else {}))
