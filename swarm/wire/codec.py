"""The wire format of every message, and its checked decoding.

A message travels as a msgpack array ``[SCHEMA_VERSION, tag, field, ...]`` (fields in the
order of swarm.wire.messages), vectors as lists of float64 (msgpack doubles, so values cross
the wire bit for bit). :func:`decode` accepts exactly what :func:`encode` can produce within
the schema's limits and raises :class:`WireError` naming the first thing wrong with anything
else; a role drops such a message and counts it by kind.

:func:`encode`, :func:`decode` and :func:`sense_rows` have a backend (swarm.native) for the
messages of a lockstep tick: a Command, an agent's row of a SenseAll.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from swarm import native
from swarm.wire.bodies import check_end, parse
from swarm.wire.messages import (ABSURD_SCALAR, MAX_MESSAGE_BYTES, MAX_TEXT,
                                 SCHEMA_VERSION, TYPES, Command, Control, Frames, Message,
                                 Payload, Sense, SenseAll, SenseBatch, WireError)

_packer = msgpack.Packer(use_bin_type=True)


def _vector(v: Any) -> list[float]:
    """A vector field as the list of floats it travels as."""
    return np.asarray(v, dtype=float).ravel().tolist()


@native.accelerated
def encode(msg: Message) -> bytes:
    """The message's bytes on the wire."""
    body: list[Any] = [SCHEMA_VERSION, msg.TAG]
    for name, kind in msg.spec():
        v = getattr(msg, name)
        body.append(_vector(v) if kind is None else v)
    return _packer.pack(body)


def _short(value: Any, most: int = 40) -> str:
    """A value from the wire as an error message may quote it: its repr, cut to ``most``."""
    text = repr(value)
    return text if len(text) <= most else text[:most] + "..."


def _unpack(data: Any) -> list:
    """The envelope [version, tag, ...] of a payload; raises WireError if it is not one."""
    if type(data) is not bytes:
        raise WireError("malformed", f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError("malformed", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, list) or len(body) < 2:
        raise WireError("malformed", "expected [version, tag, ...]")
    version = body[0]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError("unknown_version", f"schema version {_short(version)}, expected "
                                           f"{SCHEMA_VERSION}")
    return body


def _floats(tag: str, name: str, v: Any) -> list[float]:
    """A vector field's value checked: a list of finite floats."""
    if type(v) is not list:
        raise WireError("malformed", f"{tag}.{name}: expected a list of floats")
    for x in v:
        if type(x) is not float:
            raise WireError("malformed", f"{tag}.{name}: expected a list of floats")
        if not -math.inf < x < math.inf:  # (NaN fails it too)
            raise WireError("non_finite", f"{tag}.{name}")
    return v


def _scalar(tag: str, name: str, kind: type, v: Any) -> Any:
    """A scalar field's value checked (an int where a float is expected is converted)."""
    if kind is float and type(v) is int:
        v = float(v)
    if type(v) is not kind:
        raise WireError("malformed", f"{tag}.{name}: expected {kind.__name__}")
    if kind is float and not math.isfinite(v):
        raise WireError("non_finite", f"{tag}.{name}")
    if kind is int and abs(v) > ABSURD_SCALAR:
        raise WireError("absurd", f"{tag}.{name}: |x| > {ABSURD_SCALAR:g}")
    if kind is str and len(v) > MAX_TEXT:
        raise WireError("oversized", f"{tag}.{name}: {len(v)} characters")
    return v


def _fields(cls: type[Message], items: list[Any]) -> Message:
    spec = cls.spec()
    if len(items) != len(spec):
        raise WireError("malformed", f"{cls.TAG}: expected {len(spec)} fields, got "
                                     f"{len(items)}")
    return cls(*[_floats(cls.TAG, name, v) if kind is None else _scalar(cls.TAG, name, kind, v)
                 for (name, kind), v in zip(spec, items)])


@native.accelerated
def decode(data: bytes, expect: type[Message] | tuple[type[Message], ...] | None = None
           ) -> Message:
    """Parse one message from the wire, of type ``expect`` (or one of several) if given;
    raises WireError on anything that is not one of ours. Vectors come as lists of floats."""
    body = _unpack(data)
    tag = body[1]
    cls = TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None or not (expect is None or cls is expect
                           or (isinstance(expect, tuple) and cls in expect)):
        raise WireError("unexpected_type", f"tag {_short(tag)}")
    return _fields(cls, body[2:])


def receive(payload: Payload, expect: type[Message] | tuple[type[Message], ...]) -> Any:
    """A received payload as a message of type ``expect`` (or one of several): bytes are
    decoded (and checked); a Message handed over by an in-memory bus is only type-checked."""
    if isinstance(payload, Message):
        if type(payload) is not expect and not (isinstance(expect, tuple)
                                                 and type(payload) in expect):
            raise WireError("unexpected_type", f"tag {payload.TAG!r}")
        return payload
    return decode(payload, expect)


#: The last measurement payload sense_rows() unpacked, and its envelope (never changed there):
#: the K agents of a host (swarm.runtime.group) hand it the same bytes object in turn.
_last_sense: list = [None, None]


@native.accelerated
def sense_rows(payload: Payload, agent_id: int, n: int, period: int) -> list[Sense]:
    """Agent ``agent_id``'s own measurements in a SenseAll or SenseBatch of ``n`` agents, as
    Sense messages, one per control period it carries (tick = seq * period).

    It checks the message's envelope, its scalars and its shape (6n values per period) as
    decode() would, but the values of this agent's rows only (6 of 6n per period): it uses
    nothing else, and another agent's corrupt row is that agent's to refuse. Checking every
    value in every agent would make a tick's measurements cost O(N^2) over the swarm.
    A message handed over in memory is taken as it is (the world made it)."""
    if isinstance(payload, Message):
        msg = receive(payload, (SenseAll, SenseBatch))
        batches = [msg] if type(msg) is SenseAll else msg.split(period)
        return [_row(b.seq, b.tick, b.t, b.a, b.b, agent_id, n) for b in batches]
    if payload is _last_sense[0]:  # the agents of a host read one message each in turn
        body = _last_sense[1]
    else:
        body = _unpack(payload)
        _last_sense[:] = payload, body
    tag = body[1]
    if tag not in ("senseall", "senses"):
        raise WireError("unexpected_type", f"tag {_short(tag)}")
    if len(body) != 7:
        raise WireError("malformed", f"{tag}: expected 5 fields, got {len(body) - 2}")
    _, _, seq, second, t, a, b = body
    seq = _scalar(tag, "seq", int, seq)
    if type(a) is not list or type(b) is not list:
        raise WireError("malformed", f"{tag}: expected lists of floats")
    if tag == "senseall":
        return [_row(seq, _scalar(tag, "tick", int, second), _scalar(tag, "t", float, t),
                     a, b, agent_id, n)]
    count = _scalar(tag, "count", int, second)
    t = _floats(tag, "t", t)
    width = 3 * n
    if count <= 0 or len(t) != count or len(a) != count * width or len(b) != len(a):
        raise WireError("malformed", "senses: sizes do not match count")
    return [_row(seq + j, (seq + j) * period, t[j], a[j * width:(j + 1) * width],
                 b[j * width:(j + 1) * width], agent_id, n, tag) for j in range(count)]


def _row(seq: int, tick: int, t: float, a: Any, b: Any, agent_id: int, n: int,
         tag: str = "senseall") -> Sense:
    """Agent ``agent_id``'s row of one period's measurements a, b (3n values each) of a
    message ``tag``."""
    if len(a) != 3 * n or len(b) != 3 * n:
        raise WireError("malformed", f"{tag}: expected {3 * n} values")
    i = 3 * (agent_id - 1)
    if not 0 <= i < 3 * n:
        raise WireError("malformed", f"{tag}: no row for agent {agent_id}")
    ra, rb = a[i:i + 3], b[i:i + 3]
    if type(ra) is list:  # from the wire (in memory: the world's arrays, as they are)
        ra, rb = _floats(tag, "a", ra), _floats(tag, "b", rb)
    return Sense(agent_id, seq, tick, float(t), ra, rb)


#: What the backend's encode() writes of each message class without a text field: its tag
#: and, per field, its name and kind (i int, f float, v vector).
_LAYOUTS = {cls: (cls.TAG.encode(), tuple((name, b"v" if kind is None else
                                           (b"i" if kind is int else b"f"))
                                          for name, kind in cls.spec()))
            for cls in TYPES.values() if all(kind is not str for _, kind in cls.spec())}
native.bind(Command=Command, Sense=Sense, layouts=_LAYOUTS)


def next_frames(payload: Payload, tick: int, n: int, gaps: bool = False) -> Frames:
    """A Frames message decoded and checked as the world sends it: every tick once, in order,
    N agents wide. ``tick`` is the next one the receiver expects; raises WireError
    (``out_of_order`` for a batch that does not follow). With ``gaps`` (realtime, where the
    world drops the frames a receiver cannot take) a batch may start past ``tick``: the
    receiver counts the ticks it missed."""
    batch = receive(payload, Frames)
    width = batch.check()
    if not (batch.tick == tick or (gaps and batch.tick > tick)) or width != 3 * n:
        raise WireError("out_of_order", f"frames of tick {batch.tick} ({width // 3} agents), "
                                        f"expected tick {tick}")
    return batch


def control_of(payload: Payload, what: str) -> Control | None:
    """``payload`` as a Control of kind ``what`` (a key's other kind of message: a rejoin or a
    divergence on a command key, an end on the measurement or frame key), else None."""
    try:
        ctl = receive(payload, Control)
    except WireError:
        return None
    return ctl if ctl.what == what else None


def end_tick(payload: Payload) -> int | None:
    """The tick of the world's Control 'end' (the run ended there, before its last tick: no
    frame and no measurement from that tick on), if ``payload`` is one, else None; raises
    WireError for an 'end' whose body is not {tick}."""
    ctl = control_of(payload, "end")
    return None if ctl is None else check_end(parse(ctl.info, "end"))["tick"]


def ack(tick: int) -> Control:
    """A frame consumer's acknowledgement: it has taken the frames of ticks 0 .. tick - 1."""
    return Control("ack", str(int(tick)))


def ack_tick(payload: Any, ticks: int) -> int:
    """The tick of a Control 'ack' (swarm.wire.keys.ack) of a run of ``ticks`` ticks; raises
    WireError for anything else."""
    ctl = receive(payload, Control)
    if ctl.what != "ack" or not ctl.info.isdigit() or int(ctl.info) > ticks:
        raise WireError("malformed", f"ack: expected a tick in 0..{ticks}")
    return int(ctl.info)
