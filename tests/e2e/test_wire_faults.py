"""Bad input on the wire: a foreign Zenoh session joins a running swarm (through the hub the
run's events.jsonl names) and publishes every kind of bad message on the run's keys. Each must
be dropped and counted per kind; no process may crash or stall; and since nothing bad is ever
applied, the lockstep run must still equal its in-process twin bit for bit.

The run is a mesh (transport.topology = 'mesh'), where a session that dials the hub is linked
by gossip to every process. In the sparse topology it would reach the supervisor only."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import read_events

from swarm.bus.zenoh_bus import ZenohBus
from swarm.wire.codec import encode
from swarm.wire.messages import Command, Frames, SenseAll

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]  # real processes: not the fast tier


_events = read_events


def _bad_messages(run_id: str) -> list[tuple[str, bytes, str]]:
    """(key, payload, the kind it must be counted as)."""
    cmd2 = f"swarm/{run_id}/agent/2/cmd"
    sense = f"swarm/{run_id}/world/sense"
    frame = f"swarm/{run_id}/world/frame"
    good_cmd = encode(Command(2, 0, 0, 0.0, np.zeros(3), 0.0))
    body = msgpack.unpackb(good_cmd)
    out = [
        (cmd2, b"\x00\xffnot msgpack at all", "malformed"),
        (cmd2, msgpack.packb([99] + body[1:]), "unknown_version"),
        (cmd2, msgpack.packb(body[:2] + body[2:6] + [[math.nan, 0.0, 0.0], 0.0]), "non_finite"),
        (cmd2, msgpack.packb(body[:2] + body[2:6] + [[math.inf, 0.0, 0.0], 0.0]), "non_finite"),
        (cmd2, msgpack.packb(body[:2] + body[2:6] + [[1e300, 0.0, 0.0], 0.0]), "absurd"),
        (cmd2, encode(Command(3, 0, 0, 0.0, np.zeros(3), 0.0)), "wrong_sender"),
        (cmd2, encode(Command(2, 10**7, 10**7, 0.0, np.zeros(3), 0.0)), "out_of_window"),
        (cmd2, encode(SenseAll(0, 0, 0.0, np.zeros(12), np.zeros(12))), "unexpected_type"),
        (sense, b"garbage", "malformed"),
        (sense, encode(SenseAll(0, 0, 0.0, np.zeros(6), np.zeros(6))), "malformed"),
        (frame, encode(Frames(10**6, 1, np.zeros(1), np.zeros(12), np.zeros(12),
                              np.zeros(12))), "out_of_order"),
        (frame, b"\x93\x01", "malformed"),
    ]
    return out


def test_foreign_session_garbage_is_dropped_counted_and_harmless(tmp_path: Path) -> None:
    out = tmp_path / "run"
    sets = ["run.duration=10.0", "links.sense.latency=0.002", "links.sense.dropout=0.1",
            "transport.topology=mesh"]
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"), "--out",
            str(out), "--no-plots", "--no-live"]
    for s in sets:
        args += ["--set", s]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    sent: dict[str, int] = {}
    oversized_sent = 0
    try:
        deadline = time.monotonic() + 120
        started = None
        while started is None:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run never started"
            started = next((e for e in _events(out) if e["event"] == "started"), None)
            time.sleep(0.02)  # polling a file for the start, not a synchronization by delay
        run_id, hub = started["run_id"], started["hub"]
        bad = _bad_messages(run_id)
        with ZenohBus(connect=hub) as bus:
            pubs = {key: bus.publisher(key) for key, _, _ in bad}
            big = bus.publisher(f"swarm/{run_id}/agent/3/cmd")
            # Keep injecting while the run goes on: publications before our session's routes
            # exist are lost, so the test counts on repetition and checks counts at the end.
            while proc.poll() is None and time.monotonic() < deadline:
                for key, payload, kind in bad:
                    pubs[key](payload)
                    sent[kind] = sent.get(kind, 0) + 1
                if oversized_sent < 3:
                    big(b"\x00" * (9 << 20))
                    oversized_sent += 1
                time.sleep(0.01)  # the injection rate (bounded), not synchronization
        so, se = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, se
    assert "Traceback" not in se
    assert sum(sent.values()) > 100, sent  # the injection really ran during the run
    summary = json.loads((out / "summary.json").read_text())
    errors = summary["wire_errors"]
    world = errors.get("world", {})
    for kind in ("malformed", "unknown_version", "non_finite", "absurd", "wrong_sender",
                 "out_of_window", "unexpected_type", "oversized"):
        assert world.get(kind, 0) > 0, (kind, errors)
    for agent in ("agent 1", "agent 2", "agent 3", "agent 4"):
        assert errors.get(agent, {}).get("malformed", 0) > 0, (agent, errors)
    for role in ("monitor", "recorder"):
        assert errors.get(role, {}).get("out_of_order", 0) > 0, (role, errors)
        assert errors.get(role, {}).get("malformed", 0) > 0, (role, errors)
    # each kind is logged once per process, not once per message
    assert se.count("[world] dropped a message: malformed") == 1, se
    # nothing bad was applied: the run equals its in-process twin and was checked in full
    assert summary["monitor"]["ticks_checked"] == summary["ticks"] == 10001
    twin = tmp_path / "twin"
    rc = subprocess.run(args[:5] + ["--engine", "inprocess", "--out", str(twin), "--no-plots"]
                        + [x for s in sets for x in ("--set", s)], cwd=ROOT,
                        capture_output=True, text=True, timeout=120)
    assert rc.returncode == 0, rc.stderr
    a, b = np.load(out / "trajectory.npz"), np.load(twin / "trajectory.npz")
    for key in ("t", "p", "v", "u"):
        assert np.array_equal(a[key], b[key]), key
