"""The delay hold of ``network.delay`` and ``network.jitter``: a process in the run's bridge
namespace that takes each packet the bridge forwards from or to a delayed agent off the
kernel's path (iptables' NFQUEUE target, one queue per agent and direction) and gives it
back after its delay. netem does this inside the kernel, where the kernel has it; this one
needs only the netfilter queue (``CONFIG_NETFILTER_NETLINK_QUEUE``) and speaks its netlink
protocol directly (``linux/netfilter/nfnetlink_queue.h``), with no library.

    python -m swarm.engines.processes.hold SPEC
    python -m swarm.engines.processes.hold --probe    (binds a queue, exit 0 if it can)

SPEC is JSON: ``{"queues": {"<number>": [delay_s, jitter_s], ...}, "maxlen": N, "seed": S}``.
It binds every queue, prints ``ready`` on stdout, and holds packets until SIGTERM (the run's
end), when it prints one JSON line: how many packets it gave back and how late, past their
due time (``released``, ``late_s``: p50, p99, max; the hold's own timekeeping). Its
supervisor's death kills it.

A packet is held ``delay`` plus a uniform draw in [0, ``jitter``) seconds from the moment the
hold reads its notice (a moment after the kernel queued it: ``late_s`` leaves that wait out),
as an emulated link's latency and uniform jitter are. It is never given back before the
packet queued ahead of it in the same queue: a link's packets keep their order (netem's
jitter would reorder them). The kernel counts what each queue took and what it dropped when
full (read by the run, see swarm.engines.processes.netns).

Only the packet's id crosses to this process (the metadata copy mode): the packet stays in
the kernel, and its verdict is the only thing sent back.
"""

from __future__ import annotations

import errno
import heapq
import json
import os
import random
import select
import signal
import socket
import struct
import sys
import time

NETLINK_NETFILTER = 12
SO_RCVBUFFORCE = 33
NFNL_SUBSYS_QUEUE = 3
MSG_PACKET, MSG_CONFIG, MSG_VERDICT_BATCH = 0, 2, 3
NLMSG_ERROR = 2
NLM_F_REQUEST, NLM_F_ACK = 1, 4
CFG_CMD, CFG_PARAMS, CFG_QUEUE_MAXLEN, CFG_MASK, CFG_FLAGS = 1, 2, 3, 4, 5  # NFQA_CFG_*
#: NFQA_CFG_F_GSO: a large segment is queued whole, not cut into packets for the hold first
F_GSO = 1 << 2
CMD_BIND = 1  # NFQNL_CFG_CMD_BIND
COPY_META = 1  # NFQNL_COPY_META: the packet's metadata, not its bytes
PACKET_HDR, VERDICT_HDR = 1, 2  # NFQA_PACKET_HDR, NFQA_VERDICT_HDR
NF_ACCEPT = 1
#: The socket's receive buffer [bytes]: room for a burst of packets' notices.
RCVBUF = 1 << 22
#: The most packet notices read in a row before the due packets are given back.
READ_BURST = 64
#: The lateness histogram's bins: 10 us wide, up to 1 s.
LATE_BIN, LATE_BINS = 1e-5, 100_000

_HEADER = struct.Struct("=IHHII")  # struct nlmsghdr: length, type, flags, seq, port id
_NFGEN = struct.Struct("=BBH")  # struct nfgenmsg: family, version, queue (big endian)
_ATTR = struct.Struct("=HH")  # struct nlattr: length, type


def _attr(kind: int, data: bytes) -> bytes:
    size = _ATTR.size + len(data)
    return _ATTR.pack(size, kind) + data + b"\0" * (-size % 4)


def message(kind: int, queue: int, attrs: list[bytes], flags: int = NLM_F_REQUEST) -> bytes:
    """A netfilter-queue netlink message of ``kind`` for ``queue``."""
    body = _NFGEN.pack(socket.AF_UNSPEC, 0, socket.htons(queue)) + b"".join(attrs)
    return _HEADER.pack(_HEADER.size + len(body), (NFNL_SUBSYS_QUEUE << 8) | kind, flags, 0,
                        0) + body


def bind_messages(queue: int, maxlen: int) -> list[bytes]:
    """The requests that bind ``queue`` to this socket, copy only the metadata, let it hold
    ``maxlen`` packets and take large segments whole (F_GSO); each asks the kernel for an
    acknowledgement."""
    flags = NLM_F_REQUEST | NLM_F_ACK
    gso = struct.pack(">I", F_GSO)
    return [message(MSG_CONFIG, queue, [_attr(CFG_CMD, struct.pack("=BBH", CMD_BIND, 0, 0))],
                    flags),
            message(MSG_CONFIG, queue, [_attr(CFG_PARAMS, struct.pack(">IB", 0, COPY_META))],
                    flags),
            message(MSG_CONFIG, queue, [_attr(CFG_QUEUE_MAXLEN, struct.pack(">I", maxlen))],
                    flags),
            message(MSG_CONFIG, queue, [_attr(CFG_MASK, gso), _attr(CFG_FLAGS, gso)], flags)]


def verdict(queue: int, packet_id: int) -> bytes:
    """Give packet ``packet_id`` of ``queue`` back to the kernel's path (accept it), and
    every packet of that queue queued before it (a batch verdict)."""
    return message(MSG_VERDICT_BATCH, queue, [_attr(VERDICT_HDR, struct.pack(
        ">II", NF_ACCEPT, packet_id))])


def packets(data: bytes) -> list[tuple[int, int]]:
    """(queue, packet id) of every packet notice in ``data`` (one read of the socket, which
    may hold several netlink messages); other messages are skipped."""
    found = []
    off = 0
    while off + _HEADER.size <= len(data):
        length, kind = _HEADER.unpack_from(data, off)[:2]
        if length < _HEADER.size or off + length > len(data):
            break  # (a truncated read: nothing more in it can be read)
        if kind == (NFNL_SUBSYS_QUEUE << 8) | MSG_PACKET:
            queue = socket.ntohs(_NFGEN.unpack_from(data, off + _HEADER.size)[2])
            at = off + _HEADER.size + _NFGEN.size
            while at + _ATTR.size <= off + length:
                size, attr = _ATTR.unpack_from(data, at)
                if size < _ATTR.size:
                    break
                if attr & 0x3FFF == PACKET_HDR:
                    found.append((queue, struct.unpack_from(">I", data, at + _ATTR.size)[0]))
                    break
                at += (size + 3) & ~3
        off += (length + 3) & ~3
    return found


def acknowledged(data: bytes) -> int:
    """The error number of the kernel's acknowledgement in ``data`` (0: done)."""
    length, kind = _HEADER.unpack_from(data)[:2]
    if kind != NLMSG_ERROR or length < _HEADER.size + 4:
        return 0
    return -struct.unpack_from("=i", data, _HEADER.size)[0]


class Schedule:
    """When each queue's packets go back: queued at ``now``, a packet is due ``delay`` plus a
    uniform draw in [0, jitter) later, and never before the one queued ahead of it."""

    def __init__(self, queues: dict[int, tuple[float, float]], rng: random.Random):
        self.queues = queues
        self.rng = rng
        self.last = {q: float("-inf") for q in queues}

    def due(self, queue: int, now: float) -> float:
        delay, jitter = self.queues[queue]
        at = max(now + delay + (self.rng.random() * jitter if jitter > 0 else 0.0),
                 self.last[queue])
        self.last[queue] = at
        return at


class Lateness:
    """How late [s] the hold let packets go, past their due time: a histogram of
    LATE_BIN-wide bins up to LATE_BINS of them (the last holds everything beyond), and the
    largest."""

    def __init__(self) -> None:
        self.bins = [0] * LATE_BINS
        self.count = 0
        self.max = 0.0

    def add(self, late: float) -> None:
        self.bins[min(int(late / LATE_BIN), LATE_BINS - 1)] += 1
        self.count += 1
        self.max = max(self.max, late)

    def quantile(self, q: float) -> float:
        """The upper edge of the bin that holds quantile ``q`` (the max if that is less)."""
        need, seen = q * self.count, 0
        for k, n in enumerate(self.bins):
            seen += n
            if seen >= need and seen:
                return min((k + 1) * LATE_BIN, self.max)
        return self.max

    def summary(self) -> dict:
        return {"released": self.count, "late_s": {"p50": self.quantile(0.5),
                                                   "p99": self.quantile(0.99),
                                                   "max": self.max}}


def bound(queues: list[int], maxlen: int) -> socket.socket:
    """A netlink socket bound to every queue; OSError naming the queue the kernel refused."""
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
    sock.bind((0, 0))
    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF)
    for q in queues:
        for request in bind_messages(q, maxlen):
            sock.send(request)
            err = acknowledged(sock.recv(65536))
            if err:
                raise OSError(err, f"netfilter queue {q}: the kernel refused the binding "
                                   f"({os.strerror(err)})")
    return sock


class Stop(Exception):
    """SIGTERM: the run's end."""


def _stop(_signum: int, _frame: object) -> None:
    raise Stop


def serve(spec: dict, lateness: Lateness) -> None:
    """Bind the queues, say ready, and hold packets until SIGTERM (Stop) or a kill."""
    queues = {int(q): (float(d), float(j)) for q, (d, j) in spec["queues"].items()}
    schedule = Schedule(queues, random.Random(spec.get("seed", 0)))
    sock = bound(list(queues), int(spec["maxlen"]))
    print("ready", flush=True)
    held: list[tuple[float, int, int, int]] = []  # (due, order, queue, packet id): a heap
    order = 0
    while True:
        timeout = max(0.0, held[0][0] - time.monotonic()) if held else None
        if select.select([sock], [], [], timeout)[0]:
            for _ in range(READ_BURST):  # the notices there are, then the verdicts
                try:
                    data = sock.recv(1 << 16, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                except OSError as exc:  # notices the kernel could not deliver (it counts them)
                    if exc.errno == errno.ENOBUFS:
                        continue
                    raise
                now = time.monotonic()
                for q, packet_id in packets(data):
                    if q in queues:
                        heapq.heappush(held, (schedule.due(q, now), order, q, packet_id))
                        order += 1
        now = time.monotonic()
        last: dict[int, int] = {}  # queue -> the last packet id given back now
        while held and held[0][0] <= now:
            due, _, q, packet_id = heapq.heappop(held)
            last[q] = packet_id
            lateness.add(now - due)
        for q, packet_id in last.items():  # (a queue's packets go back in their order)
            sock.send(verdict(q, packet_id))


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m swarm.engines.processes.hold SPEC|--probe", file=sys.stderr)
        return 2
    if argv[0] == "--probe":  # can this namespace bind a queue? (netns.nfqueue_problem)
        try:
            bound([0], 1).close()
        except OSError as exc:
            print(f"delay hold: {exc}", file=sys.stderr, flush=True)
            return 1
        return 0
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # (Ctrl-C is the supervisor's to handle)
    signal.signal(signal.SIGTERM, _stop)
    lateness = Lateness()
    try:
        serve(json.loads(argv[0]), lateness)
    except Stop:
        print(json.dumps(lateness.summary()), flush=True)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"delay hold: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
