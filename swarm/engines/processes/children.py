"""The supervisor's bookkeeping of the run's processes: each child (spawned or started by
hand) and what is known of it, events.jsonl, and the reading of the children's reports,
presence and exits."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from swarm import law as user_law
from swarm import strict_json
from swarm.engines.processes import forks
from swarm.files import claim
from swarm.runtime.node import memory_mb
from swarm.wire.bodies import report_body
from swarm.wire.codec import decode
from swarm.wire.messages import Report, WireError

#: s a vanished hand-started process, or a child that exited with code 0, has to show its
#: done report; and a child that exited with code 1 (a child's code after it reported an
#: error) its error report
LOST_GRACE = 2.0


@dataclass
class Child:
    """A process of the run: spawned here (proc) or started by hand elsewhere (proc None)."""

    role: str
    ident: int
    proc: subprocess.Popen | None
    wired: bool = False
    done: dict | None = None
    error: dict | None = None
    exited: int | None = None
    lost: bool = False  # its liveliness token vanished before it reported done
    lost_at: float = 0.0
    silent_since: float | None = None  # exited with code 0 and no done report yet (when)
    restarts: int = 0
    waits_for: str = ""  # not wired yet: what it said it waits for (its 'wiring' report)
    #: started by hand with another config and refused before the start: its token's going
    #: is still to come, and no loss (another may join in its place)
    refused: bool = False
    mark: user_law.Mark | None = None  # an agent with a user's law: where its law is
    law: str = ""  # that law (controller.law)

    @property
    def name(self) -> str:
        return f"{self.role} {self.ident}" if self.role == "agent" else self.role

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class Events:
    """events.jsonl: what happened to the run's processes, with run and wall time."""

    path: Path
    t0: float = field(default_factory=time.monotonic)
    #: where the run's lines to its user go as they happen (errors, warnings): stderr unless
    #: the caller takes them (RunOptions.say)
    say: Callable[[str], None] = field(default=lambda line: print(line, file=sys.stderr,
                                                                  flush=True))

    def __post_init__(self) -> None:
        claim(self.path)

    def __call__(self, event: str, **info: Any) -> None:
        rec = {"event": event, "wall_time": time.time(),
               "since_start_s": round(time.monotonic() - self.t0, 4), **info}
        with open(self.path, "a") as f:
            f.write(strict_json.dumps(rec) + "\n")


def rss_mb(pid: int) -> float | None:
    """The resident memory of process ``pid`` in MB (None if it is gone), from /proc."""
    return memory_mb(pid).get("rss_mb")


#: A role computes on 3-vectors and small matrices, where a BLAS thread pool only costs: each
#: process would start one thread per core at numpy's import (`import numpy` took 0.26 s of
#: CPU with them, 0.18 s without, on 2 cores) and keep them. A value the user set is kept.
ROLE_THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


#: SWARM_SPAWN=exec: every child a fresh interpreter, as a child in a namespace always is
#: (the one switch of spawn(); the default, fork, forks them from swarm.engines.processes.forks)
SPAWN_ENV = "SWARM_SPAWN"


def spawn(role: str, args: list[str], env_extra: dict[str, str] | None = None,
          enter: list[str] = ()) -> subprocess.Popen | forks.Forked:
    """A role process: forked from the fork server, which imported the role modules once
    (swarm.engines.processes.forks; 256 agents started in 9.5-12.8 s, not 94.5 s), or a fresh
    interpreter; never a fork of this process, which holds a Zenoh session. It learns its
    parent's pid so that it can tell, from its first instruction on, if that is gone.
    ``enter``: a prefix that execs it in a network namespace of the run (nsenter: the
    interpreter is still our child)."""
    env = {**ROLE_THREADS, **os.environ, "PYTHONUNBUFFERED": "1",
           "SWARM_SUPERVISOR_PID": str(os.getpid()), **(env_extra or {})}
    if not enter and os.environ.get(SPAWN_ENV, "fork") != "exec":
        return forks.fork(role, args, env)
    return subprocess.Popen([*enter, sys.executable, "-m", "swarm.engines.processes.child", role,
                             *args], env=env, stdin=subprocess.DEVNULL)


def mark_env(mark: user_law.Mark | None) -> dict[str, str] | None:
    """The environment that gives an agent process its mark."""
    return {user_law.MARK_ENV: str(mark.path)} if mark is not None else None


def _law_ended(c: Child) -> bool:
    """Whether a child that exited was inside its user's law (its mark says so): then its law
    ended the process (os._exit, a crash, a signal), and that is its error."""
    where = c.mark.read() if c.mark is not None and c.error is None else None
    if where is None:
        return False
    c.mark.leave()
    tick, _ = where
    line = user_law.process_ended(c.exited).line(c.ident, tick, c.law)
    c.error = {"role": c.role, "id": c.ident, "type": "RunFailure", "message": line,
               "traceback": ""}
    return True


def slow_law(children: list[Child], limit: float) -> str:
    """The failure line of a user's law whose call has lasted more than ``limit`` s, or ''."""
    for c in children:
        where = c.mark.read() if c.mark is not None and c.running() else None
        if where is not None and where[1] > limit:
            return user_law.LawError(f"did not return within {limit:g} s").line(
                c.ident, where[0], c.law)
    return ""


def check_exits(children: list[Child], events: Events) -> list[Child]:
    """Children that died or vanished before reporting done (exit codes are recorded)."""
    dead = []
    now = time.monotonic()
    for c in children:
        if c.proc is not None and c.exited is None and c.proc.poll() is not None:
            c.exited = c.proc.returncode
            events("exited", role=c.role, id=c.ident, pid=c.pid, code=c.exited)
            if _law_ended(c):
                events("error", role=c.role, id=c.ident, type=c.error["type"],
                       message=c.error["message"])
                dead.append(c)
            elif c.exited == 1 and c.error is None:
                c.silent_since = now  # a child that failed reports why: it may be on its way
            elif c.exited != 0:
                dead.append(c)
            elif c.done is None:
                c.silent_since = now  # its done report may still be on its way
        elif c.proc is not None and c.silent_since is not None:
            # A child's report and its exit travel apart (the report through Zenoh, the exit
            # through waitpid): a clean exit whose report does not follow within the grace
            # period is a child that ended without reporting; a failed one (code 1) whose
            # error report does not follow is a failure of unknown cause.
            if c.error is not None or (c.exited != 0 and now - c.silent_since > LOST_GRACE):
                c.silent_since = None
                dead.append(c)
            elif c.done is not None:
                c.silent_since = None
            elif now - c.silent_since > LOST_GRACE:
                c.silent_since = None
                dead.append(c)
        elif c.proc is None and c.lost and c.done is None and c.exited is None:
            # Presence and reports travel apart: a process that reported done and left may be
            # seen leaving first. Only a silence past the grace period is a loss.
            if time.monotonic() - c.lost_at > LOST_GRACE:
                c.exited = -1
                events("lost", role=c.role, id=c.ident)
                dead.append(c)
    return dead


def describe(c: Child) -> str:
    if c.error and c.error.get("type") == "RunFailure":  # one line that names what failed
        return str(c.error.get("message"))
    if c.error:
        return f"{c.name} failed: {c.error.get('type')}: {c.error.get('message')}"
    if c.proc is None:
        return f"{c.name} (started by hand) vanished without reporting the end of its run"
    if c.exited is not None and c.exited < 0:
        return f"{c.name} (pid {c.pid}) was killed by {signal.Signals(-c.exited).name}"
    if c.exited == 0 and c.done is None:
        return (f"{c.name} (pid {c.pid}) exited with code 0 without reporting the end of its "
                f"run within {LOST_GRACE:g} s")
    return f"{c.name} (pid {c.pid}) exited with code {c.exited}"


def reap(c: Child, events: Events) -> None:
    """Make sure a dead child's process is gone and its exit recorded (before a restart)."""
    if c.proc is None:
        return
    if c.proc.poll() is None:
        c.proc.kill()
    c.proc.wait()
    if c.exited is None:
        c.exited = c.proc.returncode
        events("exited", role=c.role, id=c.ident, pid=c.pid, code=c.exited)


def drain(children: list[Child], reports: Any, events: Events, timeout: float,
           errors: Callable[[WireError], None], budget: float | None = None) -> None:
    """Wait up to ``timeout`` s for report and presence items and take those there, for at
    most ``budget`` s (None: all of them): items that come faster than the supervisor reads
    them (a flood, a slow machine) must not keep its loop from its other checks; the rest
    waits for the next call. A report that is not a Report, comes from no process of the run
    or on another's key, or whose body does not follow its schema (swarm.wire.bodies), and a
    liveliness token of no process of the run, are dropped and counted in ``errors``."""
    item = reports.get(timeout=timeout)
    until = None if budget is None else time.monotonic() + budget
    while item is not None:
        try:
            _take(children, events, item[0], item[1])
        except WireError as err:
            errors(err)
        item = reports.get_nowait() if until is None or time.monotonic() < until else None


def _child(children: list[Child], role: str, ident: str) -> Child | None:
    return next((c for c in children if c.role == role and str(c.ident) == ident), None)


#: The error type of a process refused for a config that is not the supervisor's
#: (swarm.runtime.node.ConfigMismatch).
REFUSED = "ConfigMismatch"


def _take(children: list[Child], events: Events, key: str, payload: bytes | str) -> None:
    """One item of the supervisor's inbox: a report on report/<role>/<id> or a liveliness
    event on alive/<role>/<id>; raises WireError if it must be dropped."""
    role, _, ident = key.rpartition("/")
    role = role.rpartition("/")[2]
    if isinstance(payload, str):  # a token appeared ('put') or vanished ('delete')
        c = _child(children, role, ident)
        if c is None:
            if (role, ident) != ("supervisor", "0"):  # our own token is seen too
                raise WireError("wrong_sender", f"a liveliness token {role[:40]}/"
                                                f"{ident[:40]}: no process of this run")
        elif payload == "delete" and c.refused:
            c.refused = False  # the refused one leaving
        elif payload == "delete" and c.done is None and c.proc is None and not c.lost:
            # A local child's end is known from its exit code; presence matters for the ones
            # started by hand elsewhere.
            c.lost, c.lost_at = True, time.monotonic()
        return
    rep = decode(payload, Report)
    c = _child(children, rep.role, str(rep.ident))
    if c is None or (rep.role, str(rep.ident)) != (role, ident):
        raise WireError("wrong_sender", f"a report of {rep.role[:40]} {rep.ident} on "
                                        f"report/{role[:40]}/{ident[:40]}")
    body = report_body(rep)
    if rep.what == "wired":
        if not c.wired:  # (a process repeats its report until the start)
            events("wired", role=c.role, id=c.ident)
        c.wired = True
    elif rep.what == "wiring":
        c.waits_for = body["waits_for"][:200]
    elif rep.what == "rejoined":
        events("rejoined", role=c.role, id=c.ident, pid=c.pid, **body)
    elif rep.what == "event":  # the world's record, live (sim time in it)
        events(body.pop("event"), source=c.name, **body)
    elif rep.what == "done":
        c.done = body
    elif rep.what == "error" and body["type"] == REFUSED and c.proc is None and not c.wired:
        # one started by hand with another config, refused before the start: the run waits
        # for one with the same (the wiring's own deadline ends a wait for nothing)
        events.say(f"warning: {c.name}, started by hand, was refused: its resolved config "
                   f"is not this run's (the same config file and --set overrides are "
                   f"needed); waiting for {c.name} again")
        events("refused", role=c.role, id=c.ident, message=body["message"])
        if c.lost:  # (its token's going came first)
            c.lost = False
        else:
            c.refused = True
    elif rep.what == "error":
        c.error = body
        events("error", role=c.role, id=c.ident, type=body["type"], message=body["message"])
