"""The transport seam: a small publish/subscribe interface with two implementations.

- :class:`swarm.bus.memory.MemoryBus`: in-memory, single process, deterministic; the
  in-process engine and most tests use it.
- :class:`swarm.bus.zenoh_bus.ZenohBus`: Zenoh 1.x peer sessions on loopback (or configured
  endpoints); one per process of ``swarm up``.

Everything above this seam (roles, control law, links, monitor checks) sees only bytes on
keys. Keys read like paths: ``swarm/<run-id>/agent/<id>/cmd`` (see docs/architecture.md).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Callable


class Inbox(ABC):
    """One FIFO fed by one or more subscriptions, in arrival order.

    Items are (key, payload) for data subscriptions, or (key, "put" | "delete") for
    liveliness watches (payload is then a str)."""

    @abstractmethod
    def get(self, timeout: float | None = None) -> tuple[str, bytes | str] | None:
        """The next item, waiting up to ``timeout`` seconds (None: forever); None on timeout."""

    @abstractmethod
    def get_nowait(self) -> tuple[str, bytes | str] | None:
        """The next item if one is already there, else None."""


class Bus(ABC):
    """A session on the message bus; a context manager that closes everything it declared."""

    @abstractmethod
    def publisher(self, key: str, block: bool = False) -> Callable[[bytes], None]:
        """Declare a publisher on ``key`` once; the returned function puts one payload (it
        waits while the transport cannot take it). ``block``: it waits even on a key whose
        data the bus drops when congested (ZenohBus.drop_when_congested): for the wiring's
        probes, which must arrive."""

    def message_publisher(self, key: str, encode: Callable[[Any], bytes]
                          ) -> Callable[[Any], None]:
        """Like publisher(), for message values: they are put as ``encode(msg)`` unless the bus
        can carry them as they are (MemoryBus, which skips the wire format)."""
        put = self.publisher(key)
        return lambda msg: put(encode(msg))

    @abstractmethod
    def inbox(self, key_exprs: list[str], into: Inbox | None = None) -> Inbox:
        """Subscribe to every key expression (wildcards allowed) and merge them into one FIFO:
        ``into`` if given (an inbox of this bus's kind), else a new one."""

    @abstractmethod
    def token(self, key: str) -> None:
        """Declare a liveliness token on ``key``, held until close()."""

    @abstractmethod
    def watch(self, key_expr: str, inbox: Inbox | None = None) -> Inbox:
        """Liveliness events of tokens matching ``key_expr`` (existing ones included) as
        (key, "put") and (key, "delete") items, into ``inbox`` if given, else a new one."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""

    def links_up(self) -> bool:
        """Whether every link this session dials for its data is up (a bus with links of one
        kind only: always)."""
        return True

    def on_failure(self, hook: Callable[[BaseException], None]) -> None:
        """Call ``hook(exc)`` when an exception leaves this bus's ``with`` block, before the
        session closes: a process can still say why it failed."""
        self.__dict__.setdefault("_failure_hooks", []).append(hook)

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, _type: object, exc: BaseException | None, _tb: object) -> None:
        try:
            for hook in self.__dict__.get("_failure_hooks", []) if exc is not None else []:
                hook(exc)
        finally:
            self.close()
