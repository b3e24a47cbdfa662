"""The supervisor's run of its children, once they are spawned: the wiring handshake, the
watch until the run ends (restarts and the agent-loss policy), and the stop that reaps them."""

from __future__ import annotations

import signal
import subprocess
import time
from typing import Any, Callable

from swarm import law as user_law
from swarm.engines.processes.children import (Child, Events, check_exits, describe, drain,
                                              reap, slow_law)
from swarm.engines.processes.hosts import ids_text
from swarm.runtime.node import PROBE_PERIOD
from swarm.wire.codec import encode
from swarm.wire.messages import Control, WireError

#: s a child has to exit after the stop message (or after the last child that exited or
#: reported its end, so that many children leaving a slow machine are not cut short), then
#: SIGTERM, then SIGKILL
GRACE = 3.0
#: s without a process newly wired after which wiring failed (a start that is only slow, a
#: large swarm or a loaded machine, goes on)
WIRE_TIMEOUT = 60.0


class Failure(Exception):
    """The run cannot go on (its message says why): a child that failed or died before the
    start, or wiring that stopped making progress."""


def wire(children: list[Child], reports: Any, ctl: Any, events: Events,
         errors: Callable[[WireError], None], digest: str,
         check: Callable[[], None] = lambda: None) -> None:
    """Probe the control key until every child reported wired; fails once WIRE_TIMEOUT s
    pass with no child newly wired. ``check`` raises to end it (an interrupt). The probe
    carries the run's config ``digest``: a process of another config refuses itself before
    it reports wired (swarm.runtime.node.Node.wire)."""
    probe = encode(Control("probe", f"supervisor/0 {digest}"))
    began = time.monotonic()
    deadline = began + WIRE_TIMEOUT
    wired = 0
    while not all(c.wired for c in children):
        check()
        ctl(probe)
        drain(children, reports, events, PROBE_PERIOD, errors, PROBE_PERIOD)
        dead = check_exits(children, events)
        if dead:
            raise Failure(describe(dead[0]) + " before the run started")
        now = time.monotonic()
        if sum(c.wired for c in children) > wired:
            wired = sum(c.wired for c in children)
            deadline = now + WIRE_TIMEOUT
        elif now > deadline:
            raise Failure(f"processes not wired after {now - began:.0f} s (none newly in the "
                           f"last {WIRE_TIMEOUT:g} s): {_unwired(children)}")


def _unwired(children: list[Child]) -> str:
    """The children not wired, named; those started by hand first when the others spawned
    here wait with them (the world waits for every agent: it is not what is missing); then
    what the first few said they wait for (their 'wiring' reports)."""
    late = [c for c in children if not c.wired]
    by_hand = [c for c in late if c.proc is None and not c.waits_for]  # (none heard of)
    spawned = [c for c in late if c not in by_hand]
    said = "".join(f"; {c.name} {c.waits_for}" for c in [c for c in late if c.waits_for][:3])
    if not (by_hand and spawned):
        return names(late) + said
    return (f"{names(by_hand)}, to be started by hand (--external), never joined; "
            f"{names(spawned)} waited for them{said}")


def names(children: list[Child]) -> str:
    """'world, monitor, agents 3-40,52': the children named, agents as ranges (a failure
    among 1,000 agents reads in one line)."""
    others = [c.name for c in children if c.role != "agent"]
    agents = sorted({c.ident for c in children if c.role == "agent"})
    if len(agents) == 1:
        others.append(f"agent {agents[0]}")
    elif agents:
        others.append(f"agents {ids_text(tuple(agents))}")
    return ", ".join(others)


def watch(children: list[Child], reports: Any, events: Events, run: dict,
          errors: Callable[[WireError], None], respawn: Callable[[Child], None] | None = None,
          check: Callable[[], None] = lambda: None) -> str:
    """Until the world, monitor and recorder are done (and in lockstep every agent). Returns
    why the run failed ('' if it did not): a child failed or died first, or a user's law
    passed swarm.law's call limit (the reason is printed), so that the caller still collects
    what the children measured before it stops them. A dead
    agent is restarted (run.restart = 'on-failure', at most run.max_restarts times, after
    run.restart_backoff doubled at each restart); beyond that, with run.on_agent_loss = hold
    or zero, it is reported and the run goes on (the world applies the policy). ``check``
    raises to end it (an interrupt)."""
    restart = run["restart"] == "on-failure" and respawn is not None
    needed = [c for c in children if c.role != "agent" or run["mode"] == "lockstep"]
    tolerated: set[str] = set()
    due: dict[str, float] = {}  # agents waiting for their restart -> when
    world = next(c for c in children if c.role == "world")
    world_done_at: float | None = None
    limit = user_law.call_limit()
    while not all(c.done is not None for c in needed):
        check()
        drain(children, reports, events, 0.05, errors)
        now = time.monotonic()
        if world.done is not None and world_done_at is None:
            world_done_at = now
        late = _late(needed, world_done_at, now, run["end_timeout"]) or \
            slow_law(children, limit)
        if late:
            events.say(f"error: {late}; ending the run")
            events("timeout", message=late)
            return late
        _restart_due(children, due, events, respawn)
        dead = []
        for c in check_exits(children, events) + [c for c in children if c.error]:
            if c not in dead and c.name not in tolerated and c.name not in due:
                dead.append(c)
        # an agent's failure first: the world's loss of that agent follows from it
        dead.sort(key=lambda c: not (c.role == "agent" and c.error))
        why = _agent_policy(dead, run, restart, needed, tolerated, due, events) or \
            (describe(dead[0]) if dead else "")
        if why:
            events.say(f"error: {why}; ending the run")
            return why
    return ""


def _restart_due(children: list[Child], due: dict[str, float], events: Events,
                 respawn: Callable[[Child], None] | None) -> None:
    """Start again each agent whose restart is due (``due``: name -> when), as new."""
    for c in children:
        if c.name in due and time.monotonic() >= due[c.name]:
            del due[c.name]
            reap(c, events)
            c.exited = c.error = c.done = c.silent_since = None
            c.wired = False
            respawn(c)


def _agent_policy(dead: list[Child], run: dict, restart: bool, needed: list[Child],
                  tolerated: set[str], due: dict[str, float], events: Events) -> str:
    """The restart and agent-loss policy for the agents in ``dead``: one to be restarted gets
    its time in ``due``, one the run goes on without (run.on_agent_loss = hold or zero) is
    ``tolerated`` and no longer ``needed``; both leave ``dead``. Returns why the run ends when
    an agent's restarts are used up ('' otherwise)."""
    on_agent_loss = run["on_agent_loss"]
    for c in list(dead):
        if c.role != "agent":
            continue
        if restart and c.proc is not None and c.restarts < run["max_restarts"]:
            c.restarts += 1
            delay = run["restart_backoff"] * 2 ** (c.restarts - 1)
            due[c.name] = time.monotonic() + delay
            dead.remove(c)
            events.say(f"warning: {describe(c)}; restarting it in {delay:g} s (restart "
                       f"{c.restarts} of {run['max_restarts']})")
            events("restarting", role=c.role, id=c.ident, attempt=c.restarts,
                   backoff_s=delay, cause=describe(c))
        elif on_agent_loss != "abort" and (not c.error or restart):
            tolerated.add(c.name)
            dead.remove(c)
            if c in needed:
                needed.remove(c)
            spent = (f" (run.max_restarts = {run['max_restarts']} restarts used)"
                     if restart else "")
            events.say(f"warning: {describe(c)}{spent}; the world applies run.on_agent_loss "
                       f"= {on_agent_loss!r}")
            events("policy", role=c.role, id=c.ident, on_agent_loss=on_agent_loss)
        elif restart:
            return (f"{describe(c)}, and its run.max_restarts = {run['max_restarts']} "
                    f"restarts are used")
    return ""


def _late(needed: list[Child], world_done_at: float | None, now: float,
          end_timeout: float) -> str:
    """Why the run can no longer end by itself ('' while it still can): the world is done but
    a process the run needs has not reported its end within run.end_timeout s. A process
    that is still running but will never finish (a lost frame, a hang) then ends the run with
    an error naming it, instead of holding the supervisor forever."""
    if world_done_at is None or now - world_done_at <= end_timeout:
        return ""
    late = [c.name for c in needed if c.done is None]
    return (f"no end-of-run report from {', '.join(late)} within run.end_timeout = "
            f"{end_timeout:g} s of the world's" if late else "")


def stop(children: list[Child], ctl: Any, reports: Any, events: Events,
         errors: Callable[[WireError], None], hurry: Callable[[], bool] = lambda: False,
         why: str = "end of run", await_reports: bool = False) -> None:
    """Stop message (saying ``why``), grace period (GRACE s from the stop or from the last
    child that exited or reported its end; cut short once ``hurry()``), SIGTERM, SIGKILL;
    returns when every child is reaped, with the reports they sent on their way out. With
    ``await_reports`` (a run that ended as planned), a child that exited with code 0 and
    whose report has not come is waited for within the grace period too (a child the stop
    cut short exits 0 with no report: an interrupted or failed run does not wait for it)."""
    try:
        ctl(encode(Control("stop", why)))
    except Exception:
        pass
    deadline = time.monotonic() + GRACE

    def progress() -> tuple[int, int]:  # (children left, children that reported their end)
        return sum(c.running() for c in children), sum(c.done is not None for c in children)

    def awaited() -> bool:  # one left cleanly and its report is not here: it may be on its
        return any(c.proc is not None and c.proc.poll() == 0 and c.done is None  # way (a
                   for c in children)  # lossy link resends it after the process is gone)

    (running, reported) = progress()
    while (running or (await_reports and awaited())) and time.monotonic() < deadline \
            and not hurry():
        drain(children, reports, events, 0.05, errors, 0.05)
        (left, done) = progress()
        if left < running or done > reported:
            running, reported, deadline = left, done, time.monotonic() + GRACE
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = [c for c in children if c.running()]
        for c in alive:
            events("signal", role=c.role, id=c.ident, pid=c.pid, signal=sig.name)
            c.proc.send_signal(sig)
        for c in alive:
            try:
                c.proc.wait(timeout=GRACE)
            except subprocess.TimeoutExpired:
                pass
    drain(children, reports, events, 0.05, errors, GRACE)  # what a SIGTERM had them report
    check_exits(children, events)
