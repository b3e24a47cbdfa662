"""An agent process of ``swarm up``: one robot's controller on a Zenoh session."""

from __future__ import annotations

import os
import time

from agents.agent import AgentRole
from swarm import law as user_law
from swarm.runtime import drive
from swarm.runtime.group import Group, GroupBus
from swarm.runtime.node import PROBE_PERIOD, Node, Stop, is_probe
from swarm.runtime.process import STALL_TIMEOUT, WIRE_TIMEOUT, Context, Hosting
from swarm.wire import keys
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Control, Resume, WireError
from swarm.wire.protocol import HISTORY


class AgentHosting(Hosting):
    """The agents of a process (``--id``: one; ``--ids``: a host of several, each still its
    own participant: keys, presence, reports, links), until the run's last control tick
    (lockstep) or until stopped (realtime). Its role is a swarm.runtime.group.Group of their
    AgentRoles, on one session. ``args.rejoin``: this is a restart of an agent that died (one
    agent); the run's start information (the supervisor's start message)."""

    role = "agent"

    def open(self, ctx: Context):
        n, run_id = ctx.scenario.n, ctx.args.run_id
        ids = ctx.args.agent_ids
        for agent_id in ids:
            if not 1 <= agent_id <= n:
                raise ValueError(f"--id {agent_id}: expected an agent id in 1..{n}")
        spec = ctx.cfg["controller"]["law"]
        gbus = GroupBus(ctx.bus)
        ctx.members = [Node(ctx.bus, run_id, "agent", i, ctx.cfg, lead=ctx.node)
                       for i in ids[1:]]
        roles, publish, expect = [], {}, set()
        for node, agent_id in zip([ctx.node, *ctx.members], ids):
            # a user's law runs here; the supervisor reads where it is from its mark
            law = (user_law.Direct(spec, agent_id, os.environ.get(user_law.MARK_ENV))
                   if spec != user_law.BUILTIN and agent_id > 1 else None)
            if ctx.realtime:  # a command a link cannot take now is dropped, never waited for
                ctx.bus.drop_when_congested([keys.cmd(run_id, agent_id),
                                             keys.peer(run_id, agent_id)])
            role = AgentRole(ctx.scenario, agent_id - 1, gbus, run_id,
                             on_wire_error=node.wire_errors, realtime=ctx.realtime, law=law)
            # the probes wait for room: a host's, put back to back, must not be dropped
            publish[keys.cmd(run_id, agent_id)] = ctx.bus.publisher(keys.cmd(run_id, agent_id),
                                                                 block=True)
            if role.pub_peer is not None:
                publish[keys.peer(run_id, agent_id)] = ctx.bus.publisher(
                    keys.peer(run_id, agent_id), block=True)
            expect |= {role.sense_key} | ({role.peer_key} if role.peer_key else set())
            if role.parent_alive_key:
                gbus.watch(role.parent_alive_key, role.inbox)
            roles.append(role)
        return Group(gbus, roles, stay=ctx.realtime), publish, expect, set()

    def start(self, ctx: Context, group: Group, publish: dict, expect: set[str],
              alive: set[str]) -> None:
        node = ctx.node
        if ctx.args.rejoin is None:
            early = node.wire(group.inbox, publish, expect, WIRE_TIMEOUT, alive=alive,
                              members=ctx.members)
            if ctx.realtime:  # the window is where the run is by now, not its tick 0: a
                for role in _clocked(node, group):  # start that came late (over a lossy
                    _window_at(role, role.now())  # link) meets the run under way
            drive.handle_items(group, early)
            return
        node.accept_start(ctx.args.rejoin)  # checked like a start message
        resume_inbox = ctx.bus.inbox([keys.resume(ctx.args.run_id, ctx.args.ident)])
        role = group.roles[0]
        resume, early = _rejoin(node, role, group.inbox, resume_inbox, WIRE_TIMEOUT)
        role.resume(resume)
        if ctx.realtime:
            _clocked(node, group)
        drive.handle_items(group, early)
        node.report("rejoined", {"first_seq": resume.first, "world_tick": resume.tick,
                                 "measurements_resent": resume.count})

    def run(self, ctx: Context, group: Group) -> dict:
        node, roles = ctx.node, group.roles
        if ctx.realtime:
            try:
                _realtime(node, group, drive.RunClock(node.start_info["t0"]))
            except Stop:
                pass  # the normal end of a realtime agent: the world is done
        else:
            drive.lockstep(node, group, STALL_TIMEOUT, lambda: _waiting(roles),
                           ctx.cfg["network"]["resend_after"])
        stats = group.stats()
        for member, mine in zip(ctx.members, stats[1:]):
            mine["wire_errors"] = member.wire_errors.counts
            member.report("done", mine)
        return stats[0]

    def linger(self, ctx: Context, group: Group) -> None:
        """Stay until the stop: in lockstep the world may not have the last commands yet
        (drive.linger; a realtime run ended at the stop already)."""
        drive.linger(ctx.node, group)


def _waiting(roles: list[AgentRole]) -> str:
    """What the first agent that is not done waits for, at which tick."""
    role = next((r for r in roles if not r.done), roles[0])
    who = f"agent {role.agent.id}'s " if len(roles) > 1 else ""
    return f"{who}{role.agent.waiting_for(role.k)} at tick {role.k}"


HOSTING = AgentHosting()


def _rejoin(node: Node, role: AgentRole, inbox, resume_inbox, timeout: float
            ) -> tuple[Resume, list]:
    """Ask the world to take this restarted agent back: repeat a 'rejoin' request on the
    command key (a retransmit timer, as in the wiring handshake) until the world's Resume has
    arrived and something was heard on the measurement key (so both routes exist). Returns
    the Resume and the data items that arrived meanwhile in ``inbox`` (the role's)."""
    request = encode(Control("rejoin", f"agent/{role.agent.id}"))
    resume: Resume | None = None
    heard = False
    early: list = []
    deadline = time.monotonic() + timeout
    next_request = 0.0
    while resume is None or not heard:
        now = time.monotonic()
        if now > deadline:
            missing = "no answer from the world" if resume is None else "no measurements"
            raise TimeoutError(f"rejoin: {missing} after {timeout:g} s")
        if now >= next_request:
            role.pub_cmd(request)
            next_request = now + PROBE_PERIOD
        item = inbox.get(timeout=PROBE_PERIOD / 2)
        while item is not None:
            key, payload = item
            if key == role.sense_key and isinstance(payload, bytes):
                heard = True
                if not is_probe(payload):  # the world probes this key when it answers
                    early.append(item)
            elif isinstance(payload, bytes) or key == role.parent_alive_key:
                early.append(item)
            item = inbox.get_nowait()
        while (got := resume_inbox.get_nowait()) is not None:
            try:
                resume = checked_resume(got[1], role.agent.id, role.s.ticks, role.s.period,
                                        role.agent.realtime)
            except WireError as err:
                node.wire_errors(err)
        node.poll_control()
    return resume, early


def checked_resume(payload: bytes, agent_id: int, ticks: int, period: int, realtime: bool
                   ) -> Resume:
    """The world's answer to agent ``agent_id``'s rejoin request, checked against what the
    world can say (world.membership.Membership.rejoin_request): for this agent, at a tick of the
    run, and unless it is a refusal, the first command seq the world needs (-1 in realtime)
    and at most HISTORY measurements it had sent by then, whose sizes add up. Raises
    WireError."""
    msg = decode(payload, Resume)
    if msg.agent != agent_id:
        raise WireError("wrong_sender", f"resume for agent {msg.agent} on agent {agent_id}'s "
                                        f"key")
    if not 0 <= msg.tick <= ticks:
        raise WireError("malformed", f"resume: tick {msg.tick} outside the run")
    if msg.refused:
        return msg  # the world will not take it back: the agent ends with its reason
    last = (ticks - 1) // period
    if realtime:
        if msg.first != -1 or msg.count:
            raise WireError("malformed", "resume: realtime resumes from the present")
        return msg
    if not 0 <= msg.first <= last + 1:
        raise WireError("malformed", f"resume: first command seq {msg.first} outside the run")
    if not 0 <= msg.count <= HISTORY or msg.from_seq < 0 or \
            msg.from_seq + msg.count - 1 > msg.tick // period:
        raise WireError("malformed", f"resume: measurements {msg.from_seq} .. "
                                     f"{msg.from_seq + msg.count - 1} do not fit")
    msg.senses(period)  # raises WireError unless the sizes add up
    return msg


def _clocked(node: Node, group: Group) -> list[AgentRole]:
    """Realtime: give each agent the run clock, from the start's epoch, before anything that
    came is handled: each message's arrival is timed by it (LinkStats.arrived)."""
    clock = drive.RunClock(node.start_info["t0"])
    for role in group.roles:
        role.now = clock.now
    return group.roles


def _window_at(role: AgentRole, now: float) -> None:
    """Realtime: the receive window's reference, the tick of run time ``now`` [s]."""
    role.k = int(now / role.s.dt)


def _realtime(node: Node, group: Group, clock: drive.RunClock) -> None:
    """Answer each agent's measurement as soon as it is usable (arrived and its emulated
    delay elapsed), until the stop message (the world may run late: an agent never leaves
    first)."""
    roles = group.roles
    while True:
        now = clock.now()
        target = now + 0.05
        for role in roles:
            _window_at(role, now)
            due = role.agent.sense.next_due() if role.diverged is None else None
            if due is not None:
                target = min(target, due)
        clock.wait_until(node, group, target, wake_on_message=True)
        for role in roles:
            role.act_realtime(clock.now())
