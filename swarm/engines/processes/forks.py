"""Role processes forked from one interpreter that imported their modules once (a fork server),
instead of N fresh interpreters that each import numpy and Zenoh: the start of a large swarm
is bound by those imports on a small machine (256 agents: 94.5 s to start as fresh
interpreters, 9.5 and 12.8 s forked, on 2 cores).

The server (this file, run as ``BOOT`` says) is a fresh interpreter: it holds no
Zenoh session and no thread (ROLE_THREADS keeps numpy's pool at one thread). It imports the
role modules, then reads requests on its stdin, one JSON line each (role, arguments,
environment), forks a child for each and answers on a pipe of its own with the child's pid,
and later with its exit status. A child closes the server's pipes, takes the environment it
was given, makes the server the process it must not outlive (PR_SET_PDEATHSIG, as a spawned
child does with the supervisor) and runs the role's entry as ``python -m
swarm.engines.processes.child`` would; it leaves through the interpreter's own exit (atexit
handlers, threads joined), with the role's exit code.

The server exits when its stdin closes: at the end of a run (:func:`stop`) or when the
supervisor dies (the server's own PR_SET_PDEATHSIG does it too); then every child it forked
gets SIGTERM. :class:`Forked` gives the supervisor the ``subprocess.Popen`` surface it uses.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from importlib import import_module
from typing import Any

#: What the fork server imports before it forks the first child: what every role needs, and
#: the agents' modules. The world, monitor and recorder (one process each) import their own
#: after the fork; in the server they would be in every agent's memory too (0.4 MB each).
PRELOAD = ["numpy", "zenoh", "swarm.engines.processes.child", "swarm.runtime.process",
           "swarm.bus.zenoh_bus", "agents.process"]


class _Server:
    """The supervisor's end of a running fork server: its requests, and a thread that reads
    its answers (pids in the order asked, exit statuses as they come)."""

    def __init__(self, env: dict[str, str]) -> None:
        read, write = os.pipe()
        self.proc = subprocess.Popen([sys.executable, "-c", BOOT, __file__, str(write)],
                                     stdin=subprocess.PIPE, pass_fds=(write,), env=env)
        os.close(write)
        self.answers = os.fdopen(read, "r")
        self.lock = threading.Condition()
        self.pids: list[int] = []  # answered, not yet taken
        self.codes: dict[int, int] = {}
        self.closed = False
        self.reader = threading.Thread(target=self._read, name="forks", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.answers:
            what, pid, *code = line.split()
            with self.lock:
                if what == "pid":
                    self.pids.append(int(pid))
                else:
                    self.codes[int(pid)] = int(code[0])
                self.lock.notify_all()
        with self.lock:
            self.closed = True
            self.lock.notify_all()

    def fork(self, role: str, args: list[str], env: dict[str, str]) -> int:
        with self.lock:
            self.proc.stdin.write(json.dumps({"role": role, "args": args, "env": env}).encode()
                                  + b"\n")
            self.proc.stdin.flush()
            while not self.pids:
                if self.closed:
                    raise RuntimeError("the fork server exited: "
                                       f"code {self.proc.poll()} (its errors are above)")
                self.lock.wait()
            return self.pids.pop(0)

    def stop(self) -> None:
        """Close its stdin: it exits; wait for it and for its last answers."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        self.proc.wait()
        self.reader.join()
        self.answers.close()


_server: list[_Server] = []


def fork(role: str, args: list[str], env: dict[str, str]) -> "Forked":
    """A role process forked from the fork server (started on the first call of a run, with
    ``env``, the children's environment, as its own)."""
    if _server and _server[0].closed:  # (it died: reap it, start another)
        stop()
    if not _server:
        _server.append(_Server(env))
    server = _server[0]
    return Forked(server, server.fork(role, args, env))


def stop() -> None:
    """Stop the fork server, if one runs (at a run's end: nothing outlives a run, whoever
    started it; the next run starts one again)."""
    if _server:
        _server.pop().stop()


class Forked:
    """A forked child, with what the supervisor uses of subprocess.Popen: ``returncode`` is
    its exit code, or -N for signal N."""

    def __init__(self, server: _Server, pid: int) -> None:
        self._server = server
        self.pid = pid

    @property
    def returncode(self) -> int | None:
        return self._server.codes.get(self.pid)

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        with self._server.lock:
            if not self._server.lock.wait_for(
                    lambda: self.pid in self._server.codes or self._server.closed, timeout):
                raise subprocess.TimeoutExpired(f"forked child {self.pid}", timeout or 0.0)
        code = self.returncode
        if code is None:  # the server is gone: its children got SIGTERM
            raise RuntimeError(f"the fork server exited before child {self.pid}")
        return code

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:  # (not after its exit: its pid may be reused)
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


# ---- the server ------------------------------------------------------------------------------


def _serve(answer_fd: int) -> None:
    """The fork server's loop (see the module docstring). Returns in the server at the end of
    its stdin; in a child it never returns: it raises SystemExit with the role's code. Every
    answer is written here, never in a signal handler: a SIGCHLD that came while the handler
    wrote would run it again inside that write (a reentrant call, which ended a server)."""
    from swarm.lifetime import signal_on_parent_death

    # the supervisor's death ends the server, and so its children: by SIGKILL, for the
    # server ignores SIGTERM as it ignores SIGINT. A terminal or `timeout` sends those to the
    # whole group; the children are the supervisor's to stop, and the server must answer for
    # them until then (one that died took their exit statuses with it, and the supervisor
    # failed with a traceback)
    signal_on_parent_death(signal.SIGKILL)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _preload(PRELOAD)
    from swarm.runtime import node  # (after: its imports are swarm's own)

    node.die_with_parent()  # (exits if the supervisor died before the request above)
    signal_on_parent_death(signal.SIGKILL)  # (die_with_parent asked for SIGTERM)
    answers = os.fdopen(answer_fd, "w", buffering=1)
    wake_r, wake_w = os.pipe()  # SIGCHLD wakes the select() below (signal.set_wakeup_fd)
    for fd in (wake_r, wake_w):
        os.set_blocking(fd, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda _sig, _frame: None)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # (Ctrl-C is the supervisor's and the roles')
    server, stdin, pending = os.getpid(), sys.stdin.fileno(), b""
    while True:
        ready = select.select([stdin, wake_r], [], [])[0]
        if wake_r in ready:
            while True:
                try:
                    if not os.read(wake_r, 4096):
                        break
                except BlockingIOError:
                    break
        while True:  # every child that ended, whatever woke us
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            answers.write(f"exit {pid} {os.waitstatus_to_exitcode(status)}\n")
        if stdin not in ready:
            continue
        data = os.read(stdin, 1 << 16)
        if not data:
            return
        *lines, pending = (pending + data).split(b"\n")
        for line in lines:
            pid = os.fork()
            if pid == 0:
                signal.set_wakeup_fd(-1)
                for fd in (wake_r, wake_w):
                    os.close(fd)
                _child(json.loads(line), answers, server)  # raises SystemExit
            answers.write(f"pid {pid}\n")


#: The packages of the project's own, which an editable install leaves as sources only.
OWN = ("swarm", "agents", "world")
#: The server's start: this file run by its path under a name of its own, so that nothing of
#: swarm's is imported (with ``-m``, its packages' __init__ and what they import) before
#: _preload. (Its own imports are the standard library's.)
BOOT = ("import importlib.util, sys; "
        "spec = importlib.util.spec_from_file_location('swarm_fork_server', sys.argv[1]); "
        "server = importlib.util.module_from_spec(spec); spec.loader.exec_module(server); "
        "server._serve(int(sys.argv[2]))")


def _preload(names: list[str], packages: tuple[str, ...] = OWN) -> None:
    """Import ``names``. Where Python may not write bytecode (PYTHONDONTWRITEBYTECODE), it
    compiles every module of ``packages`` as it imports it, and what the compiler leaves of
    its heap would be in every child's memory (1.2 MB an agent process): a throwaway child
    then compiles them into a directory of the server's own, the server imports them from
    there, and the directory is removed (but for a SIGKILL in that second). The installed
    packages (numpy, zenoh), whose bytecode their installation wrote, are imported first,
    from their own; standard-library modules that only swarm's import are compiled in the
    child too, once."""
    own = [n for n in names if n.split(".")[0] in packages] if sys.dont_write_bytecode else []
    for name in names:
        if name not in own:
            import_module(name)
    if not own:
        return
    try:
        cache: str | None = tempfile.mkdtemp(prefix="swarm-bytecode-")
    except OSError:  # (no temporary directory to write in: they are compiled here)
        cache = None
    prefix = sys.pycache_prefix
    try:
        if cache is not None:
            sys.pycache_prefix = cache
            _compile_in_a_child(own)
        for name in own:
            import_module(name)
    finally:
        sys.pycache_prefix = prefix
        if cache is not None:
            shutil.rmtree(cache, ignore_errors=True)


def _compile_in_a_child(names: list[str]) -> None:
    """Import ``names`` in a throwaway child that may write their bytecode (under
    sys.pycache_prefix), and wait for it. (The server has no thread yet: a fork is safe.)"""
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            from swarm.lifetime import signal_on_parent_death

            signal_on_parent_death(signal.SIGKILL)  # (a fork clears it)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            sys.dont_write_bytecode = False
            for name in names:
                import_module(name)
            code = 0
        finally:
            os._exit(code)
    os.waitpid(pid, 0)  # (had it failed, the server's imports compile as they would have)


def _child(request: dict, answers: Any, server: int) -> None:
    """A forked child of ``server``: the role process's entry (swarm.engines.processes.child).
    (Not getppid(): the server may be gone already, and the child would take init for it.)"""
    for sig in (signal.SIGCHLD, signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    answers.close()
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    sys.stdin = open(0, closefd=False)
    os.environ.clear()
    os.environ.update(request["env"], SWARM_SUPERVISOR_PID=str(server))
    from swarm.engines.processes import child
    from swarm.runtime import node

    node.adopt_supervisor()  # (swarm.law.PROBE only asks whether it is set: it is, as here)
    node.die_with_parent()
    raise SystemExit(child.main([request["role"], *request["args"]]))

