"""swarm.wire.codec.sense_rows: an agent's own rows of the world's SenseAll / SenseBatch. On
every well-formed message it gives what decoding the whole message and taking the row gives, bit
for bit; on a bad one it raises the same WireError kind; it checks only the values of the rows it
returns (another agent's corrupt row is that agent's to refuse). Its C version (swarm._fast, the
agents' usual tick) gives what its Python reference gives, and answers a well-formed SenseAll
itself."""

from __future__ import annotations

import contextlib
import math
from typing import Any, Iterator

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm import native
from swarm.wire.codec import encode, receive, sense_rows
from swarm.wire.messages import SCHEMA_VERSION, Sense, SenseAll, SenseBatch, WireError

SETTINGS = settings(deadline=None, max_examples=150, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
FLOATS = st.floats(allow_nan=False, allow_infinity=False)


#: sense_rows' Python definition (the same function when the C backend is off).
reference = native.REFERENCES["sense_rows"]


def whole_then_row(payload: Any, agent_id: int, n: int, period: int) -> list[Sense]:
    """The definition: decode and check the whole message, then take the agent's rows."""
    msg = receive(payload, (SenseAll, SenseBatch))
    rows = []
    for batch in [msg] if type(msg) is SenseAll else msg.split(period):
        if len(batch.a) != 3 * n or len(batch.b) != 3 * n:
            raise WireError("malformed", f"senseall: expected {3 * n} values")
        rows.append(batch.row(agent_id))
    return rows


def row_bytes(v: Any) -> bytes:
    """The bits of a row's a or b: a list of 3 floats or a float64 array of 3."""
    if type(v) is list:
        assert len(v) == 3 and all(type(x) is float for x in v)
        return np.array(v, dtype=float).tobytes()
    assert type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (3,)
    return v.tobytes()


def same(got: list[Sense], want: list[Sense]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert type(g) is Sense
        assert (g.agent, g.seq, g.tick) == (w.agent, w.seq, w.tick)
        assert all(type(x) is int for x in (g.agent, g.seq, g.tick))
        assert type(g.t) is float and g.t.hex() == w.t.hex()
        for x, y in ((g.a, w.a), (g.b, w.b)):
            assert row_bytes(x) == row_bytes(y)  # bits: -0.0, subnormals


def rows_or_error(f: Any, payload: Any, agent_id: int, n: int, period: int) -> Any:
    try:
        return f(payload, agent_id, n, period)
    except WireError as err:
        return err


def same_outcome(got: Any, want: Any) -> None:
    """The same rows, bit for bit, or a WireError of the same kind and text."""
    if isinstance(want, WireError):
        assert isinstance(got, WireError), got
        assert (got.kind, str(got)) == (want.kind, str(want))
    else:
        assert not isinstance(got, WireError), got
        same(got, want)


@contextlib.contextmanager
def falling_back(fast: Any) -> Iterator[list]:
    """The calls C's sense_rows hands to its Python reference while the block runs (the
    reference still answers them)."""
    if not native.ENABLED:
        pytest.skip("the C backend is switched off (SWARM_PURE_PYTHON=1)")
    calls: list = []

    def spy(*args: Any, **kw: Any) -> Any:
        calls.append(args)
        return reference(*args, **kw)

    fast.fallback("sense_rows", spy)
    try:
        yield calls
    finally:
        fast.fallback("sense_rows", reference)


def c_answers(fast: Any, payload: Any, agent_id: int, n: int, period: int = 1) -> bool:
    """sense_rows() gives what its reference gives; True if C answered it itself, and then with
    one row whose a and b are lists of 3 floats."""
    with falling_back(fast) as calls:
        got = rows_or_error(sense_rows, payload, agent_id, n, period)
    same_outcome(got, rows_or_error(reference, payload, agent_id, n, period))
    if calls:
        return False
    assert type(got) is list and len(got) == 1
    assert type(got[0].a) is list and type(got[0].b) is list
    return True


@st.composite
def messages(draw):
    n = draw(st.integers(2, 40))
    period = draw(st.integers(1, 3))
    count = draw(st.integers(1, 4))
    seq = draw(st.integers(0, 10**6))
    vec = st.lists(FLOATS, min_size=3 * n * count, max_size=3 * n * count)
    a, b = np.array(draw(vec)), np.array(draw(vec))
    t = np.array(draw(st.lists(st.floats(0, 1e6), min_size=count, max_size=count)))
    if count == 1 and draw(st.booleans()):
        msg = SenseAll(seq, seq * period, float(t[0]), a, b)
    else:
        msg = SenseBatch(seq, count, t, a, b)
    return msg, n, period, draw(st.integers(1, n))


@SETTINGS
@given(messages())
def test_equals_decoding_the_whole_message(case) -> None:
    msg, n, period, agent_id = case
    payload = encode(msg)
    same(sense_rows(payload, agent_id, n, period), whole_then_row(payload, agent_id, n, period))
    same(sense_rows(msg, agent_id, n, period), whole_then_row(msg, agent_id, n, period))
    same(reference(payload, agent_id, n, period), whole_then_row(payload, agent_id, n, period))
    same(reference(msg, agent_id, n, period), whole_then_row(msg, agent_id, n, period))


def _body(n: int = 4, **change) -> list:
    a = [0.5] * (3 * n)
    body = [SCHEMA_VERSION, "senseall", 7, 7, 0.007, a, list(a)]
    for index, value in change.items():
        body[int(index[1:])] = value
    return body


def _kind(payload, agent_id: int = 2, n: int = 4) -> str | None:
    try:
        whole_then_row(payload, agent_id, n, 1)
    except WireError as err:
        return err.kind
    return None


BAD = {
    "not msgpack": b"\x00\xffnot msgpack",
    "truncated": msgpack.packb(_body())[:-5],
    "wrong version": msgpack.packb(_body(f0=2)),
    "bool version": msgpack.packb(_body(f0=True)),
    "other tag": msgpack.packb(_body(f1="sense")),
    "unknown tag": msgpack.packb(_body(f1="nope")),
    "too few values": msgpack.packb(_body(f5=[0.5] * 9)),
    "b shorter than a": msgpack.packb(_body(f6=[0.5] * 9)),
    "vector not a list": msgpack.packb(_body(f5="abc")),
    "seq a float": msgpack.packb(_body(f2=7.0)),
    "tick absurd": msgpack.packb(_body(f3=10**18)),
    "t infinite": msgpack.packb(_body(f4=math.inf)),
    "nan in my row": msgpack.packb(_body(f5=[0.5] * 3 + [math.nan] + [0.5] * 8)),
    "infinite in my row": msgpack.packb(_body(f6=[0.5] * 5 + [math.inf] + [0.5] * 6)),
    "int in my row": msgpack.packb(_body(f5=[0.5] * 4 + [1] + [0.5] * 7)),
    "batch count mismatch": encode(SenseBatch(3, 2, np.zeros(2), np.zeros(12), np.zeros(12))),
    "batch t short": msgpack.packb([SCHEMA_VERSION, "senses", 3, 2, [0.0], [0.5] * 24,
                                    [0.5] * 24]),
    "batch nan in my row": msgpack.packb([SCHEMA_VERSION, "senses", 3, 2, [0.0, 0.001],
                                          [0.5] * 15 + [math.nan] + [0.5] * 8, [0.5] * 24]),
}


@pytest.mark.parametrize("name", list(BAD))
def test_a_bad_message_raises_what_decoding_it_raises(name: str) -> None:
    payload = BAD[name]
    want = _kind(payload)
    assert want is not None, "the case must be bad for the definition too"
    for f in (sense_rows, reference):
        with pytest.raises(WireError) as err:
            f(payload, 2, 4, 1)
        assert err.value.kind == want


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1, "x", None])
def test_another_agents_corrupt_row_is_theirs_to_refuse(bad: Any) -> None:
    a = [0.5] * 12
    a[9] = bad  # agent 4's row
    payload = msgpack.packb(_body(f5=a))
    assert _kind(payload) in ("non_finite", "malformed")  # the whole message: refused
    for f in (sense_rows, reference):
        rows = f(payload, 2, 4, 1)  # agent 2 uses its own row
        assert np.asarray(rows[0].a).tolist() == [0.5] * 3
        with pytest.raises(WireError) as err:
            f(payload, 4, 4, 1)
        assert err.value.kind == _kind(payload)


# ---- the C sense_rows: the agents' usual tick reads its row with it ---------------------------


@SETTINGS
@given(messages())
def test_c_answers_every_well_formed_senseall_and_leaves_the_rest(fast, case) -> None:
    """C reads an agent's row of a well-formed SenseAll itself (as lists of 3 floats), the
    reference's rows bit for bit; a SenseBatch and a message handed over in memory it leaves to
    the reference."""
    msg, n, period, agent_id = case
    payload = encode(msg)
    assert c_answers(fast, payload, agent_id, n, period) == (type(msg) is SenseAll)
    assert not c_answers(fast, msg, agent_id, n, period)  # a message handed over in memory


@SETTINGS
@given(st.integers(0, 6), st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63 - 1),
                                    st.floats(), st.text(max_size=3),
                                    st.lists(st.floats(), max_size=14)))
def test_c_takes_a_mutated_field_as_the_reference_does(fast, j: int, value) -> None:
    """One field changed to anything: C either leaves the message to the reference or reads
    what the reference reads; whatever the reference raises, sense_rows raises."""
    body = _body()
    body[j] = value
    payload = msgpack.packb(body)
    for agent_id in (1, 2, 4):
        c_answers(fast, payload, agent_id, 4)


@pytest.mark.parametrize("name", list(BAD))
def test_c_leaves_every_bad_message_to_the_reference(fast, name: str) -> None:
    assert not c_answers(fast, BAD[name], 2, 4)


def test_c_reads_only_its_own_row(fast) -> None:
    a = [0.5] * 12
    a[9] = math.nan  # agent 4's row: agent 2 still reads its own, agent 4 leaves it
    payload = msgpack.packb(_body(f5=a))
    assert c_answers(fast, payload, 2, 4)
    assert sense_rows(payload, 2, 4, 1)[0].a == [0.5] * 3
    assert not c_answers(fast, payload, 4, 4)
    assert not c_answers(fast, payload, 5, 4)  # no such agent
    assert not c_answers(fast, payload, 0, 4)
    assert not c_answers(fast, msgpack.packb(_body()), 2, 5)  # not 5 agents wide
    assert c_answers(fast, msgpack.packb(_body()), 2, 4)
