"""Several roles on one bus session (swarm.runtime.group): each key subscribed once, each
message handed to every role that asked for its key, and agents in a Group computing what
agents on buses of their own compute, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from agents.agent import AgentRole
from swarm import config as config_mod
from swarm.apps import new
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.runtime import drive
from swarm.runtime.group import Group, GroupBus
from swarm.scenario import Scenario
from world.world import WorldRole


class Taker:
    """A role that notes what it was handed; done after ``ticks`` messages."""

    def __init__(self, bus, keys: list[str], ticks: int = 10, watch: str | None = None):
        self.inbox = bus.inbox(keys)
        if watch:
            bus.watch(watch, self.inbox)
        self.got: list[tuple[str, object]] = []
        self.seen: list[tuple[str, str]] = []
        self.ticks = ticks

    @property
    def done(self) -> bool:
        return len(self.got) >= self.ticks

    def handle(self, key: str, payload: object) -> None:
        self.got.append((key, payload))

    def presence(self, key: str, what: str) -> None:
        self.seen.append((key, what))

    def progress(self) -> bool:
        return False

    def stats(self) -> dict:
        return {"got": len(self.got)}


def test_each_key_is_subscribed_once_and_each_message_reaches_every_role_that_asked() -> None:
    net = MemoryNetwork(objects=False)
    gbus = GroupBus(MemoryBus(net))
    a, b, c = Taker(gbus, ["k/sense", "k/1"]), Taker(gbus, ["k/sense"]), Taker(gbus, ["k/2"])
    group = Group(gbus, [a, b, c])
    assert sorted(expr for expr, box in net.subscriptions if box is gbus.box) == \
        ["k/1", "k/2", "k/sense"]  # one subscription per key, for the whole group
    put = MemoryBus(net).publisher
    put("k/sense")(b"s")
    put("k/1")(b"one")
    put("k/2")(b"two")
    assert drive.drain(group, group.inbox.get_nowait())
    assert a.got == [("k/sense", b"s"), ("k/1", b"one")]
    assert b.got == [("k/sense", b"s")] and c.got == [("k/2", b"two")]
    assert group.stats() == [{"got": 2}, {"got": 1}, {"got": 1}] and not group.done


@pytest.mark.parametrize("stay", [False, True])
def test_a_role_that_is_done_takes_nothing_more_unless_the_group_stays(stay: bool) -> None:
    net = MemoryNetwork(objects=False)
    gbus = GroupBus(MemoryBus(net))
    short, long = Taker(gbus, ["k"], ticks=1), Taker(gbus, ["k"], ticks=3)
    group = Group(gbus, [short, long], stay=stay)
    put = MemoryBus(net).publisher("k")
    for payload in (b"1", b"2", b"3"):
        put(payload)
    drive.drain(group, group.inbox.get_nowait())
    assert len(long.got) == 3 and group.done
    assert len(short.got) == (3 if stay else 1)


def test_presence_goes_to_the_roles_that_watch_the_token() -> None:
    net = MemoryNetwork(objects=False)
    gbus = GroupBus(MemoryBus(net))
    watcher, other = Taker(gbus, ["k"], watch="alive/agent/1"), Taker(gbus, ["k"])
    group = Group(gbus, [watcher, other])
    peer = MemoryBus(net)
    peer.token("alive/agent/1")
    peer.close()
    drive.drain(group, group.inbox.get_nowait())
    assert watcher.seen == [("alive/agent/1", "put"), ("alive/agent/1", "delete")]
    assert other.seen == []


def test_a_wildcard_has_no_one_route_and_a_hosted_inbox_is_not_read() -> None:
    gbus = GroupBus(MemoryBus(MemoryNetwork()))
    with pytest.raises(ValueError, match="exact keys, not 'k/\\*'"):
        gbus.inbox(["k/*"])
    with pytest.raises(RuntimeError, match="handed its messages by the group"):
        gbus.inbox(["k"]).get()


def _world_and(agents_on, cfg: dict) -> np.ndarray:
    """The run of ``cfg`` with a world and agents made by ``agents_on(net, scenario)``, over
    msgpack bytes as over Zenoh; the world's final positions and velocities."""
    scenario = Scenario.from_config(cfg)
    net = MemoryNetwork(objects=False)
    world = WorldRole(scenario, MemoryBus(net), "g", on_frame=lambda frame: None)
    drive.together([world, *agents_on(net, scenario)])
    assert world.done
    return np.concatenate([world.world.p, world.world.v])


@pytest.mark.parametrize("per_host", [2, 5])
def test_agents_in_groups_compute_what_agents_on_their_own_buses_compute(per_host: int) -> None:
    cfg = new.make(5, "line", duration=0.3)
    cfg["controller"]["nominal"] = "communicated"
    cfg["links"] = {"sense": {"latency": 0.003, "jitter": 0.002, "dropout": 0.2},
                    "command": {"latency": 0.002, "dropout": 0.1},
                    "peer": {"latency": 0.001, "dropout": 0.3}}
    cfg = config_mod.validate(cfg)

    def alone(net, s):
        return [AgentRole(s, i, MemoryBus(net), "g") for i in range(s.n)]

    def hosted(net, s):
        groups = []
        for first in range(0, s.n, per_host):
            gbus = GroupBus(MemoryBus(net))
            groups.append(Group(gbus, [AgentRole(s, i, gbus, "g")
                                       for i in range(first, min(first + per_host, s.n))]))
        return groups

    np.testing.assert_array_equal(_world_and(hosted, cfg), _world_and(alone, cfg))


def test_a_resend_goes_to_the_roles_not_done_yet() -> None:
    net = MemoryNetwork(objects=False)
    gbus = GroupBus(MemoryBus(net))
    short, long = Taker(gbus, ["k"], ticks=1), Taker(gbus, ["k"], ticks=3)
    resent = []
    short.resend = lambda: resent.append("short")
    long.resend = lambda: resent.append("long")
    group = Group(gbus, [short, long])
    group.resend()
    assert resent == ["short", "long"]
    MemoryBus(net).publisher("k")(b"1")
    drive.drain(group, group.inbox.get_nowait())
    assert short.done and not long.done
    resent.clear()
    group.resend()
    assert resent == ["long"]
