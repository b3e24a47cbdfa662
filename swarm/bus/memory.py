"""An in-memory bus: every MemoryBus opened on one MemoryNetwork hears the others, at once and
in publication order. Single-threaded use only (the in-process engine)."""

from __future__ import annotations

from collections import deque
from typing import Any, Callable

from swarm.bus import Bus, Inbox


def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style matching: '*' is one chunk, '**' any number of chunks (including none)."""
    e, k = expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (e[i] == "*" or e[i] == k[j]) and match(i + 1, j + 1)

    return match(0, 0)


class MemoryInbox(Inbox):
    def __init__(self) -> None:
        self.items: deque = deque()

    def get(self, timeout: float | None = None):
        return self.items.popleft() if self.items else None

    def get_nowait(self):
        return self.items.popleft() if self.items else None


class MemoryNetwork:
    """The shared medium of a set of MemoryBus sessions. With ``objects`` (the default),
    message_publisher() hands Message values over as they are, skipping msgpack: they are
    immutable values, and msgpack carries float64 exactly, so nothing but speed changes."""

    def __init__(self, objects: bool = True) -> None:
        self.objects = objects
        self.subscriptions: list[tuple[str, MemoryInbox]] = []
        self.watches: list[tuple[str, MemoryInbox]] = []
        self.tokens: dict[str, int] = {}
        self._routes: dict[str, list[MemoryInbox]] = {}

    def route(self, key: str) -> list[MemoryInbox]:
        if key not in self._routes:
            self._routes[key] = [box for expr, box in self.subscriptions if key_matches(expr, key)]
        return self._routes[key]

    def liveliness(self, key: str, what: str) -> None:
        for expr, box in self.watches:
            if key_matches(expr, key):
                box.items.append((key, what))


class MemoryBus(Bus):
    def __init__(self, network: MemoryNetwork):
        self.net = network
        self._tokens: list[str] = []
        self._boxes: list[MemoryInbox] = []
        self.closed = False

    def publisher(self, key: str, block: bool = False) -> Callable[[Any], None]:
        """Puts bytes, or the values message_publisher() is given as they are (Messages: a
        role's handle() takes either, swarm.wire.messages.Payload). It never drops: ``block``
        changes nothing."""
        net = self.net

        def put(payload: Any) -> None:
            for box in net.route(key):
                box.items.append((key, payload))

        return put

    def message_publisher(self, key: str, encode: Callable[[Any], bytes]
                          ) -> Callable[[Any], None]:
        if not self.net.objects:
            return super().message_publisher(key, encode)
        return self.publisher(key)  # the Message itself is the payload

    def inbox(self, key_exprs: list[str], into: Inbox | None = None) -> MemoryInbox:
        if into is not None and not isinstance(into, MemoryInbox):
            raise TypeError(f"inbox() needs a MemoryInbox, got {type(into).__name__}")
        box = into if into is not None else MemoryInbox()
        self.net.subscriptions.extend((expr, box) for expr in key_exprs)
        self.net._routes.clear()
        if into is None:
            self._boxes.append(box)
        return box

    def token(self, key: str) -> None:
        self._tokens.append(key)
        self.net.tokens[key] = self.net.tokens.get(key, 0) + 1
        self.net.liveliness(key, "put")

    def watch(self, key_expr: str, inbox: Inbox | None = None) -> MemoryInbox:
        box = inbox if isinstance(inbox, MemoryInbox) else MemoryInbox()
        self.net.watches.append((key_expr, box))
        for key in self.net.tokens:
            if key_matches(key_expr, key):
                box.items.append((key, "put"))
        return box

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for key in self._tokens:
            self.net.tokens[key] -= 1
            if not self.net.tokens[key]:
                del self.net.tokens[key]
                self.net.liveliness(key, "delete")
        self.net.subscriptions = [(e, b) for e, b in self.net.subscriptions
                                  if b not in self._boxes]
        self.net.watches = [(e, b) for e, b in self.net.watches if b not in self._boxes]
        self.net._routes.clear()
