"""Bad input on the wire: a foreign Zenoh session joins a running swarm (through its hub: the
test picks the hub's endpoint and the run id) and publishes every kind of bad message on every
key the run has, the control plane included (ctl, report/<role>/<id>, liveliness tokens of
processes that do not exist), from the moment the children are spawned to the run's end.
Each must be dropped and counted per process and kind; no process may crash or stall; and
since nothing bad is ever applied, the lockstep run must still equal its in-process twin bit
for bit.

What is never sent: a well-formed valid message of the control plane (a `stop`, a `start`, a
`done`, a rejoin request...), which no check can tell from the real one (access control is
what refuses those: tests/e2e/test_security.py).

The first run is a mesh (transport.topology = 'mesh'), where a session that dials the hub is
linked by gossip to every process. In the sparse topology (the default) it reaches the
supervisor only, which must survive it too (the second test)."""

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
from deadlines import deadline, slowdown

from swarm.bus.zenoh_bus import ZenohBus, free_port
from swarm.wire.codec import encode
from swarm.wire.messages import (Command, Control, Frames, Peer, Report, Resume, SenseAll)

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]  # real processes: not the fast tier

N = 4  # agents in paper.toml
ROLES = [("world", 0)] + [("agent", i) for i in range(1, N + 1)] + [("monitor", 0),
                                                                      ("recorder", 0)]


_events = read_events


def _bad_messages(run_id: str) -> list[tuple[str, bytes, str]]:
    """On the data keys: (key, payload, the kind the world counts it as, if it reads it)."""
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
        (cmd2, msgpack.packb(body[:3] + [10**16, 10**16] + body[5:]), "absurd"),
        (cmd2, encode(Command(3, 0, 0, 0.0, np.zeros(3), 0.0)), "wrong_sender"),
        (cmd2, encode(Command(2, 10**7, 10**7, 0.0, np.zeros(3), 0.0)), "out_of_window"),
        (cmd2, encode(SenseAll(0, 0, 0.0, np.zeros(12), np.zeros(12))), "unexpected_type"),
        (cmd2, encode(Control("rejoin", "agent/3")), "wrong_sender"),  # another's rejoin
        (sense, b"garbage", "malformed"),
        (sense, encode(SenseAll(0, 0, 0.0, np.zeros(6), np.zeros(6))), "malformed"),
        (frame, encode(Frames(10**6, 1, np.zeros(1), np.zeros(12), np.zeros(12),
                              np.zeros(12))), "out_of_order"),
        (frame, b"\x93\x01", "malformed"),
        # a divergence that is not its sender's, or whose body is not a record; an end
        # whose body is not {tick}: dropped and counted, the run goes on
        (cmd2, encode(Control("diverged", json.dumps(
            {"agent": 3, "tick": 5, "t": 0.005, "quantity": "command"}))), "wrong_sender"),
        (cmd2, encode(Control("diverged", '{"agent": 2}')), "malformed"),
        # a divergence far ahead of any tick its sender can be at (the world would step
        # towards it) or at no control tick
        (cmd2, encode(Control("diverged", json.dumps(
            {"agent": 2, "tick": 10**6, "t": 1e3, "quantity": "command"}))), "out_of_window"),
        (cmd2, encode(Control("diverged", "not json")), "malformed"),
        (sense, encode(Control("end", '{"tick": "soon"}')), "malformed"),
        (frame, encode(Control("end", "[1]")), "malformed"),
        (f"swarm/{run_id}/ack/recorder", b"\xc1", "malformed"),
        (f"swarm/{run_id}/ack/monitor", encode(Control("ack", "-1")), "malformed"),
        (f"swarm/{run_id}/ack/monitor", encode(Control("ack", "99999999")), "malformed"),
    ]
    for i in range(1, N + 1):
        cmd, peer = f"swarm/{run_id}/agent/{i}/cmd", f"swarm/{run_id}/agent/{i}/u"
        resume = f"swarm/{run_id}/agent/{i}/resume"
        other = i % N + 1
        out += [
            (cmd, b"\xc1", "malformed"),
            (cmd, encode(Command(other, 0, 0, 0.0, np.zeros(3), 0.0)), "wrong_sender"),
            (peer, b"\xc1not a peer", "malformed"),
            (peer, encode(Peer(other, 0, 0, 0.0, np.zeros(3))), "wrong_sender"),
            (peer, encode(Peer(i, 0, 0, 0.0, np.zeros(2))), "malformed"),
            (peer, encode(Peer(i, 10**7, 10**7, 0.0, np.zeros(3))), "out_of_window"),
            (resume, b"\x00", "malformed"),
            (resume, encode(Resume(i, 0, 0, 0, 5, np.zeros(1), np.zeros(3), np.zeros(3), "")),
             "malformed"),
        ]
    return out


def _bad_control(run_id: str) -> list[tuple[str, bytes]]:
    """On the control plane: garbage, and well-formed messages whose bodies are wrong."""
    ctl = f"swarm/{run_id}/ctl"
    out = [
        (ctl, b"\x00\xffgarbage"),
        (ctl, encode(Control("start", "{not json"))),
        (ctl, encode(Control("start", "[1, 2]"))),
        (ctl, encode(Control("start", ""))),
        (ctl, encode(Control("start", '{"t0": "soon", "config_digest": "x"}'))),
        (ctl, encode(Control("start", '{"t0": NaN, "config_digest": "x"}'))),
        (ctl, encode(Control("start", "[" * 20000))),
        (ctl, encode(Control("bogus", ""))),
        (ctl, msgpack.packb([1, "ctl", "stop", 5])),  # not a Control: info is not text
        (ctl, encode(Report("world", 0, "done", "{}"))),
        (f"swarm/{run_id}/monitor/alerts", b"\x00 not an alert"),
    ]
    for role, ident in ROLES:
        key = f"swarm/{run_id}/report/{role}/{ident}"
        out += [
            (key, msgpack.packb([1, "report", role, ident, "done", "{not json"])),
            (key, encode(Report(role, ident, "done", "[1, 2]"))),
            (key, encode(Report(role, ident, "done", '{"monitor": [], "wire_errors": 3}'))),
            (key, encode(Report(role, ident, "done", "[" * 20000))),
            (key, encode(Report(role, ident, "error", "[1, 2]"))),
            (key, encode(Report(role, ident, "error", '{"role": "x"}'))),
            (key, encode(Report(role, ident, "event", '{"agent": 1, "tick": 0, "t": 0.0}'))),
            (key, encode(Report(role, ident, "rejoined", "{bad json"))),
            (key, encode(Report(role, ident, "wired", "surprise"))),
            (key, encode(Report(role, ident, "what", "{}"))),
            (key, encode(Report("world" if role != "world" else "monitor", 0, "done", "{}"))),
            (key, encode(Report(role, ident + 50, "done", "{}"))),
            (key, encode(Control("probe", "x"))),
            (key, b"\xc1garbage"),
        ]
    out.append((f"swarm/{run_id}/report/ghost/7", encode(Report("ghost", 7, "done", "{}"))))
    return out


#: liveliness tokens of processes that do not exist (the world watches alive/agent/*)
GHOSTS = ("alive/agent/99", "alive/agent/x", "alive/agent/0", "alive/ghost/0")


def _up(out: Path, sets: list[str], run_id: str, hub: str) -> tuple[list[str], subprocess.Popen]:
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"), "--out",
            str(out), "--no-plots", "--no-live", "--run-id", run_id, "--listen", hub]
    for s in sets:
        args += ["--set", s]
    return args, subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, start_new_session=True)


def _flood(proc: subprocess.Popen, out: Path, run_id: str, hub: str,
           data: list[tuple[str, bytes, str]], control: list[tuple[str, bytes]],
           until: float) -> int:
    """From the moment the children are spawned (the hub is up) to the run's end (or the
    monotonic time ``until``), publish every bad message again and again, and declare and
    undeclare the ghost tokens; returns how many messages were published. The pause between
    two rounds is a quiet machine's times the slowdown, so that the flood takes about the
    same share of a busy machine as of a quiet one."""
    while not any(e["event"] == "spawned" for e in _events(out)):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < until, "nothing was spawned"
        time.sleep(0.02)  # polling a file for the spawn, not a synchronization by delay
    sent = 0
    rounds = 0
    pause = 0.01 * slowdown()
    with ZenohBus(connect=[hub]) as bus:
        payloads = [(key, p) for key, p, _ in data] + control
        pubs = {key: bus.publisher(key) for key, _ in payloads}
        # the world's subscriber is matched (a route exists): the first 9 MiB messages after
        # that are sent on every round, so that a loaded machine's few rounds still carry one
        big = bus.session.declare_publisher(f"swarm/{run_id}/agent/3/cmd")
        bigs_matched = 0
        liveliness = bus.session.liveliness()
        tokens: list = []
        # Keep injecting while the run goes on: publications before our session's routes
        # exist are lost, so the test counts on repetition and checks counts at the end.
        while proc.poll() is None and time.monotonic() < until:
            for key, payload in payloads:
                pubs[key](payload)
                sent += 1
            matched = bigs_matched < 3 and big.matching_status.matching
            if matched or rounds % 20 == 0:  # not at every round: 9 MiB each
                big.put(b"\x00" * (9 << 20))
                bigs_matched += matched
            rounds += 1
            if tokens:  # a ghost's token goes ('delete') ...
                for tok in tokens:
                    tok.undeclare()
                tokens = []
            else:  # ... and comes ('put')
                tokens = [liveliness.declare_token(f"swarm/{run_id}/{g}") for g in GHOSTS]
            time.sleep(pause)  # the injection rate (bounded), not synchronization
        for tok in tokens:
            tok.undeclare()
        big.undeclare()
    return sent


def _flooded_run(out: Path, sets: list[str], run_id: str, hub: str,
                 data: list[tuple[str, bytes, str]]) -> tuple[list[str], int, dict, str]:
    """`swarm up` flooded with ``data`` and the bad control messages until it ends; it must
    end with exit 0 and no traceback. Returns its arguments, the messages sent, its summary
    and its stderr."""
    args, proc = _up(out, sets, run_id, hub)
    try:
        sent = _flood(proc, out, run_id, hub, data, _bad_control(run_id),
                      time.monotonic() + deadline(150))
        _, se = proc.communicate(timeout=deadline(120))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, se
    assert "Traceback" not in se
    return args, sent, json.loads((out / "summary.json").read_text()), se


def _twin_equal(args: list[str], sets: list[str], out: Path, twin: Path) -> None:
    rc = subprocess.run(args[:5] + ["--engine", "inprocess", "--out", str(twin), "--no-plots"]
                        + [x for s in sets for x in ("--set", s)], cwd=ROOT,
                        capture_output=True, text=True, timeout=deadline(120))
    assert rc.returncode == 0, rc.stderr
    a, b = np.load(out / "trajectory.npz"), np.load(twin / "trajectory.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        assert np.array_equal(a[key], b[key]), key


def test_foreign_session_garbage_is_dropped_counted_and_harmless(tmp_path: Path) -> None:
    out = tmp_path / "run"
    sets = ["run.duration=2.0", "links.sense.latency=0.002", "links.sense.dropout=0.1",
            "controller.nominal=communicated", "transport.topology=mesh"]
    run_id, hub = f"faults-{os.getpid()}", f"tcp/127.0.0.1:{free_port()}"
    args, sent, summary, se = _flooded_run(out, sets, run_id, hub, _bad_messages(run_id))
    assert sent > 1000, sent  # the injection really ran during the run
    errors = summary["wire_errors"]
    world = errors.get("world", {})
    for kind in ("malformed", "unknown_version", "non_finite", "absurd", "wrong_sender",
                 "out_of_window", "unexpected_type", "oversized"):
        assert world.get(kind, 0) > 0, (kind, errors)
    for agent in range(1, N + 1):
        name = f"agent {agent}"
        assert errors.get(name, {}).get("malformed", 0) > 0, (name, errors)
        if agent > 1:  # a follower reads its parent's input (communicated law)
            assert errors[name].get("wrong_sender", 0) > 0, (name, errors)
            assert errors[name].get("out_of_window", 0) > 0, (name, errors)
    for role in ("monitor", "recorder"):
        assert errors.get(role, {}).get("out_of_order", 0) > 0, (role, errors)
        assert errors.get(role, {}).get("malformed", 0) > 0, (role, errors)
    assert errors["monitor"].get("wrong_sender", 0) > 0, errors  # reports not of an agent
    sup = errors.get("supervisor", {})
    for kind in ("malformed", "wrong_sender", "unexpected_type"):
        assert sup.get(kind, 0) > 0, (kind, errors)
    # each kind is logged once per process, not once per message
    assert se.count("[world] dropped a message: malformed") == 1, se
    assert se.count("[supervisor] dropped a message: malformed") == 1, se
    # nothing bad was applied: the run equals its in-process twin and was checked in full
    assert summary["monitor"]["ticks_checked"] == summary["ticks"] == 2001
    assert all(p["exit_code"] == 0 for p in summary["processes"].values()), summary["processes"]
    assert not [e for e in _events(out) if e["event"] in ("error", "agent_down", "agent_lost")]
    _twin_equal(args, sets, out, tmp_path / "twin")


def test_the_supervisor_survives_a_flood_of_its_hub_in_the_sparse_topology(tmp_path: Path
                                                                           ) -> None:
    """The default topology: a local process that dials the hub reaches the supervisor
    (its reports and presence), which drops and counts every bad report and token."""
    out = tmp_path / "run"
    sets = ["run.duration=2.0"]
    run_id, hub = f"sparse-{os.getpid()}", f"tcp/127.0.0.1:{free_port()}"
    args, sent, summary, _ = _flooded_run(out, sets, run_id, hub, [])
    assert summary["topology"] == "sparse"
    sup = summary["wire_errors"].get("supervisor", {})
    assert sup.get("malformed", 0) > 0 and sup.get("wrong_sender", 0) > 0, (sent, summary)
    assert summary["monitor"]["ticks_checked"] == summary["ticks"] == 2001
    _twin_equal(args, sets, out, tmp_path / "twin")
