"""Your own control law: the interface ``controller.law`` calls a follower's law through.

``controller.law = "path/to/file.py:function"`` (a path relative to the working directory, or
absolute) or ``"package.module:function"`` (importable on PYTHONPATH) names a function

    def law(x: LawInput) -> Sequence[float]       # u_i [m/s^2], 3 finite numbers

that every follower calls once per control period, in its own process under ``swarm up``,
instead of the built-in law (the paper's divergent flow, or the nominal law alone). ``x`` is
what the follower knows at that tick (below); the agent then clips the result to the actuator
box ``controller.a_max`` as it does for every law. The leader keeps its own tracking law.
``"builtin"`` (the default) is the built-in law chosen by ``controller.barrier``.

The interface is stable: fields may be added at the end of :class:`LawInput`, never removed,
renamed or changed in meaning. See docs/custom-law.md.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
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

_loaded: dict[str, Law] = {}


def resolve(spec: str) -> str:
    """``spec`` with a file path made absolute (relative to the working directory), so that
    every process of a run, whatever its directory, loads the same file."""
    where, sep, name = spec.rpartition(":")
    if sep and _is_file(where):
        return f"{Path(where).expanduser().resolve()}:{name}"
    return spec


def _is_file(where: str) -> bool:
    return where.endswith(".py") or "/" in where or "\\" in where


def load(spec: str) -> Law:
    """The function ``spec`` names; ValueError with one line saying what is wrong."""
    if spec in _loaded:
        return _loaded[spec]
    where, sep, name = spec.rpartition(":")
    if not sep or not where or not name.isidentifier():
        raise ValueError("expected 'path/to/file.py:function' or 'package.module:function'")
    try:
        if _is_file(where):
            path = Path(where)
            if not path.is_file():
                raise ValueError(f"{where}: no such file")
            mod_name = f"swarm_user_law_{abs(hash(str(path.resolve())))}"
            module_spec = importlib.util.spec_from_file_location(mod_name, path)
            if module_spec is None or module_spec.loader is None:
                raise ValueError(f"{where}: not a Python file")
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[mod_name] = module
            module_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except ValueError:
        raise
    except ModuleNotFoundError as exc:
        raise ValueError(f"cannot import {where}: {exc}") from None
    except BaseException as exc:  # the user's module failed while it was imported
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise ValueError(f"importing {where} failed: {type(exc).__name__}: {exc}") from None
    fn = getattr(module, name, None)
    if fn is None:
        raise ValueError(f"{where} has no function {name!r}")
    if not callable(fn):
        raise ValueError(f"{where}: {name!r} is not a function")
    _loaded[spec] = fn
    return fn


def call(law: Law, x: LawInput) -> np.ndarray:
    """u_i from the user's law; ValueError with one line if it raised or did not return 3
    numbers (3 that are not all finite are the run's divergence: agents.agent)."""
    try:
        out = law(x)
    except Exception as exc:
        text = str(exc) if len(str(exc)) <= 200 else str(exc)[:197] + "..."
        raise ValueError(f"raised {type(exc).__name__}: {text}") from None
    try:
        u = np.array(out, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"returned {type(out).__name__}: expected 3 finite numbers") from None
    if u.shape != (3,):
        shown = np.array2string(u, precision=4, threshold=6)
        raise ValueError(f"returned {shown}: expected 3 numbers")
    return u
