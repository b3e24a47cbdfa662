"""The Zenoh implementation of the bus: one Zenoh 1.x peer session per process.

Topology (no multicast scouting, loopback by default)
-----------------------------------------------------
Multicast discovery is switched off, so processes find each other through one *hub*:

- the hub (supervisor or world) listens on a fixed port that it picked beforehand::

      port = free_port()
      hub = ZenohBus(listen=[f"tcp/127.0.0.1:{port}"])

- every other process listens on an ephemeral port and connects to the hub::

      bus = ZenohBus(connect=[f"tcp/127.0.0.1:{port}"])      # listen defaults to :0

  Zenoh's gossip (on by default for peers) then tells the peers about each other and they
  open direct links, so data does not have to go through the hub. (That is the ``mesh``
  topology; ``swarm up`` by default gives each process the endpoints it must dial and turns
  gossip off instead: see swarm/engines/processes/topology.py.)

A listener on ``tcp/127.0.0.1:0`` cannot be a hub because zenoh-python has no call that
returns the port the OS chose; hence :func:`free_port`.

Choices, and the measurements behind them (2 cores, loopback, see benchmarks/raw_fanout.py)
-------------------------------------------------------------------------------------------
- Inboxes: every subscription gets Zenoh's default FIFO channel and one daemon *pump* thread
  that blocks in ``handler.recv()`` (GIL released while waiting) and moves each sample into the
  inbox's ``queue.SimpleQueue``. ``get(timeout)`` is then a ``SimpleQueue.get`` (after a
  get_nowait() that works around a CPython 3.11 bug, see swarm.bus.zenoh_inbox). Measured in the
  lockstep fan-out loop (median of 5 runs, ticks/s, N repliers):

  ==========================================  ======  ======  ======
  strategy                                      N=1     N=4     N=8
  ==========================================  ======  ======  ======
  one FIFO, blocking ``recv()`` (reference)     5761    2745    1254
  FIFO + pump thread -> SimpleQueue (chosen)    5437    2626    1186
  ``Callback(indirect=True)`` -> SimpleQueue    3785    2559    1232
  ``Callback(indirect=False)`` -> SimpleQueue   3952    1851    1104
  FIFOs polled with ``try_recv`` + back-off     4019    1286      -
  ==========================================  ======  ======  ======

  (N=1 runs are bimodal, 3.5k-15k ticks/s whatever the strategy; N=4 and N=8 are stable to
  about 10 %.) The single blocking ``recv()`` cannot merge several subscriptions nor time out
  (there is no ``recv(timeout)``); the pump costs about 5 % against it. ``indirect=False``
  callbacks run on Zenoh's network thread and fight the main thread for the GIL (30 % slower
  at N=4). ``indirect=True`` callbacks are as fast as the pump but a process that exits with
  one still declared hangs forever (reproduced here); a process that exits with a pump still
  running exits at once, so forgetting close() cannot hang the interpreter.
- Publishers: ``express=True`` (no batching), ``CongestionControl.BLOCK`` (lockstep must not
  lose a message), ``Priority.REAL_TIME`` (measured no slower: medians 11.4k vs 9.1k ticks/s
  at N=1, 2456 vs 2238 at N=4, 1210 vs 1176 at N=8). Keys named in
  :meth:`ZenohBus.drop_when_congested` get ``CongestionControl.DROP`` instead, waiting at
  most 100 us for room (``DROP_WAIT_US``, ``REAL_TIME_QUEUE``): a realtime process's data, of
  which a stale message is better dropped than waited for. A link that loses packets (TCP
  waiting out a retransmission timeout) otherwise holds a blocking put for as long: a realtime
  world whose two agents' links lost 10 % of their packets had 32 to 55 % of its ticks late
  (docs/network.md).

- Shared memory off (``transport/shared_memory/enabled: false``). Zenoh 1.x otherwise puts
  every message over 3 KB (a batch of frames, a large swarm's batch of measurements) in a
  16 MB pool in /dev/shm that the sender creates and every receiver maps, and RSS counts the
  touched pool in each of them. Measured with 16 agents in lockstep, 2 ms link latency (two
  runs each, alternating): agent RSS 71.9 / 71.3 MB with it, 51.6 / 51.4 MB without; world
  83.8 / 84.5 MB against 57.4 / 56.0; 859 / 919 ticks/s against 947 / 1034. Our messages are
  too small for the pool to pay, and runs across machines cannot use it at all.

Ordering: items of one subscription reach the inbox in Zenoh's delivery order (so one
publisher's messages on one key stay in order). Items of *different* subscriptions of one
inbox (e.g. a data key and a liveliness watch) are moved by different pump threads and can
interleave differently from their arrival at the socket; Zenoh does not order data against
liveliness either (they travel at different priorities), so do not rely on it.
"""

from __future__ import annotations

import atexit
import errno
import json
import os
import socket
import threading
import time
import weakref
from typing import Any, Callable

import zenoh

from swarm.bus import Bus, Inbox
from swarm.bus.zenoh_inbox import CLOSED, ZenohInbox

__all__ = ["ZenohBus", "ZenohInbox", "free_port", "free_ports", "session_config", "unreachable"]

#: Zenoh's link lease [ms] (its default is 10 s): a process stopped longer than the lease
#: (SIGSTOP, a debugger, a machine that stalls) has its links closed by its peers and loses
#: what they had queued for it. A process that dies closes its sockets and is seen at once.
LEASE_MS = 60_000

#: How long [ms] opening a link may take (the TCP connection and Zenoh's handshake over it,
#: either end; Zenoh's default is 10 s). TCP sends its SYN again after 1, 2, 3, 4, 6, 10 s
#: (and 1 s apart under swarm.bus.kernel.tune_namespace): at 30 % loss on each end of a veth
#: 10 s often ran out, and a peer learnt by gossip is dialled once, so that pair of processes
#: stayed unlinked and the run never started (docs/network.md). Half the wiring's 60 s, so
#: that a link Zenoh dials again (the hub) gets a second attempt within them.
OPEN_TIMEOUT_MS = 30_000

#: How long [ms] a blocking put waits for a link to take a message before Zenoh closes the link
#: with what it queued (Zenoh's default is 5 s): as long as the lease, so that a link that
#: loses packets (TCP backing off its retransmissions for seconds) loses nothing either.
BLOCK_CLOSE_MS = LEASE_MS

#: How long [us] a put of a dropping publisher (drop_when_congested) waits for room on a link
#: before it drops the message (Zenoh's default is 1000: a whole tick of a realtime world).
#: Not 0: the transmit thread needs about 10 us a message to drain the queue, and with no wait
#: every put of a burst beyond the queue was dropped though no link was congested (a host's
#: agents answering one measurement: 3 of 4 agents' commands lost, 75 % of 64 put back to
#: back; with 100 us none of 64, the burst taking 0.65 ms).
DROP_WAIT_US = 100
#: Open timeout [ms] with datagrams: a udp/ handshake that lost a datagram is dialled again
#: after it (every link of such a run is an explicit dial with retries, never by gossip).
DATAGRAM_OPEN_MS = 2_000
#: Link lease [ms] with datagrams (Zenoh's default). A udp/ handshake whose last datagram is
#: lost most likely leaves the listener a link the dialler never had, and with max_links = 2
#: new dials are refused until the lease closes it: with LEASE_MS runs at 10 and 30 % loss
#: took 62 to 129 s to start, or never did (docs/network.md).
DATAGRAM_LEASE_MS = 10_000
#: Batches a link's real-time priority queue holds (Zenoh's default is 2, its maximum 16): a
#: burst of up to 16 express messages goes out without waiting.
REAL_TIME_QUEUE = 16


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host``, for the hub's listen endpoint.

    The socket is closed before returning, so another process could in principle take the port
    before the hub binds it; on a quiet loopback this does not happen in practice, and the hub's
    ``zenoh.open`` fails loudly if it does."""
    return free_ports(host, 1)[0]


def free_ports(host: str, count: int, avoid: set[int] = frozenset()) -> list[int]:
    """``count`` distinct TCP ports free a moment ago on ``host``, none of them in ``avoid``
    (ports picked earlier, e.g. the hub's). All are held bound until the last one is found, so
    that the OS cannot hand out one port twice (it may, to binds that follow a close)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    held: list[socket.socket] = []
    ports: list[int] = []
    try:
        while len(ports) < count:
            s = socket.socket(family, socket.SOCK_STREAM)
            held.append(s)
            s.bind((host, 0))
            port = int(s.getsockname()[1])
            if port not in avoid:
                ports.append(port)
        return ports
    finally:
        for s in held:
            s.close()


#: Seconds a process tries to reach an endpoint it is to dial before it says that nothing
#: answers there: a hub started at the same moment has that long to listen.
DIAL_WAIT = 10.0


#: Seconds between two connection attempts of :func:`unreachable`; each stays open (the kernel
#: retransmitting its SYN) until one is accepted or the wait is over.
DIAL_PERIOD = 0.2


def unreachable(endpoint: str, wait: float = DIAL_WAIT) -> str | None:
    """Why nothing can be dialled at ``endpoint`` (one endpoint_problem accepts), or None
    once something accepts a connection there, tried for up to ``wait`` s; each probe is
    closed at once. tcp/ and tls/ endpoints are probed over TCP (a TLS listener accepts the
    TCP part), unixsock-stream/ ones on their socket; udp/ and quic/ ones have no connection
    to probe (None).

    A new attempt starts every DIAL_PERIOD s while the earlier ones are still under way: one
    refused at once (a hub not listening yet) is tried again, and one whose packets are lost
    is not abandoned before TCP has sent its SYN again (at 30 % loss on each end of a link,
    attempts of 1 s each found nothing in 10 s in one run in three)."""
    address = endpoint.split("#", 1)[0].split("?", 1)[0]
    proto, _, rest = address.partition("/")
    shown = repr(endpoint) if len(endpoint) <= 80 else repr(endpoint[:77] + "...")
    if proto == "unixsock-stream":
        family, targets = socket.AF_UNIX, [rest]
    elif proto in ("tcp", "tls"):
        host, _, port = rest.rpartition(":")
        try:
            found = socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError, ValueError) as exc:
            return (f"cannot resolve the host of {shown} "
                    f"({getattr(exc, 'strerror', None) or exc})")
        family = found[0][0]
        targets = [a[4] for a in found if a[0] == family]
    else:
        return None
    return _dial(family, targets, wait, shown)


def _dial(family: int, targets: list[Any], wait: float, shown: str) -> str | None:
    """unreachable()'s attempts: non-blocking connects to every target, a new round every
    DIAL_PERIOD s, all of them kept until one connects or ``wait`` s have passed."""
    import selectors

    deadline = time.monotonic() + wait
    why = "timed out"
    with selectors.DefaultSelector() as pending:
        try:
            while True:
                for target in targets:
                    probe = socket.socket(family, socket.SOCK_STREAM)
                    probe.setblocking(False)
                    code = probe.connect_ex(target)
                    if code == 0:
                        probe.close()
                        return None
                    if code in (errno.EINPROGRESS, errno.EAGAIN):
                        pending.register(probe, selectors.EVENT_WRITE)
                    else:
                        why = os.strerror(code)
                        probe.close()
                round_end = min(deadline, time.monotonic() + DIAL_PERIOD)
                while (left := round_end - time.monotonic()) > 0:
                    for key, _ in pending.select(left) if pending.get_map() else ():
                        probe = key.fileobj
                        code = probe.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                        pending.unregister(probe)
                        probe.close()
                        if code == 0:
                            return None
                        why = os.strerror(code)
                    if not pending.get_map():
                        time.sleep(max(0.0, left))
                if time.monotonic() >= deadline:
                    return f"nothing answers at {shown} ({why}; tried for {wait:g} s)"
        finally:
            for key in list(pending.get_map().values()):
                key.fileobj.close()


#: Slots of a liveliness watch's FIFO: more than the tokens a run has (one per process and
#: per agent, at most 4,096 agents).
LIVELINESS_SLOTS = 1 << 16


def _pump_data(handler: Any, put: Callable[[Any], None]) -> None:
    """Move samples from a subscriber's Zenoh FIFO into an inbox until the FIFO closes.

    ``handler.recv()`` is called on the handler object, not on the Subscriber: a thread blocked
    in ``Subscriber.recv()`` keeps the Subscriber borrowed and ``undeclare()`` from another thread
    then fails with ``RuntimeError: Already borrowed``. Undeclaring (or closing the session)
    closes the channel; recv() drains what is left and then raises ZError, ending the thread."""
    recv = handler.recv
    try:
        while True:
            sample = recv()
            put((str(sample.key_expr), sample.payload.to_bytes()))
    except zenoh.ZError:
        return


def _pump_liveliness(handler: Any, put: Callable[[Any], None]) -> None:
    """Like :func:`_pump_data` for a liveliness subscriber: items are (key, "put"|"delete")."""
    recv = handler.recv
    put_kind = zenoh.SampleKind.PUT
    try:
        while True:
            sample = recv()
            put((str(sample.key_expr), "put" if sample.kind == put_kind else "delete"))
    except zenoh.ZError:
        return


_open_buses: "weakref.WeakSet[ZenohBus]" = weakref.WeakSet()


@atexit.register
def _close_forgotten_buses() -> None:
    """Close sessions a program forgot to close, so that its peers see its liveliness tokens go
    at once rather than after the link lease. (Not needed to exit: pumps are daemon threads.)"""
    for bus in list(_open_buses):
        try:
            bus.close()
        except Exception:  # interpreter shutdown: best effort only
            pass


def session_config(listen: list[str] | None = None, connect: list[str] | None = None,
                   extra: dict[str, Any] | None = None, datagrams: bool = False
                   ) -> zenoh.Config:
    """The Zenoh config of a ZenohBus (its arguments, see there) before the session opens."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(False))
    conf.insert_json5("listen/endpoints",
                      json.dumps(list(listen) if listen else ["tcp/127.0.0.1:0"]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # Zenoh 1.x moves messages over 3 KB through a 16 MB shared-memory pool per sender,
    # which every receiver maps: see "Shared memory" in the module docstring.
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(False))
    # A peer silent for the lease is dropped with everything queued for it: long enough
    # that a process (or a laptop) stalled for seconds loses nothing (LEASE_MS).
    conf.insert_json5("transport/link/tx/lease", json.dumps(LEASE_MS))
    conf.insert_json5("transport/unicast/open_timeout", json.dumps(OPEN_TIMEOUT_MS))
    conf.insert_json5("transport/unicast/accept_timeout", json.dumps(OPEN_TIMEOUT_MS))
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      json.dumps(BLOCK_CLOSE_MS * 1000))  # (in us)
    # Only the publishers of drop_when_congested drop, after DROP_WAIT_US without room.
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                      json.dumps(DROP_WAIT_US))
    conf.insert_json5("transport/link/tx/queue/size/real_time", json.dumps(REAL_TIME_QUEUE))
    if datagrams:  # a udp/ link beside each tcp/ one, for the best-effort data
        conf.insert_json5("transport/unicast/max_links", json.dumps(2))
        conf.insert_json5("transport/unicast/open_timeout", json.dumps(DATAGRAM_OPEN_MS))
        conf.insert_json5("transport/unicast/accept_timeout", json.dumps(DATAGRAM_OPEN_MS))
        conf.insert_json5("transport/link/tx/lease", json.dumps(DATAGRAM_LEASE_MS))
        conf.insert_json5("adminspace/enabled", json.dumps(True))  # for links_up()
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


class ZenohBus(Bus):
    """A Zenoh peer session and everything declared on it; see the module docstring.

    ``listen``: endpoints to listen on (default ``["tcp/127.0.0.1:0"]``, fine for every process
    but the hub); ``connect``: endpoints to connect to (the hub's); ``extra``: further config
    entries, key path -> JSON-able value (e.g. ``{"transport/auth/usrpwd/user": "a"}`` or TLS
    under ``transport/link/tls``), applied last so they may override the defaults.
    ``datagrams``: a ``udp/`` link beside ``tcp/`` (:meth:`publisher`, :meth:`links_up`)."""

    def __init__(
        self,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        extra: dict[str, Any] | None = None,
        datagrams: bool = False,
    ) -> None:
        conf = session_config(listen, connect, extra, datagrams)
        self.datagrams = datagrams
        self._connect = list(connect or [])
        self._links_up = False
        self._lock = threading.Lock()
        # (key, congestion control) -> the publisher, its put
        self._publishers: dict[tuple[str, int], Any] = {}
        self._puts: dict[tuple[str, int], Callable[[bytes], None]] = {}
        self._subscribers: list[Any] = []
        self._pumps: list[threading.Thread] = []
        self._tokens: list[Any] = []
        self._boxes: list[ZenohInbox] = []
        self._dropping: list[zenoh.KeyExpr] = []
        self.closed = False
        self.session = zenoh.open(conf)
        #: This session's Zenoh id (hex string), e.g. to tell processes apart in logs.
        self.zid: str = str(self.session.zid())
        _open_buses.add(self)

    # -- publishing ---------------------------------------------------------------------------

    def publisher(self, key: str, block: bool = False) -> Callable[[bytes], None]:
        """Declare (once per key) an express, real-time-priority publisher on ``key`` and return
        its ``put``; calling it after close() raises. Its put waits while a link cannot take the
        message (CongestionControl.BLOCK), unless ``key`` was named in drop_when_congested()
        and ``block`` is False. (A dropping publisher drops what a link cannot take within
        DROP_WAIT_US: the wiring's probes, which must arrive, use ``block``, a publisher of
        its own on the same key.) With ``datagrams`` a dropping publisher is best effort too:
        Zenoh sends it over the peer's ``udp/`` link, where a lost packet is a lost message."""
        with self._lock:
            self._check_open()
            control = zenoh.CongestionControl.BLOCK if block else self.congestion_control(key)
            at = (key, int(control))  # (CongestionControl is not hashable)
            put = self._puts.get(at)
            if put is None:
                dropping = control == zenoh.CongestionControl.DROP
                pub = self.session.declare_publisher(
                    key,
                    express=True,
                    congestion_control=control,
                    priority=zenoh.Priority.REAL_TIME,
                    reliability=(zenoh.Reliability.BEST_EFFORT if self.datagrams and dropping
                                 else zenoh.Reliability.RELIABLE),
                )
                self._publishers[at] = pub
                put = self._puts[at] = pub.put  # the bound method: no extra Python frame
            return put

    def drop_when_congested(self, key_exprs: list[str]) -> None:
        """Publishers on keys matching one of ``key_exprs`` (wildcards allowed), declared from
        now on, drop a message a link cannot take at once (CongestionControl.DROP, waiting
        DROP_WAIT_US) instead of waiting for room: for data of which only the freshest
        matters (a realtime run's measurements and commands, whose receivers see the gap in
        the seqs). Raises ValueError if a publisher matching one is already declared."""
        if isinstance(key_exprs, str):
            raise TypeError("drop_when_congested() takes a list of key expressions, not a str")
        with self._lock:
            self._check_open()
            exprs = [zenoh.KeyExpr(e) for e in key_exprs]
            declared = [k for k, _ in self._publishers if any(e.includes(k) for e in exprs)]
            if declared:
                raise ValueError(f"drop_when_congested: publishers already declared on "
                                 f"{sorted(declared)}")
            self._dropping.extend(exprs)

    def congestion_control(self, key: str) -> zenoh.CongestionControl:
        """What a publisher declared now on ``key`` does when a link cannot take a message."""
        if any(e.includes(key) for e in self._dropping):
            return zenoh.CongestionControl.DROP
        return zenoh.CongestionControl.BLOCK

    # -- receiving ----------------------------------------------------------------------------

    def inbox(self, key_exprs: list[str], into: Inbox | None = None) -> ZenohInbox:
        """One FIFO fed by a subscription on each key expression (wildcards allowed): ``into``
        (a ZenohInbox of this bus) if given, else a new one."""
        if isinstance(key_exprs, str):
            raise TypeError("inbox() takes a list of key expressions, not a str")
        if into is not None and not isinstance(into, ZenohInbox):
            raise TypeError(f"inbox() needs a ZenohInbox, got {type(into).__name__}")
        box = into if into is not None else ZenohInbox()
        with self._lock:
            self._check_open()
            if into is None:
                self._boxes.append(box)
            for expr in key_exprs:
                sub = self.session.declare_subscriber(expr)
                self._start_pump(sub, _pump_data, box, expr)
        return box

    def token(self, key: str) -> None:
        """Declare a liveliness token on ``key``, held until close() (or until the process dies:
        a killed process's token vanishes at its peers within milliseconds)."""
        with self._lock:
            self._check_open()
            self._tokens.append(self.session.liveliness().declare_token(key))

    def watch(self, key_expr: str, inbox: Inbox | None = None) -> ZenohInbox:
        """Liveliness events of tokens matching ``key_expr``, existing ones first (history), as
        (key, "put") / (key, "delete") items, into ``inbox`` (a ZenohInbox) or a new inbox."""
        if inbox is not None and not isinstance(inbox, ZenohInbox):
            raise TypeError(f"watch() needs a ZenohInbox, got {type(inbox).__name__}")
        with self._lock:
            self._check_open()
            box = inbox if inbox is not None else ZenohInbox()
            if inbox is None:
                self._boxes.append(box)
            # The tokens already there are handed over inside the declaration, before the
            # pump runs: a FIFO of Zenoh's default 256 slots filled and the declaration waited
            # forever (a monitor declaring its watch among 1,000 agents' tokens).
            sub = self.session.liveliness().declare_subscriber(
                key_expr, zenoh.handlers.FifoChannel(LIVELINESS_SLOTS), history=True)
            self._start_pump(sub, _pump_liveliness, box, key_expr)
        return box

    def links_up(self) -> bool:
        """With ``datagrams``: whether every ``udp/`` endpoint it dials is a link's far end
        (Zenoh's admin space); until then best-effort data to that peer goes over tcp/."""
        if not self.datagrams or self._links_up:
            return True
        wanted = {ep.split("#")[0] for ep in self._connect if ep.startswith("udp/")}
        links = set()
        for reply in self.session.get(f"@/{self.zid}/peer", timeout=1.0):
            if reply.ok is None:
                continue
            try:
                info = json.loads(reply.ok.payload.to_bytes())
                links |= {link["dst"] for s in info["sessions"] for link in s["links"]}
            except (ValueError, KeyError, TypeError):
                continue  # not Zenoh's listing as this bus knows it: the links not seen
        self._links_up = wanted <= links
        return self._links_up

    def _start_pump(self, sub: Any, pump: Callable[[Any, Callable[[Any], None]], None],
                    box: ZenohInbox, expr: str) -> None:
        """Keep ``sub`` for close() and start its daemon pump thread (daemon: never blocks exit)."""
        self._subscribers.append(sub)
        thread = threading.Thread(target=pump, args=(sub.handler, box._put),
                                  name=f"zenoh-pump {expr}", daemon=True)
        thread.start()
        self._pumps.append(thread)

    # -- closing ------------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare subscribers, publishers and tokens, then close the session; idempotent.

        Undeclaring before closing is what the Zenoh notes ask for (a subscriber still declared
        at exit can hang the interpreter); it also ends the pump threads, which are joined
        briefly so that everything received before close() is in the inboxes afterwards."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            _open_buses.discard(self)
            try:
                for sub in self._subscribers:
                    _quietly(sub.undeclare)
                for pub in self._publishers.values():
                    _quietly(pub.undeclare)
                for tok in self._tokens:
                    _quietly(tok.undeclare)
            finally:
                try:
                    self.session.close()
                except zenoh.ZError as exc:
                    # A peer that no longer reads (frozen, stopped with SIGSTOP) holds the
                    # close until Zenoh's own timeout: closed for this process all the same.
                    if "timed out" not in str(exc):
                        raise
            for thread in self._pumps:
                thread.join(timeout=1.0)
            for box in self._boxes:
                box._put(CLOSED)
            self._subscribers.clear()
            self._publishers.clear()
            self._puts.clear()
            self._tokens.clear()
            self._pumps.clear()

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("ZenohBus is closed")

    def __enter__(self) -> "ZenohBus":
        return self

    def __repr__(self) -> str:
        return f"ZenohBus(zid={self.zid}{', closed' if self.closed else ''})"


def _quietly(undeclare: Callable[[], None]) -> None:
    """Undeclare, ignoring the error Zenoh raises for an entity that is already gone."""
    try:
        undeclare()
    except zenoh.ZError:
        pass
