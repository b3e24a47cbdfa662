"""A user's law in a helper process of its own (:class:`Hosted`, the in-process engine's), so
that a law that exits, crashes or loops cannot take the run with it (swarm.law: the interface,
its errors, and :class:`swarm.law.Direct`, the call in the agent's own process)."""

from __future__ import annotations

import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from typing import Callable, Sequence

import numpy as np

from swarm import law
from swarm.law import (START_LIMIT, LawError, LawInput, _one_line, call_limit, checked,
                       failure, load, process_ended)
from swarm.lifetime import signal_on_parent_death


# The helper process of Hosted: requests and replies on two pipes (never its stdin/stdout,
# which stay the user's for print()). A request is one packed LawInput; a reply is b"u" and 3
# float64, or b"e" and a JSON [what, detail].

_HEAD_IN = struct.Struct("<qqq")  # agent, tick, which optional fields are None
_FLOATS = 26
_REQUEST_SIZE = _HEAD_IN.size + 8 * _FLOATS
_REPLY_U = struct.Struct("<3d")
_HEAD = struct.Struct("<cI")
_NO_OMEGA = np.zeros(3)


def _pack(x: LawInput) -> bytes:
    none = (x.omega is None) | (x.a_max is None) << 1 | (x.d_dot is None) << 2
    vectors = np.concatenate((x.e, x.nu, x.e_star, _NO_OMEGA if x.omega is None else x.omega,
                              x.u_neighbour, (x.t, x.age, x.kp, x.kv, x.ko, x.eta, x.r,
                                              x.d_floor, 0.0 if x.a_max is None else x.a_max,
                                              x.dt, 0.0 if x.d_dot is None else x.d_dot)))
    return _HEAD_IN.pack(x.agent, x.tick, none) + vectors.astype(float, copy=False).tobytes()


def _unpack(data: bytes) -> LawInput:
    agent, tick, none = _HEAD_IN.unpack_from(data)
    f = np.frombuffer(data, dtype=np.float64, count=_FLOATS, offset=_HEAD_IN.size).copy()
    s = f[15:].tolist()
    x = LawInput.__new__(LawInput)  # a frozen dataclass: its fields filled as its __init__ does
    x.__dict__.update(
        agent=agent, tick=tick, t=s[0], e=f[0:3], nu=f[3:6], age=s[1], e_star=f[6:9],
        omega=None if none & 1 else f[9:12], u_neighbour=f[12:15], kp=s[2], kv=s[3], ko=s[4],
        eta=s[5], r=s[6], d_floor=s[7], a_max=None if none & 2 else s[8], dt=s[9],
        d_dot=None if none & 4 else s[10])
    return x


def _die_with_parent(parent: int) -> None:
    signal_on_parent_death(signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(1)


def _serve(spec: str, rfd: int, wfd: int, parent: int, agents: list[int] = ()) -> None:
    """The helper process: load the law (and its module of each of ``agents``, within the
    start's limit rather than their first calls'), say so, then answer requests until the
    pipe closes."""
    _die_with_parent(parent)
    law.PROBE = False  # (this process is the probe)

    def reply(kind: bytes, body: bytes) -> None:
        try:
            os.write(wfd, _HEAD.pack(kind, len(body)) + body)
        except OSError:  # the engine stopped waiting (an interrupt) and closed the pipe
            os._exit(0)

    def error(err: LawError) -> None:
        reply(b"e", json.dumps([err.what, err.detail]).encode())

    # each agent's call goes to a module of its own (load(spec, agent)); one not loaded here
    # is at its first call
    own: dict[int, Callable] = {}
    try:
        load(spec)
        for agent in agents:
            own[agent] = load(spec, agent)
    except BaseException as exc:  # noqa: BLE001 - reported, the parent ends the run
        error(LawError("could not be loaded in its process", _one_line(str(exc))))
        return
    reply(b"r", b"")
    size = _REQUEST_SIZE
    reader = os.fdopen(rfd, "rb", buffering=0)
    while True:
        data = b""
        while len(data) < size:
            chunk = reader.read(size - len(data))
            if not chunk:
                os._exit(0)  # the run is over
            data += chunk
        try:
            x = _unpack(data)
            fn = own.get(x.agent)
            if fn is None:
                try:
                    fn = own[x.agent] = load(spec, x.agent)
                except ValueError as exc:  # (it loaded once: a module that fails now)
                    raise LawError("could not be loaded in its process",
                                   _one_line(str(exc))) from None
            u = checked(fn(x))
        except LawError as err:
            error(err)
            continue
        except BaseException as exc:  # SIGINT is ignored here: every exception is the law's
            error(failure(exc))
            continue
        reply(b"u", _REPLY_U.pack(*u))


#: Seconds between two checks (Hosted's ``check``) while a law's reply is awaited: how late
#: an interrupt may end the wait for a slow law (a reply that comes ends it at once).
CHECK_PERIOD = 0.05


class Hosted:
    """The law of ``spec`` called in a helper process of its own (one for a run, shared by
    its followers, each calling its own module of the law: swarm.law.load; the calls run one
    at a time, in the order the engine makes them). ``limit``: seconds a call may take. ``check()``
    runs every CHECK_PERIOD s while a reply is awaited, and what it raises ends the wait (the
    in-process engine's noted signals: an interrupt while a slow law computes)."""

    def __init__(self, spec: str, limit: float | None = None,
                 check: Callable[[], None] | None = None, agents: Sequence[int] = ()):
        """``agents``: the ids whose modules the helper loads before it says it is ready
        (within START_LIMIT); any other agent's is loaded at its first call."""
        self.spec = spec
        self.limit = call_limit() if limit is None else limit
        self.check = check
        req_r, self._req = os.pipe()
        self._rep, rep_w = os.pipe()
        self._buf = b""
        self._poll = select.poll()
        self._poll.register(self._rep, select.POLLIN)
        # Ctrl-C and SIGTERM to the whole group are the engine's to act on, not the law's:
        # the helper leaves when its pipe closes (or its parent dies)
        code = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "signal.signal(signal.SIGTERM, signal.SIG_IGN); import sys, json; "
                "sys.path[:] = json.loads(sys.argv[1]); from swarm.law_helper import _serve; "
                "_serve(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), "
                "json.loads(sys.argv[6]))")
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", code, json.dumps(sys.path), spec, str(req_r),
                 str(rep_w), str(os.getpid()), json.dumps([int(a) for a in agents])],
                pass_fds=(req_r, rep_w), stdin=subprocess.DEVNULL)
        finally:
            os.close(req_r)
            os.close(rep_w)
        try:
            self._reply(START_LIMIT, "did not finish within")
        except BaseException:
            self.close()
            raise

    def __call__(self, x: LawInput) -> np.ndarray:
        """u_i; LawError if the law failed, passed the limit or ended its process."""
        try:
            os.write(self._req, _pack(x))
        except BrokenPipeError:
            raise self._ended() from None
        return np.array(_REPLY_U.unpack(self._reply(self.limit, "did not return within")))

    def _reply(self, limit: float, late: str) -> bytes:
        """The helper's next reply's body; LawError if it is an error, comes late (the helper
        is killed) or never comes (the helper ended)."""
        deadline = time.monotonic() + limit
        kind, size = _HEAD.unpack(self._read(_HEAD.size, deadline, limit, late))
        body = self._read(size, deadline, limit, late)
        if kind == b"e":
            what, detail = json.loads(body)
            raise LawError(what, detail)
        return body

    def _read(self, n: int, deadline: float, limit: float, late: str) -> bytes:
        """``n`` bytes of the helper's replies (what came beyond them is kept for the next)."""
        while len(self._buf) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                self.proc.kill()
                raise LawError(f"{late} {limit:g} s")
            if self.check is not None:
                self.check()
                left = min(left, CHECK_PERIOD)
            if not self._poll.poll(max(1, int(left * 1000) + 1)):
                continue  # the deadline is checked above
            chunk = os.read(self._rep, 65536)
            if not chunk:
                if self.check is not None:  # an interrupt that ended it too is the interrupt
                    self.check()
                raise self._ended()
            self._buf += chunk
        data, self._buf = self._buf[:n], self._buf[n:]
        return data

    def _ended(self) -> BaseException:
        """The helper process is gone: how it ended (SIGINT: an interrupt of the whole group,
        Ctrl-C, which the caller is about to see too)."""
        try:
            code = self.proc.wait(timeout=START_LIMIT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        if code == -signal.SIGINT:
            return KeyboardInterrupt()
        return process_ended(code)

    def close(self) -> None:
        """End the helper process and reap it."""
        for fd in (self._req, self._rep):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.proc.poll() is None:
            try:
                self.proc.wait(timeout=1.0)  # it leaves once its pipe is closed
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc.wait()
