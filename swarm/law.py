"""Your own control law: the interface ``controller.law`` calls a follower's law through.

``controller.law = "path/to/file.py:function"`` (a path relative to the working directory, or
absolute) or ``"package.module:function"`` (importable on PYTHONPATH) names a function

    def law(x: LawInput) -> Sequence[float]       # u_i [m/s^2], 3 numbers

that every follower calls once per control period, in its own process under ``swarm up``,
instead of the built-in law (the paper's divergent flow, or the nominal law alone). ``x`` is
what the follower knows at that tick (below); the agent then clips the result to the actuator
box ``controller.a_max`` as it does for every law. The leader keeps its own tracking law.
``"builtin"`` (the default) is the built-in law chosen by ``controller.barrier``.

The interface is stable: fields may be added at the end of :class:`LawInput`, never removed,
renamed or changed in meaning. See docs/custom-law.md.

However a law fails, the run ends with one line naming the agent, the tick and the cause
(:class:`LawError`), never with a traceback, an exit 0 or a hang. How a law is called:

* :class:`Direct` calls it in this process (an agent process of ``swarm up``). Everything it
  raises is caught, SystemExit and a KeyboardInterrupt of its own included; a real interrupt
  (SIGINT, SIGTERM) that lands inside it still interrupts. While it runs, its agent, tick and
  start time are in a small shared file (:class:`Mark`) when the supervisor gave one, so that
  the supervisor can name a law that ended its process (``os._exit``, a crash) and end a call
  that passes CALL_LIMIT.
* :class:`swarm.law_helper.Hosted` calls it in a helper process (the in-process engine: one
  for the run), so that a law that exits, crashes or loops cannot take the run with it: a call
  that passes CALL_LIMIT, or whose process ends, ends the run, and what was recorded is kept.
"""

from __future__ import annotations

import importlib
import importlib.util
import mmap
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

BUILTIN = "builtin"


@dataclass(frozen=True)
class LawInput:
    """What follower i knows when it computes its input at control tick ``tick``.

    Vectors are numpy arrays of shape (3,) in the world frame; do not modify them.
    """

    agent: int  #: the follower's id (2..N; 1 is the leader)
    tick: int  #: the control tick k the input is for
    t: float  #: its time k dt [s] (the run time in realtime mode)
    e: np.ndarray  #: relative position e_i = p_i - p_{i-1} as measured [m] (after predict)
    nu: np.ndarray  #: relative velocity nu_i = v_i - v_{i-1} as measured [m/s] (after predict)
    age: float  #: age of that measurement at t [s] (0 on a perfect link)
    e_star: np.ndarray  #: desired edge e*_i(t) [m]
    omega: np.ndarray | None  #: angular velocity of the desired edge [rad/s]; None: static
    u_neighbour: np.ndarray  #: u_{i-1} as the nominal variant knows it [m/s^2]
    kp: float  #: gains of this follower (agents[k].gains)
    kv: float
    ko: float
    eta: float  #: bound of h(s) = eta / sqrt(1 + s) (controller.eta)
    r: float  #: safety distance r [m]
    d_floor: float  #: floor on d_i in the divergent flow (controller.d_floor)
    a_max: float | None  #: actuator box [m/s^2] the result is clipped to (None: no box)
    dt: float  #: control period [s]
    d_dot: float | None  #: d_i' estimated from range (flow_source = "range"), else None


#: What a law is: LawInput -> 3 numbers.
Law = Callable[[LawInput], Sequence[float]]

_loaded: dict[tuple[str, int | None], Law] = {}


def resolve(spec: str) -> str:
    """``spec`` with a file path made absolute (relative to the working directory), so that
    every process of a run, whatever its directory, loads the same file."""
    where, sep, name = spec.rpartition(":")
    if sep and _is_file(where):
        return f"{Path(where).expanduser().resolve()}:{name}"
    return spec


def _is_file(where: str) -> bool:
    return where.endswith(".py") or "/" in where or "\\" in where


#: Whether load() first imports a law's module in a helper process (Hosted), so that a module
#: that ends its process (os._exit, a crash) or hangs while it is imported is a config error
#: instead of ending or holding the command. Off in that helper and in the processes that
#: swarm up spawns (it checked already).
PROBE = "SWARM_SUPERVISOR_PID" not in os.environ


def load(spec: str, agent: int | None = None) -> Law:
    """The function ``spec`` names; ValueError with one line saying what is wrong. With
    ``agent``, in a module of that agent's own: every agent has its law's module to itself,
    its globals included, as one process per agent would give it, whatever process it runs
    in (in process, an agent host). The modules that one imports are shared in a process."""
    if (spec, agent) in _loaded:
        return _loaded[spec, agent]
    where, sep, name = spec.rpartition(":")
    if not sep or not where or not name.isidentifier():
        raise ValueError("expected 'path/to/file.py:function' or 'package.module:function'")
    if _is_file(where) and not Path(where).is_file():
        raise ValueError(f"{where}: no such file")
    if PROBE and not any(loaded == spec for loaded, _ in _loaded):  # (once a spec)
        from swarm.law_helper import Hosted

        try:
            Hosted(spec).close()
        except LawError as err:
            if err.what == "could not be loaded in its process":
                raise ValueError(err.detail) from None  # load()'s own message, from there
            raise ValueError(f"importing {where} {err}") from None
    module_spec = None
    own = "" if agent is None else f"_swarm_agent_{agent}"
    if _is_file(where):
        path = Path(where)
        mod_name = f"swarm_user_law_{abs(hash(str(path.resolve())))}{own}"
        module_spec = importlib.util.spec_from_file_location(mod_name, path)
        if module_spec is None or module_spec.loader is None:
            raise ValueError(f"{where}: not a Python file")
    elif own:  # a module of a package, again under a name of its own (the same package)
        try:
            found = importlib.util.find_spec(where)
        except (ImportError, ValueError) as exc:
            raise ValueError(f"cannot import {where}: {exc}") from None
        if found is None:
            raise ValueError(f"cannot import {where}: no module named {where!r}")
        if found.origin is None or not found.has_location:
            raise ValueError(f"{where}: not a module of a file, which each agent can have to "
                             f"itself")
        module_spec = importlib.util.spec_from_file_location(where + own, found.origin)
        if module_spec is None or module_spec.loader is None:
            raise ValueError(f"{where}: not a Python file")
    watched = watch_signals()
    before = _arrived[0]
    try:
        if module_spec is not None:
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[module_spec.name] = module
            module_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except ModuleNotFoundError as exc:
        raise ValueError(f"cannot import {where}: {exc}") from None
    except BaseException as exc:  # the user's module failed while it was imported
        if _interrupted(before):  # a real Ctrl-C or SIGTERM during the import
            raise
        raise ValueError(f"importing {where} failed: {_raised(exc)}") from None
    finally:
        unwatch_signals(watched)
    fn = getattr(module, name, None)
    if fn is None:
        raise ValueError(f"{where} has no function {name!r}")
    if not callable(fn):
        raise ValueError(f"{where}: {name!r} is not a function")
    _loaded[spec, agent] = fn
    return fn




# ---- calling a law ---------------------------------------------------------------------------

#: Seconds one call of a user's law may take (SWARM_LAW_TIMEOUT overrides it): past that the
#: run ends (the in-process engine and an agent started by swarm up; an agent started by hand
#: has the world's stall timeout, 30 s). A first call that compiles (numba, jax) counts too.
CALL_LIMIT = 20.0
#: Seconds the helper process of Hosted has to import numpy and the law's module.
START_LIMIT = 120.0
#: The environment variable that gives an agent process the path of its Mark.
MARK_ENV = "SWARM_LAW_MARK"
#: The longest exception message a failure line echoes.
MESSAGE_MAX = 200


def call_limit() -> float:
    """CALL_LIMIT, or SWARM_LAW_TIMEOUT (seconds > 0) where it is set to one."""
    text = os.environ.get("SWARM_LAW_TIMEOUT", "")
    try:
        value = float(text)
    except ValueError:
        return CALL_LIMIT
    return value if 0 < value < float("inf") else CALL_LIMIT


class LawError(Exception):
    """The user's law failed: ``what`` it did ("raised ZeroDivisionError", "returned [1. 2.]",
    "did not return within 20 s", "ended its process") and a ``detail`` (its message, what
    was expected), for :meth:`line`."""

    def __init__(self, what: str, detail: str = ""):
        super().__init__(f"{what}: {detail}" if detail else what)
        self.what = what
        self.detail = detail

    def line(self, agent: int, tick: int, spec: str) -> str:
        """The one line a run ends with: "agent 2's law (x.py:law) raised ZeroDivisionError at
        tick 20: division by zero"."""
        head = f"agent {agent}'s law ({shown(spec)}) {self.what} at tick {tick}"
        return f"{head}: {self.detail}" if self.detail else head


def shown(spec: str) -> str:
    """A law's spec as a message shows it: its file relative to the working directory when it
    is inside it."""
    where, sep, name = spec.rpartition(":")
    if sep and _is_file(where):
        try:
            rel = os.path.relpath(where)
        except ValueError:
            rel = where
        if not rel.startswith(".."):
            where = rel
    text = f"{where}:{name}" if sep else spec
    return text if len(text) <= MESSAGE_MAX else "..." + text[-(MESSAGE_MAX - 3):]


def _one_line(text: str) -> str:
    text = " ".join(text.split())
    return text if len(text) <= MESSAGE_MAX else text[:MESSAGE_MAX - 3] + "..."


def _user_text(make: Callable[[], str], instead: str) -> str:
    """make(), text made by the user's objects (their __str__, __repr__), or ``instead`` if it
    raises; a real interrupt that lands there (a signal came) goes on."""
    try:
        return make()
    except BaseException:
        if _arrived[0] != _at_call[0]:
            raise
        return instead


def _raised(exc: BaseException) -> str:
    """What an exception of the user's code says, in one line."""
    message = _user_text(lambda: _one_line(str(exc)), "(its message could not be shown)")
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def failure(exc: BaseException) -> LawError:
    """The LawError of an exception that escaped the user's law."""
    if isinstance(exc, SystemExit):
        code = _user_text(lambda: _one_line(repr(exc.code)), "...")
        return LawError(f"called sys.exit({'' if exc.code is None else code})")
    detail = _user_text(lambda: _one_line(str(exc)), "(its message could not be shown)")
    return LawError(f"raised {type(exc).__name__}", detail)


def checked(out: object) -> np.ndarray:
    """The law's result (3 real numbers: a list, a tuple, an array of shape (3,)) as float64;
    LawError for anything else, strings, None, booleans, other shapes, which numpy would take
    for numbers. Numbers not finite are the run's divergence (agents.agent), not a failure; so
    are the masked values of a masked array (NaN: numpy would give the data under the mask)."""
    u = None
    try:
        ma = sys.modules.get("numpy.ma")  # (imported by a law that returns a masked array)
        if ma is not None and isinstance(out, ma.MaskedArray):
            out = ma.filled(out.astype(float), np.nan)  # a masked value is no number
        a = np.asarray(out)
        items = out if isinstance(out, (list, tuple)) else a if a.ndim == 1 else ()
        if not any(x is None or isinstance(x, (str, bytes, bool, np.bool_)) for x in items):
            if a.dtype.kind in "iuf":
                u = a.astype(float)
            elif a.dtype.kind == "O" and a.ndim == 1:  # numbers of other types (__float__)
                u = np.array(out, dtype=float)
    except BaseException as exc:  # (its conversion raised, or exited)
        if _arrived[0] != _at_call[0]:  # a real interrupt (a signal came): not the law's
            raise
        reason = "" if isinstance(exc, (TypeError, ValueError)) else f" ({_raised(exc)})"
        raise LawError(f"returned {type(out).__name__}",
                       f"expected 3 numbers{reason}") from None
    if u is None or u.shape != (3,):
        shown = _user_text(lambda: np.array2string(out, precision=4, threshold=6) if isinstance(
            out, np.ndarray) and out.dtype.kind != "O" else repr(out), type(out).__name__)
        raise LawError(f"returned {_one_line(shown)}", "expected 3 numbers")
    return u


# Real interrupts. SIGINT and SIGTERM reach a process's Python handlers, which raise (a
# KeyboardInterrupt, the processes' Stop) wherever the main thread is, also inside a law. A
# law may raise KeyboardInterrupt itself: that is the law failing, not an interrupt. The
# handlers are wrapped so that they count what arrives; an exception that escapes a call
# while a signal arrived is the interrupt's and goes on as it would have.

_arrived = [0]  # signals that reached a wrapped handler
_at_call = [0]  # _arrived when the current call started
_last: list[BaseException | None] = [None]  # what the last wrapped handler raised


def watch_signals() -> dict:
    """Wrap the Python handlers of SIGINT and SIGTERM, where they are Python handlers (in the
    main thread only), so that _arrived counts them; returns what unwatch_signals() needs to
    put the handlers back. Handlers wrapped already are left as they are."""
    wrapped: dict = {}
    if threading.current_thread() is not threading.main_thread():
        return wrapped
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if not callable(handler) or getattr(handler, "swarm_counts", False):
            continue

        def counted(signum, frame, handler=handler):
            _arrived[0] += 1
            try:
                handler(signum, frame)
            except BaseException as exc:
                _last[0] = exc
                raise

        counted.swarm_counts = True  # type: ignore[attr-defined]
        signal.signal(sig, counted)
        wrapped[sig] = (handler, counted)
    return wrapped


def unwatch_signals(wrapped: dict) -> None:
    """Put back the handlers watch_signals() wrapped (where nobody replaced them since)."""
    for sig, (handler, counted) in wrapped.items():
        if signal.getsignal(sig) is counted:
            signal.signal(sig, handler)


def _interrupted(before: int) -> bool:
    return _arrived[0] != before


class Mark:
    """A small shared file where an agent process notes that it is in its law: int64 in_law,
    tick, the call's start (CLOCK_MONOTONIC ns, the same clock in every process of a
    machine). It outlives the process (os._exit, a crash, SIGKILL): its supervisor reads it."""

    SIZE = 32

    def __init__(self, path: str | os.PathLike, create: bool = False):
        self.path = Path(path)
        if create:
            self.path.write_bytes(bytes(self.SIZE))
        fd = os.open(self.path, os.O_RDWR)
        try:
            self.map = mmap.mmap(fd, self.SIZE)
        finally:
            os.close(fd)
        self.words = np.frombuffer(self.map, dtype=np.int64, count=4)

    def enter(self, tick: int) -> None:
        w = self.words
        w[1] = tick
        w[2] = time.monotonic_ns()
        w[0] = 1

    def leave(self) -> None:
        self.words[0] = 0

    def read(self) -> tuple[int, float] | None:
        """(tick, seconds in the law) while a call is under way, else None."""
        w = self.words
        if not w[0]:
            return None
        return int(w[1]), (time.monotonic_ns() - int(w[2])) / 1e9

    def close(self) -> None:
        del self.words
        self.map.close()


class Direct:
    """The law of ``spec`` called in this process, agent ``agent``'s own (load()); ``mark``:
    the path of its Mark (the supervisor's, in SWARM_LAW_MARK), or None."""

    def __init__(self, spec: str, agent: int, mark: str | None = None):
        self.spec = spec
        self.fn = load(spec, agent)
        self.mark = Mark(mark) if mark else None
        self._watched = watch_signals()  # until close()

    def __call__(self, x: LawInput) -> np.ndarray:
        """u_i; LawError if the law failed (KeyboardInterrupt, Stop: a real interrupt)."""
        before = _at_call[0] = _arrived[0]
        _last[0] = None
        if self.mark is not None:
            self.mark.enter(x.tick)
        try:
            out = self.fn(x)
            u = checked(out)
        except LawError:
            raise
        except BaseException as exc:
            if _interrupted(before):
                raise
            raise failure(exc) from None
        finally:
            if self.mark is not None:
                self.mark.leave()
        if _interrupted(before) and _last[0] is not None:
            swallowed, _last[0] = _last[0], None
            raise swallowed  # the law caught the interrupt: it still interrupts
        return u

    def close(self) -> None:
        unwatch_signals(self._watched)
        self._watched = {}
        if self.mark is not None:
            self.mark.close()
            self.mark = None


#: Signals that another process sends as often as a law does (kill, timeout, a terminal): a
#: process ended by one of them inside its law's call may not have been ended by the law.
SENT_SIGNALS = (signal.SIGKILL, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def process_ended(code: int | None) -> LawError:
    """The error of a law whose process ended during its call, from the exit status: the law
    ended it (os._exit, a crash: SIGSEGV), or, for a signal another process may have sent
    (SENT_SIGNALS), it was in its call when that came."""
    if code is not None and code < 0 and -code in SENT_SIGNALS:
        return LawError("was in its call", f"its process was {exit_text(code)} (by the law, "
                                           f"or from outside)")
    return LawError("ended its process", exit_text(code))


def exit_text(code: int | None) -> str:
    """How a process ended, from its exit status: "exited with code 0", "killed by SIGSEGV"."""
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"
