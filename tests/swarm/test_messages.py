"""swarm.wire.messages and swarm.wire.codec: every type round-trips bit for bit, and decode
rejects everything else with a WireError of the right kind; encode and decode (C where
swarm._fast has them, see swarm.native) give what their Python references give. Instances are
built from each type's spec(), so the tests follow the field lists as they change."""

from __future__ import annotations

import contextlib
import math
import sys
import struct
from typing import Any, Iterator

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm import native
from swarm.wire import messages
from swarm.wire.codec import decode, encode
from swarm.wire.messages import (ABSURD_SCALAR, MAX_MESSAGE_BYTES, MAX_TEXT,
                                 SCHEMA_VERSION, TYPES, WireError)

#: The Python definitions that encode() and decode() stand for (the same functions when the C
#: backend is off).
encode_reference = native.REFERENCES["encode"]
decode_reference = native.REFERENCES["decode"]

SETTINGS = settings(deadline=None, max_examples=200, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
KINDS = {"malformed", "unknown_version", "unexpected_type", "non_finite", "absurd", "oversized"}

#: The largest finite float: floats on the wire have no bound but finiteness.
LARGEST = sys.float_info.max
# Values whose float64 bits are easy to lose: subnormal, negative zero, 1/3, the largest.
AWKWARD = [1.0 / 3.0, -0.0, 5e-324, 2.2250738585072014e-308, -LARGEST, 1e300, 0.1, 123456.789e-3,
           np.nextafter(1.0, 2.0), 6.02214076e23 / 1e15]
# The same for scalars (times, phi).
AWKWARD_SCALARS = [*AWKWARD, ABSURD_SCALAR, -ABSURD_SCALAR, float(np.nextafter(ABSURD_SCALAR, 0)),
                   2.0**49 + 0.5, -(2.0**-1074), 2.0**-1022 - 2.0**-1074]


def sample_values(cls: type, offset: int = 0) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, (name, kind) in enumerate(cls.spec()):
        if kind is None:
            n = 3 * (k + 1)
            out[name] = np.array([AWKWARD[(i + k + offset) % len(AWKWARD)] for i in range(n)])
        elif kind is int:
            out[name] = 7 + k + offset
        elif kind is float:
            out[name] = 0.1 * (k + 1) + offset
        elif kind is str:
            out[name] = f"r\u00f4le-{k}-{offset}"
        else:  # pragma: no cover - a new scalar kind in messages._KINDS
            raise AssertionError(f"no sample for {kind}")
    return out


def sample(cls: type, offset: int = 0) -> messages.Message:
    return cls(**sample_values(cls, offset))


def body(msg: messages.Message) -> list:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def vector_bytes(v: Any) -> bytes:
    """The float64 bits of a decoded vector field, which must be a list of floats or a 1-D
    float64 array."""
    if type(v) is list:
        assert all(type(x) is float for x in v)
        return np.array(v, dtype=float).tobytes()
    assert type(v) is np.ndarray and v.dtype == np.float64 and v.ndim == 1
    return v.tobytes()


def assert_same(a: messages.Message, b: messages.Message) -> None:
    assert type(a) is type(b)
    for name, kind in type(a).spec():
        x, y = getattr(a, name), getattr(b, name)
        if kind is None:
            x = np.asarray(x, dtype=float).ravel()
            assert x.tobytes() == vector_bytes(y), name  # bit for bit, -0.0 and subnormals too
        else:
            assert type(y) is kind and x == y, name
            if kind is float:
                assert struct.pack("<d", x) == struct.pack("<d", y), name


def reject(data: bytes, kind: str, expect: type | None = None) -> WireError:
    with pytest.raises(WireError) as info:
        decode(data, expect)
    assert info.value.kind == kind, str(info.value)
    assert str(info.value).startswith(kind + ": ")
    return info.value


def field_index(cls: type, wanted: Any) -> list[int]:
    """Positions in the wire body (after version and tag) of fields of one kind."""
    return [2 + k for k, (_, kind) in enumerate(cls.spec()) if kind is wanted]


ALL = sorted(TYPES.items())
IDS = [tag for tag, _ in ALL]
WITH_VECTORS = [(t, c) for t, c in ALL if field_index(c, None)]
WITH = {kind: [(t, c) for t, c in ALL if field_index(c, kind)] for kind in (int, float, str)}


def test_types_are_registered_by_tag() -> None:
    assert TYPES and all(cls.TAG == tag for tag, cls in TYPES.items())
    assert len({cls.TAG for cls in TYPES.values()}) == len(TYPES)


# ---- round trips ------------------------------------------------------------------------------


@pytest.mark.parametrize("tag, cls", ALL, ids=IDS)
def test_round_trip(tag: str, cls: type) -> None:
    msg = sample(cls)
    data = encode(msg)
    assert isinstance(data, bytes) and len(data) <= MAX_MESSAGE_BYTES
    wire = msgpack.unpackb(data, raw=False)
    assert wire[:2] == [SCHEMA_VERSION, tag]
    assert len(wire) == 2 + len(cls.spec())
    assert_same(msg, decode(data))
    assert_same(msg, decode(data, expect=cls))
    # encoding is deterministic and a decoded message encodes to the same bytes
    assert encode(decode(data)) == data
    assert encode_reference(decode(data)) == data


@pytest.mark.parametrize("tag, cls", WITH_VECTORS, ids=[t for t, _ in WITH_VECTORS])
def test_vector_accepts_array_of_any_shape_and_ravels(tag: str, cls: type) -> None:
    values = sample_values(cls)
    name = next(n for n, k in cls.spec() if k is None)
    values[name] = np.arange(6, dtype=float).reshape(2, 3) / 7.0
    out = decode(encode(cls(**values)))
    assert vector_bytes(getattr(out, name)) == (np.arange(6, dtype=float) / 7.0).tobytes()


def _bits(low: int, high: int) -> st.SearchStrategy[float]:
    """Floats from raw float64 bit patterns (every exponent and mantissa, both signs)."""
    return st.integers(low, high).map(lambda b: struct.unpack("<d", struct.pack("<Q", b))[0])


def within(bound: float, extremes: list[float]) -> st.SearchStrategy[float]:
    """Every finite float64 with |x| <= bound: uniform values, raw bit patterns (subnormals,
    -0.0, the last ulp below the bound) and the extremes."""
    in_range = lambda x: math.isfinite(x) and abs(x) <= bound  # noqa: E731
    return st.one_of(
        st.floats(min_value=-bound, max_value=bound, allow_nan=False, allow_infinity=False),
        st.one_of(_bits(0, 2**64 - 1), _bits(0, 2**52), _bits(2**63, 2**63 + 2**52)).filter(
            in_range),
        st.sampled_from([x for x in extremes if in_range(x)]),
        st.sampled_from([bound, -bound, float(np.nextafter(bound, 0)), -0.0, 5e-324, -5e-324]),
    )


finite = within(LARGEST, AWKWARD)
finite_scalar = within(LARGEST, AWKWARD_SCALARS)
scalar_int = st.one_of(st.integers(-int(ABSURD_SCALAR), int(ABSURD_SCALAR)),
                       st.sampled_from([0, -1, int(ABSURD_SCALAR), -int(ABSURD_SCALAR), 2**31,
                                        2**32 + 1, 2**49 + 1]))


def drawn_values(cls: type, data: Any, vector: Any) -> dict[str, Any]:
    """Field values of ``cls`` drawn from ``data``; ``vector()`` draws each vector field."""
    values = sample_values(cls)
    for name, kind in cls.spec():
        if kind is None:
            values[name] = vector()
        elif kind is float:
            values[name] = data.draw(finite_scalar)
        elif kind is int:
            values[name] = data.draw(scalar_int)
        elif kind is str:
            values[name] = data.draw(st.text(max_size=20))
    return values


@SETTINGS
@given(st.sampled_from(WITH_VECTORS), st.data())
def test_float64_bit_exact(item, data) -> None:
    tag, cls = item
    msg = cls(**drawn_values(
        cls, data, lambda: np.array(data.draw(st.lists(finite, max_size=12)), dtype=float)))
    assert_same(msg, decode(encode(msg), expect=cls))


@SETTINGS
@given(st.sampled_from(WITH[str]), st.text(), st.text())
def test_strings_round_trip(item, a: str, b: str) -> None:
    tag, cls = item
    values = sample_values(cls)
    names = [n for n, k in cls.spec() if k is str]
    values[names[0]] = a
    values[names[-1]] = b
    assert_same(cls(**values), decode(encode(cls(**values))))


# ---- rejections -------------------------------------------------------------------------------


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x93\x01", b"\xff" * 7, b"\xdd\xff\xff\xff\xff",
                                  pack([1, "ctl", "a", "b"])[:-1],
                                  pack([1, "ctl", "a", "b"]) + b"\x00"],
                         ids=["empty", "reserved-byte", "truncated-array", "junk",
                              "huge-array-header", "truncated-message", "trailing-byte"])
def test_rejects_non_msgpack(data: bytes) -> None:
    reject(data, "malformed")


@pytest.mark.parametrize("obj", [{"v": 1}, 1, "ctl", None, [], [SCHEMA_VERSION], b"\x01\x02",
                                 {1: 2}], ids=["map", "int", "str", "nil", "empty", "one",
                                               "bin", "int-keyed-map"])
def test_rejects_msgpack_that_is_not_a_message(obj: Any) -> None:
    reject(pack(obj), "malformed")


@pytest.mark.parametrize("tag, cls", ALL, ids=IDS)
@pytest.mark.parametrize("version", [0, 2, SCHEMA_VERSION + 1, -1, "1", None, [1]])
def test_rejects_unknown_schema_version(tag: str, cls: type, version: Any) -> None:
    wire = body(sample(cls))
    wire[0] = version
    reject(pack(wire), "unknown_version")


@pytest.mark.parametrize("tag, cls", ALL, ids=IDS)
@pytest.mark.parametrize("version", [True, 1.0])
def test_rejects_version_of_the_wrong_type(tag: str, cls: type, version: Any) -> None:
    # True and 1.0 compare equal to 1: the version must be exactly the int 1
    wire = body(sample(cls))
    wire[0] = version
    reject(pack(wire), "unknown_version")


@pytest.mark.parametrize("tag", ["nope", "", "CTL", "sense ", 1, None, b"ctl", ["ctl"]])
def test_rejects_unknown_tag(tag: Any) -> None:
    wire = body(sample(messages.Control))
    wire[1] = tag
    reject(pack(wire), "unexpected_type")


@pytest.mark.parametrize("tag, cls", ALL, ids=IDS)
def test_expect_mismatch(tag: str, cls: type) -> None:
    data = encode(sample(cls))
    for other in TYPES.values():
        if other is not cls:
            reject(data, "unexpected_type", expect=other)


@pytest.mark.parametrize("tag, cls", ALL, ids=IDS)
def test_rejects_wrong_field_count(tag: str, cls: type) -> None:
    wire = body(sample(cls))
    reject(pack(wire[:-1]), "malformed")
    reject(pack(wire + [wire[-1]]), "malformed")
    reject(pack(wire[:2]), "malformed")
    err = reject(pack(wire + [0]), "malformed")
    assert tag in str(err)


@pytest.mark.parametrize("tag, cls", WITH_VECTORS, ids=[t for t, _ in WITH_VECTORS])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_vectors(tag: str, cls: type, bad: float) -> None:
    for pos in field_index(cls, None):
        for where in (0, -1):
            wire = body(sample(cls))
            wire[pos][where] = bad
            err = reject(pack(wire), "non_finite")
            assert cls.spec()[pos - 2][0] in str(err)  # names the field


@pytest.mark.parametrize("tag, cls", WITH[float], ids=[t for t, _ in WITH[float]])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_scalars(tag: str, cls: type, bad: float) -> None:
    for pos in field_index(cls, float):
        wire = body(sample(cls))
        wire[pos] = bad
        reject(pack(wire), "non_finite")


@pytest.mark.parametrize("tag, cls", WITH_VECTORS, ids=[t for t, _ in WITH_VECTORS])
def test_huge_finite_vectors_are_accepted(tag: str, cls: type) -> None:
    """A delayed or unsaturated law produces huge inputs, and states follow: only finiteness is
    checked (refusing them stalled runs that the in-process engine completes)."""
    for pos in field_index(cls, None):
        wire = body(sample(cls))
        wire[pos][1], wire[pos][2] = LARGEST, -1e300
        got = getattr(decode(pack(wire)), cls.spec()[pos - 2][0])
        assert got[1] == LARGEST and got[2] == -1e300


def test_rejects_oversized_payload() -> None:
    reject(b"\x00" * (MAX_MESSAGE_BYTES + 1), "oversized")
    big = messages.Control(what="x", info="y" * MAX_MESSAGE_BYTES)
    reject(encode(big), "oversized")


def _command_of_size(size: int) -> messages.Command:
    """A Command whose encoding is exactly ``size`` bytes. A str may not exceed MAX_TEXT
    characters, so the bytes are floats in u (9 each, behind a 5-byte array32 header); the
    widths of the three ints (1, 2, 3, 5 or 9 bytes) make up the remainder modulo 9."""
    widths = (0, 200, 40_000, 2**31, 2**33)  # all well within ABSURD_SCALAR

    def command(agent: int, seq: int, tick: int, n: int) -> messages.Command:
        return messages.Command(agent=agent, seq=seq, tick=tick, t=0.5,
                                u=np.full(n, 1.0 / 3.0), phi=-0.0)

    for agent in widths:
        for seq in widths:
            for tick in widths:
                empty = len(encode(command(agent, seq, tick, 0)))  # u: a 1-byte header
                n, rest = divmod(size - empty - 4, 9)
                if rest == 0 and n > 0xFFFF:
                    msg = command(agent, seq, tick, n)
                    assert len(encode(msg)) == size
                    return msg
    raise AssertionError(f"no Command of {size} bytes")


def test_accepts_payload_of_exactly_the_limit() -> None:
    msg = _command_of_size(MAX_MESSAGE_BYTES)
    data = encode(msg)
    assert len(data) == MAX_MESSAGE_BYTES
    assert_same(msg, decode(data))
    bigger = encode(_command_of_size(MAX_MESSAGE_BYTES + 1))
    assert len(bigger) == MAX_MESSAGE_BYTES + 1
    reject(bigger, "oversized")


@pytest.mark.parametrize("tag, cls", WITH[str], ids=[t for t, _ in WITH[str]])
def test_rejects_oversized_text(tag: str, cls: type) -> None:
    for pos in field_index(cls, str):
        name = cls.spec()[pos - 2][0]
        for ok in ("y" * MAX_TEXT, "\u00f4" * MAX_TEXT, "\U0001f600" * MAX_TEXT):  # characters
            wire = body(sample(cls))
            wire[pos] = ok
            assert getattr(decode(pack(wire)), name) == ok
        for bad in ("y" * (MAX_TEXT + 1), "\U0001f600" * (MAX_TEXT + 1), "y" * (4 * MAX_TEXT)):
            wire = body(sample(cls))
            wire[pos] = bad
            data = pack(wire)
            assert len(data) <= MAX_MESSAGE_BYTES  # the field is too long, not the payload
            err = reject(data, "oversized")
            assert f"{tag}.{name}" in str(err)


@pytest.mark.parametrize("kind", [int], ids=["int"])
def test_rejects_absurd_scalars(kind: type) -> None:
    """Ticks, sequence numbers and agent ids beyond ABSURD_SCALAR are corrupt (floats have no
    bound but finiteness: test_huge_finite_scalars_are_accepted)."""
    big = int(ABSURD_SCALAR)
    bad_values = [big + 1, -(big + 1), 2**53, 2**63 - 1, -(2**63), 2**64 - 1]
    ok_values = [big, -big, big - 1]
    assert WITH[kind], f"no message has a {kind.__name__} field"
    for tag, cls in WITH[kind]:
        for pos in field_index(cls, kind):
            name = cls.spec()[pos - 2][0]
            for bad in bad_values:
                wire = body(sample(cls))
                wire[pos] = bad
                err = reject(pack(wire), "absurd")
                assert f"{tag}.{name}" in str(err)
            for ok in ok_values:  # the bound itself is accepted
                wire = body(sample(cls))
                wire[pos] = ok
                value = getattr(decode(pack(wire)), name)
                assert type(value) is kind and value == ok


def test_huge_finite_scalars_are_accepted() -> None:
    """Times and phi: finite is all a float field must be (an int there becomes a float)."""
    for tag, cls in WITH[float]:
        for pos in field_index(cls, float):
            name = cls.spec()[pos - 2][0]
            for ok in (1e300, -LARGEST, 2**64 - 1):
                wire = body(sample(cls))
                wire[pos] = ok
                value = getattr(decode(pack(wire)), name)
                assert type(value) is float and value == float(ok)


def _wrong_scalars(kind: type) -> list[Any]:
    return {int: [1.5, "1", True, None, [1], b"1"],
            float: ["0.5", True, False, None, [0.5], b"x", {"a": 1}],
            str: [1, 1.5, b"start", None, True, ["a"]]}[kind]


@pytest.mark.parametrize("kind", [int, float, str], ids=["int", "float", "str"])
def test_rejects_wrong_scalar_types(kind: type) -> None:
    cases = WITH[kind]
    assert cases, f"no message has a {kind.__name__} field"
    for tag, cls in cases:
        for pos in field_index(cls, kind):
            for bad in _wrong_scalars(kind):
                wire = body(sample(cls))
                wire[pos] = bad
                err = reject(pack(wire), "malformed")
                assert f"{tag}.{cls.spec()[pos - 2][0]}" in str(err)


def test_int_is_accepted_for_a_float_field() -> None:
    tag, cls = WITH[float][0]
    pos = field_index(cls, float)[0]
    wire = body(sample(cls))
    wire[pos] = 3
    out = decode(pack(wire))
    value = getattr(out, cls.spec()[pos - 2][0])
    assert type(value) is float and value == 3.0


@pytest.mark.parametrize("bad", [0.5, "abc", None, {"a": 1.0}, [[1.0, 2.0]], [1, 2.0], ["1.0"],
                                 [[1.0], [2.0]], [1.0, [2.0]], [True]],
                         ids=["scalar", "str", "nil", "map", "nested", "int-first", "str-item",
                              "matrix", "ragged", "bool-item"])
def test_rejects_vectors_that_are_not_lists_of_floats(bad: Any) -> None:
    for tag, cls in WITH_VECTORS:
        for pos in field_index(cls, None):
            wire = body(sample(cls))
            wire[pos] = bad
            reject(pack(wire), "malformed")


@pytest.mark.parametrize("bad", [[1.0, "2", True], [1.0, b"3"], [1.0, 2], [1.0, None],
                                 [1.0, 2.0, 3.0, False], [0.5] * 40 + [7]],
                         ids=["str-and-bool", "bin", "int", "nil", "bool-last", "int-last"])
def test_rejects_vectors_with_a_later_non_float(bad: list) -> None:
    # every element is checked, not only the first
    for tag, cls in WITH_VECTORS:
        for pos in field_index(cls, None):
            wire = body(sample(cls))
            wire[pos] = bad
            reject(pack(wire), "malformed")


def test_empty_vector_is_accepted() -> None:
    tag, cls = WITH_VECTORS[0]
    pos = field_index(cls, None)[0]
    wire = body(sample(cls))
    wire[pos] = []
    assert vector_bytes(getattr(decode(pack(wire)), cls.spec()[pos - 2][0])) == b""


# ---- fuzz -------------------------------------------------------------------------------------


def _only_wire_errors(data: bytes) -> None:
    try:
        msg = decode(data)
    except WireError as exc:
        assert exc.kind in KINDS, exc.kind
    else:
        assert isinstance(msg, tuple(TYPES.values()))


@settings(deadline=None, max_examples=300, database=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_raise_wire_error(data: bytes) -> None:
    _only_wire_errors(data)


@SETTINGS
@given(st.sampled_from(ALL), st.data())
def test_mutated_messages_only_raise_wire_error(item, data) -> None:
    """Flip, cut or extend a valid encoding: never anything but a WireError."""
    tag, cls = item
    raw = bytearray(encode(sample(cls)))
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        pos = data.draw(st.integers(0, max(0, len(raw) - 1)))
        if op == "flip" and raw:
            raw[pos] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            del raw[pos:pos + data.draw(st.integers(1, 8))]
        else:
            raw[pos:pos] = data.draw(st.binary(min_size=1, max_size=8))
    _only_wire_errors(bytes(raw))


msgpack_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
              st.text(max_size=10), st.binary(max_size=10)),
    lambda inner: st.one_of(st.lists(inner, max_size=5),
                            st.dictionaries(st.text(max_size=5), inner, max_size=3)),
    max_leaves=20,
)


@SETTINGS
@given(st.sampled_from(ALL), st.lists(msgpack_values, max_size=8))
def test_random_fields_only_raise_wire_error(item, fields: list) -> None:
    tag, cls = item
    _only_wire_errors(pack([SCHEMA_VERSION, tag, *fields]))


def test_resume_carries_measurements_and_checks_their_sizes() -> None:
    from swarm.wire.messages import Resume

    msg = Resume(3, 7, 9, 5, 2, np.array([0.005, 0.006]), np.arange(6.0), -np.arange(6.0), "")
    back = decode(encode(msg), Resume)
    rows = back.senses(period=1)
    assert [(r.agent, r.seq, r.tick, r.t) for r in rows] == [(3, 5, 5, 0.005), (3, 6, 6, 0.006)]
    np.testing.assert_array_equal(rows[1].a, [3.0, 4.0, 5.0])
    np.testing.assert_array_equal(rows[1].b, [-3.0, -4.0, -5.0])
    bad = Resume(3, 7, 9, 5, 3, np.array([0.005, 0.006]), np.arange(6.0), -np.arange(6.0), "")
    with pytest.raises(WireError, match="malformed"):
        decode(encode(bad), Resume).senses(period=1)


def test_sense_and_command_batches_split_into_what_was_joined() -> None:
    from swarm.wire.messages import Command, CommandBatch, SenseAll, SenseBatch

    senses = [SenseAll(5 + j, (5 + j) * 2, 0.01 * j, np.arange(6.0) + j, -np.arange(6.0) - j)
              for j in range(3)]
    back = decode(encode(SenseBatch.join(senses)), SenseBatch).split(period=2)
    assert [(m.seq, m.tick, m.t) for m in back] == [(m.seq, m.tick, m.t) for m in senses]
    for x, y in zip(back, senses):
        np.testing.assert_array_equal(x.a, y.a)
        np.testing.assert_array_equal(x.b, y.b)
    cmds = [Command(3, 7 + j, (7 + j) * 2, 0.1 * j, np.array([j, 2.0 * j, 3.0]), 0.5 * j)
            for j in range(4)]
    got = decode(encode(CommandBatch.join(cmds)), CommandBatch).split(period=2)
    assert [(c.agent, c.seq, c.tick, c.t, c.phi) for c in got] == \
        [(c.agent, c.seq, c.tick, c.t, c.phi) for c in cmds]
    for x, y in zip(got, cmds):
        np.testing.assert_array_equal(x.u, y.u)
    with pytest.raises(WireError, match="malformed"):
        SenseBatch(5, 3, np.zeros(2), np.zeros(18), np.zeros(18)).split(1)
    with pytest.raises(WireError, match="malformed"):
        CommandBatch(3, 7, 0, np.zeros(0), np.zeros(0), np.zeros(0)).split(1)


# ---- encode and decode against their references ----------------------------------------------


@contextlib.contextmanager
def falling_back(fast: Any, name: str) -> Iterator[list]:
    """The calls the C function ``name`` hands to its Python reference while the block runs (the
    reference still answers them)."""
    if not native.ENABLED:
        pytest.skip("the C backend is switched off (SWARM_PURE_PYTHON=1)")
    reference = native.REFERENCES[name]
    calls: list = []

    def spy(*args: Any, **kw: Any) -> Any:
        calls.append(args)
        return reference(*args, **kw)

    fast.fallback(name, spy)
    try:
        yield calls
    finally:
        fast.fallback(name, reference)


vector_forms = st.sampled_from(["array", "list", "ints", "2d", "float32", "tuple", "strided",
                                "numpy-floats"])


def as_form(values: list[float], form: str) -> Any:
    """One vector in the forms a caller may hand a message (all must encode alike)."""
    if form == "array":
        return np.array(values, dtype=float)
    if form == "list":
        return [float(x) for x in values]
    if form == "ints":  # a list of ints travels as floats, as an array of them would
        return [int(x) for x in values]
    if form == "2d":
        return np.array(values, dtype=float).reshape(-1, 3) if len(values) % 3 == 0 else \
            np.array(values, dtype=float)
    if form == "float32":
        return np.array(np.clip(values, -1e38, 1e38), dtype=np.float32)  # within float32
    if form == "strided":  # not contiguous
        return np.repeat(np.array(values, dtype=float), 2)[::2]
    if form == "numpy-floats":  # a list of np.float64 (a float subclass)
        return list(np.array(values, dtype=float))
    return tuple(values)


@SETTINGS
@given(st.sampled_from(ALL), st.data())
def test_encode_gives_the_bytes_of_the_loop_over_the_spec(item, data) -> None:
    """encode() (C's where it covers the message) gives the bytes of its reference, a loop over
    the spec, and of the message's body packed by hand, whatever form the vectors come in."""
    tag, cls = item

    def vector() -> Any:
        form = data.draw(vector_forms)
        raw = data.draw(st.lists(finite if form != "ints" else
                                 st.integers(-1000, 1000).map(float), max_size=12))
        return as_form(raw, form)

    values = drawn_values(cls, data, vector)
    msg = cls(**values)
    by_hand = pack([SCHEMA_VERSION, tag, *[
        np.asarray(values[name], dtype=float).ravel().tolist() if kind is None else values[name]
        for name, kind in cls.spec()]])
    assert encode(msg) == encode_reference(msg) == by_hand
    assert_same(msg, decode(encode(msg), expect=cls))


def test_encode_answers_in_c_for_the_messages_of_a_tick(fast) -> None:
    """What the world and the agents send every tick (ints, floats, float64 arrays and lists of
    floats) C encodes itself; anything else (text, an int where a float is expected, other
    vector forms) it hands to the reference. The same bytes either way."""
    u = [0.1, -0.2, 0.3]
    ours = [messages.Command(2, 5, 5, 0.005, u, 0.5),
            messages.Command(2, 2**40, 2**40, 1e9, np.array(u), -0.0),
            messages.Peer(1, 0, 0, 0.0, np.zeros(3)),
            messages.Sense(3, 7, 7, 0.007, np.ones(3), [0.5, 0.25, -0.0]),
            messages.SenseAll(7, 7, 0.007, np.arange(12.0), -np.arange(12.0)),
            messages.SenseBatch(7, 2, [0.007, 0.008], np.arange(24.0), np.zeros(24)),
            messages.Frame(9, 0.009, np.ones((4, 3)), np.zeros((4, 3)), np.arange(12.0)),
            messages.Frames(9, 1, np.array([0.009]), np.ones(12), np.zeros(12), np.ones(12)),
            messages.CommandBatch(2, 5, 2, [0.005, 0.006], np.zeros(6), [0.0, 1.0])]
    others = [messages.Control("start", "{}"), messages.Report("world", 0, "done", "{}"),
              messages.Resume(3, 1, 2, 0, 0, [], [], [], ""),
              messages.Command(2, 5, 5, 0, u, 0.5),  # t an int
              messages.Command(True, 5, 5, 0.005, u, 0.5),  # a bool is not an int
              messages.Command(2, 2**63, 5, 0.005, u, 0.5),  # beyond int64
              messages.Command(2, 5, 5, 0.005, tuple(u), 0.5),
              messages.Command(2, 5, 5, 0.005, [1, 2.5, 3], 0.5),
              messages.Command(2, 5, 5, 0.005, np.array(u, dtype=np.float32), 0.5),
              messages.Command(2, 5, 5, 0.005, np.repeat(u, 2)[::2], 0.5)]
    for batch, declined in ((ours, 0), (others, len(others))):
        with falling_back(fast, "encode") as calls:
            got = [encode(m) for m in batch]
        assert len(calls) == declined
        assert got == [encode_reference(m) for m in batch]


def test_a_list_of_floats_is_packed_as_it_is_and_anything_else_converted() -> None:
    cmd = messages.Command(2, 0, 0, 0.0, [1.5, -0.0, 3.0], 0.0)
    assert body(cmd)[6] == [1.5, -0.0, 3.0]
    assert struct.pack("<d", body(cmd)[6][1]) == struct.pack("<d", -0.0)
    mixed = messages.Command(2, 0, 0, 0.0, [1, 2.5, 3], 0.0)  # ints: converted, never sent
    assert [type(x) for x in body(mixed)[6]] == [float, float, float]
    nested = messages.Command(2, 0, 0, 0.0, [[1.0, 2.0, 3.0]], 0.0)
    assert body(nested)[6] == [1.0, 2.0, 3.0]


def _decoded_or_error(decoder: Any, data: Any, expect: Any = messages.Command) -> Any:
    try:
        return decoder(data, expect)
    except WireError as err:
        return err


def _same_outcome(got: Any, want: Any) -> None:
    """decode() took a payload as its reference did: the same message, bit for bit (vectors as
    lists of floats or float64 arrays), or a WireError of the same kind and text."""
    if isinstance(want, WireError):
        assert isinstance(got, WireError), got
        assert (got.kind, str(got)) == (want.kind, str(want))
    else:
        assert not isinstance(got, WireError), got
        assert_same(want, got)


def _decode_like_the_reference(fast: Any, data: Any, expect: Any = messages.Command) -> bool:
    """decode(data, expect) gives what the reference gives; True if C answered it itself, and
    then (a Command) with u a list of 3 floats."""
    with falling_back(fast, "decode") as calls:
        got = _decoded_or_error(decode, data, expect)
    _same_outcome(got, _decoded_or_error(decode_reference, data, expect))
    if calls:
        return False
    assert type(got) is messages.Command
    assert type(got.u) is list and len(got.u) == 3 and all(type(x) is float for x in got.u)
    return True


@SETTINGS
@given(st.data())
def test_decode_of_a_command_is_the_references(fast, data) -> None:
    """C decodes the usual well-formed command (u three floats, which it keeps as a list) to the
    reference's values; a mutated one either alike or it leaves it to the reference."""
    values = drawn_values(messages.Command, data,
                          lambda: data.draw(st.lists(finite, min_size=3, max_size=3)))
    raw = pack([SCHEMA_VERSION, "cmd", *values.values()])
    assert _decode_like_the_reference(fast, raw)
    assert _decode_like_the_reference(fast, raw, None)
    assert _decode_like_the_reference(fast, raw, (messages.Peer, messages.Command))
    # and a mutated field: either both take it alike, or C leaves it to the reference
    fields = list(values.values())
    j = data.draw(st.integers(0, len(fields) - 1))
    fields[j] = data.draw(msgpack_values)
    raw = pack([data.draw(st.sampled_from([SCHEMA_VERSION, 2, "1"])),
                data.draw(st.sampled_from(["cmd", "cmds", "peer"])), *fields])
    for expect in (messages.Command, None, messages.Peer):
        _decode_like_the_reference(fast, raw, expect)


@SETTINGS
@given(st.binary(max_size=120))
def test_decode_takes_garbage_as_the_reference_does(fast, data: bytes) -> None:
    _decode_like_the_reference(fast, data)
    _decode_like_the_reference(fast, data, None)


def test_decode_leaves_the_unusual_to_the_reference(fast) -> None:
    ok = [SCHEMA_VERSION, "cmd", 2, 5, 5, 0.005, [1.0, 2.0, 3.0], 0.5]
    assert _decode_like_the_reference(fast, pack(ok))
    for j, bad in [(5, 5), (7, 0), (6, [1.0, 2.0]), (6, [1.0, 2.0, 3.0, 4.0]), (6, [1, 2.0, 3.0]),
                   (5, math.nan), (6, [math.inf, 0.0, 0.0]), (2, True), (3, 2**60)]:
        body = list(ok)
        body[j] = bad
        assert not _decode_like_the_reference(fast, pack(body)), (j, bad)
    in_memory = messages.Command(2, 5, 5, 0.0, [0.0] * 3, 0.0)
    assert not _decode_like_the_reference(fast, in_memory)
    assert _decoded_or_error(decode, in_memory).kind == "malformed"  # bytes only
    assert not _decode_like_the_reference(fast, pack(ok) + b"\x00" * 300)
    assert not _decode_like_the_reference(fast, bytearray(pack(ok)))
    assert not _decode_like_the_reference(fast, pack(ok), messages.Peer)


@pytest.mark.parametrize("tag, cls", ALL)
def test_the_fast_constructor_builds_what_the_dataclass_one_does(tag: str, cls: type) -> None:
    """Messages are built by a generated __init__ (fields straight into the instance dict):
    the same instance as a frozen dataclass's own __init__ builds (one object.__setattr__ per
    field), by position or keyword, and frozen."""
    import dataclasses
    values = sample_values(cls)
    ref = cls.__new__(cls)
    for name, value in values.items():
        object.__setattr__(ref, name, value)
    assert list(values) == [f.name for f in dataclasses.fields(cls)]
    for msg in (cls(**values), cls(*values.values())):
        assert msg == ref and vars(msg) == vars(ref)
        assert encode(msg) == encode(ref)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(msg, next(iter(values)), None)
    with pytest.raises(TypeError):
        cls(*list(values.values())[:-1])  # a field missing is still an error


def test_encode_writes_each_class_its_own_tag() -> None:
    """C encodes the message classes it was given (swarm.native.bind) by their own layouts; a
    class derived from one of them must still encode its own tag."""
    from dataclasses import dataclass

    cmd = messages.Command(1, 2, 3, 0.5, [1.0, 2.0, 3.0], 0.1)
    first = encode(cmd)
    assert encode(cmd) == first == encode_reference(cmd)

    @dataclass(frozen=True)
    class Derived(messages.Command):
        TAG = "derived"  # (not annotated: a class attribute, not a field)

    derived = Derived(1, 2, 3, 0.5, [1.0, 2.0, 3.0], 0.1)
    assert msgpack.unpackb(encode(derived))[1] == "derived"
    assert encode(derived) == encode_reference(derived)
    assert msgpack.unpackb(encode(derived))[2:] == msgpack.unpackb(first)[2:]
    assert msgpack.unpackb(encode(cmd))[1] == "cmd"
