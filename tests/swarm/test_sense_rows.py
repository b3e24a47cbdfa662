"""messages.sense_rows: an agent's own rows of the world's SenseAll / SenseBatch. On every
well-formed message it gives what decoding the whole message and taking the row gives, bit for
bit; on a bad one it raises the same WireError kind; it checks only the values of the rows it
returns (another agent's corrupt row is that agent's to refuse)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm.messages import (ABSURD, SCHEMA_VERSION, Sense, SenseAll, SenseBatch, WireError,
                            own_senseall, sense_rows, sense_rows_checked)

SETTINGS = settings(deadline=None, max_examples=150, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
FLOATS = st.floats(-ABSURD, ABSURD, allow_nan=False)


# The definition: decode and check the whole message, then take the agent's row.
whole_then_row = sense_rows_checked


def same(got: list[Sense], want: list[Sense]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert (g.agent, g.seq, g.tick) == (w.agent, w.seq, w.tick)
        assert type(g.t) is float and g.t.hex() == w.t.hex()
        for x, y in ((g.a, w.a), (g.b, w.b)):
            assert x.dtype == y.dtype == np.float64 and x.shape == y.shape == (3,)
            assert x.tobytes() == y.tobytes()  # bits: -0.0, subnormals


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
    payload = msg.to_msgpack()
    same(sense_rows(payload, agent_id, n, period), whole_then_row(payload, agent_id, n, period))
    same(sense_rows(msg, agent_id, n, period), whole_then_row(msg, agent_id, n, period))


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
    "absurd in my row": msgpack.packb(_body(f6=[0.5] * 5 + [1e300] + [0.5] * 6)),
    "int in my row": msgpack.packb(_body(f5=[0.5] * 4 + [1] + [0.5] * 7)),
    "batch count mismatch": SenseBatch(3, 2, np.zeros(2), np.zeros(12), np.zeros(12))
    .to_msgpack(),
    "batch t short": msgpack.packb([SCHEMA_VERSION, "senses", 3, 2, [0.0], [0.5] * 24,
                                    [0.5] * 24]),
    "batch nan in my row": msgpack.packb([SCHEMA_VERSION, "senses", 3, 2, [0.0, 0.001],
                                          [0.5] * 15 + [math.nan] + [0.5] * 8, [0.5] * 24]),
}


@pytest.mark.parametrize("as_lists", [False, True])
@pytest.mark.parametrize("name", list(BAD))
def test_a_bad_message_raises_what_decoding_it_raises(name: str, as_lists: bool) -> None:
    payload = BAD[name]
    want = _kind(payload)
    assert want is not None, "the case must be bad for the definition too"
    with pytest.raises(WireError) as err:
        sense_rows(payload, 2, 4, 1, as_lists=as_lists)
    assert err.value.kind == want


def test_another_agents_corrupt_row_is_theirs_to_refuse() -> None:
    a = [0.5] * 12
    a[9] = math.nan  # agent 4's row
    payload = msgpack.packb(_body(f5=a))
    assert _kind(payload) == "non_finite"  # decoding the whole message refused it
    rows = sense_rows(payload, 2, 4, 1)  # agent 2 uses its own row
    assert rows[0].a.tolist() == [0.5] * 3
    with pytest.raises(WireError) as err:
        sense_rows(payload, 4, 4, 1)
    assert err.value.kind == "non_finite"


@SETTINGS
@given(messages())
def test_rows_as_lists_carry_the_same_floats(case) -> None:
    msg, n, period, agent_id = case
    payload = msg.to_msgpack()
    listed = sense_rows(payload, agent_id, n, period, as_lists=True)
    want = whole_then_row(payload, agent_id, n, period)
    assert len(listed) == len(want)
    for g, w in zip(listed, want):
        assert (g.agent, g.seq, g.tick, g.t.hex()) == (w.agent, w.seq, w.tick, w.t.hex())
        for x, y in ((g.a, w.a), (g.b, w.b)):
            assert type(x) is list and len(x) == 3 and all(type(v) is float for v in x)
            assert np.array(x).tobytes() == y.tobytes()


# ---- own_senseall: the agents' fast lane reads its row with it ---------------------------------


def _lane_equals_rows(payload, agent_id: int, n: int, period: int) -> bool:
    """own_senseall() gives what sense_rows(as_lists=True) gives as its one row, or None;
    True if it gave a row."""
    got = own_senseall(payload, agent_id, n)
    if got is None:
        return False
    rows = sense_rows(payload, agent_id, n, period, as_lists=True)
    assert len(rows) == 1
    row = rows[0]
    seq, tick, t, a, b = got
    assert (seq, tick, t.hex()) == (row.seq, row.tick, row.t.hex())
    assert type(a) is list and type(b) is list
    assert np.array(a).tobytes() == np.array(row.a).tobytes()
    assert np.array(b).tobytes() == np.array(row.b).tobytes()
    return True


@SETTINGS
@given(messages())
def test_own_senseall_reads_every_well_formed_senseall_and_nothing_else(case) -> None:
    msg, n, period, agent_id = case
    payload = msg.to_msgpack()
    assert _lane_equals_rows(payload, agent_id, n, period) == (type(msg) is SenseAll)
    assert own_senseall(msg, agent_id, n) is None  # a message handed over in memory


@SETTINGS
@given(st.integers(0, 6), st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63 - 1),
                                    st.floats(), st.text(max_size=3),
                                    st.lists(st.floats(), max_size=14)))
def test_own_senseall_takes_a_mutated_field_only_as_sense_rows_does(j: int, value) -> None:
    """One field changed to anything: own_senseall() either leaves the message to
    sense_rows() or reads what sense_rows() reads; it never raises."""
    body = _body()
    body[j] = value
    payload = msgpack.packb(body)
    try:
        sense_rows(payload, 2, 4, 1, as_lists=True)
    except WireError:
        assert own_senseall(payload, 2, 4) is None
        return
    _lane_equals_rows(payload, 2, 4, 1)


@pytest.mark.parametrize("name", list(BAD))
def test_own_senseall_leaves_every_bad_message_to_sense_rows(name: str) -> None:
    assert own_senseall(BAD[name], 2, 4) is None


def test_own_senseall_reads_only_its_own_row() -> None:
    a = [0.5] * 12
    a[9] = math.nan  # agent 4's row: agent 2 still reads its own, agent 4 leaves it
    payload = msgpack.packb(_body(f5=a))
    assert own_senseall(payload, 2, 4)[3] == [0.5] * 3
    assert own_senseall(payload, 4, 4) is None
    assert own_senseall(payload, 5, 4) is None  # no such agent
    assert own_senseall(msgpack.packb(_body()), 2, 5) is None  # not 5 agents wide
