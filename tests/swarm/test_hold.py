"""The delay hold (swarm.engines.processes.hold): its netlink messages byte for byte as
linux/netfilter/nfnetlink_queue.h lays them out, its reading of the kernel's packet notices,
and its schedule (a packet held delay plus [0, jitter), never before the one ahead of it).
The kernel side is tests/e2e/test_namespaces.py's."""

from __future__ import annotations

import random
import socket
import struct
from pathlib import Path

import pytest

from swarm.engines.processes import hold, netns


def _notice(queue: int, packet_id: int, extra: bytes = b"") -> bytes:
    """A packet notice as the kernel sends it: nlmsghdr, nfgenmsg, attributes (a mark first,
    so the header is not always the first attribute)."""
    mark = struct.pack("=HH", 8, 3) + struct.pack(">I", 7)  # NFQA_MARK
    hdr = struct.pack("=HH", 11, 1 | 0x8000) + struct.pack(">IHB", packet_id, 0x0800, 0) + b"\0"
    body = struct.pack("=BBH", socket.AF_INET, 0, socket.htons(queue)) + mark + hdr + extra
    return struct.pack("=IHHII", 16 + len(body), (3 << 8) | 0, 0, 0, 0) + body


def test_the_bind_and_verdict_messages_are_laid_out_as_the_kernel_reads_them() -> None:
    cmd, params, maxlen, gso = hold.bind_messages(5, 1000)
    length, kind, flags = struct.unpack_from("=IHH", cmd)
    assert (length, kind, flags) == (len(cmd), (3 << 8) | 2, 1 | 4)  # CONFIG, request + ack
    assert struct.unpack_from("=BBH", cmd, 16) == (socket.AF_UNSPEC, 0, socket.htons(5))
    assert struct.unpack_from("=HHBBH", cmd, 20) == (8, 1, 1, 0, 0)  # CFG_CMD: BIND
    assert struct.unpack_from("=HH", params, 20) == (9, 2) and len(params) == 32  # padded
    assert struct.unpack_from(">IB", params, 24) == (0, 1)  # range 0, the metadata only
    assert struct.unpack_from(">I", maxlen, 24) == (1000,)
    assert struct.unpack_from("=HH", gso, 20) == (8, 4) and struct.unpack_from("=HH", gso, 28) \
        == (8, 5)  # CFG_MASK, CFG_FLAGS: large segments whole
    assert struct.unpack_from(">I", gso, 24) == struct.unpack_from(">I", gso, 32) == (1 << 2,)
    v = hold.verdict(5, 77)
    assert struct.unpack_from("=IHH", v) == (len(v), (3 << 8) | 3, 1)  # VERDICT_BATCH, no ack
    assert struct.unpack_from("=HH", v, 20) == (12, 2)
    assert struct.unpack_from(">II", v, 24) == (1, 77)  # NF_ACCEPT, the packet's id


def test_every_packet_notice_of_a_read_is_found_and_anything_else_skipped() -> None:
    ack = struct.pack("=IHHIIi", 20, 2, 0, 0, 0, 0)  # an acknowledgement, not a packet
    data = _notice(3, 41) + ack + _notice(4, 42, b"\0" * 12)
    assert hold.packets(data) == [(3, 41), (4, 42)]
    assert hold.packets(data[:-5]) == [(3, 41)]  # a cut read: what is whole is read
    assert hold.packets(b"") == [] and hold.packets(b"\xff" * 3) == []
    assert hold.acknowledged(ack) == 0
    assert hold.acknowledged(struct.pack("=IHHIIi", 20, 2, 0, 0, 0, -1)) == 1  # EPERM
    assert hold.acknowledged(_notice(1, 1)) == 0


def test_a_packet_is_held_its_delay_and_jitter_and_never_passes_the_one_ahead() -> None:
    s = hold.Schedule({0: (0.010, 0.0), 1: (0.005, 0.004)}, random.Random(1))
    assert [s.due(0, t) for t in (1.0, 1.001)] == [pytest.approx(1.010), pytest.approx(1.011)]
    arrivals = [2.0 + k * 1e-4 for k in range(500)]
    dues = [s.due(1, t) for t in arrivals]
    assert all(d >= t + 0.005 for d, t in zip(dues, arrivals))  # at least the delay
    assert dues == sorted(dues)  # in order, however the draws fell
    apart = [3.0 + k * 0.01 for k in range(500)]  # further apart than the jitter: free
    held = [s.due(1, t) - t for t in apart]
    assert 0.005 <= min(held) and max(held) < 0.009 and max(held) - min(held) > 0.003
    assert s.due(0, 2.0) == pytest.approx(2.010)  # queues apart: 1's backlog is not 0's


def test_the_lateness_quantiles_are_read_from_the_histogram_to_its_resolution() -> None:
    late = hold.Lateness()
    assert late.summary() == {"released": 0, "late_s": {"p50": 0.0, "p99": 0.0, "max": 0.0}}
    for k in range(1000):
        late.add(k * 1e-6)  # 0 .. 999 us
    late.add(5.0)  # beyond the last bin: counted there, and the max
    got = late.summary()
    assert got["released"] == 1001 and got["late_s"]["max"] == 5.0
    assert abs(got["late_s"]["p50"] - 0.0005) <= hold.LATE_BIN + 1e-12  # (a bin's top edge)
    assert abs(got["late_s"]["p99"] - 0.00099) <= hold.LATE_BIN + 1e-12


def test_each_agent_and_way_has_a_queue_of_its_own() -> None:
    seen = {netns.queue(i, way) for i in range(64) for way in netns.WAYS}
    assert len(seen) == 128 and min(seen) == 0


def test_a_delay_without_iptables_is_refused_naming_the_package(monkeypatch) -> None:
    from swarm import config

    cfg = config.load(Path(__file__).resolve().parents[2] / "configs" / "paper.toml",
                      ["network.namespaces=true", "agents[1].network.delay=0.01"])
    monkeypatch.setattr(netns.sys, "platform", "linux")
    monkeypatch.setattr(netns.os, "geteuid", lambda: 0)
    monkeypatch.setattr(netns.shutil, "which",
                        lambda tool: None if tool == "iptables" else f"/usr/sbin/{tool}")
    assert netns.problem(cfg) == ("network.namespaces = true needs iptables (iptables "
                                  "package), not found")
    monkeypatch.setattr(netns.shutil, "which", lambda tool: f"/usr/sbin/{tool}")
    monkeypatch.setattr(netns, "nfqueue_problem", lambda: "No chain/target/match by that name")
    assert netns.problem(cfg) == ("network.delay and network.jitter need iptables' NFQUEUE "
                                  "target on the bridge's ports, which this machine refused: "
                                  "No chain/target/match by that name")
