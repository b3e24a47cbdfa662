"""Every function of the C backend (swarm._fast, bound by swarm.native.accelerated) against its
Python reference (native.REFERENCES): the same float bits, the same bytes, the same WireError
kind, on the usual inputs (which C computes itself) and on everything it hands back to the
reference (which must still come out as the reference's answer).

``check`` runs the bound function with a spy registered as its fallback, so a test also knows
whether C computed a case or declined it; the reference runs entirely in Python (the follower's
reference calls control.saturate, which is C's when bound: here it is the reference's too)."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable
from unittest import mock

import msgpack
import numpy as np
import pytest
from deadlines import deadline
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents import control
from swarm import native, vectors
from swarm.bus import zenoh_inbox
from swarm.wire import codec
from swarm.wire.messages import (ABSURD_SCALAR, TYPES, Command, CommandBatch, Control,
                                 Frame, Frames, Peer, Report, Resume, Sense, SenseAll,
                                 SenseBatch, WireError)
from world import dynamics, sensing

ROOT = Path(__file__).resolve().parents[1]
REF = native.REFERENCES
BOUND: dict[str, Callable[..., Any]] = {
    "follower_input": control.follower_input, "leader_input": control.leader_input,
    "saturate": control.saturate, "step": dynamics.step,
    "relative_measurements": sensing.relative_measurements, "encode": codec.encode,
    "decode": codec.decode, "sense_rows": codec.sense_rows, "all_finite": vectors.all_finite,
    "quiet_get": zenoh_inbox.quiet_get,
}
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True, database=None)
encode_ref = REF["encode"]


def _pure(name: str) -> Callable[..., Any]:
    """The reference, with every backend name it calls bound to its reference too."""
    def call(*args: Any, **kw: Any) -> Any:
        with mock.patch.object(control, "saturate", REF["saturate"]):
            return REF[name](*args, **kw)
    return call


@pytest.fixture(scope="module")
def check(c_backend: Any, values: Callable[[Any], Any]) -> Callable[..., tuple[Any, bool]]:
    """check(name, *args, declines=None, **kw): the bound function and the reference give the
    same outcome (values, or the same exception: WireError by kind); the arguments are left as
    they were; ``declines`` True / False: C handed the case back / computed it itself. Returns
    (outcome, declined)."""

    def outcome(f: Callable[..., Any], args: tuple, kw: dict) -> Any:
        try:
            with np.errstate(all="ignore"):
                result = f(*args, **kw)
        except WireError as exc:
            return ("WireError", exc.kind)
        except Exception as exc:  # the same type either way
            return ("raises", type(exc).__name__)
        return ("ok", values(result))

    def run(name: str, *args: Any, declines: bool | None = None, **kw: Any
            ) -> tuple[Any, bool]:
        reference, calls = REF[name], []

        def spy(*a: Any, **k: Any) -> Any:
            calls.append(1)
            return reference(*a, **k)

        before = values((args, kw))
        c_backend.fallback(name, spy)
        try:
            got = outcome(BOUND[name], args, kw)
        finally:
            c_backend.fallback(name, reference)
        assert values((args, kw)) == before, "the arguments were changed"
        want = outcome(_pure(name), args, kw)
        assert got == want, (name, args, kw)
        declined = bool(calls)
        if got[0] != "ok":
            assert declined, "an error that is not the reference's"
        if declines is not None:
            assert declined == declines, "declined" if declined else "computed"
        return got, declined

    return run


def test_every_accelerated_name_is_bound_to_c(c_backend: Any) -> None:
    assert native.ENABLED and native.name() == "c"
    assert sorted(REF) == sorted(BOUND)
    for name, f in BOUND.items():
        assert f is getattr(c_backend, name), name
        assert REF[name] is not f and REF[name].__name__ == name


@pytest.mark.slow
@pytest.mark.parametrize("value, expect", [(None, "c"), ("1", "python"), ("0", "c"),
                                           ("", "c")])
def test_swarm_pure_python_switches_the_backend_off_at_import(value: str | None, expect: str,
                                                              fast: Any) -> None:
    env = {k: v for k, v in os.environ.items() if k != "SWARM_PURE_PYTHON"}
    if value is not None:
        env["SWARM_PURE_PYTHON"] = value
    code = ("from swarm import native; from agents import control; from world import dynamics; "
            "from swarm.wire import codec; "
            "print(native.name(), native.ENABLED, control.follower_input is "
            "native.REFERENCES['follower_input'], codec.encode is native.REFERENCES['encode'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True).stdout.split()
    pure = expect == "python"
    assert out == [expect, str(not pure), str(pure), str(pure)]


# ---- strategies --------------------------------------------------------------------------------

coord = st.floats(-1e3, 1e3) | st.sampled_from([0.0, -0.0])


def vec3(elements: st.SearchStrategy = coord) -> st.SearchStrategy:
    """A 3-vector as the agents hold one: a list or a tuple of floats, or a float64 array."""
    return st.tuples(elements, elements, elements).flatmap(
        lambda xs: st.sampled_from([list(xs), tuple(xs), np.array(xs)]))


gain = st.floats(0.0, 30.0) | st.integers(0, 30)
a_max = st.none() | st.floats(1e-3, 1e3) | st.integers(1, 1000) | st.just(math.inf)


def _dist(e: Any) -> float:
    e0, e1, e2 = (float(x) for x in e)
    return math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


# ---- the law -----------------------------------------------------------------------------------


@SETTINGS
@given(e=vec3(), nu=vec3(), e_star=vec3(), u_nb=vec3(), kp=gain, kv=gain,
       ko=gain | st.just(0.0), eta=st.floats(0.1, 10.0) | st.integers(1, 10),
       r=st.floats(0.0, 2.0), floor=st.sampled_from([1e-6, 1e-3, 0.1]) | st.floats(1e-9, 1.0),
       a_max=a_max, d_dot_none=st.booleans())
def test_follower_input(check, e, nu, e_star, u_nb, kp, kv, ko, eta, r, floor, a_max,
                        d_dot_none) -> None:
    args = (e, nu, e_star, None, None, u_nb, kp, kv, ko, eta, r, floor, a_max)
    # (a zero |e| is the reference's: g is undefined there)
    _, declined = check("follower_input", *args, *[None] * d_dot_none,
                        declines=_dist(e) == 0.0)
    if not declined:
        got_u, got_phi = control.follower_input(*args)
        assert type(got_u) is list and all(type(x) is float for x in got_u)
        assert type(got_phi) is float


@SETTINGS
@given(p=vec3(), v=vec3(), pr=vec3(), vr=vec3(), ar=vec3(), kp=gain, kv=gain)
def test_leader_input(check, p, v, pr, vr, ar, kp, kv) -> None:
    check("leader_input", p, v, pr, vr, ar, kp, kv, declines=False)
    got = control.leader_input(p, v, pr, vr, ar, kp, kv)
    assert type(got) is list and all(type(x) is float for x in got)


@SETTINGS
@given(u=vec3(st.floats(-1e6, 1e6) | st.sampled_from([0.0, -0.0, math.inf, -math.inf])),
       a_max=a_max)
def test_saturate(check, u, a_max) -> None:
    check("saturate", u, a_max, declines=False)
    got = control.saturate(u, a_max)
    assert type(got) is list and all(type(x) is float for x in got)


E, NU, ES, Z = [1.0, 0.2, -0.1], [-0.5, 0.1, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]
GAINS = (10.0, 7.0, 7.0, 1.0, 0.3, 1e-6, 2.0)  # kp, kv, ko, eta, r, d_floor, a_max
NAN, INF = math.nan, math.inf


def _follower(**change: Any) -> tuple:
    args = dict(e=E, nu=NU, e_star=ES, omega=None, omega_dot=None, u_neighbour=Z, kp=10.0,
                kv=7.0, ko=7.0, eta=1.0, safety_distance=0.3, d_floor=1e-6, a_max=2.0)
    args.update(change)
    return tuple(args.values())


FOLLOWER_DECLINES = {
    "omega": _follower(omega=np.array([0.0, 0.0, 0.4]), omega_dot=np.zeros(3)),
    "omega zero": _follower(omega=np.zeros(3), omega_dot=np.zeros(3)),
    "d_dot": (*_follower(), -0.2),
    "batched": _follower(e=np.array([E, [2.0, 0.0, 0.0]]), nu=np.array([NU, NU])),
    "float32": _follower(e=np.array(E, dtype=np.float32)),
    "int array": _follower(nu=np.array([0, 1, 0])),
    "an int in a list": _follower(e=[1, 0.2, -0.1]),
    "big-endian": _follower(nu=np.array(NU, dtype=">f8")),
    "strided": _follower(e=np.array([1.0, 9.0, 0.2, 9.0, -0.1, 9.0])[::2]),
    "4-vector": _follower(e_star=[1.0, 0.0, 0.0, 0.0]),
    "(1, 3)": _follower(u_neighbour=np.zeros((1, 3))),
    "list subclass": _follower(e=type("L", (list,), {})(E)),
    "NaN in e": _follower(e=[NAN, 0.0, 0.0]),
    "NaN in nu": _follower(nu=[0.0, NAN, 0.0]),
    "NaN gain": _follower(kp=NAN),
    "NaN eta": _follower(eta=NAN),
    "NaN ko": _follower(ko=NAN),
    "NaN r": _follower(safety_distance=NAN),
    "inf in e": _follower(e=[INF, 0.0, 0.0]),
    "inf in nu": _follower(nu=[INF, 0.0, 0.0]),
    "inf e_star": _follower(e_star=[INF, 0.0, 0.0]),
    "zero distance": _follower(e=Z),
    "underflowing distance": _follower(e=[1e-200, 0.0, -1e-200]),
    "zero gap, zero floor": _follower(e=[0.3, 0.0, 0.0], d_floor=0.0),
    "bool gain": _follower(kp=True),
    "int gain beyond 2**53": _follower(kv=2 ** 60),
    "float32 gain": _follower(kp=np.float32(10.0)),
    "0-d array gain": _follower(ko=np.array(7.0)),
    "str gain": _follower(eta="1"),
    "too few": _follower()[:12],
    "too many": (*_follower(), None, None),
}
FOLLOWER_COMPUTES = {
    "d_dot None": (*_follower(), None),
    "int gains": _follower(kp=10, kv=7, ko=7, eta=1, a_max=2),
    "numpy float64 gains": _follower(kp=np.float64(10.0), d_floor=np.float64(1e-3)),
    "numpy float64 elements": _follower(e=[np.float64(1.0), 0.2, -0.1]),
    "read-only array": _follower(e=np.array(E)),
    "inf neighbour input": _follower(u_neighbour=[INF, -INF, 0.0]),
    "inf a_max": _follower(a_max=INF),
    "no a_max": _follower(a_max=None),
    "ko zero": _follower(ko=0.0),
    "ko int zero": _follower(ko=0),
    "negative a_max": _follower(a_max=-1.5),
    "inside the safety distance": _follower(e=[0.1, 0.0, 0.0]),
    "huge e": _follower(e=[1e200, -1e200, 3.0]),
    "overflowing e": _follower(u_neighbour=[INF, 0.0, 0.0], ko=0.0, a_max=None,
                               e=[1e308, 1e308, 0.0]),
}
FOLLOWER_COMPUTES["read-only array"][0].flags.writeable = False


@pytest.mark.parametrize("args", FOLLOWER_DECLINES.values(), ids=FOLLOWER_DECLINES.keys())
def test_follower_input_declines(check, args) -> None:
    check("follower_input", *args, declines=True)


@pytest.mark.parametrize("kw", [{"d_dot": None}, {"a_max": 2.0}], ids=str)
def test_follower_input_declines_keywords(check, kw) -> None:
    args = _follower()[:12] if "a_max" in kw else _follower()
    check("follower_input", *args, declines=True, **kw)


@pytest.mark.parametrize("args", FOLLOWER_COMPUTES.values(), ids=FOLLOWER_COMPUTES.keys())
def test_follower_input_computes(check, args) -> None:
    check("follower_input", *args, declines=False)


P, V, PR, VR, AR = [1.0, 2.0, 3.0], [0.1, -0.2, 0.3], [0.5, 2.0, 2.5], [0.0, 0.0, 0.1], Z
LEADER_DECLINES = {
    "batched": (np.array([P, P]), np.array([V, V]), PR, VR, AR, 4.0, 4.0),
    "float32": (np.array(P, dtype=np.float32), V, PR, VR, AR, 4.0, 4.0),
    "an int in a list": ([1, 2.0, 3.0], V, PR, VR, AR, 4.0, 4.0),
    "NaN": (P, [NAN, 0.0, 0.0], PR, VR, AR, 4.0, 4.0),
    "inf - inf": ([INF, 0.0, 0.0], V, [INF, 0.0, 0.0], VR, AR, 4.0, 4.0),
    "NaN gain": (P, V, PR, VR, AR, NAN, 4.0),
    "int gain beyond 2**53": (P, V, PR, VR, AR, 4.0, -(2 ** 54) - 1),
    "too few": (P, V, PR, VR, AR, 4.0),
}


@pytest.mark.parametrize("args", LEADER_DECLINES.values(), ids=LEADER_DECLINES.keys())
def test_leader_input_declines(check, args) -> None:
    check("leader_input", *args, declines=True)


def test_leader_input_declines_keywords(check) -> None:
    check("leader_input", P, V, PR, VR, AR, 4.0, kv=4.0, declines=True)


def test_leader_input_computes_inf(check) -> None:
    check("leader_input", [INF, 0.0, 0.0], V, PR, VR, [0.0, -INF, 0.0], 4, 4, declines=False)


SATURATE_DECLINES = {
    "batched": (np.ones((2, 3)), 0.5),
    "4-vector": ([1.0, 2.0, 3.0, 4.0], 0.5),
    "float32": (np.ones(3, dtype=np.float32), 0.5),
    "ints": ([1, 2, 3], 2),
    "NaN in u": ([NAN, 0.0, 5.0], 1.0),
    "NaN in u, no bound": ([NAN, 0.0, 5.0], None),
    "a_max a str": ([1.0, 2.0, 3.0], "2"),
    "a_max float32": ([1.0, 2.0, 3.0], np.float32(2.0)),
    "a_max beyond 2**53": ([1.0, 2.0, 3.0], 2 ** 60),
    "too few": ([1.0, 2.0, 3.0],),
}


@pytest.mark.parametrize("args", SATURATE_DECLINES.values(), ids=SATURATE_DECLINES.keys())
def test_saturate_declines(check, args) -> None:
    check("saturate", *args, declines=True)


def test_saturate_declines_keywords(check) -> None:
    check("saturate", [1.0, 2.0, 3.0], a_max=2.0, declines=True)


# Edge cases where a sloppy backend would disagree: zero bounds (the sign of a zero), NaN
# bounds and floors (declined).


@pytest.mark.parametrize("u, bound", [([-1.0, 1.0, 0.0], 0.0), ([0.0, 1.0, 2.0], -0.0),
                                      ([-0.0, 0.0, 1.0], 0)], ids=["0.0", "-0.0", "int 0"])
def test_saturate_at_a_zero_bound(check, u, bound) -> None:
    check("saturate", u, bound)


def test_follower_input_at_a_zero_bound(check) -> None:
    check("follower_input", *_follower(a_max=0.0))


def test_saturate_at_a_nan_bound(check) -> None:
    check("saturate", [1.0, 2.0, 3.0], NAN)


def test_follower_input_at_a_nan_bound(check) -> None:
    check("follower_input", *_follower(a_max=NAN))


def test_follower_input_at_a_nan_floor(check) -> None:
    check("follower_input", *_follower(d_floor=NAN))


# ---- the world ---------------------------------------------------------------------------------

state = st.floats(-1e6, 1e6) | st.sampled_from([0.0, -0.0])


@st.composite
def states(draw: Any, shape: tuple[int, ...] | None = None) -> tuple[np.ndarray, ...]:
    if shape is None:
        shape = draw(st.sampled_from([(3,), (1, 3), (2, 3), (4, 3), (7, 3), (0, 3), (2, 4, 3)]))
    return tuple(draw(arrays(np.float64, shape, elements=state)) for _ in range(3))


@SETTINGS
@given(puv=states(), dt=st.floats(1e-6, 0.1) | st.sampled_from([1e-3, 0.01, 0, 1, 2]))
def test_step(check, puv, dt) -> None:
    check("step", *puv, dt, declines=False)


@st.composite
def swarm_states(draw: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 8))
    p, v, _ = draw(states((n, 3)))
    parent = np.array([-1] + [draw(st.integers(0, n - 1)) for _ in range(n - 1)],
                      dtype=np.int64)
    return p, v, parent


@SETTINGS
@given(pvp=swarm_states())
def test_relative_measurements(check, pvp) -> None:
    check("relative_measurements", *pvp, declines=False)


def test_relative_measurements_of_a_chain_by_hand() -> None:
    p = np.array([[1.0, 2.0, 3.0], [0.0, 2.0, 3.5], [-1.0, 0.0, 0.0]])
    v = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    e, nu = sensing.relative_measurements(p, v, np.array([-1, 0, 1]))
    assert np.asarray(e).tolist() == [[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5], [-1.0, -2.0, -3.5]]
    assert np.asarray(nu).tolist() == [[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0], [1.0, 1.0, 1.0]]


P4 = np.arange(12.0).reshape(4, 3) ** 1.5
V4 = np.arange(12.0).reshape(4, 3)[::-1].copy() * 0.25
U4 = np.full((4, 3), -0.75)
STEP_DECLINES = {
    "broadcast u": (P4, V4, np.ones(3), 0.01),
    "float32": (P4.astype(np.float32), V4, U4, 0.01),
    "int arrays": (np.arange(12).reshape(4, 3), V4, U4, 0.01),
    "Fortran order": (P4, np.asfortranarray(V4), U4, 0.01),
    "strided": (P4, V4, np.full((4, 6), 0.5)[:, ::2], 0.01),
    "lists": (P4.tolist(), V4.tolist(), U4.tolist(), 0.01),
    "NaN in v": (P4, np.where(V4 == 0.0, NAN, V4), U4, 0.01),
    "NaN dt": (P4, V4, U4, NAN),
    "inf * 0": (P4, V4, np.full((4, 3), INF), 0.0),
    "inf - inf": (np.full((4, 3), INF), np.full((4, 3), -INF), U4, 1.0),
    "dt float32": (P4, V4, U4, np.float32(0.01)),
    "dt a str": (P4, V4, U4, "0.01"),
    "too few": (P4, V4, U4),
}


@pytest.mark.parametrize("args", STEP_DECLINES.values(), ids=STEP_DECLINES.keys())
def test_step_declines(check, args) -> None:
    check("step", *args, declines=True)


def test_step_declines_keywords(check) -> None:
    check("step", P4, V4, U4, dt=0.01, declines=True)


def test_step_of_0d_states_gives_arrays_of_the_same_bits(c_backend) -> None:
    """(Not the contract's usual case: the reference gives numpy scalars there, C 0-d arrays.)"""
    args = (np.array(1.5), np.array(-0.25), np.array(3.0), 0.01)
    got, want = dynamics.step(*args), REF["step"](*args)
    assert [np.asarray(x).tobytes() for x in got] == [np.asarray(x).tobytes() for x in want]


def test_step_computes_read_only_and_infinite_states(check) -> None:
    p = P4.copy()
    p.flags.writeable = False
    check("step", p, V4, U4, 0.01, declines=False)
    check("step", np.full((4, 3), INF), V4, U4, 0.01, declines=False)


PARENT = np.array([-1, 0, 1, 1], dtype=np.int64)
RM_DECLINES = {
    "parent int32": (P4, V4, PARENT.astype(np.int32)),
    "parent a list": (P4, V4, PARENT.tolist()),
    "parent uint64": (P4, V4, np.array([0, 0, 1, 1], dtype=np.uint64)),
    "parent -1 below the leader": (P4, V4, np.array([-1, 0, -1, 1])),
    "parent out of range": (P4, V4, np.array([-1, 0, 4, 1])),
    "parent too short": (P4, V4, PARENT[:3]),
    "batched": (np.stack([P4, V4]), np.stack([V4, P4]), PARENT),
    "float32": (P4.astype(np.float32), V4, PARENT),
    "(N, 2)": (P4[:, :2].copy(), V4[:, :2].copy(), PARENT),
    "v of another shape": (P4, V4[:3], PARENT),
    "no agents": (np.zeros((0, 3)), np.zeros((0, 3)), PARENT[:0]),
    "NaN": (np.where(P4 > 10, NAN, P4), V4, PARENT),
    "inf - inf": (np.full((4, 3), INF), V4, PARENT),
}


@pytest.mark.parametrize("args", RM_DECLINES.values(), ids=RM_DECLINES.keys())
def test_relative_measurements_declines(check, args) -> None:
    check("relative_measurements", *args, declines=True)


def test_relative_measurements_declines_keywords(check) -> None:
    check("relative_measurements", P4, V4, parent=PARENT, declines=True)


def test_relative_measurements_computes_a_leader_own_parent_and_inf(check) -> None:
    check("relative_measurements", P4, V4, np.array([0, 0, 0, 2]), declines=False)
    check("relative_measurements", P4, np.where(V4 > 2, INF, V4), np.array([-1, 0, 0, 0]),
          declines=False)


def test_relative_measurements_with_the_leaders_parent_out_of_range(check) -> None:
    check("relative_measurements", P4, V4, np.array([4, 0, 1, 1]))


# ---- the checks ---------------------------------------------------------------------------------

maybe_finite = st.floats(-1e300, 1e300) | st.sampled_from([0.0, -0.0, NAN, INF, -INF, 5e-324])
checked = (arrays(np.float64, st.sampled_from([(3,), (1,), (0,), (4, 3), (0, 3), (2, 4, 3), (7,)]),
                  elements=maybe_finite)
           | st.lists(maybe_finite, max_size=7) | st.lists(maybe_finite, max_size=4).map(tuple))


@SETTINGS
@given(args=st.lists(checked, max_size=3))
def test_all_finite(check, args) -> None:
    check("all_finite", *args, declines=False)


ALL_FINITE_DECLINES = {
    "float32": (np.array([1.0, NAN, 2.0], dtype=np.float32),),
    "ints": (np.arange(6).reshape(2, 3),),
    "a list of ints": ([1, 2, 3],),
    "a nested list": ([[1.0, 2.0, 3.0], [4.0, 5.0, INF]],),
    "a 0-d array": (np.array(1.0),),
    "strided": (np.full((4, 6), INF)[:, ::2],),
    "Fortran order": (np.asfortranarray(np.full((4, 3), 1.0)),),
    "a masked array": (np.ma.array([1.0, NAN, 3.0]),),
    "a str among floats, after a NaN": ([NAN, 1.0, "2"],),
    "a float, then a list of ints": (np.zeros(3), [0, 1]),
}


@pytest.mark.parametrize("args", ALL_FINITE_DECLINES.values(), ids=ALL_FINITE_DECLINES.keys())
def test_all_finite_declines(check, args) -> None:
    check("all_finite", *args, declines=True)


def test_all_finite_declines_keywords(check) -> None:
    check("all_finite", a=np.zeros(3), declines=True)


def test_all_finite_stops_at_the_first_argument_that_is_not(check) -> None:
    """False at the first argument holding a NaN or an infinity, without reading the next (which
    the reference would not read either)."""
    assert check("all_finite", np.full((4, 3), INF), [0, 1], declines=False)[0] == ("ok", ("bool", False))
    assert check("all_finite", [1.0, -INF], "x", declines=False)[0] == ("ok", ("bool", False))
    assert check("all_finite", np.zeros((4, 3)), [1.0, 2.0, 3.0])[0] == ("ok", ("bool", True))


# ---- the codec: encode -------------------------------------------------------------------------

INT_EDGES = [0, 1, -1, 31, 32, -31, -32, -33, 127, 128, -127, -128, -129, 255, 256, 2 ** 15 - 1,
             2 ** 15, -(2 ** 15), -(2 ** 15) - 1, 65535, 65536, 2 ** 31 - 1, 2 ** 31,
             -(2 ** 31), -(2 ** 31) - 1, 2 ** 32 - 1, 2 ** 32, 2 ** 63 - 1, -(2 ** 63)]
any_int = (st.integers(-(2 ** 63), 2 ** 63 - 1) | st.sampled_from(INT_EDGES)
           | st.integers(-300, 70000))
any_float = st.floats() | st.sampled_from([0.0, -0.0, NAN, INF, -INF, 5e-324])
any_nan = st.integers(0, 2 ** 52 - 1).map(
    lambda m: struct.unpack("<d", struct.pack("<Q", 0xFFF0000000000000 | m | 1))[0])


def vectors(elements: st.SearchStrategy = any_float | any_nan) -> st.SearchStrategy:
    """A vector field: a list of floats or a float64 array (1-D, or (k, 3) C-ordered)."""
    def forms(xs: list[float]) -> st.SearchStrategy:
        options = [xs, np.array(xs, dtype=float)]
        if xs and len(xs) % 3 == 0:
            options.append(np.array(xs, dtype=float).reshape(-1, 3))
        return st.sampled_from(options)
    return st.lists(elements, max_size=20).flatmap(forms)


def messages(cls: type, ints: st.SearchStrategy = any_int,
             floats: st.SearchStrategy = any_float) -> st.SearchStrategy:
    kinds = {int: ints, float: floats, str: st.text(max_size=12), None: vectors()}
    return st.builds(cls, *[kinds[kind] for _, kind in cls.spec()])


ALL_MESSAGES = st.one_of([messages(cls) for cls in TYPES.values()])


@SETTINGS
@given(msg=ALL_MESSAGES)
def test_encode(check, msg) -> None:
    """Every message; those with a text field (Resume, Control, Report) are the reference's."""
    (_, (_, data)), _ = check("encode", msg,
                              declines=any(kind is str for _, kind in msg.spec()))
    assert type(data) is bytes


@pytest.mark.parametrize("cls", [Command, Sense, SenseAll, Frames, Frame, Peer, CommandBatch,
                                 SenseBatch, Resume], ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(data=st.data())
def test_encode_each_message(check, cls, data) -> None:
    msg = data.draw(messages(cls))
    check("encode", msg, declines=cls is Resume)


def _cmd(**change: Any) -> Command:
    fields = dict(agent=3, seq=12, tick=24, t=0.024, u=[0.5, -1.0, 2.0], phi=-0.25)
    fields.update(change)
    return Command(*fields.values())


class _MyCommand(Command):
    pass


ENCODE_DECLINES = {
    "a tuple vector": _cmd(u=(0.5, -1.0, 2.0)),
    "an int in a vector": _cmd(u=[1, -1.0, 2.0]),
    "a bool in a vector": _cmd(u=[True, -1.0, 2.0]),
    "a float32 in a vector": _cmd(u=[np.float32(0.5), -1.0, 2.0]),
    "a float32 array": _cmd(u=np.array([0.5, -1.0, 2.0], dtype=np.float32)),
    "an int array": _cmd(u=np.array([1, 2, 3])),
    "a strided array": _cmd(u=np.arange(6.0)[::2]),
    "a Fortran-ordered array": Frames(0, 2, np.zeros(2), np.arange(6.0).reshape(3, 2).T,
                                      np.zeros(6), np.zeros(6)),
    "a bool int field": _cmd(agent=True),
    "a float in an int field": _cmd(seq=12.0),
    "an int in a float field": _cmd(t=1),
    "an int64 field": _cmd(tick=np.int64(24)),
    "an int beyond int64": _cmd(seq=2 ** 63),
    "an uint64 max": _cmd(seq=2 ** 64 - 1),
    "an int beyond uint64": _cmd(seq=2 ** 64),
    "an int below int64": _cmd(seq=-(2 ** 63) - 1),
    "None for a vector": _cmd(u=None),
    "a subclass": _MyCommand(3, 12, 24, 0.024, [0.5, -1.0, 2.0], -0.25),
    "Resume": Resume(2, 5, 10, 3, 1, [0.1], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], ""),
    "Control": Control("start", ""),
    "Report": Report("agent", 3, "done", "{}"),
    "not a message": 5,
}


@pytest.mark.parametrize("msg", ENCODE_DECLINES.values(), ids=ENCODE_DECLINES.keys())
def test_encode_declines(check, msg) -> None:
    check("encode", msg, declines=True)


def test_encode_declines_keywords_and_extra_arguments(check) -> None:
    check("encode", msg=_cmd(), declines=True)
    check("encode", _cmd(), None, declines=True)


def test_encode_computes_numpy_floats_and_long_vectors(check) -> None:
    check("encode", _cmd(t=np.float64(0.5), phi=np.float64(-0.0)), declines=False)
    check("encode", _cmd(u=[np.float64(0.5), -1.0, 2.0]), declines=False)
    for n in (15, 16, 65535, 65536):  # the array header's forms
        check("encode", Frame(1, 0.0, np.linspace(-1.0, 1.0, n), [], np.zeros((n // 3, 3))),
              declines=False)


def test_encode_is_msgpack_of_the_layout() -> None:
    """An independent statement of the bytes of one Command."""
    data = codec.encode(_cmd(agent=200, seq=-40, tick=70000))
    assert data == msgpack.packb([1, "cmd", 200, -40, 70000, 0.024, [0.5, -1.0, 2.0], -0.25],
                                 use_bin_type=True)
    assert data[:4] == bytes([0x98, 0x01, 0xa3]) + b"c"


# ---- the codec: decode -------------------------------------------------------------------------

cmd_int = st.integers(-int(ABSURD_SCALAR), int(ABSURD_SCALAR)) | any_int
cmd_float = st.floats(-1e15, 1e15) | any_float
cmd_u = (st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=3, max_size=3)
         | st.lists(any_float, min_size=3, max_size=3) | st.lists(any_float, max_size=5))
COMMANDS = st.builds(Command, cmd_int, cmd_int, cmd_int, cmd_float, cmd_u, cmd_float)
EXPECT = st.sampled_from([None, Command, (Command, Peer), (Peer, Command), (Command,), Peer,
                          SenseAll, (Sense, Peer), ()])


def _usual(cmd: Command) -> bool:
    """What C decodes itself: ints within the schema's limit, finite floats, 3 finite u."""
    return (all(abs(x) <= ABSURD_SCALAR for x in (cmd.agent, cmd.seq, cmd.tick))
            and all(math.isfinite(x) for x in (cmd.t, cmd.phi))
            and len(cmd.u) == 3 and all(math.isfinite(x) for x in cmd.u))


def _admits_command(expect: Any) -> bool:
    return expect is None or expect is Command or (type(expect) is tuple and Command in expect)


@SETTINGS
@given(cmd=COMMANDS, expect=EXPECT)
def test_decode(check, cmd, expect) -> None:
    data, usual = encode_ref(cmd), _usual(cmd)
    (got, _), _ = check("decode", data, declines=not usual)
    check("decode", data, expect, declines=not (usual and _admits_command(expect)))
    if usual:
        assert got == "ok"
        back = codec.decode(data)
        assert type(back) is Command and type(back.u) is list


@st.composite
def mutated(draw: Any, payloads: st.SearchStrategy) -> bytes:
    """A payload cut, extended, with bytes replaced, inserted or deleted."""
    data = draw(payloads)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["cut", "extend", "replace", "insert", "delete"]))
        i = draw(st.integers(0, len(data)))
        if op == "cut":
            data = data[:i]
        elif op == "extend":
            data += draw(st.binary(min_size=1, max_size=9))
        elif op == "insert":
            data = data[:i] + bytes([draw(st.integers(0, 255))]) + data[i:]
        elif i < len(data):
            byte = b"" if op == "delete" else bytes([draw(st.integers(0, 255))])
            data = data[:i] + byte + data[i + 1:]
    return data


@SETTINGS
@given(data=mutated(st.builds(encode_ref, COMMANDS)), expect=EXPECT)
def test_decode_a_mutated_command(check, data, expect) -> None:
    check("decode", data)
    check("decode", data, expect)


#: a field of a hand-made Command: what the world sends, and anything else msgpack carries
field = (st.integers(-(2 ** 63), 2 ** 64 - 1) | st.floats() | st.none() | st.booleans()
         | st.text(max_size=4) | st.binary(max_size=4)
         | st.lists(st.floats() | st.integers(-5, 5), max_size=4))


@st.composite
def hand_made(draw: Any) -> bytes:
    body = [draw(st.sampled_from([1, 1, 1, 0, 2, 1.0, "1"])),
            draw(st.sampled_from(["cmd", "cmd", "cmd", "peer", "sense", "cmds", "", 7]))]
    body += [draw(field) for _ in range(draw(st.sampled_from([6, 6, 6, 5, 7])))]
    bin_type, single = draw(st.booleans()), draw(st.booleans())
    try:
        return msgpack.packb(body, use_bin_type=bin_type, use_single_float=single)
    except OverflowError:  # a float beyond float32
        return msgpack.packb(body, use_bin_type=bin_type)


@SETTINGS
@given(data=hand_made(), expect=EXPECT)
def test_decode_a_hand_made_command(check, data, expect) -> None:
    check("decode", data, expect)


def _int_forms(x: int) -> list[bytes]:
    """Every msgpack encoding of the int x."""
    forms = []
    if 0 <= x <= 0x7F or -32 <= x < 0:
        forms.append(struct.pack("b" if x < 0 else "B", x))
    for head, fmt, lo, hi in [(0xCC, ">B", 0, 2 ** 8 - 1), (0xCD, ">H", 0, 2 ** 16 - 1),
                              (0xCE, ">I", 0, 2 ** 32 - 1), (0xCF, ">Q", 0, 2 ** 64 - 1),
                              (0xD0, ">b", -(2 ** 7), 2 ** 7 - 1),
                              (0xD1, ">h", -(2 ** 15), 2 ** 15 - 1),
                              (0xD2, ">i", -(2 ** 31), 2 ** 31 - 1),
                              (0xD3, ">q", -(2 ** 63), 2 ** 63 - 1)]:
        if lo <= x <= hi:
            forms.append(bytes([head]) + struct.pack(fmt, x))
    return forms


def _double(x: float) -> bytes:
    return b"\xcb" + struct.pack(">d", x)


@SETTINGS
@given(ints=st.tuples(cmd_int, cmd_int, cmd_int), data=st.data(),
       t=cmd_float, u=cmd_u, phi=cmd_float, array16=st.booleans())
def test_decode_every_int_encoding(check, ints, data, t, u, phi, array16) -> None:
    """Ints in any of msgpack's encodings (not only the shortest, which encode writes), and
    the arrays' 16-bit headers: a valid Command however it was packed."""
    encoded = [data.draw(st.sampled_from(_int_forms(x))) for x in ints]
    head = b"\xdc\x00\x08" if array16 else b"\x98"
    vec = (b"\xdc" + struct.pack(">H", len(u)) if array16 else bytes([0x90 | len(u)]))
    payload = (head + b"\x01\xa3cmd" + b"".join(encoded) + _double(t) + vec
               + b"".join(map(_double, u)) + _double(phi))
    cmd = Command(*ints, t, u, phi)
    check("decode", payload, declines=not _usual(cmd))


VALID_CMD = encode_ref(_cmd())
DECODE_DECLINES = {
    "bytearray": (bytearray(VALID_CMD),),
    "memoryview": (memoryview(VALID_CMD),),
    "str": (VALID_CMD.decode("latin-1"),),
    "None": (None,),
    "expect Peer": (VALID_CMD, Peer),
    "expect SenseAll": (VALID_CMD, SenseAll),
    "expect a list": (VALID_CMD, [Command]),
    "expect ()": (VALID_CMD, ()),
    "a Peer": (encode_ref(Peer(2, 1, 2, 0.5, [1.0, 2.0, 3.0])),),
    "a SenseAll": (encode_ref(SenseAll(1, 2, 0.5, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])),),
    "float32 u": (msgpack.packb([1, "cmd", 3, 12, 24, 0.024, [0.5, -1.0, 2.0], -0.25],
                                use_single_float=True),),
    "an int t": (encode_ref(_cmd(t=1)),),
    "an int in u": (msgpack.packb([1, "cmd", 3, 12, 24, 0.024, [1, -1.0, 2.0], -0.25]),),
    "a str8 tag": (VALID_CMD.replace(b"\xa3cmd", b"\xd9\x03cmd"),),
    "4 u": (encode_ref(_cmd(u=[0.5, -1.0, 2.0, 3.0])),),
    "2 u": (encode_ref(_cmd(u=[0.5, -1.0])),),
    "a trailing byte": (VALID_CMD + b"\x00",),
    "cut": (VALID_CMD[:-1],),
    "empty": (b"",),
    "version 2": (VALID_CMD[:1] + b"\x02" + VALID_CMD[2:],),
    "7 fields": (msgpack.packb([1, "cmd", 3, 12, 24, 0.024, [0.5, -1.0, 2.0]]),),
    "9 fields": (msgpack.packb([1, "cmd", 3, 12, 24, 0.024, [0.5, -1.0, 2.0], -0.25, 0]),),
    "a map": (msgpack.packb({"cmd": 1}),),
    "NaN phi": (encode_ref(_cmd(phi=NAN)),),
    "inf t": (encode_ref(_cmd(t=-INF)),),
    "infinite u": (encode_ref(_cmd(u=[0.5, -1.0, math.inf])),),
    "absurd tick": (encode_ref(_cmd(tick=10 ** 15 + 1)),),
    "NaN phi": (encode_ref(_cmd(phi=math.nan)),),
    "an uint64 agent": (encode_ref(_cmd(agent=2 ** 64 - 1)),),
    "oversized": (VALID_CMD + b"\x00" * 300,),
}


@pytest.mark.parametrize("args", DECODE_DECLINES.values(), ids=DECODE_DECLINES.keys())
def test_decode_declines(check, args) -> None:
    check("decode", *args, declines=True)


def test_decode_declines_keywords(check) -> None:
    check("decode", VALID_CMD, expect=Command, declines=True)
    check("decode", data=VALID_CMD, declines=True)


def test_decode_computes_the_limits(check) -> None:
    at = 10 ** 15
    for cmd in (_cmd(agent=at, seq=-at, tick=0), _cmd(t=1e300, phi=-sys.float_info.max),
                _cmd(u=[sys.float_info.max, -1e300, -0.0])):
        (got, _), _ = check("decode", encode_ref(cmd), Command, declines=False)
        assert got == "ok"


# ---- the codec: sense_rows ---------------------------------------------------------------------

row_value = st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from([0.0, -0.0])


@st.composite
def senseall(draw: Any, values_: st.SearchStrategy = row_value | any_float
             ) -> tuple[SenseAll, int]:
    n = draw(st.integers(1, 7))
    a, b = (draw(st.lists(values_, min_size=3 * n, max_size=3 * n)) for _ in range(2))
    return SenseAll(draw(cmd_int), draw(cmd_int), draw(cmd_float), a, b), n


def _row_usual(msg: SenseAll, agent_id: int, n: int) -> bool:
    i = 3 * (agent_id - 1)
    return (1 <= agent_id <= n and len(msg.a) == 3 * n
            and all(abs(x) <= ABSURD_SCALAR for x in (msg.seq, msg.tick))
            and math.isfinite(msg.t)
            and all(math.isfinite(x) for x in [*msg.a[i:i + 3], *msg.b[i:i + 3]]))


@SETTINGS
@given(msg_n=senseall(), data=st.data(), period=st.integers(1, 5))
def test_sense_rows(check, msg_n, data, period) -> None:
    msg, n = msg_n
    agent_id = data.draw(st.integers(1, n) | st.integers(-2, n + 2) | st.sampled_from(
        [2 ** 63 - 1, -(2 ** 63), 2 ** 64, 2 ** 62]), label="agent_id")
    n_arg = data.draw(st.sampled_from([n, n, n, n - 1, n + 1, 0]), label="n")
    payload = encode_ref(msg)
    (got, _), _ = check("sense_rows", payload, agent_id, n_arg, period,
                        declines=not _row_usual(msg, agent_id, n_arg))
    if _row_usual(msg, agent_id, n_arg):
        (row,) = codec.sense_rows(payload, agent_id, n_arg, period)
        assert type(row) is Sense and type(row.a) is list and type(row.b) is list


@SETTINGS
@given(msg_n=senseall(row_value), data=st.data(), period=st.integers(1, 5))
def test_sense_rows_of_a_mutated_senseall(check, msg_n, data, period) -> None:
    msg, n = msg_n
    payload = data.draw(mutated(st.just(encode_ref(msg))), label="payload")
    check("sense_rows", payload, data.draw(st.integers(1, n), label="agent_id"), n, period)


@SETTINGS
@given(batch=messages(SenseBatch, cmd_int, cmd_float), in_memory=st.booleans(),
       agent_id=st.integers(0, 3), n=st.integers(1, 3), period=st.integers(1, 4))
def test_sense_rows_of_a_batch(check, batch, in_memory, agent_id, n, period) -> None:
    """A SenseBatch, and any message handed over in memory, are the reference's."""
    check("sense_rows", batch if in_memory else encode_ref(batch), agent_id, n, period,
          declines=True)


S3 = SenseAll(4, 8, 0.008, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
              [-0.0, -1.0, -2.0, -3.0, -4.0, -5.0, -6.0, -7.0, -8.0])
VALID_S3 = encode_ref(S3)
SENSE_DECLINES = {
    "in memory": (S3, 2, 3, 1),
    "id 0": (VALID_S3, 0, 3, 1),
    "id n + 1": (VALID_S3, 4, 3, 1),
    "id huge": (VALID_S3, 2 ** 70, 3, 1),
    "id a bool": (VALID_S3, True, 3, 1),
    "id an int64": (VALID_S3, np.int64(2), 3, 1),
    "n 0": (VALID_S3, 1, 0, 1),
    "n too small": (VALID_S3, 1, 2, 1),
    "n too large": (VALID_S3, 1, 4, 1),
    "n a float": (VALID_S3, 1, 3.0, 1),
    "too few": (VALID_S3, 1, 3),
    "an int t": (encode_ref(SenseAll(4, 8, 0, S3.a, S3.b)), 1, 3, 1),
    "another agent's int": (msgpack.packb([1, "senseall", 4, 8, 0.5, [*S3.a[:8], 8], S3.b]),
                            1, 3, 1),
    "another agent's string": (msgpack.packb([1, "senseall", 4, 8, 0.5, [*S3.a[:8], "x"],
                                              S3.b]), 2, 3, 1),
    "its own int": (msgpack.packb([1, "senseall", 4, 8, 0.5, [1, *S3.a[1:]], S3.b]), 1, 3, 1),
    "its own NaN": (encode_ref(SenseAll(4, 8, 0.5, S3.a, [*S3.b[:4], NAN, *S3.b[5:]])),
                    2, 3, 1),
    "its own infinite value": (encode_ref(SenseAll(4, 8, 0.5, [*S3.a[:6], -math.inf, *S3.a[7:]],
                                                 S3.b)), 3, 3, 1),
    "absurd seq": (encode_ref(SenseAll(10 ** 16, 8, 0.5, S3.a, S3.b)), 1, 3, 1),
    "a Command": (VALID_CMD, 1, 3, 1),
    "a trailing byte": (VALID_S3 + b"\xc0", 1, 3, 1),
    "cut": (VALID_S3[:-3], 1, 3, 1),
    "bytearray": (bytearray(VALID_S3), 1, 3, 1),
    "float32 values": (msgpack.packb([1, "senseall", 4, 8, 0.5, S3.a, S3.b],
                                     use_single_float=True), 1, 3, 1),
}


@pytest.mark.parametrize("args", SENSE_DECLINES.values(), ids=SENSE_DECLINES.keys())
def test_sense_rows_declines(check, args) -> None:
    check("sense_rows", *args, declines=True)


def test_sense_rows_declines_keywords(check) -> None:
    check("sense_rows", VALID_S3, 1, 3, period=1, declines=True)


def test_sense_rows_computes_what_it_does_not_check(check) -> None:
    """Another agent's NaN or absurd value is that agent's to refuse: the row is given."""
    bad = encode_ref(SenseAll(4, 8, 0.5, [*S3.a[:3], NAN, 1e300, *S3.a[5:]], S3.b))
    for agent_id in (1, 3):
        (got, _), _ = check("sense_rows", bad, agent_id, 3, 2, declines=False)
        assert got == "ok"
    check("sense_rows", bad, 2, 3, 2, declines=True)  # its own NaN: non_finite
    (row,) = codec.sense_rows(VALID_S3, 3, 3, 7)
    assert (row.agent, row.seq, row.tick, row.t) == (3, 4, 8, 0.008)
    assert row.a == [6.0, 7.0, 8.0] and row.b == [-6.0, -7.0, -8.0]


def test_sense_rows_checks_a_messages_shape_once_for_the_agents_of_a_host(check) -> None:
    """The K agents of a host read one bytes object in turn: its shape (every value a float64)
    is checked at the first read only, and never carried over to other bytes, even bytes
    equal to it but for one value of another agent's."""
    for agent_id in (1, 2, 3, 1):  # the same object: the first read checks, the others trust
        check("sense_rows", VALID_S3, agent_id, 3, 1, declines=False)
        (row,) = codec.sense_rows(VALID_S3, agent_id, 3, 1)
        assert row.a == S3.a[3 * (agent_id - 1):3 * agent_id]
    other = msgpack.packb([1, "senseall", 4, 8, 0.008, [*S3.a[:8], "x" * 8], S3.b])
    assert len(other) == len(VALID_S3) and other != VALID_S3
    check("sense_rows", other, 1, 3, 1, declines=True)  # new bytes: checked again
    check("sense_rows", VALID_S3, 2, 3, 1, declines=False)
    copy = bytes(bytearray(VALID_S3))  # equal bytes, another object: checked again, fine
    assert copy is not VALID_S3
    check("sense_rows", copy, 3, 3, 1, declines=False)


# ---- quiet_get: a timed wait with the caught signals blocked (tests/bus/test_inbox_timeout.py
# has what it is for) ----------------------------------------------------------------------


def _blocked(tid: int) -> int:
    """Thread ``tid``'s blocked signals, as the mask /proc gives."""
    for line in Path(f"/proc/self/task/{tid}/status").read_text().splitlines():
        if line.startswith("SigBlk:"):
            return int(line.split()[1], 16)
    raise AssertionError("no SigBlk line")


def _mask(signals: Any) -> int:
    return sum(1 << (int(s) - 1) for s in signals)


@pytest.mark.parametrize("backend", ["c", "python"])
def test_quiet_get_blocks_the_caught_signals_while_it_waits_and_then_restores(
        c_backend: Any, backend: str) -> None:
    """While the get waits, this thread blocks CAUGHT besides what it blocked already; after
    it, what it blocked before, whether it returned an item or raised Empty."""
    import queue
    import signal
    import threading

    get = zenoh_inbox.quiet_get if backend == "c" else REF["quiet_get"]
    tid = threading.get_native_id()
    q: queue.SimpleQueue = queue.SimpleQueue()
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGWINCH})  # blocked before: kept
    try:
        before = _blocked(tid)
        seen: list[int] = []
        over = threading.Event()

        def watch() -> None:  # until the mask changes, then release the get
            while not seen and not over.is_set():
                mask = _blocked(tid)
                if mask != before:
                    seen.append(mask)
                    q.put("item")

        watcher = threading.Thread(target=watch)
        watcher.start()
        try:
            got = get(q, deadline(30.0))
        except queue.Empty:
            got = None
        over.set()
        watcher.join()
        assert got == "item" and seen == [before | _mask(zenoh_inbox.CAUGHT)]
        assert _blocked(tid) == before
        with pytest.raises(queue.Empty):
            get(q, 0.0)
        assert _blocked(tid) == before
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGWINCH})


def test_quiet_get_hands_keywords_to_the_reference(c_backend: Any) -> None:
    import queue

    q: queue.SimpleQueue = queue.SimpleQueue()
    q.put("x")
    calls = []

    def spy(*a: Any, **k: Any) -> Any:
        calls.append(k)
        return REF["quiet_get"](*a, **k)

    c_backend.fallback("quiet_get", spy)
    try:
        assert zenoh_inbox.quiet_get(q, timeout=0.0) == "x"
    finally:
        c_backend.fallback("quiet_get", REF["quiet_get"])
    assert calls == [{"timeout": 0.0}]


def test_quiet_get_restores_the_mask_when_a_handler_raises(monkeypatch) -> None:
    """A Python handler may run as the reference changes the mask (pthread_sigmask runs
    pending handlers) and raise there (a role's SIGTERM raises Stop): the mask is restored
    all the same; the reference left the caught signals blocked for good there. (The C
    backend runs no handler inside.) The raise is made by a pthread_sigmask that blocks the
    signals, then raises as such a handler would."""
    import queue
    import signal
    import threading

    class Raised(Exception):
        pass

    real = signal.pthread_sigmask

    def raising(how: int, mask: Any) -> Any:
        old = real(how, mask)
        if how == signal.SIG_BLOCK and set(mask) == set(zenoh_inbox.CAUGHT):
            raise Raised
        return old

    tid = threading.get_native_id()
    before = _blocked(tid)
    monkeypatch.setattr(signal, "pthread_sigmask", raising)
    with pytest.raises(Raised):
        REF["quiet_get"](queue.SimpleQueue(), 0.0)
    monkeypatch.undo()
    assert _blocked(tid) == before
