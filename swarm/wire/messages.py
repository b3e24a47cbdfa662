"""Messages between processes: small frozen values with an explicit msgpack form.

This module is the schema: each message kind, its fields, their units and the limits a
value on the wire must respect. Its encoding (``[SCHEMA_VERSION, tag, field, ...]`` as msgpack,
vectors as lists of float64) and its checked decoding are swarm.wire.codec's.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 8 << 20  # a report of a run of hundreds of agents fits
#: An integer field (a tick, a sequence number, an agent id) larger in magnitude than this is
#: corrupt: no run has that many ticks. Float fields (states, inputs, times, phi) have no such
#: bound, only finiteness: a delayed or saturated law legitimately produces huge inputs, and the
#: wire refuses garbage, not physics.
ABSURD_SCALAR = 1e15
MAX_TEXT = 1 << 20  # characters in a text field (reports carry JSON statistics)


class WireError(ValueError):
    """A message that is not one of ours; ``kind`` names what was wrong with it."""

    def __init__(self, kind: str, detail: str):
        self.kind = kind
        super().__init__(f"{kind}: {detail}")


_KINDS = {"int": int, "float": float, "str": str}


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
        return cls(frames[0].tick, len(frames), np.array([f.t for f in frames]),
                   np.concatenate([f.p for f in frames], axis=None),
                   np.concatenate([f.v for f in frames], axis=None),
                   np.concatenate([f.u for f in frames], axis=None))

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
    """A process -> the supervisor: ``what`` is 'wired', 'wiring' (info: what a process not
    wired yet waits for), 'done' (info: JSON statistics), 'error' (info: role, exception and
    traceback), 'rejoined' (a restarted agent is back) or 'event' (info: a JSON record for
    events.jsonl, e.g. the world's agent_down)."""

    TAG: ClassVar[str] = "report"
    role: str
    ident: int
    what: str
    info: str


#: What a role's handle() takes: the bytes that crossed a wire (decode() checks them), or, over
#: an in-memory bus (swarm.bus.memory), a Message handed over as it is: the engine's own
#: world or agent made it in the same process, so only its type is checked (codec.receive,
#: codec.sense_rows).
Payload = bytes | Message


TYPES: dict[str, type[Message]] = {
    cls.TAG: cls for cls in (Sense, SenseAll, SenseBatch, Command, CommandBatch, Peer, Frame,
                             Frames, Resume, Control, Report)
}


def _fast_init(cls: type[Message]):
    """An __init__ for a frozen message class that stores its fields straight into the
    instance dict: a fifth of the cost of the one dataclass writes (one object.__setattr__
    per field; 0.35 against 1.86 us for a Sense), on the several messages every tick
    builds (measured again: 0.9 against 2.0 us for a Command, call included). The instance is
    as frozen. The one generated code of the package."""
    names = [f.name for f in fields(cls)]
    source = (f"def __init__(self, {', '.join(names)}):\n    d = self.__dict__\n"
              + "".join(f"    d[{name!r}] = {name}\n" for name in names))
    scope: dict[str, Any] = {}
    exec(source, scope)
    return scope["__init__"]


for _cls in TYPES.values():
    _cls.__init__ = _fast_init(_cls)
