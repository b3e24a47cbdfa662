"""Messages between processes: small frozen values with an explicit msgpack form.

Every message travels as a msgpack array ``[SCHEMA_VERSION, tag, field, ...]``. Vectors travel
as lists of floats (msgpack doubles, so float64 values cross the wire bit for bit).
:func:`decode` checks the version, the tag, the field count and the types, and raises
:class:`WireError` (with a ``kind`` for per-kind counting) on anything else.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, fields
from typing import Any, Callable, ClassVar

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 8 << 20  # a report of a run of hundreds of agents fits
#: Anything larger in magnitude than this in a state or command is treated as corrupt.
ABSURD = 1e9
#: Scalars (ticks, sequence numbers, times, phi) above this are corrupt too.
ABSURD_SCALAR = 1e15
MAX_TEXT = 1 << 20  # characters in a text field (reports carry JSON statistics)


class WireError(ValueError):
    """A message that is not one of ours; ``kind`` names what was wrong with it."""

    def __init__(self, kind: str, detail: str):
        self.kind = kind
        super().__init__(f"{kind}: {detail}")


_KINDS = {"int": int, "float": float, "str": str}
_F8 = np.dtype(float)
_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's msgpack Packer: the same bytes as msgpack.packb, without building a
    Packer per message (half of an encode's cost on the hot path)."""
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    return packer


@dataclass(frozen=True)
class Message:
    TAG: ClassVar[str] = ""
    VECTORS: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def spec(cls) -> list[tuple[str, type | None]]:
        """(name, scalar type or None for a vector) per field, computed once per class."""
        cached = cls.__dict__.get("_spec")
        if cached is None:
            cached = [(f.name, None if f.name in cls.VECTORS else _KINDS[str(f.type)])
                      for f in fields(cls)]
            setattr(cls, "_spec", cached)
        return cached

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.to_msgpack = Message.to_msgpack  # its own encoder, not a parent's compiled one

    def to_msgpack(self) -> bytes:
        """The message's bytes on the wire. The first call compiles the class's encoder and
        puts it in the class's place of this method, so later calls are that one call."""
        encode = _compile_encode(type(self))
        setattr(type(self), "to_msgpack", encode)
        return encode(self)

    @classmethod
    def packer(cls, own: bool = False) -> Callable[..., bytes]:
        """A function of the field values (in field order) that returns the bytes to_msgpack()
        gives for the message they make, without making it (a hot path's encoder). ``own``:
        one with a msgpack Packer of its own, for one thread only (it skips finding the
        thread's Packer on every call)."""
        if own:
            return _compile_pack(cls, msgpack.Packer(use_bin_type=True))
        pack = cls.__dict__.get("_pack")
        if pack is None:
            pack = _compile_pack(cls)
            setattr(cls, "_pack", pack)
        return pack

    def _to_msgpack_generic(self) -> bytes:
        """to_msgpack() by the definition: a loop over the spec (the generated encoder's
        reference in the tests)."""
        body: list[Any] = [SCHEMA_VERSION, self.TAG]
        for name, kind in self.spec():
            v = getattr(self, name)
            if kind is None:
                v = _vector(v)
            body.append(v)
        return _packer().pack(body)

    @classmethod
    def from_fields(cls, items: list[Any]) -> "Message":
        """The message from its decoded fields; raises WireError naming the first bad one."""
        fast = cls.__dict__.get("_fast")
        if fast is None:
            fast = _compile_fast(cls)
            setattr(cls, "_fast", fast)
        return fast(items)

    @classmethod
    def _from_fields_checked(cls, items: list[Any]) -> "Message":
        """from_fields() step by step: the path that names what is wrong (and the definition
        of what is accepted; _compile_fast's code accepts a subset of it, the usual case)."""
        spec = cls.spec()
        if len(items) != len(spec):
            raise WireError("malformed", f"{cls.TAG}: expected {len(spec)} fields, "
                                         f"got {len(items)}")
        values = {}
        for (name, kind), v in zip(spec, items):
            if kind is None:
                if not isinstance(v, list):
                    raise WireError("malformed", f"{cls.TAG}.{name}: expected a list of floats")
                # Plain Python checks: on the 3 to 40 floats of our messages they cost a
                # fraction of numpy's per-call overhead, and decoding is on the hot path.
                for x in v:
                    if type(x) is not float:
                        raise WireError("malformed", f"{cls.TAG}.{name}: expected a list of "
                                                     f"floats")
                    if not -ABSURD <= x <= ABSURD:
                        if x != x or x in (math.inf, -math.inf):
                            raise WireError("non_finite", f"{cls.TAG}.{name}")
                        raise WireError("absurd", f"{cls.TAG}.{name}: |x| > {ABSURD:g}")
                values[name] = np.array(v, dtype=float)
            else:
                if kind is float and type(v) is int:
                    v = float(v)
                if type(v) is not kind:
                    raise WireError("malformed", f"{cls.TAG}.{name}: expected {kind.__name__}")
                if kind is float and not math.isfinite(v):
                    raise WireError("non_finite", f"{cls.TAG}.{name}")
                if kind is not str and abs(v) > ABSURD_SCALAR:
                    raise WireError("absurd", f"{cls.TAG}.{name}: |x| > {ABSURD_SCALAR:g}")
                if kind is str and len(v) > MAX_TEXT:
                    raise WireError("oversized", f"{cls.TAG}.{name}: {len(v)} characters")
                values[name] = v
        return cls(**values)


def _vector(v: Any) -> list[float]:
    """A vector field as the list of floats it travels as."""
    if type(v) is np.ndarray and v.ndim == 1 and v.dtype == _F8:
        return v.tolist()
    return np.asarray(v, dtype=float).ravel().tolist()


def _compile_encode(cls: type[Message]):
    """to_msgpack() for ``cls`` with its fields written out (the same bytes as the loop over
    the spec in _to_msgpack_generic, without its per-field Python overhead on the hot path)."""
    return _compile_packing(cls, lambda name: f"self.{name}", "encode(self)")


def _compile_pack(cls: type[Message], packer: msgpack.Packer | None = None):
    """pack(*field values) for ``cls``: to_msgpack() of the message those values would make,
    without making it (the same code as _compile_encode's, on arguments); with ``packer``,
    packed by that one instead of the calling thread's."""
    names = [name for name, _ in cls.spec()]
    return _compile_packing(cls, lambda name: name, f"pack({', '.join(names)})", packer)


def _compile_packing(cls: type[Message], ref: Callable[[str], str], signature: str,
                     packer: msgpack.Packer | None = None):
    items = [str(SCHEMA_VERSION), "TAG"]
    for name, kind in cls.spec():
        v = ref(name)
        if kind is None:  # an array of float64, or a list of floats kept as it is
            # (_x, not a field's name: pack() has the fields as its arguments)
            items.append(f"(_x.tolist() if type(_x := {v}) is ndarray and _x.ndim == 1 "
                         f"and _x.dtype == F8 else _x if type(_x) is list and "
                         f"FLOAT.issuperset(map(type, _x)) else vector(_x))")
        else:
            items.append(v)
    # the thread's Packer without a call to _packer() once it exists
    call = '(getattr(local, "packer", None) or packer()).pack' if packer is None else "bound"
    source = f"def {signature}:\n    return {call}([{', '.join(items)}])"
    scope = {"packer": _packer, "local": _local,
             "bound": packer.pack if packer is not None else None,
             "TAG": cls.TAG, "ndarray": np.ndarray, "F8": _F8, "vector": _vector,
             "FLOAT": {float}}
    exec(source, scope)
    return scope[signature.split("(")[0]]


def _compile_fast(cls: type[Message]):
    """A from_fields for ``cls`` with its checks written out per field, for the hot path (a
    generic loop over the spec costs about 2 us per message in Python). It accepts exactly the
    well-formed messages that need no conversion (an int where a float is expected, say) and
    hands anything else to _from_fields_checked, which converts or raises the precise error."""
    spec = cls.spec()
    names = [f"f{j}" for j in range(len(spec))]
    lines = ["def fast(items):",
             f"    if len(items) != {len(spec)}:",
             "        return checked(items)",
             f"    {', '.join(names)}{',' if len(names) == 1 else ''} = items"]
    for name, (_, kind) in zip(names, spec):
        if kind is None:
            # short lists: a Python loop; long ones: the element types in one C pass, then
            # the range in numpy (NaN fails it too)
            lines += [f"    if type({name}) is not list:",
                      "        return checked(items)",
                      f"    if len({name}) > LONG:",
                      f"        if set(map(type, {name})) != FLOAT:",
                      "            return checked(items)",
                      f"        {name} = array({name}, dtype=float)",
                      f"        if not (absolute({name}) <= ABSURD).all():",
                      "            return checked(items)",
                      "    else:",
                      f"        for x in {name}:",
                      "            if type(x) is not float or not -ABSURD <= x <= ABSURD:",
                      "                return checked(items)",
                      f"        {name} = array({name}, dtype=float)"]
        elif kind is str:
            lines += [f"    if type({name}) is not str or len({name}) > MAX_TEXT:",
                      "        return checked(items)"]
        else:
            lines += [f"    if type({name}) is not {kind.__name__} "
                      f"or not -ABSURD_SCALAR <= {name} <= ABSURD_SCALAR:",
                      "        return checked(items)"]
    lines.append(f"    return cls({', '.join(names)})")
    scope = {"checked": cls._from_fields_checked, "cls": cls, "array": np.array,
             "absolute": np.absolute, "FLOAT": {float}, "LONG": 16,
             "ABSURD": ABSURD, "ABSURD_SCALAR": ABSURD_SCALAR, "MAX_TEXT": MAX_TEXT}
    exec("\n".join(lines), scope)
    return scope["fast"]


@dataclass(frozen=True)
class Sense(Message):
    """World -> agent: the measurement sampled at ``tick``, sent at run time ``t`` [s] (sim
    time in lockstep, wall time since the start in realtime; the same holds for Command and
    Peer). For a follower, a = e_i [m] and
    b = nu_i [m/s] relative to its parent; for the leader, a = p_1 [m] and b = v_1 [m/s];
    world frame."""

    TAG: ClassVar[str] = "sense"
    VECTORS: ClassVar[tuple[str, ...]] = ("a", "b")
    agent: int
    seq: int
    tick: int
    t: float
    a: np.ndarray
    b: np.ndarray


@dataclass(frozen=True)
class Command(Message):
    """Agent -> world: the input u_i [m/s^2, world frame] computed at ``tick``, and phi_i [1/s]
    as the agent estimated it (0 for the leader)."""

    TAG: ClassVar[str] = "cmd"
    VECTORS: ClassVar[tuple[str, ...]] = ("u",)
    agent: int
    seq: int
    tick: int
    t: float
    u: np.ndarray
    phi: float


@dataclass(frozen=True)
class Peer(Message):
    """Agent i-1 -> agent i: its input u_{i-1} [m/s^2], for the communicated nominal law."""

    TAG: ClassVar[str] = "peer"
    VECTORS: ClassVar[tuple[str, ...]] = ("u",)
    agent: int
    seq: int
    tick: int
    t: float
    u: np.ndarray


@dataclass(frozen=True)
class Frame(Message):
    """World -> monitor and recorder: the ground truth at ``tick``: p, v [m, m/s] (N*3, agent id
    order, world frame) and the input u [m/s^2] applied over [t, t + dt)."""

    TAG: ClassVar[str] = "frame"
    VECTORS: ClassVar[tuple[str, ...]] = ("p", "v", "u")
    tick: int
    t: float
    p: np.ndarray
    v: np.ndarray
    u: np.ndarray


@dataclass(frozen=True)
class SenseAll(Message):
    """World -> every agent, one message per control tick: the measurements of all N agents
    (a, b as in Sense, N*3 each, agent id order). One put instead of N on the world's critical
    path; each agent takes its own row (``row``)."""

    TAG: ClassVar[str] = "senseall"
    VECTORS: ClassVar[tuple[str, ...]] = ("a", "b")
    seq: int
    tick: int
    t: float
    a: np.ndarray
    b: np.ndarray

    def row(self, agent_id: int) -> Sense:
        i = 3 * (agent_id - 1)
        return Sense(agent_id, self.seq, self.tick, self.t, self.a[i:i + 3], self.b[i:i + 3])


@dataclass(frozen=True)
class SenseBatch(Message):
    """World -> every agent, lockstep: the SenseAll of control periods seq .. seq + count - 1
    (t (count,), a and b (count*3N) as in SenseAll; tick = seq * period). The world sends one
    when it has run several periods ahead before it must wait for commands (a link latency of
    a tick or more lets it): one put and one decode instead of count."""

    TAG: ClassVar[str] = "senses"
    VECTORS: ClassVar[tuple[str, ...]] = ("t", "a", "b")
    seq: int
    count: int
    t: np.ndarray
    a: np.ndarray
    b: np.ndarray

    @classmethod
    def join(cls, items: list[SenseAll]) -> "SenseBatch":
        return cls(items[0].seq, len(items), np.array([m.t for m in items]),
                   np.concatenate([m.a for m in items]), np.concatenate([m.b for m in items]))

    def split(self, period: int) -> list[SenseAll]:
        """The SenseAll messages again; raises WireError if the sizes do not add up."""
        width, rem = divmod(len(self.a), self.count) if self.count > 0 else (0, 1)
        if rem or len(self.t) != self.count or len(self.b) != len(self.a) or width % 3:
            raise WireError("malformed", "senses: sizes do not match count")
        return [SenseAll(self.seq + j, (self.seq + j) * period, float(self.t[j]),
                         self.a[j * width:(j + 1) * width], self.b[j * width:(j + 1) * width])
                for j in range(self.count)]


@dataclass(frozen=True)
class CommandBatch(Message):
    """Agent -> world, lockstep: its commands of control periods seq .. seq + count - 1
    (t and phi (count,), u (count*3); tick = seq * period), when it could act on several
    periods at once (measurements that came in a SenseBatch, or together)."""

    TAG: ClassVar[str] = "cmds"
    VECTORS: ClassVar[tuple[str, ...]] = ("t", "u", "phi")
    agent: int
    seq: int
    count: int
    t: np.ndarray
    u: np.ndarray
    phi: np.ndarray

    @classmethod
    def join(cls, items: list[Command]) -> "CommandBatch":
        return cls(items[0].agent, items[0].seq, len(items), np.array([c.t for c in items]),
                   np.concatenate([c.u for c in items]), np.array([c.phi for c in items]))

    def split(self, period: int) -> list[Command]:
        """The Commands again; raises WireError if the sizes do not add up."""
        if self.count <= 0 or len(self.t) != self.count or len(self.phi) != self.count \
                or len(self.u) != 3 * self.count:
            raise WireError("malformed", "cmds: sizes do not match count")
        return [Command(self.agent, self.seq + j, (self.seq + j) * period, float(self.t[j]),
                        self.u[3 * j:3 * j + 3], float(self.phi[j]))
                for j in range(self.count)]


@dataclass(frozen=True)
class Frames(Message):
    """World -> monitor and recorder: the frames of ticks tick .. tick + count - 1 in one
    message (lockstep batches a few, realtime sends each tick at once): t (count,) and p, v, u
    (count*N*3) as in Frame."""

    TAG: ClassVar[str] = "frames"
    VECTORS: ClassVar[tuple[str, ...]] = ("t", "p", "v", "u")
    tick: int
    count: int
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    u: np.ndarray

    @classmethod
    def join(cls, frames: list[Frame]) -> "Frames":
        if type(frames[0].p) is list:  # a world on floats: flat lists travel as they are
            p: list[float] = []
            v: list[float] = []
            u: list[float] = []
            for f in frames:  # += of lists: a third of a comprehension's time
                p += f.p
                v += f.v
                u += f.u
            return cls(frames[0].tick, len(frames), [f.t for f in frames], p, v, u)
        return cls(frames[0].tick, len(frames), np.array([f.t for f in frames]),
                   np.concatenate([np.ravel(f.p) for f in frames]),
                   np.concatenate([np.ravel(f.v) for f in frames]),
                   np.concatenate([np.ravel(f.u) for f in frames]))

    def check(self) -> int:
        """Raise WireError unless the sizes add up to ``count`` frames; returns 3N."""
        n3, rem = divmod(len(self.p), self.count) if self.count > 0 else (0, 1)
        if rem or len(self.t) != self.count or len(self.v) != len(self.p) or \
                len(self.u) != len(self.p) or n3 % 3:
            raise WireError("malformed", "frames: sizes do not match count")
        return n3

    def split(self) -> list[Frame]:
        """The frames again; raises WireError if the sizes do not add up."""
        n3 = self.check()
        return [Frame(self.tick + j, float(self.t[j]), self.p[j * n3:(j + 1) * n3],
                      self.v[j * n3:(j + 1) * n3], self.u[j * n3:(j + 1) * n3])
                for j in range(self.count)]


@dataclass(frozen=True)
class Resume(Message):
    """World -> a restarted agent: the answer to its rejoin request. In lockstep, ``first`` is
    the first command seq the world still needs from it (the world is at ``tick``) and the
    agent's measurements of seqs from_seq .. from_seq + count - 1 travel again (t (count,),
    a and b (count*3) as in Sense), since they were sent while it was down. In realtime
    ``first`` is -1 and count 0. ``refused`` is empty, or why the world will not take it back
    (it was already declared lost)."""

    TAG: ClassVar[str] = "resume"
    VECTORS: ClassVar[tuple[str, ...]] = ("t", "a", "b")
    agent: int
    first: int
    tick: int
    from_seq: int
    count: int
    t: np.ndarray
    a: np.ndarray
    b: np.ndarray
    refused: str

    def senses(self, period: int) -> list[Sense]:
        """The measurements it carries; raises WireError if the sizes do not add up."""
        if self.count < 0 or len(self.t) != self.count or len(self.a) != 3 * self.count \
                or len(self.b) != 3 * self.count:
            raise WireError("malformed", "resume: sizes do not match count")
        return [Sense(self.agent, self.from_seq + j, (self.from_seq + j) * period,
                      float(self.t[j]), self.a[3 * j:3 * j + 3], self.b[3 * j:3 * j + 3])
                for j in range(self.count)]


@dataclass(frozen=True)
class Control(Message):
    """Supervisor or world -> everyone: lifecycle. ``what`` is 'start' or 'stop'; ``info`` a
    short reason or a JSON document."""

    TAG: ClassVar[str] = "ctl"
    what: str
    info: str


@dataclass(frozen=True)
class Report(Message):
    """A process -> the supervisor: ``what`` is 'wired', 'done' (info: JSON statistics),
    'error' (info: role, exception and traceback), 'rejoined' (a restarted agent is back) or
    'event' (info: a JSON record for events.jsonl, e.g. the world's agent_down)."""

    TAG: ClassVar[str] = "report"
    role: str
    ident: int
    what: str
    info: str


TYPES: dict[str, type[Message]] = {
    cls.TAG: cls for cls in (Sense, SenseAll, SenseBatch, Command, CommandBatch, Peer, Frame,
                             Frames, Resume, Control, Report)
}


def _fast_init(cls: type[Message]):
    """An __init__ for a frozen message class that stores its fields straight into the
    instance dict: a fifth of the cost of the one dataclass writes (one object.__setattr__
    per field; 0.35 against 1.86 us for a Sense), on the several messages every tick
    builds. The instance is as frozen."""
    names = [f.name for f in fields(cls)]
    source = (f"def __init__(self, {', '.join(names)}):\n    d = self.__dict__\n"
              + "".join(f"    d[{name!r}] = {name}\n" for name in names))
    scope: dict[str, Any] = {}
    exec(source, scope)
    return scope["__init__"]


for _cls in TYPES.values():
    _cls._dataclass_init = _cls.__init__  # the reference the tests compare with
    _cls.__init__ = _fast_init(_cls)


def receive(payload: Any, expect: type[Message] | tuple[type[Message], ...]) -> Any:
    """A received payload as a message of type ``expect`` (or one of several): bytes are
    decoded (and checked); a Message handed over by an in-memory bus is only type-checked."""
    if isinstance(payload, Message):
        if type(payload) is not expect and not (isinstance(expect, tuple)
                                                 and type(payload) in expect):
            raise WireError("unexpected_type", f"tag {payload.TAG!r}")
        return payload
    if isinstance(expect, tuple):
        msg = decode(payload)
        if type(msg) not in expect:
            raise WireError("unexpected_type", f"tag {msg.TAG!r}")
        return msg
    return decode(payload, expect)


def decode(data: bytes, expect: type[Message] | None = None) -> Message:
    """Parse one message from the wire; raises WireError on anything that is not one of ours."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError("malformed", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, list) or len(body) < 2:
        raise WireError("malformed", "expected [version, tag, ...]")
    version, tag = body[0], body[1]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError("unknown_version", f"schema version {version!r}, expected "
                                           f"{SCHEMA_VERSION}")
    cls = TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None or (expect is not None and cls is not expect):
        raise WireError("unexpected_type", f"tag {tag!r}")
    return cls.from_fields(body[2:])


def decode_command(data: Any) -> Command | None:
    """decode(data, Command) for the usual well-formed command (u three floats, which it keeps
    as a list); None for anything else, which decode() then accepts or names. The world's
    hot path: one call instead of decode's chain, on every command."""
    if type(data) is not bytes or len(data) > 256:  # a command is about 60 bytes
        return None
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception:
        return None
    if type(body) is not list or len(body) != 8:
        return None
    version, tag, agent, seq, tick, t, u, phi = body
    if (type(version) is int and version == SCHEMA_VERSION and tag == "cmd"
            and _scalar_ok(agent, int) and _scalar_ok(seq, int) and _scalar_ok(tick, int)
            and _scalar_ok(t, float) and _scalar_ok(phi, float) and type(u) is list
            and len(u) == 3 and _floats_ok(u)):
        return Command(agent, seq, tick, t, u, phi)
    return None


def sense_rows(payload: Any, agent_id: int, n: int, period: int, as_lists: bool = False
               ) -> list[Sense]:
    """Agent ``agent_id``'s own measurements in a SenseAll or SenseBatch of ``n`` agents, as
    Sense messages. Raises WireError as decode() would, with one difference: of the 6n values
    per period only this agent's 6 are checked, since it uses nothing else (a corrupt row of
    another agent is that agent's to refuse). Decoding and checking all 6n values in every
    agent made the measurements cost O(N^2) a tick over the swarm: at N = 64, 28 us per agent
    and message against 3.3 us for a one-agent Sense. Anything irregular goes through
    receive(), which names what is wrong.

    ``as_lists``: the rows of a well-formed message may carry a and b as lists of 3 floats
    (the same values) instead of arrays, for the agents' float path (numpy's per-call cost on
    3-vectors is most of an agent's tick); rows from anywhere else are arrays, so a caller
    accepts both."""
    if type(payload) is bytes and len(payload) <= MAX_MESSAGE_BYTES:
        try:
            body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception:  # garbage: receive() says what kind
            body = None
        if type(body) is list and len(body) == 7 and body[0] == SCHEMA_VERSION \
                and type(body[0]) is int:
            rows = _own_rows(body, agent_id, n, period, list if as_lists else np.array)
            if rows is not None:
                return rows
    return sense_rows_checked(payload, agent_id, n, period, as_lists)


def sense_rows_checked(payload: Any, agent_id: int, n: int, period: int,
                       as_lists: bool = False) -> list[Sense]:
    """sense_rows() by the definition: decode and check the whole message, then take the
    agent's rows (what agents did before sense_rows; the reference its tests compare with).
    A message handed over in memory may carry lists (a world on floats): rows are arrays
    unless ``as_lists``."""
    msg = receive(payload, (SenseAll, SenseBatch))
    rows = []
    for batch in [msg] if type(msg) is SenseAll else msg.split(period):
        if len(batch.a) != 3 * n or len(batch.b) != 3 * n:
            raise WireError("malformed", f"senseall: expected {3 * n} values")
        row = batch.row(agent_id)
        if not as_lists and type(row.a) is list:
            row = Sense(row.agent, row.seq, row.tick, row.t, np.array(row.a, dtype=float),
                        np.array(row.b, dtype=float))
        rows.append(row)
    return rows


def _floats_ok(values: list) -> bool:
    for x in values:
        if type(x) is not float or not -ABSURD <= x <= ABSURD:
            return False
    return True


def _scalar_ok(x: Any, kind: type) -> bool:
    return type(x) is kind and -ABSURD_SCALAR <= x <= ABSURD_SCALAR


def own_senseall(payload: Any, agent_id: int, n: int
                 ) -> tuple[int, int, float, list[float], list[float]] | None:
    """(seq, tick, t, a, b) of agent ``agent_id``'s row of a well-formed SenseAll of ``n``
    agents, a and b as lists of 3 floats; None for anything else (a SenseBatch, a probe,
    anything irregular), about which sense_rows() decides. What it returns is what
    sense_rows(..., as_lists=True) returns as its one row (tested): the agents' fast lane."""
    if type(payload) is not bytes or len(payload) > MAX_MESSAGE_BYTES:
        return None
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:
        return None
    if type(body) is list and len(body) == 7 and type(body[0]) is int \
            and body[0] == SCHEMA_VERSION and body[1] == "senseall":
        return _senseall_row(body, agent_id, n)
    return None


def _senseall_row(body: list, agent_id: int, n: int
                  ) -> tuple[int, int, float, list[float], list[float]] | None:
    """The checks of a decoded SenseAll ``body`` ([version, "senseall", seq, tick, t, a, b])
    that sense_rows() makes on the usual message, and agent ``agent_id``'s row if they pass."""
    _, _, seq, tick, t, a, b = body
    width = 3 * n
    i = 3 * (agent_id - 1)
    if not (_scalar_ok(seq, int) and _scalar_ok(tick, int) and _scalar_ok(t, float)
            and type(a) is list and type(b) is list and len(a) == width == len(b)
            and 0 <= i < width):
        return None
    ra, rb = a[i:i + 3], b[i:i + 3]
    return (seq, tick, t, ra, rb) if _floats_ok(ra + rb) else None


def _own_rows(body: list, agent_id: int, n: int, period: int, vector: Any
               ) -> list[Sense] | None:
    """sense_rows() for a well-formed message, or None (then the checked path decides);
    ``vector`` makes a and b of a row from their slices (np.array, or list)."""
    tag = body[1]
    if tag == "senseall":
        row = _senseall_row(body, agent_id, n)
        if row is None:
            return None
        seq, tick, t, ra, rb = row
        return [Sense(agent_id, seq, tick, t, vector(ra), vector(rb))]
    _, _, seq, count, t, a, b = body
    width = 3 * n
    i = 3 * (agent_id - 1)
    if tag == "senses":
        if not (_scalar_ok(seq, int) and type(a) is list and type(b) is list
                and 0 <= i < width and _scalar_ok(count, int) and count > 0
                and type(t) is list and len(t) == count
                and len(a) == count * width == len(b) and _floats_ok(t)):
            return None
        rows = []
        for j in range(count):
            ra, rb = a[j * width + i:j * width + i + 3], b[j * width + i:j * width + i + 3]
            if not (_floats_ok(ra) and _floats_ok(rb)):
                return None
            rows.append(Sense(agent_id, seq + j, (seq + j) * period, t[j], vector(ra),
                              vector(rb)))
        return rows
    return None
