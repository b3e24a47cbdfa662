"""The world role: ground truth, dynamics and sensing; it does no control.

:class:`World` holds the state of every agent, samples their measurements, applies the freshest
command that has arrived over each command link (holding the last one) and integrates one step.
:class:`WorldRole` connects it to a bus: it publishes measurements and ground-truth frames and
consumes commands, advancing as far as the commands it holds allow (lockstep).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from swarm.bus import Bus
from swarm.errors import Diverged, first_divergence
from swarm.vectors import all_finite, first_not_finite
from swarm.wire.bodies import check_diverged, parse
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import ack_tick, control_of, encode, receive
from swarm.wire.messages import (Command, CommandBatch, Frame, Frames, Payload, SenseAll,
                                 SenseBatch, WireError)
from swarm.wire.protocol import check_window, frame_window
from world import dynamics
from world.membership import Membership
from world.sensing import Sensor


#: What an agent's command key carries (besides a restarted agent's rejoin request).
COMMANDS = (Command, CommandBatch)


class World:
    def __init__(self, scenario: Scenario, realtime: bool = False):
        self.s = scenario
        self.realtime = realtime
        self.p, self.v = scenario.initial_state()
        self.u = np.zeros_like(self.p)
        sensing = scenario.cfg["sensing"]
        self.sensor = Sensor(scenario.parent, sensing["position_noise"],
                             sensing["velocity_noise"], scenario.noise_rng())
        self.commands = [scenario.receiver("command", i) for i in range(scenario.n)]
        self._ready_k, self._ready_from = -1, 0  # see ready()
        #: set by step() when the state it integrated is not finite (raised by the role)
        self.diverged: Diverged | None = None

    def sense(self, k: int, sent: float | None = None) -> SenseAll:
        """The measurements of every agent sampled at tick k (a control tick); ``sent`` is the
        run time they leave at (default: the tick's sim time)."""
        seq = k // self.s.period
        t = k * self.s.dt if sent is None else sent
        e, nu = self.sensor.measure(self.p, self.v)
        if not all_finite(e, nu):  # (the state is: step() checked it)
            rows = [i for i in (first_not_finite(e), first_not_finite(nu)) if i >= 0]
            raise Diverged(min(rows) + 1, k, k * self.s.dt, "measurement")
        return SenseAll(seq, k, t, e.ravel(), nu.ravel())

    def push_command(self, msg: Command) -> None:
        rx = self.commands[msg.agent - 1]
        if self.realtime:
            rx.push_arrived(msg.seq, msg)
        else:
            rx.push(msg.seq, msg)

    def ready(self, k: int) -> bool:
        """Whether every command due at tick k has arrived (lockstep): waiting_for(k) is empty,
        found without building the list (this is asked after every command that arrives).
        The links before the first one found missing at k are not asked again at k: arrivals
        cannot make them miss anything (only restore() could, and it is realtime's)."""
        commands = self.commands
        i = self._ready_from if self._ready_k == k else 0
        while i < len(commands):
            if commands[i].waiting_for(k) is not None:
                self._ready_k, self._ready_from = k, i
                return False
            i += 1
        return True

    def may_complete(self, k: int, i: int) -> bool:
        """Whether a command arriving on link i can make tick k ready: not if ready(k) found
        another link missing (the links before that one are complete; it still misses)."""
        return self._ready_k != k or i == self._ready_from

    def waiting_for(self, k: int) -> list[int]:
        """Ids of the agents whose command due at tick k has not arrived (lockstep)."""
        return [i + 1 for i, rx in enumerate(self.commands) if rx.waiting_for(k) is not None]

    def step(self, k: int, now: float | None = None) -> Frame:
        """Apply the commands held at tick k, return the frame of tick k, integrate to k + 1.
        In realtime, ``now`` [s] is the run time: the commands are those arrived by then."""
        u = self.u
        for i, rx in enumerate(self.commands):
            held = rx.take(k) if now is None else rx.take_arrived(now)
            if held is not None:
                u[i] = held.u
        # p and v are rebound (not written) by the step below; u is written in place next tick.
        frame = Frame(k, k * self.s.dt, self.p, self.v, u.copy())
        if k + 1 < self.s.ticks:
            self.p, self.v = dynamics.step(self.p, self.v, u, self.s.dt)
            if not all_finite(self.p, self.v):
                self.diverged = self._state_diverged(k + 1)
        return frame

    def _state_diverged(self, k: int) -> Diverged:
        """The state at tick k is not finite: which agent's, and position or velocity."""
        i, j = first_not_finite(self.p), first_not_finite(self.v)
        if i >= 0 and (j < 0 or i <= j):
            return Diverged(i + 1, k, k * self.s.dt, "position")
        return Diverged(j + 1, k, k * self.s.dt, "velocity")

    def finished(self, agent_id: int) -> bool:
        """Whether agent ``agent_id``'s command for the last control tick has arrived."""
        last = (self.s.ticks - 1) // self.s.period
        return self.commands[agent_id - 1].has(last)

    def lose(self, agent_id: int, k: int, policy: str) -> dict:
        """Agent ``agent_id`` is gone at tick k: apply ``policy`` ('hold' its last command or
        'zero' acceleration) from now on, and never wait for it again."""
        rx = self.commands[agent_id - 1]
        zero = Command(agent_id, -1, -1, 0.0, np.zeros(3), 0.0)
        # hold: the last command held (zero if none ever arrived); zero: zero acceleration
        rx.lose(zero if policy == "zero" or rx.held_seq < 0 else None)
        return {"event": "agent_lost", "agent": agent_id, "tick": k, "t": k * self.s.dt,
                "policy": policy}

    def link_stats(self) -> dict:
        return {str(i + 1): rx.stats.summary(self.s.dt) for i, rx in enumerate(self.commands)}


class WorldRole:
    """A World on a bus. ``on_frame`` receives each frame; by default frames are published.
    Who of the agents is still here (loss, restarts, rejoins) is kept by ``members``."""

    def __init__(self, scenario: Scenario, bus: Bus, run_id: str,
                 on_frame: Callable[[Frame], None] | None = None,
                 on_wire_error: Callable[[WireError], None] | None = None,
                 realtime: bool = False, clock: Callable[[], float] | None = None,
                 frame_consumers: tuple[str, ...] = ()):
        self.s = scenario
        self.world = World(scenario, realtime)
        self.pub_sense = bus.publisher(keys.sense(run_id))
        self.send_sense = bus.message_publisher(keys.sense(run_id), encode)
        self._last_sense = None
        self.pub_frame = None
        if on_frame is None:  # publish every frame at once (world/process.py may batch them)
            self.pub_frame = bus.publisher(keys.frame(run_id))
            send_frames = bus.message_publisher(keys.frame(run_id), encode)
            on_frame = lambda f: send_frames(Frames.join([f]))  # noqa: E731
        self.on_frame = on_frame
        self.on_wire_error = on_wire_error
        # Lockstep over a network: the world runs at most `window` ticks ahead of the frames
        # each consumer has taken (swarm.wire.protocol.FRAME_WINDOW_BYTES: so a consumer that
        # falls behind holds the run back, and no frame is ever lost).
        self._ack_keys = {} if realtime else {keys.ack(run_id, r): r for r in frame_consumers}
        self.acked = {r: 0 for r in self._ack_keys.values()}
        self.window = frame_window(scenario.n)
        self._frame_limit = self.window if self.acked else scenario.ticks  # first tick held
        self.inbox = bus.inbox([keys.cmd(run_id, "*"), *self._ack_keys])
        self._cmd_keys = {keys.cmd(run_id, i): i for i in range(1, scenario.n + 1)}
        # Wall clock for the loss grace (None: apply a loss at once). Presence and data travel
        # apart, so an agent that sent its last command and left can be seen leaving first.
        self.members = Membership(scenario, self.world, bus, run_id, clock, self.pub_sense,
                                  on_wire_error)
        self.k = 0
        #: realtime: the run clock, to time each command's arrival (LinkStats.arrived)
        self.now: Callable[[], float] | None = None
        #: agents whose law gave a command that is not finite (their Control 'diverged')
        self.diverged_agents: list[dict] = []
        self._sensed = -1
        # Whether progress() may have something to do: False after it ran, until a command for
        # the link ready() found missing arrives, or anything else happens (see handle())
        self._stale = True

    @property
    def done(self) -> bool:
        return self.k >= self.s.ticks

    def resend(self) -> None:
        """Lockstep, waited network.resend_after for commands: send the last measurements
        again (swarm.runtime.drive.lockstep; an agent takes a copy for nothing)."""
        if self._last_sense is not None:
            self.send_sense(self._last_sense)

    def handle(self, key: str, payload: Payload) -> None:
        if key in self._ack_keys:
            return self._ack(key, payload)
        try:
            msg = receive(payload, COMMANDS)
            if self._cmd_keys.get(key) != msg.agent:  # agent i commands on its own key only
                raise WireError("wrong_sender", f"command for agent {msg.agent} on {key}")
            if type(msg) is Command:
                if len(msg.u) != 3:
                    raise WireError("malformed", f"cmd.u: expected 3 values, got {len(msg.u)}")
                cmds = [msg]
            else:
                cmds = msg.split(self.s.period)
            for cmd in cmds:
                check_window(cmd.seq, cmd.tick, self.s.period, self.k, self.s.horizon,
                             self.s.last_seq, self.world.realtime)
        except WireError as err:
            if err.kind == "unexpected_type":
                try:
                    if self.members.rejoin_request(key, payload, self.k) \
                            or self._agent_diverged(key, payload):
                        self._stale = True
                        return
                except WireError as bad:
                    err = bad
            if self.on_wire_error is None:
                raise
            self.on_wire_error(err)
            return
        if self.members.rejoining and self.members.commanded(msg.agent, msg.seq, self.k):
            self._stale = True
        for cmd in cmds:
            self.world.push_command(cmd)
            if self.now is not None:  # realtime: how the real transport brought it
                self.world.commands[cmd.agent - 1].stats.arrived(
                    cmd.seq, self.now() - cmd.t, self.s.period * self.s.dt)
            # Only a command on the link ready() found missing at this tick can complete it.
            if self.world.may_complete(self.k, cmd.agent - 1):
                self._stale = True

    def _agent_diverged(self, key: str, payload: Payload) -> bool:
        """An agent's law gave a command that is not finite: its Control 'diverged' on its
        command key, in order after its last command. True if the payload was one."""
        ctl = control_of(payload, "diverged")
        if ctl is None:
            return False
        rec = check_diverged(parse(ctl.info, "diverged"))
        if self._cmd_keys.get(key) != rec["agent"]:
            raise WireError("wrong_sender", f"divergence of agent {rec['agent']} on {key}")
        period, realtime = self.s.period, self.world.realtime
        if rec["tick"] % period and not realtime:  # (realtime: the tick the law ran at)
            raise WireError("malformed", f"diverged.tick {rec['tick']}: not a control tick")
        check_window(rec["tick"] // period, rec["tick"], period, self.k, self.s.horizon,
                     self.s.last_seq, realtime)
        self.diverged_agents.append(rec)
        return True

    def _ack(self, key: str, payload: bytes) -> None:
        try:
            tick = ack_tick(payload, self.s.ticks)
        except WireError as err:
            if self.on_wire_error is None:
                raise
            self.on_wire_error(err)
            return
        role = self._ack_keys[key]
        if tick > self.acked[role]:
            self.acked[role] = tick
            self._frame_limit = min(self.acked.values()) + self.window
            self._stale = True

    def state_at(self, tick: int) -> list | None:
        """The agents' positions at ``tick`` as a list (N x 3) if the world holds that state
        now: stopped there in lockstep, where an agent's law diverged (progress()). Those
        of realtime's ticks are the frames'."""
        if self.world.realtime or self.k != tick or not all_finite(self.world.p):
            return None
        return self.world.p.tolist()

    def end_if_diverged(self, k: int) -> None:
        """Raise Diverged at tick k if an agent's law gave a command that is not finite at k
        or before: the run ends there, once every tick before it is stepped (their commands
        were sent before the divergence), so that the state at that tick, the one the law
        was given, is judged too and each engine records the same ticks (Recorder.finish). A
        realtime world behind the run clock learns of it early, and steps on to it too."""
        if self.diverged_agents:
            end = first_divergence(self.diverged_agents)
            if k >= end["tick"]:
                raise Diverged(**end)

    def behind(self) -> str:
        """The frame consumers the world waits for, if any: 'recorder (taken to tick 384)'."""
        if not self.acked:
            return ""
        slow = min(self.acked.values())
        if self.k < self._frame_limit:
            return ""
        return ", ".join(f"{r} (frames taken to tick {t})" for r, t in self.acked.items()
                         if t == slow)

    def presence(self, key: str, what: str) -> None:
        """An agent's liveliness token came or went: see world.membership."""
        self._stale = True
        self.members.presence(key, what, self.k)

    def check_suspects(self) -> None:
        self.members.check(self.k)

    def progress(self) -> bool:
        """Advance every tick the held commands allow; True if anything happened."""
        members = self.members
        if not (self._stale or members.suspects or members.down):  # (watching, no call)
            return False  # nothing arrived that could complete this tick (see handle())
        self._stale = False
        if members.suspects or members.down:
            members.check(self.k)
        moved = False
        senses: list[SenseAll] = []  # sent together when the world must wait (or is done)
        # The newest frame goes out after the measurements: the agents, whom the next tick
        # waits for, get theirs first, and the frame's bookkeeping overlaps their work.
        frame = None
        try:
            while self.k < self.s.ticks:
                k = self.k
                self.end_if_diverged(k)
                if k >= self._frame_limit:
                    return moved  # a consumer is behind: its ack moves the run on
                if self._sensed < k and k % self.s.period == 0:
                    sense = self.world.sense(k)
                    members.remember(sense)
                    senses.append(sense)
                    self._sensed = k
                    moved = True
                if not self.world.ready(k):
                    return moved
                if frame is not None:
                    self.on_frame(frame)
                frame = self.world.step(k)
                self.k += 1
                moved = True
                if self.world.diverged is not None:
                    raise self.world.diverged  # (frame k is finite: it goes out below)
            return moved
        finally:
            if senses:
                self._last_sense = senses[0] if len(senses) == 1 else SenseBatch.join(senses)
                self.send_sense(self._last_sense)
            if frame is not None:
                self.on_frame(frame)
