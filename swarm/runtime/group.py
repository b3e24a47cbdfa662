"""Several roles in one process, on one bus session: an agent host (``run.agents_per_process``).

Each role is made as in a process of its own, on a :class:`GroupBus` in place of the bus: its
publishers are the session's, but each key it subscribes to is subscribed once for the whole
group, into one inbox, and each message that arrives is handed to every role that subscribed
to its key. A :class:`Group` of those roles is itself a role (swarm.runtime.drive.Role): the
runtime drives it, in lockstep or in realtime, as it drives one role, and it advances its
roles in turn. Every role keeps what makes it a participant of the run: its keys, its state,
its statistics; the process gives each a Node of its own (presence and reports).

A measurement message carries every agent's rows and each agent reads its own: the K agents
of a host read the one message the session received (swarm.wire.codec unpacks it once).
"""

from __future__ import annotations

from typing import Any, Callable

from swarm.bus import Bus, Inbox


class Hosted(Inbox):
    """What a role of a group holds as its inbox: the keys it asked for. Its group reads the
    bus for it (Group.inbox); reading this one is a mistake."""

    def __init__(self, key_exprs: list[str]):
        self.key_exprs = list(key_exprs)

    def get(self, timeout: float | None = None):
        raise RuntimeError("a role of a group is handed its messages by the group")

    get_nowait = get


class GroupBus:
    """The bus as a role of a group sees it: publishing and presence are the session's;
    ``inbox`` and ``watch`` subscribe each key once, into the group's one inbox."""

    def __init__(self, bus: Bus):
        self.bus = bus
        self.box = bus.inbox([])
        self.routes: dict[str, list[Hosted]] = {}
        self._watched: set[str] = set()

    def __getattr__(self, name: str) -> Any:  # publisher, message_publisher, token, ...
        return getattr(self.bus, name)

    def inbox(self, key_exprs: list[str], into: Inbox | None = None) -> Hosted:
        box = Hosted(key_exprs) if into is None else into
        for expr in key_exprs:
            self._route(expr, box)
            if len(self.routes[expr]) == 1:
                self.bus.inbox([expr], into=self.box)
        return box

    def watch(self, key_expr: str, inbox: Inbox | None = None) -> Hosted:
        box = inbox if isinstance(inbox, Hosted) else Hosted([])
        self._route(key_expr, box)
        if key_expr not in self._watched:
            self._watched.add(key_expr)
            self.bus.watch(key_expr, self.box)
        return box

    def _route(self, expr: str, box: Hosted) -> None:
        if "*" in expr or "$" in expr:  # a message's key then names no one route
            raise ValueError(f"a role of a group subscribes to exact keys, not {expr!r}")
        routes = self.routes.setdefault(expr, [])
        if box not in routes:
            routes.append(box)


class Group:
    """Roles made on one GroupBus, as one role: each message goes to every role that
    subscribed to its key, in the order the roles were made; ``progress`` advances each in
    that order; it is done when all are. ``stay``: a role that is done still takes its
    messages, as a realtime agent stays until the stop; else (lockstep) it takes nothing more,
    as its process would have ended."""

    def __init__(self, gbus: GroupBus, roles: list, stay: bool = False):
        self.roles = list(roles)
        self.stay = stay
        self.inbox = gbus.box
        by_box = {id(role.inbox): role for role in self.roles}
        self.routes: dict[str, list] = {key: [by_box[id(b)] for b in boxes if id(b) in by_box]
                                        for key, boxes in gbus.routes.items()}

    @property
    def done(self) -> bool:
        return all(role.done for role in self.roles)

    def handle(self, key: str, payload: Any) -> None:
        for role in self.routes.get(key, ()):
            if self.stay or not role.done:
                role.handle(key, payload)

    def presence(self, key: str, what: str) -> None:
        for role in self.routes.get(key, ()):
            on: Callable | None = getattr(role, "presence", None)
            if on is not None and (self.stay or not role.done):
                on(key, what)

    def resend(self) -> None:
        """The resend of each role not done yet (swarm.runtime.drive.lockstep)."""
        for role in self.roles:
            resend = getattr(role, "resend", None)
            if resend is not None and not role.done:
                resend()

    def progress(self) -> bool:
        moved = False
        for role in self.roles:
            if not role.done:
                moved = role.progress() or moved
        return moved

    def stats(self) -> list[dict]:
        """Each role's stats, in order."""
        return [role.stats() for role in self.roles]
