"""The world's tick in C (swarm/_fast.c) against the Python it stands in for: a command read
(messages.decode_command), the dynamics stepped (dynamics.step_floats) and the measurements
taken (sensing.relative_measurements_floats). Wherever C answers it must give the Python's
values, types and bits; on what the agents and the world really hand it, it must answer."""

from __future__ import annotations

import random

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.messages import SCHEMA_VERSION, Command, decode_command
from world import dynamics
from world.sensing import relative_measurements_floats

ints = st.one_of(st.integers(-40, 300), st.integers(-2**63, 2**64 - 1),
                 st.sampled_from([10**15, 10**15 + 1, -10**15, -10**15 - 1]), st.booleans())
floats = st.one_of(st.floats(-3.0, 3.0), st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([1e9, -1e9, 1e9 * (1 + 2**-52), 1e15, 1.5e15, -0.0]))


def _fields(c: Command) -> tuple:
    return (c.agent, c.seq, c.tick, c.t, c.u, c.phi)


@st.composite
def command_payloads(draw):
    version = draw(st.sampled_from([SCHEMA_VERSION] * 4 + [0, True, 1.0]))
    tag = draw(st.sampled_from(["cmd"] * 4 + ["peer", "cmds"]))
    u = draw(st.lists(st.one_of(floats, st.just(1)), min_size=2, max_size=4))
    body = [version, tag, draw(ints), draw(ints), draw(ints), draw(st.one_of(floats, ints)), u,
            draw(st.one_of(floats, ints))]
    if draw(st.integers(0, 19)) == 0:
        body.pop()
    try:
        payload = msgpack.packb(body, use_single_float=draw(st.integers(0, 9)) == 0)
    except OverflowError:
        payload = b"\x98"
    cut = draw(st.sampled_from(["none"] * 8 + ["cut", "extra", "flip"]))
    if cut == "cut":
        payload = payload[:draw(st.integers(0, len(payload) - 1))]
    elif cut == "extra":
        payload += b"\xc0"
    elif cut == "flip":
        j = draw(st.integers(0, len(payload) - 1))
        payload = payload[:j] + bytes([payload[j] ^ draw(st.integers(1, 255))]) + payload[j + 1:]
    return payload


@settings(max_examples=3000, deadline=None)
@given(command_payloads())
def test_command_fields_are_decode_commands_or_none(fast, bits, payload: bytes) -> None:
    got = fast.command_fields(payload)
    if got is not None:
        want = decode_command(payload)
        assert want is not None and bits(got) == bits(_fields(want))


def test_command_fields_read_what_the_agents_send(fast, bits) -> None:
    rnd = random.Random(4)
    pack = Command.packer()
    for _ in range(2000):
        seq = rnd.choice([0, 1, 127, 128, 300, 70000, 2**33, 10**15])
        u = [rnd.choice([0.0, -0.0, rnd.uniform(-1e9, 1e9), rnd.uniform(-3, 3)]) for _ in "xyz"]
        payload = pack(rnd.randint(1, 64), seq, seq, seq * 1e-3, u, rnd.uniform(-1e15, 1e15))
        got = fast.command_fields(payload)
        assert got is not None and bits(got) == bits(_fields(decode_command(payload)))
        assert Command(*got) == decode_command(payload)


def test_command_fields_leave_other_objects_to_python(fast) -> None:
    ok = Command.packer()(2, 1, 1, 0.001, [0.0, 0.0, 0.0], 0.0)
    assert fast.command_fields(ok) is not None
    assert fast.command_fields(bytearray(ok)) is None
    assert fast.command_fields(ok + b"\x00" * 300) is None  # too long for a command
    assert fast.command_fields(None) is None


state = st.lists(st.one_of(st.floats(-10.0, 10.0), st.floats(-1e9, 1e9),
                           st.sampled_from([0.0, -0.0, 5e-324])), min_size=0, max_size=48)


@settings(max_examples=1500, deadline=None)
@given(data=st.data(), dt=st.one_of(st.sampled_from([0.001, 0.002, 0.01]), st.floats(0, 1)))
def test_step_is_step_floats(fast, bits, data, dt: float) -> None:
    p = data.draw(state)
    v = data.draw(st.lists(st.floats(-10, 10), min_size=len(p), max_size=len(p)))
    u = data.draw(st.lists(st.floats(-1e9, 1e9), min_size=len(p), max_size=len(p)))
    assert bits(fast.step(p, v, u, dt)) == bits(dynamics.step_floats(p, v, u, dt))


@pytest.mark.parametrize("args", [
    ([0.0], [0.0, 1.0], [0.0], 0.001), ([0.0], [0.0], [0], 0.001), ((0.0,), [0.0], [0.0], 0.001),
    ([0.0], [0.0], [0.0], 1),
])
def test_step_leaves_other_objects_to_python(fast, args) -> None:
    assert fast.step(*args) is None


@settings(max_examples=1500, deadline=None)
@given(data=st.data(), n=st.integers(1, 16))
def test_measure_is_relative_measurements_floats(fast, bits, data, n: int) -> None:
    p = data.draw(st.lists(st.floats(-1e9, 1e9), min_size=3 * n, max_size=3 * n))
    v = data.draw(st.lists(st.floats(-1e9, 1e9), min_size=3 * n, max_size=3 * n))
    parents = [data.draw(st.integers(0, i - 1)) for i in range(1, n)]
    edges = [(3 * i, 3 * j) for i, j in zip(range(1, n), parents)]
    assert bits(fast.measure(p, v, edges)) == bits(relative_measurements_floats(p, v, edges))


@pytest.mark.parametrize("edges", [[(3, 6)], [(3, -3)], [(3.0, 0)], [[3, 0]], [(3, 0, 1)]])
def test_measure_leaves_other_edges_to_python(fast, edges) -> None:
    p = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert fast.measure(p, p, edges) is None
    assert fast.measure(p, p, [(3, 0)]) is not None


def _command(**change) -> bytes:
    body = {"version": SCHEMA_VERSION, "tag": "cmd", "agent": 2, "seq": 7, "tick": 7, "t": 0.007,
            "u": [0.1, -0.2, 0.3], "phi": 0.5}
    body.update(change)
    return msgpack.packb(list(body.values()))


@pytest.mark.parametrize("payload", [
    _command() + b"\xc0", _command(phi=1.5e15), _command(t=-1.5e15), _command(u=[0.1, 2e9, 0.0]),
    _command(u=[0.1, float("nan"), 0.0]), _command(seq=10**15 + 1), _command(agent=True),
    _command(u=[0.1, 0.2]), _command(tag="peer"), _command(version=2), _command(t=7),
], ids=["trailing", "phi", "t", "u-range", "u-nan", "seq", "bool", "u-short", "tag", "version",
        "t-int"])
def test_command_fields_refuse_each_defect_decode_command_refuses(fast, payload) -> None:
    assert decode_command(payload) is None
    assert fast.command_fields(payload) is None
    assert fast.command_fields(_command()) is not None


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("args", [
    ([NAN], [1.5], [0.0], -NAN), ([1.0], [INF], [-INF], 0.001), ([NAN, 0.0], [0.0, -NAN],
                                                               [0.0, 0.0], 0.001),
])
def test_a_nan_step_is_left_to_python(fast, args) -> None:
    """Which NaN a commutative + or * keeps depends on the compiler's operand order: C leaves
    any NaN result to Python."""
    assert fast.step(*args) is None
    assert any(x != x for x in sum(dynamics.step_floats(*args), []))


def test_a_nan_measurement_is_left_to_python(fast) -> None:
    p = [0.0, 0.0, 0.0, INF, 0.0, 0.0]
    assert fast.measure(p, [0.0] * 6, [(3, 0)]) is not None  # inf - 0 is inf, not NaN
    p[0] = INF
    assert fast.measure(p, [0.0] * 6, [(3, 0)]) is None  # inf - inf is NaN


@pytest.mark.parametrize("edge", [(2**63 - 1, 0), (0, 2**63 - 1), (2**63 - 3, 0), (-2**63, 0)])
def test_measure_refuses_edges_beyond_the_state_however_large(fast, edge) -> None:
    """An index near the int64 limit must not wrap around into a read outside the lists."""
    assert fast.measure([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [edge]) is None
