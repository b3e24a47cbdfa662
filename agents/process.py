"""An agent process of ``swarm up``: one robot's controller on a Zenoh session."""

from __future__ import annotations

import os
import time

from agents.agent import AgentRole
from swarm import law as user_law
from swarm.errors import Diverged
from swarm.runtime import drive
from swarm.runtime.node import PROBE_PERIOD, Node, Stop, is_probe
from swarm.runtime.process import STALL_TIMEOUT, WIRE_TIMEOUT, Context, Hosting
from swarm.wire import keys
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Control, Resume, WireError
from swarm.wire.protocol import HISTORY


class AgentHosting(Hosting):
    """One agent in a process of its own: until the run's last control tick (lockstep) or
    until stopped (realtime). ``args.rejoin``: this is a restart of an agent that died; the
    run's start information (the supervisor's start message)."""

    role = "agent"

    def open(self, ctx: Context):
        n, agent_id, run_id = ctx.scenario.n, ctx.args.ident, ctx.args.run_id
        if not 1 <= agent_id <= n:
            raise ValueError(f"--id {agent_id}: expected an agent id in 1..{n}")
        spec = ctx.cfg["controller"]["law"]
        # a user's law runs here; the supervisor reads where it is from its mark
        law = (user_law.Direct(spec, os.environ.get(user_law.MARK_ENV))
               if spec != user_law.BUILTIN and agent_id > 1 else None)
        if ctx.realtime:  # a command a link cannot take now is dropped, never waited for
            ctx.bus.drop_when_congested([keys.cmd(run_id, agent_id), keys.peer(run_id, agent_id)])
        role = AgentRole(ctx.scenario, agent_id - 1, ctx.bus, run_id,
                         on_wire_error=ctx.node.wire_errors, realtime=ctx.realtime, law=law)
        publish = {keys.cmd(run_id, agent_id): role.pub_cmd}
        if role.pub_peer is not None:
            publish[keys.peer(run_id, agent_id)] = role.pub_peer
        expect = {role.sense_key} | ({role.peer_key} if role.peer_key else set())
        if role.parent_alive_key:
            ctx.bus.watch(role.parent_alive_key, role.inbox)
        return role, publish, expect, set()

    def start(self, ctx: Context, role: AgentRole, publish: dict, expect: set[str],
              alive: set[str]) -> None:
        if ctx.args.rejoin is None:
            return super().start(ctx, role, publish, expect, alive)
        node = ctx.node
        node.accept_start(ctx.args.rejoin)  # checked like a start message
        resume_inbox = ctx.bus.inbox([keys.resume(ctx.args.run_id, ctx.args.ident)])
        resume, early = _rejoin(node, role, resume_inbox, WIRE_TIMEOUT)
        role.resume(resume)
        drive.handle_items(role, early)
        node.report("rejoined", {"first_seq": resume.first, "world_tick": resume.tick,
                                 "measurements_resent": resume.count})

    def run(self, ctx: Context, role: AgentRole) -> dict:
        a, node = role.agent, ctx.node
        if ctx.realtime:
            clock = drive.RunClock(node.start_info["t0"])
            role.now = clock.now
            try:
                _realtime(node, role, clock)
            except Stop:
                pass  # the normal end of a realtime agent: the world is done
        else:
            drive.lockstep(node, role, STALL_TIMEOUT,
                           lambda: f"{a.waiting_for(role.k)} at tick {role.k}")
        return role.stats()


HOSTING = AgentHosting()


def _rejoin(node: Node, role: AgentRole, resume_inbox, timeout: float
            ) -> tuple[Resume, list]:
    """Ask the world to take this restarted agent back: repeat a 'rejoin' request on the
    command key (a retransmit timer, as in the wiring handshake) until the world's Resume has
    arrived and something was heard on the measurement key (so both routes exist). Returns
    the Resume and the data items that arrived meanwhile."""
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
        item = role.inbox.get(timeout=PROBE_PERIOD / 2)
        while item is not None:
            key, payload = item
            if key == role.sense_key and isinstance(payload, bytes):
                heard = True
                if not is_probe(payload):  # the world probes this key when it answers
                    early.append(item)
            elif isinstance(payload, bytes) or key == role.parent_alive_key:
                early.append(item)
            item = role.inbox.get_nowait()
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


def _realtime(node: Node, role: AgentRole, clock: drive.RunClock) -> None:
    """Answer each measurement as soon as it is usable (arrived and its emulated delay
    elapsed), until the stop message (the world may run late: an agent never leaves first)."""
    a = role.agent
    while True:
        role.k = int(clock.now() / role.s.dt)  # the receive window's reference
        due = a.sense.next_due()
        now = clock.now()
        target = min(due if due is not None else now + 0.05, now + 0.05)
        clock.wait_until(node, role, target, wake_on_message=True)
        if role.diverged is not None:
            continue  # it acts no more; it stays until the stop, as every realtime agent
        try:
            out = a.act_realtime(clock.now())
        except Diverged as exc:
            role.diverge(exc)
            continue
        if out is not None:
            cmd, peer = out
            role.send_cmd(cmd)
            if peer is not None and role.send_peer is not None:
                role.send_peer(peer)
