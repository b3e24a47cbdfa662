"""A run across real network stacks: the supervisor, world, monitor, recorder and agents 1-2 in
one Linux network namespace, agents 3 and 4 started by hand in another, joined by a veth pair
(the two-machine recipe of the README, on one machine). Lockstep must still equal the
in-process run bit for bit. With `tc netem` on the veth (when the kernel has it), real delay is
added to the emulated links' zero.

Skipped, with the reason, when not root, without iproute2, or when namespaces cannot be made.
Every address used lives inside namespaces this test creates and deletes.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from deadlines import deadline

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]  # real processes: not the fast tier


def _sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, check=check,
                          timeout=deadline(30))


@pytest.fixture
def two_hosts():
    """(ns_a, ns_b, addr_a): two namespaces joined by veth, 10.231.<k>.1 and .2 on them."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    tag = secrets.token_hex(3)
    a, b = f"swa-{tag}", f"swb-{tag}"
    k = int(tag[:2], 16) % 250 + 1
    made = []
    try:
        for ns in (a, b):
            r = _sh("ip", "netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
            made.append(ns)
        _sh("ip", "link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}")
        _sh("ip", "link", "set", f"va{tag}", "netns", a)
        _sh("ip", "link", "set", f"vb{tag}", "netns", b)
        for ns, dev, host in ((a, f"va{tag}", 1), (b, f"vb{tag}", 2)):
            _sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"10.231.{k}.{host}/24", "dev",
                dev)
            _sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
            _sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield a, b, f"10.231.{k}.1", f"vb{tag}"
    finally:
        for ns in made:
            _sh("ip", "netns", "del", ns, check=False)


def _spawn(ns: str, args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "swarm", *args],
                            cwd=ROOT, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _run_split(tmp: Path, a: str, b: str, addr: str, sets: list[str],
               hosts: bool = False) -> Path:
    """Agents 3 and 4 in namespace b, the rest of the run in a. ``hosts``: agents 1-2 in one
    host the supervisor spawns, 3-4 in one started by hand (`swarm agents --ids 3-4`), one
    command per machine; else an agent process each."""
    out = tmp / "split"
    hub = f"tcp/{addr}:7447"
    run_id = f"netns-{secrets.token_hex(3)}"
    cfg = str(ROOT / "configs" / "paper.toml")
    setargs = [x for s in sets for x in ("--set", s)]
    external = ["--agents-per-process", "2", "--external", "agent:3-4"] if hosts else \
        ["--external", "agent:3", "--external", "agent:4"]
    procs = [_spawn(a, ["up", cfg, "--out", str(out), "--no-plots", "--no-live", "--listen",
                        hub, "--run-id", run_id, *external, *setargs], tmp / "up.log")]
    by_hand = [["agents", "--ids", "3-4"]] if hosts else [["agent", "--id", "3"],
                                                         ["agent", "--id", "4"]]
    try:
        for n, which in enumerate(by_hand):
            procs.append(_spawn(b, [which[0], cfg, *which[1:], "--run-id", run_id,
                                    "--connect", hub, *setargs], tmp / f"agents{n}.log"))
        for p in procs:
            p.wait(timeout=deadline(180))
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    logs = {f.name: f.read_text() for f in tmp.glob("*.log")}
    assert [p.returncode for p in procs] == [0] * (1 + len(by_hand)), logs
    return out


def _inprocess(tmp: Path, sets: list[str]) -> Path:
    out = tmp / "ref"
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"),
            "--engine", "inprocess", "--out", str(out), "--no-plots"]
    r = subprocess.run(args + [x for s in sets for x in ("--set", s)], cwd=ROOT,
                       capture_output=True, text=True, timeout=deadline(120))
    assert r.returncode == 0, r.stderr
    return out


def _assert_equal(x: Path, y: Path) -> None:
    a, b = np.load(x / "trajectory.npz"), np.load(y / "trajectory.npz")
    for key in ("t", "p", "v", "u"):
        assert np.array_equal(a[key], b[key]), key
    s = json.loads((x / "summary.json").read_text())
    assert s["monitor"]["ticks_checked"] == s["ticks"]


SETS = ["run.duration=0.5", "links.sense.latency=0.002", "links.command.dropout=0.1"]


def test_run_across_two_network_stacks_equals_inprocess(two_hosts, tmp_path: Path) -> None:
    a, b, addr, _ = two_hosts
    _assert_equal(_run_split(tmp_path, a, b, addr, SETS), _inprocess(tmp_path, SETS))


def test_two_agent_hosts_on_two_network_stacks_equal_inprocess(two_hosts, tmp_path: Path
                                                              ) -> None:
    """The spread of a large swarm over machines: a host of agents per machine, one command
    each (here agents 1-2 spawned by the supervisor, 3-4 started by hand in the other stack)."""
    a, b, addr, _ = two_hosts
    out = _run_split(tmp_path, a, b, addr, SETS, hosts=True)
    _assert_equal(out, _inprocess(tmp_path, SETS))
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["run"]["agents_per_process"] == 2
    assert s["links"]["command"]["3"]["delivered"] > 0


def test_netem_delay_on_the_veth_keeps_lockstep_exact(two_hosts, tmp_path: Path) -> None:
    a, b, addr, dev_b = two_hosts
    r = _sh("ip", "netns", "exec", b, "tc", "qdisc", "add", "dev", dev_b, "root", "netem",
            "delay", "2ms", "1ms", check=False)
    if r.returncode != 0:
        pytest.skip(f"tc netem is not available here: {r.stderr.strip()}")
    _assert_equal(_run_split(tmp_path, a, b, addr, SETS), _inprocess(tmp_path, SETS))
