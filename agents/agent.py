"""The agent role: one robot's controller, independent of how its messages travel.

An :class:`Agent` is fed measurements (and, for the communicated law, its neighbour's input)
with ``push_*``, says with ``waiting_for`` what it still needs before it may act at a tick in
lockstep, and computes its command with ``act``. The in-process engine and the agent process
both drive this same class.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from agents import control, predict
from agents.cbf import SafetyFilter
from swarm import law as user_law, strict_json
from swarm.bus import Bus
from swarm.errors import Diverged, RunFailure
from swarm.vectors import all_finite
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.arrivals import Sent
from swarm.wire.codec import encode, end_tick, receive, sense_rows
from swarm.wire.messages import (Command, CommandBatch, Control, Payload, Peer, Resume, Sense,
                                 WireError)
from swarm.wire.protocol import LOSS_GRACE, check_window


_isfinite = math.isfinite


def _floats(v: np.ndarray) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


class Agent:
    """Agent index ``i`` (id i + 1). Index 0 is the leader, which tracks its own reference."""

    def __init__(self, scenario: Scenario, i: int, realtime: bool = False,
                 law: Callable[[user_law.LawInput], np.ndarray] | None = None):
        cfg = scenario.cfg
        self.realtime = realtime
        self.s = scenario
        self.i = i
        self.id = i + 1
        self.leader = i == 0
        agent = cfg["agents"][i]
        ctl = cfg["controller"]
        self.kp = agent["gains"]["kp"]
        self.kv = agent["gains"]["kv"]
        self.ko = agent["gains"]["ko"] if ctl["barrier"] == "divergent_flow" else 0.0
        self.cbf = (SafetyFilter(ctl["r"], ctl["a_max"], ctl["gamma"],
                                 ctl["a_max"] * (2.0 if ctl["cbf_braking"] == "reciprocal"
                                                 else 1.0))
                    if ctl["barrier"] == "cbf_qp" and i > 0 else None)
        self.range_rate = (control.RangeRate((), ctl["flow_filter_tau"], scenario.dt)
                           if ctl["flow_source"] == "range" else None)
        self.predict = ctl["predict"] == "constant_velocity"
        #: controller.predict = "model": the commands this agent sent (agents.predict)
        self.history = (predict.history(cfg, i, realtime=realtime)
                        if ctl["predict"] == "model" else None)
        #: controller.law: a user's law (swarm.law) in place of the built-in one, or None;
        #: ``law`` calls it (a swarm.law_helper.Hosted the engine shares), else it is called here
        self.user_law = None
        if ctl["law"] != user_law.BUILTIN and not self.leader:
            self.user_law = law if law is not None else user_law.Direct(ctl["law"], i + 1)
        self.communicated = ctl["nominal"] == "communicated"
        self.r = ctl["r"]
        self.eta = ctl["eta"]
        self.d_floor = ctl["d_floor"]
        self.a_max = ctl.get("a_max")
        self.parent = int(scenario.parent[i])
        self.has_children = bool(scenario.children(i))
        self.sense = scenario.receiver("sense", i)
        #: push_sense() as (seq, msg): a measurement has arrived (by time mode, chosen once)
        self.push_sense_seq = self.sense.push_arrived if realtime else self.sense.push
        self.peer = (scenario.receiver("peer", i)
                     if self.communicated and not self.leader else None)
        self.zero = np.zeros(3)
        f = scenario.formation
        # the law of this agent's role, one call per tick
        self._law = self._leader_input if self.leader else self._follower_input
        if self.leader:
            self._leader_trajectory = (f.leader.position, f.leader.velocity,
                                       f.leader.acceleration)
            # p*_1, v*_1, a*_1 once, when they never change (a static leader)
            self._leader_ref = ([x(0.0) for x in self._leader_trajectory]
                                if f.leader.constant else None)
        else:
            self.omega = f.omega[i] if f.rotating(i) else None
            # e*_i and u*_{i-1} once, when they never change (a static edge, a parent whose
            # desired input is constant), as tuples of floats: the law's C backend reads
            # those without numpy's buffer protocol, to the same bits
            self._e_star = _floats(f.edge(i, 0.0)) if self.omega is None else None
            self._u_star_parent = (_floats(f.desired_input(self.parent, 0.0))
                                   if f.constant_input(self.parent) else None)
        #: the law's arguments but e_i and nu_i, when they are all fixed (a static edge, a
        #: constant u*_{i-1} taken as u_{i-1}, the measurement as it came, the built-in law
        #: with the divergent flow or none): _follower_input calls it at once; else None.
        #: (An Agent keeps under 30 attributes: at 30, CPython 3.11 gave the instance a
        #: dict of its own and its attribute reads slowed down, 1.4k instructions a tick.)
        self._fixed = None
        if (not self.leader and self._e_star is not None and self._u_star_parent is not None
                and self.peer is None and not self.predict and self.history is None
                and self.range_rate is None and self.user_law is None and self.cbf is None):
            self._fixed = (self._e_star, None, None, self._u_star_parent, self.kp, self.kv,
                           self.ko, self.eta, self.r, self.d_floor, self.a_max, None)

    def stats(self) -> dict:
        """Controller statistics for summary.json (the CBF-QP's solves and fallbacks)."""
        if self.cbf is None:
            return {}
        return {"qp_solves": self.cbf.solves, "qp_infeasible": self.cbf.infeasible,
                "qp_active": self.cbf.active}

    def push_sense(self, msg: Sense) -> None:
        self.push_sense_seq(msg.seq, msg)

    def push_peer(self, msg: Peer) -> None:
        if self.peer is None:
            return
        if self.realtime:
            self.peer.push_arrived(msg.seq, msg)
        else:
            self.peer.push(msg.seq, msg)

    def waiting_for(self, k: int) -> str | None:
        """What is missing to act at tick k in lockstep ('sense', 'peer') or None."""
        if self.sense.waiting_for(k) is not None:
            return "sense"
        if self.peer is not None and self.peer.waiting_for(k) is not None:
            return "peer"
        return None

    def act(self, k: int, sent: float | None = None) -> tuple[Command, Peer | None]:
        """Lockstep: the command for control tick k (a multiple of the control period); ``sent``
        is the run time it leaves at (default: the tick's sim time)."""
        t = k * self.s.dt
        return self._act(self.sense.take(k), k, k // self.s.period, t,
                         t if sent is None else sent)

    def act_realtime(self, now: float) -> tuple[Command, Peer | None] | None:
        """Realtime: the command for the freshest measurement usable at run time ``now`` [s],
        or None if it was already answered. Its seq is the measurement's."""
        before = self.sense.held_seq
        meas = self.sense.take_arrived(now)
        if meas is None or meas.seq == before:
            return None
        k = int(now / self.s.dt)
        return self._act(meas, k, meas.seq, now, now)

    def _held_peer(self, k: int, now: float) -> Peer | None:
        assert self.peer is not None
        return self.peer.take_arrived(now) if self.realtime else self.peer.take(k)

    def _act(self, meas: Sense | None, k: int, seq: int, t: float, sent: float
             ) -> tuple[Command, Peer | None]:
        if meas is None:
            u, phi = control.saturate(self.zero, self.a_max), 0.0  # nothing measured: no thrust
            if self.peer is not None:
                self._held_peer(k, t)  # keep the peer link's bookkeeping in step
        else:
            u, phi = self._law(meas, k, t)
            # never sent: the world would refuse it (and should). phi_i too: not finite where
            # e_i = 0 (no direction g_i), which a user's finite u can reach; a run of
            # processes stalled on the refused command where the in-process one went on
            if not (all_finite(u) and _isfinite(phi)):
                raise Diverged(self.id, k, k * self.s.dt, "command")
        if self.history is not None:
            self.history.record(t, u)
        peer = (Peer(self.id, seq, k, sent, u)
                if self.communicated and self.has_children else None)
        return Command(self.id, seq, k, sent, u, float(phi)), peer

    def _leader_input(self, meas: Sense, k: int, t: float) -> tuple[np.ndarray, float]:
        ref = self._leader_ref or [x(t) for x in self._leader_trajectory]
        p, v = meas.a, meas.b
        if self.history is not None:
            p, v = self._carried(meas, k, t, False, self.zero)
        return control.saturate(control.leader_input(p, v, *ref, self.kp, self.kv),
                                self.a_max), 0.0

    def _carried(self, meas: Sense, k: int, t: float, constant_velocity: bool, u_nb
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The measurement as the law takes it (controller.predict, control.carried): its age
        counted in ticks; the model's window from its time stamp in realtime, its tick in
        lockstep."""
        dt = self.s.dt
        t_m, now = (meas.t, t) if self.realtime else (meas.tick * dt, k * dt)
        return control.carried(meas.a, meas.b, (k - meas.tick) * dt, constant_velocity,
                               self.history, t_m, now, u_nb)

    def _neighbour_input(self, k: int, t: float) -> np.ndarray:
        """u_{i-1}: the neighbour's input as it arrived (communicated), else (and before the
        first one arrives) its desired input u*_{i-1}."""
        if self.peer is not None:
            held = self._held_peer(k, t)
            if held is not None:
                return held.u
        if self._u_star_parent is not None:
            return self._u_star_parent
        return self.s.formation.desired_input(self.parent, t)

    def _follower_input(self, meas: Sense, k: int, t: float) -> tuple[np.ndarray, float]:
        """The follower's saturated input and phi_i from its measurement at tick k."""
        if self._fixed is not None:  # the call below, with what it would compute
            return control.follower_input(meas.a, meas.b, *self._fixed)
        u_nb = self._u_star_parent if self.peer is None else None  # (constant: no call)
        if u_nb is None:
            u_nb = self._neighbour_input(k, t)
        e, nu = meas.a, meas.b
        if self.predict or self.history is not None:  # latency-aware: carry it forward
            e, nu = self._carried(meas, k, t, self.predict, u_nb)
        e_star = self._e_star if self._e_star is not None else self.s.formation.edge(self.i, t)
        omega_dot = None if self.omega is None else self.zero
        d_dot = None
        if self.range_rate is not None:
            d_dot = self.range_rate.measure(meas.tick, e, self.r)
        if self.user_law is not None:
            return self._user_input(meas, k, t, e, nu, e_star, u_nb, d_dot)
        if self.cbf is None:
            return control.follower_input(e, nu, e_star, self.omega, omega_dot, u_nb, self.kp,
                                          self.kv, self.ko, self.eta, self.r, self.d_floor,
                                          self.a_max, d_dot)
        u = control.nominal(e, nu, e_star, self.omega, omega_dot, u_nb, self.kp, self.kv,
                            self.eta)
        phi = control.divergent_flow(control.relative_state(e, nu, self.r, d_dot),
                                     self.d_floor)
        return control.saturate(self.cbf.filter(u, np.asarray(e, dtype=float),
                                                np.asarray(nu, dtype=float), u_nb),
                                self.a_max), phi

    def _user_input(self, meas: Sense, k: int, t: float, e, nu, e_star, u_nb, d_dot
                    ) -> tuple[np.ndarray, float]:
        """controller.law: the user's function computes u_i (swarm.law); phi_i is computed
        as for every law, for the record. However the law fails, the run ends (RunFailure, one
        line naming this agent, the tick and the cause)."""
        e = np.asarray(e, dtype=float)
        nu = np.asarray(nu, dtype=float)
        age = (t - meas.t) if self.realtime else (k - meas.tick) * self.s.dt
        x = user_law.LawInput(
            agent=self.id, tick=k, t=t, e=e, nu=nu, age=age, e_star=np.asarray(e_star),
            omega=self.omega, u_neighbour=np.asarray(u_nb, dtype=float), kp=self.kp,
            kv=self.kv, ko=self.s.cfg["agents"][self.i]["gains"]["ko"], eta=self.eta, r=self.r,
            d_floor=self.d_floor, a_max=self.a_max, dt=self.s.dt * self.s.period,
            d_dot=None if d_dot is None else float(d_dot))
        try:
            u = self.user_law(x)
        except user_law.LawError as err:
            raise RunFailure(err.line(self.id, k, self.s.cfg["controller"]["law"])) from None
        phi = control.divergent_flow(control.relative_state(e, nu, self.r, d_dot),
                                     self.d_floor)
        return control.saturate(u, self.a_max), phi


class AgentRole:
    """An Agent on a bus: it consumes its measurements (and its neighbour's input) and publishes
    its command (and, for the communicated law, its input to its followers)."""

    def __init__(self, scenario: Scenario, i: int, bus: Bus, run_id: str,
                 on_wire_error: Callable[[WireError], None] | None = None,
                 realtime: bool = False, clock: Callable[[], float] = time.monotonic,
                 law: Callable[[user_law.LawInput], np.ndarray] | None = None):
        self.s = scenario
        self.agent = Agent(scenario, i, realtime, law)
        self.clock = clock  # wall clock for the parent's grace (see presence())
        self._parent_gone_at: float | None = None
        a = self.agent
        exprs = [keys.sense(run_id)]
        self.peer_key = None
        if a.peer is not None:
            self.peer_key = keys.peer(run_id, a.parent + 1)
            exprs.append(self.peer_key)
        self.sense_key = exprs[0]
        self.inbox = bus.inbox(exprs)
        self.pub_cmd = bus.publisher(keys.cmd(run_id, a.id))
        self.send_cmd = bus.message_publisher(keys.cmd(run_id, a.id), encode)
        talks = a.has_children and a.communicated
        self.pub_peer = bus.publisher(keys.peer(run_id, a.id)) if talks else None
        self.send_peer = (bus.message_publisher(keys.peer(run_id, a.id), encode) if talks
                          else None)
        self.on_wire_error = on_wire_error
        self._last_cmd = self._last_peer = None
        self.parent_alive_key = (keys.alive(run_id, "agent", a.parent + 1)
                                 if a.peer is not None else None)
        self.k = 0
        #: where this agent's law gave a command that is not finite ({agent, tick, t,
        #: quantity}): it acts no more, and its Control 'diverged' ends the run at the world
        self.diverged: dict | None = None
        #: the tick the world ended the run at before its last (its Control 'end')
        self.ended_at: int | None = None
        #: realtime: the run clock, to time each message's arrival (LinkStats.arrived)
        self.now: Callable[[], float] | None = None
        #: realtime: what it put on its command and peer links, for the share the transport
        #: lost of it (swarm.wire.arrivals.lost_in_transit)
        self.sent = {"command": Sent(), "peer": Sent()}

    @property
    def done(self) -> bool:
        """At the run's end; or diverged; or the world ended the run and every measurement it
        sent before has been acted on (the end may be read before them: they come first)."""
        if self.k >= self.s.ticks or self.diverged is not None:
            return True
        return self.ended_at is not None and self.agent.waiting_for(self.k) is not None

    def stats(self) -> dict:
        """What the agent reports at its end: its links and its controller's statistics,
        and where it diverged or the world ended the run."""
        a, dt = self.agent, self.s.dt
        stats: dict = {"links": {"sense": a.sense.stats.summary(dt)}, "controller": a.stats()}
        if a.peer is not None:
            stats["links"]["peer"] = a.peer.stats.summary(dt)
        if self.diverged is not None:
            stats["diverged"] = self.diverged
        if self.ended_at is not None:
            stats["ended_at"] = self.ended_at
        if a.realtime:
            stats["sent"] = {cls: sent.summary() for cls, sent in self.sent.items()
                             if cls == "command" or self.send_peer is not None}
        return stats

    def diverge(self, exc: Diverged) -> None:
        """Stop acting and tell the world, on the command key, after the commands sent."""
        self.diverged = exc.record
        self.send_cmd(Control("diverged", strict_json.dumps(exc.record)))

    def presence(self, key: str, what: str) -> None:
        """The parent's liveliness token vanished. If it died, its inputs in flight and those
        it sends while down are gone, so from now on its input is used when it comes, never
        waited for (the communicated law falls back on u*_{i-1} until the first one). A parent
        that sent its last input and left is not dead: presence and data travel apart, so it
        has LOSS_GRACE seconds for that input to show, as an agent has with the world; a token
        back within them clears it."""
        if key != self.parent_alive_key or self.agent.peer is None:
            return
        if what == "put":  # back within the grace: a route closed, the parent did not leave
            self._parent_gone_at = None
        elif what == "delete":
            self._parent_gone_at = self.clock()
            self._check_parent()

    def _check_parent(self) -> None:
        peer = self.agent.peer
        assert peer is not None and self._parent_gone_at is not None
        if peer.has((self.s.ticks - 1) // self.s.period):
            self._parent_gone_at = None  # its last input is here: it finished
        elif self.clock() - self._parent_gone_at >= LOSS_GRACE:
            self._parent_gone_at = None
            peer.eager = True

    def resume(self, msg: Resume) -> None:
        """Rejoin a running swarm after a restart, from the world's answer."""
        if msg.refused:
            raise RunFailure(f"the world did not take agent {self.agent.id} back: "
                             f"{msg.refused}")
        a = self.agent
        if a.realtime:
            self.k = msg.tick  # where the run is now: the receive window's reference
        else:
            self.k = msg.first * self.s.period
            senses = msg.senses(self.s.period)
            # what was sent before the oldest measurement the world still had is gone
            a.sense.skip_before(senses[0].seq if senses else msg.first)
            for sense in senses:
                a.push_sense(sense)
        if a.peer is not None:
            a.peer.eager = True  # the parent's earlier inputs were sent before we were here

    def act_realtime(self, now: float) -> None:
        """Realtime: answer the freshest measurement usable at run time ``now`` [s] if it was
        not answered yet (Agent.act_realtime), and count what is sent. A diverged agent acts
        no more; it stays until the stop, as every realtime agent."""
        if self.diverged is not None:
            return
        try:
            out = self.agent.act_realtime(now)
        except Diverged as exc:
            self.diverge(exc)
            return
        if out is not None:
            cmd, peer = out
            self.send_cmd(cmd)
            self.sent["command"].add(cmd.seq)
            if peer is not None and self.send_peer is not None:
                self.send_peer(peer)
                self.sent["peer"].add(peer.seq)

    def resend(self) -> None:
        """Lockstep, waited network.resend_after for inputs: send the last command and the
        last input to the followers again (swarm.runtime.drive.lockstep)."""
        if self._last_cmd is not None:
            self.send_cmd(self._last_cmd)
        if self._last_peer is not None and self.send_peer is not None:
            self.send_peer(self._last_peer)

    def handle(self, key: str, payload: Payload) -> None:
        try:
            if key == self.sense_key:
                for row in sense_rows(payload, self.agent.id, self.s.n, self.s.period):
                    check_window(row.seq, row.tick, self.s.period, self.k, self.s.horizon,
                                 self.s.last_seq, self.agent.realtime)
                    self.agent.push_sense_seq(row.seq, row)
                    if self.now is not None:
                        self.agent.sense.stats.arrived(row.seq, self.now() - row.t,
                                                       self.s.period * self.s.dt)
            elif key == self.peer_key:
                peer = receive(payload, Peer)
                if peer.agent != self.agent.parent + 1:
                    raise WireError("wrong_sender", f"input of agent {peer.agent} on {key}")
                if len(peer.u) != 3:
                    raise WireError("malformed", f"peer.u: expected 3 values, got {len(peer.u)}")
                check_window(peer.seq, peer.tick, self.s.period, self.k, self.s.horizon,
                             self.s.last_seq, self.agent.realtime)
                self.agent.push_peer(peer)
                if self.now is not None and self.agent.peer is not None:
                    self.agent.peer.stats.arrived(peer.seq, self.now() - peer.t,
                                                  self.s.period * self.s.dt)
            else:
                raise WireError("unexpected_key", key)
        except WireError as err:
            if key == self.sense_key and err.kind == "unexpected_type":
                try:
                    if self._end(payload):
                        return
                except WireError as bad:
                    err = bad
            if self.on_wire_error is None:
                raise
            self.on_wire_error(err)

    def _end(self, payload: Payload) -> bool:
        """The world's Control 'end' on the measurement key: no measurement from its tick on
        (the run diverged). True if the payload was one."""
        self.ended_at = end_tick(payload)
        return self.ended_at is not None

    def progress(self) -> bool:
        """Act at every control tick whose inputs have arrived; True if anything happened."""
        if self._parent_gone_at is not None:
            self._check_parent()
        if self.diverged is not None:
            return False  # it acts no more
        a, ticks, period = self.agent, self.s.ticks, self.s.period
        cmds: list[Command] = []  # sent together once nothing more can be computed
        diverged = None
        try:
            # until done: after the world's end (ended_at) too, it acts while its inputs are
            # here, which is what this asks
            while self.k < ticks and a.waiting_for(self.k) is None:
                cmd, peer = a.act(self.k)
                cmds.append(cmd)
                if peer is not None and self.send_peer is not None:
                    self._last_peer = peer
                    self.send_peer(peer)
                self.k += period
        except Diverged as exc:
            diverged = exc
        if cmds:
            self._last_cmd = cmds[0] if len(cmds) == 1 else CommandBatch.join(cmds)
            self.send_cmd(self._last_cmd)
        if diverged is not None:
            self.diverge(diverged)
        return bool(cmds) or diverged is not None
