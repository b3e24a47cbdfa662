"""ZenohBus against real Zenoh sessions on 127.0.0.1: a hub listening on a free port and a peer
connecting to it, in this process; plus child interpreters for the exit-hang checks.

Synchronization is always by events (a probe published until it is received, a liveliness
token seen), never by sleeping: a subscription declared in one session reaches the other one
asynchronously, and messages published before it arrives are not delivered."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

import pytest
from deadlines import deadline

from swarm.bus.zenoh_bus import ZenohBus, ZenohInbox, free_port

ROOT = Path(__file__).resolve().parents[2]
WAIT = deadline(20.0)  # s: generous upper bound of any wait for an event (tests/deadlines.py)


@pytest.fixture
def hub_port() -> int:
    return free_port()


@pytest.fixture
def pair(hub_port: int) -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """(hub, peer): the hub listens on a free port, the peer connects to it."""
    hub = ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"])
    try:
        peer = ZenohBus(connect=[f"tcp/127.0.0.1:{hub_port}"])
        try:
            yield hub, peer
        finally:
            peer.close()
    finally:
        hub.close()


def probe_until_received(put: Callable[[bytes], None], box: ZenohInbox, key: str,
                         payload: bytes = b"probe") -> None:
    """Publish ``payload`` until ``box`` receives it on ``key``: then the subscription is known
    to the publisher's session and later messages of this publisher on this key arrive."""
    end = time.monotonic() + WAIT
    while time.monotonic() < end:
        put(payload)
        item = box.get(timeout=0.05)
        while item is not None:
            if item == (key, payload):
                return
            item = box.get_nowait()
    raise AssertionError(f"probe on {key} never arrived")


def get_skipping(box: ZenohInbox, skip: set[bytes]) -> tuple[str, bytes | str]:
    """The next item that is not a leftover probe; fails after WAIT seconds."""
    while True:
        item = box.get(timeout=WAIT)
        assert item is not None, "timed out waiting for a message"
        if item[1] not in skip:
            return item


@pytest.mark.timeout(60)
def test_thousand_messages_in_order_none_lost(pair: tuple[ZenohBus, ZenohBus]) -> None:
    hub, peer = pair
    key = "swarm/test/seq"
    box = peer.inbox([key])
    put = hub.publisher(key)
    assert hub.publisher(key) is put  # declared once, reused
    probe_until_received(put, box, key)
    for i in range(1000):
        put(i.to_bytes(4, "little") + b"x" * 196)
    got = [get_skipping(box, {b"probe"}) for _ in range(1000)]
    assert all(k == key for k, _ in got)
    assert [int.from_bytes(p[:4], "little") for _, p in got] == list(range(1000))
    assert box.get_nowait() is None


@pytest.mark.timeout(60)
def test_wildcard_matches_one_chunk_only(pair: tuple[ZenohBus, ZenohBus]) -> None:
    hub, peer = pair
    box = peer.inbox(["swarm/run/agent/*/cmd"])
    everything = peer.inbox(["swarm/run/**"])  # proves the non-matching ones were delivered
    probe_key = "swarm/run/agent/0/cmd"
    probe = hub.publisher(probe_key)
    probe_until_received(probe, box, probe_key)
    probe_until_received(probe, everything, probe_key)
    sent = ["swarm/run/agent/3/sense", "swarm/run/agent/3/cmd", "swarm/run/agent/3/cmd/x",
            "swarm/run/agent/7/cmd", "swarm/run/world/cmd", "swarm/run/agent/12/cmd"]
    for key in sent:
        hub.publisher(key)(key.encode())
    probe(b"end")
    seen_all = []
    while (item := get_skipping(everything, {b"probe"})) != (probe_key, b"end"):
        seen_all.append(item[0])
    assert seen_all == sent
    seen = []
    while (item := get_skipping(box, {b"probe"})) != (probe_key, b"end"):
        seen.append(item)
    assert seen == [(k, k.encode()) for k in
                    ("swarm/run/agent/3/cmd", "swarm/run/agent/7/cmd", "swarm/run/agent/12/cmd")]


@pytest.mark.timeout(60)
def test_one_inbox_two_key_exprs(pair: tuple[ZenohBus, ZenohBus]) -> None:
    hub, peer = pair
    box = peer.inbox(["swarm/test/a", "swarm/test/b/*"])
    put_a, put_b = hub.publisher("swarm/test/a"), hub.publisher("swarm/test/b/1")
    probe_until_received(put_a, box, "swarm/test/a")
    probe_until_received(put_b, box, "swarm/test/b/1")
    for i in range(200):
        (put_a if i % 2 == 0 else put_b)(str(i).encode())
    got = [get_skipping(box, {b"probe"}) for _ in range(200)]
    from_a = [int(p) for k, p in got if k == "swarm/test/a"]
    from_b = [int(p) for k, p in got if k == "swarm/test/b/1"]
    assert from_a == list(range(0, 200, 2))  # each subscription keeps its order
    assert from_b == list(range(1, 200, 2))
    assert box.get_nowait() is None


@pytest.mark.timeout(60)
def test_liveliness_put_and_delete_when_session_closes(hub_port: int) -> None:
    hub = ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"])
    try:
        early = ZenohBus(connect=[f"tcp/127.0.0.1:{hub_port}"])
        early.token("swarm/test/alive/early")  # before the watch: must come from history
        data = hub.inbox(["swarm/test/data"])
        watch = hub.watch("swarm/test/alive/*", inbox=data)  # presence and data in one FIFO
        assert watch is data
        assert data.get(timeout=WAIT) == ("swarm/test/alive/early", "put")
        late = ZenohBus(connect=[f"tcp/127.0.0.1:{hub_port}"])
        late.token("swarm/test/alive/late")
        late.token("swarm/test/other/late")  # does not match the watch
        assert data.get(timeout=WAIT) == ("swarm/test/alive/late", "put")
        late.close()
        assert data.get(timeout=WAIT) == ("swarm/test/alive/late", "delete")
        early.close()
        assert data.get(timeout=WAIT) == ("swarm/test/alive/early", "delete")
        assert data.get_nowait() is None
    finally:
        hub.close()


@pytest.mark.timeout(60)
def test_own_token_is_seen_by_own_watch(hub_port: int) -> None:
    with ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"]) as bus:
        box = bus.watch("swarm/test/self/**")
        bus.token("swarm/test/self/me")
        assert box.get(timeout=WAIT) == ("swarm/test/self/me", "put")


@pytest.mark.timeout(60)
def test_get_timeout_returns_none(pair: tuple[ZenohBus, ZenohBus]) -> None:
    hub, _ = pair
    box = hub.inbox(["swarm/test/silence"])
    assert box.get_nowait() is None
    assert box.get(timeout=0) is None
    t0 = time.monotonic()
    assert box.get(timeout=0.2) is None
    elapsed = time.monotonic() - t0
    assert 0.15 <= elapsed < deadline(5.0)


@pytest.mark.timeout(60)
def test_close_is_idempotent_and_wakes_blocked_get(hub_port: int) -> None:
    bus = ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"], extra={"transport/link/tx/lease": 10000})
    assert isinstance(bus.zid, str) and len(bus.zid) > 0
    box = bus.inbox(["swarm/test/x"])
    bus.watch("swarm/test/alive/*", inbox=box)
    bus.token("swarm/test/alive/me")
    bus.publisher("swarm/test/x")
    assert box.get(timeout=WAIT) == ("swarm/test/alive/me", "put")
    result: list[object] = []
    waiter = threading.Thread(target=lambda: result.append(box.get()), daemon=True)
    waiter.start()
    bus.close()
    waiter.join(timeout=WAIT)
    assert not waiter.is_alive() and result == [None]
    bus.close()  # second close: no error
    with bus:
        pass  # __exit__ closes again
    assert box.get(timeout=1) is None and box.get_nowait() is None
    with pytest.raises(RuntimeError):
        bus.publisher("swarm/test/y")
    with pytest.raises(RuntimeError):
        bus.inbox(["swarm/test/y"])


class _SlowToClose:
    """A session whose close fails as Zenoh's does when a peer no longer reads (its own
    timeout), or with another error; the real session is closed after."""

    def __init__(self, session, message: str) -> None:
        self.real, self.message = session, message

    def close(self) -> None:
        import zenoh

        raise zenoh.ZError(self.message)


@pytest.mark.timeout(60)
def test_a_close_that_timed_out_is_a_close_and_another_error_is_not(hub_port: int) -> None:
    for message, fails in (("close operation timed out! at close.rs:135", False),
                           ("something else went wrong", True)):
        bus = ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"])
        box = bus.inbox(["swarm/test/x"])
        real = bus.session
        bus.session = _SlowToClose(real, message)
        try:
            if fails:
                with pytest.raises(Exception, match="something else"):
                    bus.close()
            else:
                bus.close()
                assert bus.closed and box.get(timeout=1) is None
        finally:
            real.close()


@pytest.mark.timeout(60)
def test_watch_rejects_foreign_inbox(pair: tuple[ZenohBus, ZenohBus]) -> None:
    from swarm.bus.memory import MemoryInbox

    with pytest.raises(TypeError):
        pair[0].watch("swarm/**", inbox=MemoryInbox())
    with pytest.raises(TypeError):
        pair[0].inbox("swarm/**")  # type: ignore[arg-type]


CHILD = textwrap.dedent("""
    import sys
    from swarm.bus.zenoh_bus import ZenohBus
    port, close = int(sys.argv[1]), sys.argv[2] == "close"
    bus = ZenohBus(connect=[f"tcp/127.0.0.1:{port}"])
    box = bus.inbox(["swarm/test/child/in", "swarm/test/child/other"])
    bus.watch("swarm/test/**", inbox=box)
    bus.token("swarm/test/child/alive")
    reply = bus.publisher("swarm/test/child/out")
    while True:
        item = box.get(timeout=WAIT_S)
        if item is None:
            sys.exit(3)
        if item[0] == "swarm/test/child/in":
            break
    reply(b"bye")
    if close:
        bus.close()
    # else: exit with the session and its subscribers still declared
""").replace("WAIT_S", repr(WAIT))


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.parametrize("how", ["close", "forget"])
def test_child_process_exits_without_hanging(hub_port: int, how: str) -> None:
    with ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"]) as hub:
        presence = hub.watch("swarm/test/child/alive")
        replies = hub.inbox(["swarm/test/child/out"])
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(hub_port), how],
                                 cwd=ROOT, env=env)
        try:
            assert presence.get(timeout=WAIT) == ("swarm/test/child/alive", "put")
            put = hub.publisher("swarm/test/child/in")
            end = time.monotonic() + WAIT
            while replies.get(timeout=0.05) is None:  # publish until the child answers
                assert time.monotonic() < end, "child never answered"
                put(b"go")
            assert child.wait(timeout=deadline(10)) == 0  # a hang would be forever
            assert presence.get(timeout=WAIT) == ("swarm/test/child/alive", "delete")
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()


@pytest.mark.timeout(60)
def test_publishers_named_to_drop_drop_and_the_others_block(hub_port: int) -> None:
    import zenoh

    with ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"]) as bus:
        bus.publisher("swarm/r/ctl")
        bus.drop_when_congested(["swarm/r/agent/*/cmd"])
        bus.publisher("swarm/r/agent/3/cmd")
        bus.publisher("swarm/r/agent/3/report")
        bus.publisher("swarm/r/agent/3/cmd", block=True)  # (the wiring's probes)
        modes: dict[str, set[str]] = {}
        for (key, _), pub in bus._publishers.items():
            modes.setdefault(key, set()).add(str(pub.congestion_control))
        block, drop = str(zenoh.CongestionControl.BLOCK), str(zenoh.CongestionControl.DROP)
        assert modes == {"swarm/r/ctl": {block}, "swarm/r/agent/3/cmd": {drop, block},
                         "swarm/r/agent/3/report": {block}}
        # a publisher already declared keeps what it was: saying so afterwards is a mistake
        with pytest.raises(ValueError, match="already declared"):
            bus.drop_when_congested(["swarm/r/ctl"])
        with pytest.raises(TypeError):
            bus.drop_when_congested("swarm/r/ctl")


def test_the_session_gives_a_lossy_link_time_and_drops_only_when_told() -> None:
    """Zenoh's defaults gave up opening a link after 10 s and closed a link whose blocking put
    had waited 5 s (at 30 % loss on each end of a veth, a run never started, and a lockstep
    run would lose what was queued); a dropping publisher waited 1 ms, a realtime tick."""
    import json

    from swarm.bus.zenoh_bus import LEASE_MS, session_config

    conf = session_config()

    def get(key: str):
        return json.loads(conf.get_json(key))

    assert get("transport/unicast/open_timeout") >= 30_000
    assert get("transport/unicast/accept_timeout") >= 30_000
    assert get("transport/link/tx/queue/congestion_control/block/wait_before_close") == \
        LEASE_MS * 1000  # us
    assert get("transport/link/tx/queue/congestion_control/drop/wait_before_drop") == 100
    assert get("transport/link/tx/queue/size/real_time") == 16
    # what a caller passes still comes last
    assert json.loads(session_config(extra={"transport/unicast/open_timeout": 5}).get_json(
        "transport/unicast/open_timeout")) == 5


@pytest.mark.timeout(60, method="thread")  # a declaration that hangs holds the main thread
def test_a_watch_declared_among_many_tokens_gets_them_all(hub_port: int) -> None:
    """The tokens already there are handed over inside the watch's declaration: with Zenoh's
    default 256-slot FIFO, 1,000 of them hung it for good (a monitor among 1,000 agents)."""
    with ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"]) as bus:
        for i in range(1000):
            bus.token(f"swarm/test/many/{i}")
        box = bus.watch("swarm/test/many/*")
        got = {box.get(timeout=WAIT) for _ in range(1000)}
        assert got == {(f"swarm/test/many/{i}", "put") for i in range(1000)}


@pytest.mark.timeout(60)
def test_a_burst_of_probes_on_dropping_keys_all_arrive(hub_port: int) -> None:
    """A host's agents probe their keys back to back; keys whose realtime data is dropped when
    congested drop every put beyond the link's queue with no wait. The probes' publishers
    (block=True) lose none, whatever the wait and the queue."""
    tight = {"transport/link/tx/queue/congestion_control/drop/wait_before_drop": 0,
             "transport/link/tx/queue/size/real_time": 2}
    with ZenohBus(listen=[f"tcp/127.0.0.1:{hub_port}"]) as hub, \
            ZenohBus(connect=[f"tcp/127.0.0.1:{hub_port}"], extra=tight) as host:
        box = hub.inbox(["swarm/b/**"])
        host.drop_when_congested(["swarm/b/**"])
        probe_until_received(host.publisher("swarm/b/0", block=True), box, "swarm/b/0")
        while box.get(timeout=0.2) is not None:
            pass
        puts = [host.publisher(f"swarm/b/{i}", block=True) for i in range(40)]
        for _ in range(10):
            for put in puts:
                put(b"probe")
        got = [box.get(timeout=WAIT) for _ in range(400)]
        assert None not in got
        assert sorted(k for k, _ in got) == sorted([f"swarm/b/{i}" for i in range(40)] * 10)


@pytest.mark.slow
def test_datagrams_send_the_dropping_data_best_effort_over_a_udp_link(hub_port: int) -> None:
    """network.protocol = 'udp': a dropping publisher is best effort, a blocking one (the
    probes, the control plane) reliable; links_up() holds once the udp/ endpoint the session
    dials is one of its links (Zenoh's admin space), and a bus without datagrams has nothing
    to wait for."""
    import zenoh

    from swarm.bus.zenoh_bus import DATAGRAM_LEASE_MS, session_config

    both = [f"tcp/127.0.0.1:{hub_port}", f"udp/127.0.0.1:{hub_port}"]
    with ZenohBus(listen=both, datagrams=True) as hub, \
            ZenohBus(connect=[both[0] + "#exit_on_failure=true", both[1]],
                     datagrams=True) as peer:
        peer.drop_when_congested(["swarm/r/agent/*/cmd"])
        peer.publisher("swarm/r/agent/3/cmd")
        peer.publisher("swarm/r/agent/3/cmd", block=True)
        peer.publisher("swarm/r/ctl")
        kinds = {(key, str(pub.reliability)) for (key, _), pub in peer._publishers.items()}
        best, reliable = str(zenoh.Reliability.BEST_EFFORT), str(zenoh.Reliability.RELIABLE)
        assert kinds == {("swarm/r/agent/3/cmd", best), ("swarm/r/agent/3/cmd", reliable),
                         ("swarm/r/ctl", reliable)}
        end = time.monotonic() + WAIT
        while not peer.links_up():  # the udp/ link's handshake, after the tcp/ one
            assert time.monotonic() < end, "the udp/ link never came up"
            time.sleep(0.02)  # (polling Zenoh's admin space, which has no event for it)
        assert hub.links_up()  # it dials nothing
        box = hub.inbox(["swarm/r/agent/3/cmd"])
        probe_until_received(peer.publisher("swarm/r/agent/3/cmd"), box, "swarm/r/agent/3/cmd")
    with ZenohBus(connect=[f"udp/127.0.0.1:{free_port()}"], datagrams=True) as alone:
        assert not alone.links_up()  # nobody listens there
    with ZenohBus() as plain:
        assert plain.links_up()
        plain.drop_when_congested(["swarm/r/x"])
        plain.publisher("swarm/r/x")
        (pub,) = plain._publishers.values()
        assert str(pub.reliability) == reliable  # dropping, but no datagrams: over tcp/
    conf = session_config(datagrams=True)
    assert conf.get_json("transport/unicast/max_links") == "2"
    assert conf.get_json("transport/link/tx/lease") == str(DATAGRAM_LEASE_MS)
