"""The agents' lane in C (swarm/_fast.c) against the Python it stands in for.

Each C function either gives exactly what its Python gives (the same values, types and bits;
the same bytes) or None, which hands the case back to Python: so wherever C answers it must
agree, and on what the world and the agents really send it must answer (else it is useless)."""

from __future__ import annotations

import math
import random

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import control
from swarm.messages import SCHEMA_VERSION, Command, SenseAll, own_senseall

def test_the_lane_is_built(fast) -> None:
    assert callable(fast.senseall_row) and callable(fast.follower_command)


# ---- senseall_row == own_senseall ----

ints = st.one_of(st.integers(-40, 300), st.integers(-2**63, 2**64 - 1),
                 st.sampled_from([10**15, 10**15 + 1, -10**15, -10**15 - 1, 2**63 - 1, 2**63]),
                 st.booleans())
floats = st.one_of(st.floats(-3.0, 3.0), st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([1e9, -1e9, 1e9 * (1 + 2**-52), 1e15, 1.5e15, -0.0]))


@st.composite
def sense_payloads(draw):
    n = draw(st.integers(1, 7))
    width = 3 * n
    tag = draw(st.sampled_from(["senseall", "senseall", "senseall", "senses", "cmd"]))
    version = draw(st.sampled_from([SCHEMA_VERSION] * 4 + [0, 2, True, 1.0]))
    seq, tick = draw(ints), draw(ints)
    t = draw(st.one_of(floats, ints))
    a = draw(st.lists(floats, min_size=width, max_size=width))
    b = draw(st.lists(floats, min_size=width, max_size=width))
    if draw(st.integers(0, 9)) == 0:  # a wrong length
        (a if draw(st.booleans()) else b).append(0.5)
    if draw(st.integers(0, 9)) == 0:  # not a float in some row
        (a if draw(st.booleans()) else b)[draw(st.integers(0, width - 1))] = draw(
            st.sampled_from([1, "x", None, [0.5]]))
    body = [version, tag, seq, tick, t, a, b]
    if draw(st.integers(0, 19)) == 0:
        body.append(0)  # one field too many
    try:
        payload = msgpack.packb(body, use_single_float=draw(st.integers(0, 9)) == 0)
    except OverflowError:  # an int beyond what msgpack packs
        payload = b"\x97"
    cut = draw(st.sampled_from(["none"] * 8 + ["cut", "extra", "flip"]))
    if cut == "cut" and payload:
        payload = payload[:draw(st.integers(0, len(payload) - 1))]
    elif cut == "extra":
        payload = payload + b"\x00"
    elif cut == "flip":
        j = draw(st.integers(0, len(payload) - 1))
        payload = payload[:j] + bytes([payload[j] ^ draw(st.integers(1, 255))]) + payload[j + 1:]
    agent_id = draw(st.integers(-1, n + 2))
    return payload, agent_id, n


@settings(max_examples=3000, deadline=None)
@given(sense_payloads())
def test_senseall_row_is_own_senseall_or_none(fast, bits, case) -> None:
    payload, agent_id, n = case
    got = fast.senseall_row(payload, agent_id, n)
    if got is not None:
        assert bits(got) == bits(own_senseall(payload, agent_id, n))


@pytest.mark.parametrize("n", [1, 4, 6, 16])
def test_senseall_row_reads_what_the_world_sends(fast, bits, n: int) -> None:
    rnd = random.Random(n)
    for _ in range(200):
        a = [rnd.uniform(-5, 5) for _ in range(3 * n)]
        b = [rnd.choice([0.0, -0.0, rnd.uniform(-1e9, 1e9)]) for _ in range(3 * n)]
        seq = rnd.choice([0, 5, 127, 128, 255, 256, 65535, 65536, 2**32, 10**15 // 2])
        payload = SenseAll(seq, seq * 2, seq * 0.001, a, b).to_msgpack()
        for agent_id in range(1, n + 1):
            got = fast.senseall_row(payload, agent_id, n)
            assert got is not None
            assert bits(got) == bits(own_senseall(payload, agent_id, n))


def test_senseall_row_leaves_other_objects_to_python(fast) -> None:
    ok = SenseAll(1, 1, 0.001, [0.0] * 12, [0.0] * 12).to_msgpack()
    assert fast.senseall_row(ok, 2, 4) is not None
    assert fast.senseall_row(bytearray(ok), 2, 4) is None
    assert fast.senseall_row(ok.decode("latin-1"), 2, 4) is None
    assert fast.senseall_row(ok, 5, 4) is None and fast.senseall_row(ok, 0, 4) is None
    # ids whose 3 (id - 1) would wrap around in 64 bits, or that are not even in 64 bits
    for huge in (6148914691236517207, 2**62, 2**63 - 1, 2**64, -2**63, 2.0, True):
        assert fast.senseall_row(ok, huge, 4) is None
        assert fast.senseall_row(ok, huge, 1) is None
    assert fast.senseall_row(ok, 1, 3) is None  # rows of 12 values are not those of 3 agents
    with pytest.raises(TypeError):
        fast.senseall_row(ok, 1)


def _senseall(**change) -> bytes:
    body = {"version": SCHEMA_VERSION, "tag": "senseall", "seq": 7, "tick": 7, "t": 0.007,
            "a": [0.5] * 12, "b": [-0.5] * 12}
    body.update(change)
    return msgpack.packb(list(body.values()))


@pytest.mark.parametrize("payload", [
    _senseall() + b"\xc0", _senseall(t=1.5e15), _senseall(seq=-10**15 - 1), _senseall(tick=True),
    _senseall(a=[0.5] * 3 + [2e9] + [0.5] * 8), _senseall(b=[0.5] * 4 + [float("nan")] + [0.5] * 7),
    _senseall(a=[0.5] * 11), _senseall(tag="senses"), _senseall(version=0), _senseall(t=7),
], ids=["trailing", "t", "seq", "bool", "a-range", "b-nan", "a-short", "tag", "version", "t-int"])
def test_senseall_row_refuses_each_defect_own_senseall_refuses(fast, payload) -> None:
    """Agent 2's row (values 3..5) of a SenseAll of 4 agents, with one thing wrong."""
    assert own_senseall(payload, 2, 4) is None
    assert fast.senseall_row(payload, 2, 4) is None
    assert fast.senseall_row(_senseall(), 2, 4) is not None


# ---- follower_command == pack(follower_static_floats) ----

def _python_command(e, nu, e_star, u_nb, gains, a_max, ident, seq, tick, t):
    u, phi = control.follower_static_floats(e, nu, e_star, u_nb, *gains, a_max)
    return Command.packer()(ident, seq, tick, t, u, float(phi))


vec_floats = st.one_of(st.floats(-5.0, 5.0), st.floats(-1e9, 1e9),
                       st.sampled_from([0.0, -0.0, 1e-300, 5e-324]))
vec = st.lists(vec_floats, min_size=3, max_size=3)
positive = st.one_of(st.floats(1e-6, 50.0), st.sampled_from([1.0, 0.5, 2.0]))


@settings(max_examples=3000, deadline=None)
@given(e=vec, nu=vec, e_star=vec, u_nb=vec, kp=positive, kv=positive, eta=positive,
       r=st.floats(0.0, 5.0), ko=st.one_of(st.just(0.0), positive),
       d_floor=st.one_of(positive, st.just(0.0)),
       a_max=st.one_of(st.none(), positive), seq=st.integers(0, 10**6))
def test_follower_command_is_the_python_law_packed(fast, e, nu, e_star, u_nb, kp, kv, eta, r,
                                                   ko, d_floor, a_max, seq) -> None:
    gains = (kp, kv, eta, r, ko, d_floor)
    got = fast.follower_command(e, nu, e_star, u_nb, *gains, a_max, 3, seq, 2 * seq, seq * 1e-3)
    try:
        want = _python_command(e, nu, e_star, u_nb, gains, a_max, 3, seq, 2 * seq, seq * 1e-3)
    except ZeroDivisionError:
        assert got is None  # Python raises here: C leaves it to Python
        return
    assert got == want


def test_follower_command_keeps_the_sign_of_zero(fast) -> None:
    """u = a t - b nu + 0.0 + u_nb: with all of it -0.0 the + 0.0 makes +0.0 (a compiler that
    dropped it would give -0.0)."""
    e = [1.0, 2.0, 2.0]
    args = (e, [0.0, 0.0, 0.0], e, [-0.0, -0.0, -0.0], 2.0, 3.0, 1.0, 0.5, 0.0, 0.1, None,
            2, 7, 14, 0.014)
    got = fast.follower_command(*args)
    assert got == _python_command(*args[:4], args[4:10], None, *args[11:])
    assert msgpack.unpackb(got)[6] == [0.0, 0.0, 0.0]
    assert all(math.copysign(1.0, x) == 1.0 for x in msgpack.unpackb(got)[6])


#: follower_command()'s arguments for an ordinary tick (the lane's order)
FOLLOWER_ARGS = {"e": [1.0, 2.0, 3.0], "nu": [0.1, 0.0, 0.0], "e_star": [1.0, 0.0, 0.0],
                 "u_nb": [0.0, 0.0, 0.0], "kp": 1.0, "kv": 1.0, "eta": 1.0, "r": 0.5, "ko": 1.0,
                 "d_floor": 0.1, "a_max": None, "ident": 2, "seq": 1, "tick": 1, "t": 0.001}


@pytest.mark.parametrize("bad", [{"e": [float("inf"), 0.0, 0.0]}, {"nu": [0.0, float("nan"), 0.0]},
                                 {"kp": float("nan")}, {"e_star": [float("inf"), 0.0, 0.0]},
                                 {"kv": float("inf")}])
def test_follower_command_leaves_a_nan_result_to_python(fast, bad: dict) -> None:
    """Which NaN a commutative + or * keeps depends on the compiler's operand order: C leaves
    any NaN result to Python (the lane never passes such inputs: they are checked finite)."""
    args = dict(FOLLOWER_ARGS)
    args.update(bad)
    u, phi = control.follower_static_floats(*list(args.values())[:11])
    assert any(x != x for x in [*u, phi])
    assert fast.follower_command(*args.values()) is None


def test_follower_command_leaves_a_zero_division_to_python(fast) -> None:
    zero = [0.0, 0.0, 0.0]
    assert fast.follower_command(zero, [1.0, 0.0, 0.0], zero, zero, 1.0, 1.0, 1.0, 0.5, 1.0,
                                  0.1, None, 2, 1, 1, 0.001) is None
    # the gap at the floor, and the floor at zero: max(d, d_floor) = 0
    assert fast.follower_command([0.5, 0.0, 0.0], zero, zero, zero, 1.0, 1.0, 1.0, 0.5, 1.0,
                                  0.0, None, 2, 1, 1, 0.001) is None
    with pytest.raises(ZeroDivisionError):
        control.follower_static_floats([0.5, 0.0, 0.0], zero, zero, zero, 1.0, 1.0, 1.0, 0.5,
                                       1.0, 0.0, None)


@pytest.mark.parametrize("bad", [
    {"e": (1.0, 2.0)}, {"e": [1, 2.0, 3.0]}, {"kp": 1}, {"a_max": 3}, {"ident": 2.0},
    {"seq": 2**64}, {"t": 1},
])
def test_follower_command_leaves_other_types_to_python(fast, bad: dict) -> None:
    args = dict(FOLLOWER_ARGS)
    assert fast.follower_command(*args.values()) is not None
    args.update(bad)
    assert fast.follower_command(*args.values()) is None


# ---- pack_command == Command.packer() ----

BOUNDS = [0, 1, 31, 32, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1,
          -1, -31, -32, -33, -127, -128, -129, -32768, -32769, -2**31, -2**31 - 1, -2**63]


@settings(max_examples=1500, deadline=None)
@given(agent=st.one_of(st.sampled_from(BOUNDS), st.integers(-2**63, 2**63 - 1)),
       seq=st.sampled_from(BOUNDS), tick=st.integers(-2**63, 2**63 - 1),
       t=st.floats(allow_nan=False), u=st.lists(st.floats(), min_size=3, max_size=3),
       phi=st.floats())
def test_pack_command_is_the_packer(fast, bits, agent, seq, tick, t, u, phi) -> None:
    got = fast.pack_command(agent, seq, tick, t, u, phi)
    assert bits(got) == bits(Command.packer()(agent, seq, tick, t, u, phi))


@pytest.mark.parametrize("args", [
    (2, 1, 1, 0.001, (0.0, 0.0, 0.0), 0.0), (2, 1, 1, 0.001, [0.0, 0.0], 0.0),
    (2, 1, 1, 0.001, [0, 0.0, 0.0], 0.0), (2, 1, 1, 1, [0.0, 0.0, 0.0], 0.0),
    (2, 2**64, 1, 0.001, [0.0, 0.0, 0.0], 0.0), (True, 1, 1, 0.001, [0.0, 0.0, 0.0], 0.0),
])
def test_pack_command_leaves_other_types_to_python(fast, args) -> None:
    assert fast.pack_command(*args) is None
