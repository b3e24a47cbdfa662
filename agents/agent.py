"""The agent role: one robot's controller, independent of how its messages travel.

An :class:`Agent` is fed measurements (and, for the communicated law, its neighbour's input)
with ``push_*``, says with ``waiting_for`` what it still needs before it may act at a tick in
lockstep, and computes its command with ``act``. The in-process engine and the agent process
both drive this same class.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from agents import control
from agents.cbf import SafetyFilter
from swarm import keys
from swarm.bus import Bus
from swarm.messages import (Command, CommandBatch, Peer, Resume, Sense, WireError, own_senseall,
                            receive, sense_rows)
from swarm.native import declined, native
from swarm.node import RunFailure
from swarm.scenario import Scenario
from world.world import LOSS_GRACE, check_window


class Agent:
    """Agent index ``i`` (id i + 1). Index 0 is the leader, which tracks its own reference."""

    def __init__(self, scenario: Scenario, i: int, realtime: bool = False):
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
        self.range_flow = ctl["flow_source"] == "range"
        self.flow_tau = ctl["flow_filter_tau"]
        self.predict = ctl["predict"] == "constant_velocity"
        self._range_prev: tuple[int, float] | None = None  # (tick, d) of the last measurement
        self._d_dot_hat = 0.0
        self.barrier = ctl["barrier"]
        self.communicated = ctl["nominal"] == "communicated"
        self.r = ctl["r"]
        self.eta = ctl["eta"]
        self.d_floor = ctl["d_floor"]
        self.a_max = ctl.get("a_max")
        self.parent = int(scenario.parent[i])
        self.has_children = bool(scenario.children(i))
        self.sense = scenario.receiver("sense", i)
        self.peer = (scenario.receiver("peer", i)
                     if self.communicated and not self.leader else None)
        self.zero = np.zeros(3)
        if not self.leader:
            f = scenario.formation
            self.omega = f.omega[i] if f.rotating(i) else None
        # The paper's law on a static edge, with the barrier from the measured flow: computed
        # on plain floats (control.follower_static_floats), the same bits as the vectorized
        # functions.
        self.floats = (not self.leader and self.omega is None and self.cbf is None
                       and not self.range_flow and not self.predict)
        self._e_star = (scenario.formation.edge(i, 0.0).tolist() if self.floats else None)
        # u*_{i-1} as floats when it never changes and no input is communicated (the usual
        # static formation): evaluated once instead of on every tick.
        self._u_star_parent = (scenario.formation.desired_input(self.parent, 0.0).tolist()
                               if self.floats and self.peer is None
                               and scenario.formation.constant_input(self.parent) else None)
        if self.leader:  # its law is on floats (control.leader_input_floats) whatever it tracks
            f = scenario.formation.leader
            self.floats = True
            self._leader_trajectory = (f.position, f.velocity, f.acceleration)
            # p*_1, v*_1, a*_1 as floats, once, when they never change (a static leader)
            self._leader_ref = ([x(0.0).tolist() for x in self._leader_trajectory]
                                if f.constant else None)

    def stats(self) -> dict:
        """Controller statistics for summary.json (the CBF-QP's solves and fallbacks)."""
        if self.cbf is None:
            return {}
        return {"qp_solves": self.cbf.solves, "qp_infeasible": self.cbf.infeasible,
                "qp_active": self.cbf.active}

    def push_sense(self, msg: Sense) -> None:
        if self.realtime:
            self.sense.push_arrived(msg.seq, msg)
        else:
            self.sense.push(msg.seq, msg)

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
        phi = 0.0  # every branch leaves u saturated
        if meas is None:
            u = control.saturate(self.zero, self.a_max)  # nothing measured yet: no thrust
            if self.peer is not None:
                self._held_peer(k, t)  # keep the peer link's bookkeeping in step
        elif self.floats:
            a, b = meas.a, meas.b  # lists from sense_rows(as_lists=True); arrays otherwise
            if type(a) is not list:
                a, b = a.tolist(), b.tolist()
            u, phi = self.law_floats(a, b, k, t)
        else:
            u, phi = self._follower_input(meas, k, t)
            u = control.saturate(u, self.a_max)
        peer = (Peer(self.id, seq, k, sent, np.asarray(u, dtype=float))
                if self.communicated and self.has_children else None)
        return Command(self.id, seq, k, sent, u, float(phi)), peer

    def _range_rate(self, tick: int, d: float) -> float:
        """d_i' estimated from range alone: a first-order low-pass (time constant
        flow_filter_tau) of the finite difference of successive measured d_i. A held (repeated)
        measurement leaves the estimate as it was."""
        prev = self._range_prev
        if prev is None:
            self._range_prev = (tick, d)
            return 0.0
        if tick > prev[0]:
            dt = (tick - prev[0]) * self.s.dt
            raw = (d - prev[1]) / dt
            w = dt / (self.flow_tau + dt)
            self._d_dot_hat += w * (raw - self._d_dot_hat)
            self._range_prev = (tick, d)
        return self._d_dot_hat

    def _neighbour_input(self, k: int, t: float) -> np.ndarray:
        """u_{i-1}: the neighbour's input as it arrived (communicated), else (and before the
        first one arrives) its desired input u*_{i-1}."""
        if self.peer is not None:
            held = self._held_peer(k, t)
            if held is not None:
                return held.u
        return self.s.formation.desired_input(self.parent, t)

    def law_floats(self, a: list[float], b: list[float], k: int, t: float
                   ) -> tuple[list[float], float]:
        """The saturated input and phi_i on floats (an agent with ``floats``) from its
        measurement (a, b: lists of 3 floats) at tick k, run time t."""
        if self.leader:
            ref = self._leader_ref or [x(t).tolist() for x in self._leader_trajectory]
            return control.saturate_floats(control.leader_input_floats(a, b, *ref, self.kp,
                                                                       self.kv),
                                           self.a_max), 0.0
        return self._follower_input_floats(a, b, k, t)

    def _follower_input_floats(self, e: list[float], nu: list[float], k: int, t: float
                               ) -> tuple[list[float], float]:
        """_follower_input() and saturation, for a static edge without prediction, with the
        measured flow and no QP."""
        u_nb = self._u_star_parent
        if u_nb is None:
            u_nb = self._neighbour_input(k, t).tolist()
        return control.follower_static_floats(e, nu, self._e_star, u_nb, self.kp, self.kv,
                                              self.eta, self.r, self.ko, self.d_floor,
                                              self.a_max)

    def _follower_input(self, meas: Sense, k: int, t: float) -> tuple[np.ndarray, float]:
        f = self.s.formation
        u_nb = self._neighbour_input(k, t)
        e, nu = meas.a, meas.b
        if self.predict:
            # Latency-aware: carry the measurement forward by its age at constant velocity.
            e = e + nu * ((k - meas.tick) * self.s.dt)
        u = control.nominal(e, nu, f.edge(self.i, t), self.omega,
                            None if self.omega is None else self.zero, u_nb,
                            self.kp, self.kv, self.eta)
        if self.range_flow:
            rel = control.relative_state(e, nu, self.r)
            rel = control.RelativeState(rel.e, rel.nu, rel.g, rel.d,
                                        np.asarray(self._range_rate(meas.tick, float(rel.d))))
            phi = float(control.divergent_flow(rel, self.d_floor))
            term = control.barrier_term(rel, self.ko, self.d_floor)
        else:
            term, phi = control.flow_barrier(e, nu, self.r, self.ko, self.d_floor)
        if self.ko:
            u = u + term
        elif self.cbf is not None:
            u = self.cbf.filter(u, e, nu, u_nb)
        return u, phi


class AgentRole:
    """An Agent on a bus: it consumes its measurements (and its neighbour's input) and publishes
    its command (and, for the communicated law, its input to its followers)."""

    def __init__(self, scenario: Scenario, i: int, bus: Bus, run_id: str,
                 on_wire_error: Callable[[WireError], None] | None = None,
                 realtime: bool = False, clock: Callable[[], float] = time.monotonic):
        self.s = scenario
        self.agent = Agent(scenario, i, realtime)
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
        self.send_cmd = bus.message_publisher(keys.cmd(run_id, a.id))
        talks = a.has_children and a.communicated
        self.pub_peer = bus.publisher(keys.peer(run_id, a.id)) if talks else None
        self.send_peer = bus.message_publisher(keys.peer(run_id, a.id)) if talks else None
        self.on_wire_error = on_wire_error
        self.parent_alive_key = (keys.alive(run_id, "agent", a.parent + 1)
                                 if a.peer is not None else None)
        self.k = 0
        self.lane_in_c = False  # whether the lane reads, computes and packs in C (set below)
        self._lane = self._make_lane()
        # Whether progress() may have something to do: False only right after the lane acted
        # (only the general path, presence and resume can complete a tick's inputs otherwise).
        self._stale = True

    @property
    def done(self) -> bool:
        return self.k >= self.s.ticks

    def _make_lane(self) -> Callable[[Any], bool] | None:
        """The fast lane of a lockstep tick in the usual case (the paper's): an agent on floats
        (see Agent.floats) with a perfect sense link, no communicated input, and a measurement
        that is exactly the one due at its tick. lane(payload) then does, in a handful of
        calls, what handle() and progress() would do with it (the same checks, receiver
        bookkeeping, law and command bytes; tested equal) and returns True; for anything else
        it changes nothing and returns False, and the general path decides. None if this
        agent never takes the lane. In the processes every call costs several times what it
        does in one hot loop (each wake finds the caches cold), on every tick of every agent:
        so where swarm/_fast.c was built (swarm.native), the row, the follower's law and the
        command's bytes come from C (the same values and bytes; tested); the rest stays here."""
        a = self.agent
        if a.realtime or not a.floats or not a.sense.model.perfect or a.peer is not None \
                or self.send_peer is not None:
            return None
        n, period, dt, ticks, ident = self.s.n, self.s.period, self.s.dt, self.s.ticks, a.id
        # a follower's law with its constants bound (u*_{i-1} constant), else the agent's
        static = None if a.leader or a._u_star_parent is None else (
            a._e_star, a._u_star_parent, a.kp, a.kv, a.eta, a.r, a.ko, a.d_floor, a.a_max)
        law, follower = a.law_floats, control.follower_static_floats
        # a Packer of the lane's own: it runs on the thread that drives this role only
        receiver, pack, put = a.sense, Command.packer(own=True), self.pub_cmd
        # The C parts (swarm/_fast.c) give the same rows and bytes, or None where they leave
        # the case to the Python beside them (anything unusual; a zero division in the law).
        c = native()
        self.lane_in_c = c is not None
        row_c, cmd_c, pack_c = (c.senseall_row, c.follower_command, c.pack_command) if c \
            else (declined, declined, declined)
        # the law's scalars as floats for C (float() of a config int is the same arithmetic)
        static_c = static and (*static[:2], *map(float, static[2:8]),
                               None if static[8] is None else float(static[8]))

        def lane(payload: Any) -> bool:
            row = row_c(payload, ident, n) or own_senseall(payload, ident, n)
            if row is None:
                return False
            seq, tick, t, e, nu = row
            k = self.k
            if tick != k or k >= ticks \
                    or not receiver.serve_perfect(seq, Sense(ident, seq, tick, t, e, nu), k):
                return False
            t = k * dt
            data = cmd_c(e, nu, *static_c, ident, seq, k, t) if static else None
            if data is None:  # the leader, or a follower's case C left to Python
                u, phi = follower(e, nu, *static) if static else law(e, nu, k, t)
                phi = float(phi)
                data = pack_c(ident, seq, k, t, u, phi) or pack(ident, seq, k, t, u, phi)
            put(data)
            self.k = k + period
            self._stale = False
            return True

        return lane

    def presence(self, key: str, what: str) -> None:
        """The parent's liveliness token vanished. If it died, its inputs in flight and those
        it sends while down are gone, so from now on its input is used when it comes, never
        waited for (the communicated law falls back on u*_{i-1} until the first one). A parent
        that sent its last input and left is not dead: presence and data travel apart, so it
        has LOSS_GRACE seconds for that input to show, as an agent has with the world."""
        self._stale = True
        if key == self.parent_alive_key and what == "delete" and self.agent.peer is not None:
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
        self._stale = True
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

    def handle(self, key: str, payload: bytes) -> None:
        if key == self.sense_key and self._lane is not None and self._lane(payload):
            return
        self._stale = True
        try:
            if key == self.sense_key:
                for row in sense_rows(payload, self.agent.id, self.s.n, self.s.period,
                                      self.agent.floats):
                    check_window(row.seq, row.tick, self.s.period, self.k, self.agent.realtime)
                    self.agent.push_sense(row)
            elif key == self.peer_key:
                peer = receive(payload, Peer)
                if peer.agent != self.agent.parent + 1:
                    raise WireError("wrong_sender", f"input of agent {peer.agent} on {key}")
                if len(peer.u) != 3:
                    raise WireError("malformed", f"peer.u: expected 3 values, got {len(peer.u)}")
                check_window(peer.seq, peer.tick, self.s.period, self.k, self.agent.realtime)
                self.agent.push_peer(peer)
            else:
                raise WireError("unexpected_key", key)
        except WireError as err:
            if self.on_wire_error is None:
                raise
            self.on_wire_error(err)

    def progress(self) -> bool:
        """Act at every control tick whose inputs have arrived; True if anything happened."""
        if not self._stale and self._parent_gone_at is None:
            return False  # the lane acted on the last message, and nothing came since
        if self._parent_gone_at is not None:
            self._check_parent()
        moved = False
        cmds: list[Command] = []  # sent together once nothing more can be computed
        while self.k < self.s.ticks and self.agent.waiting_for(self.k) is None:
            cmd, peer = self.agent.act(self.k)
            cmds.append(cmd)
            if peer is not None and self.send_peer is not None:
                self.send_peer(peer)
            self.k += self.s.period
            moved = True
        if cmds:
            self.send_cmd(cmds[0] if len(cmds) == 1 else CommandBatch.join(cmds))
        return moved
