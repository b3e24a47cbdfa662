"""Instructions per agent tick, counted by callgrind, run by hand (not in CI):

    python benchmarks/bench_instructions.py [--agents 64] [--host 1 32] [--ticks 500 1500]

For each host size K: K agents' roles (agents 2 .. K + 1 of a `swarm new --shape grid` swarm
of --agents, in a swarm.runtime.group.Group as an agent host runs them; K = 1 is a one-agent
process) are fed in memory, tick by tick, the world's measurement as the bytes it sends
(SenseAll), and each takes its row, keeps it in its receive window, computes the law and
encodes and puts its command: everything of an agent's tick but the Zenoh session. The script
runs itself under ``valgrind --tool=callgrind`` for two tick counts T1 < T2; the difference of
the total instructions, less the same difference of a run that only encodes the measurements
(K = 0), over (T2 - T1) K is one agent's tick (start-up, imports and the feeding cancel out).
dt = control_dt = 0.01; the distributed nominal law (no neighbour input to wait for).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm.engines.processes.children import ROLE_THREADS  # noqa: E402

RUN = "bench"


def feed(n: int, host: int, ticks: int) -> None:
    """The measured work: ``ticks`` ticks of ``host`` agents' roles (0: the feeding alone)."""
    import numpy as np

    from agents.agent import AgentRole
    from swarm import config
    from swarm.apps import new
    from swarm.bus.memory import MemoryBus, MemoryNetwork
    from swarm.runtime.group import Group, GroupBus
    from swarm.scenario import Scenario
    from swarm.wire import keys
    from swarm.wire.codec import encode
    from swarm.wire.messages import SenseAll

    raw = new.make(n, "grid", "chain", duration=1.0)
    raw["run"].update(dt=0.01, duration=ticks * 0.01)
    cfg = config.validate(raw)
    s = Scenario.from_config(cfg)
    bus = GroupBus(MemoryBus(MemoryNetwork()))
    roles = [AgentRole(s, i, bus, RUN) for i in range(1, host + 1)]
    group = Group(bus, roles)
    p = np.array([a["p0"] for a in cfg["agents"]], dtype=float)
    v = np.array([a.get("v0", [0.0, 0.0, 0.0]) for a in cfg["agents"]], dtype=float)
    parent = np.maximum(s.parent, 0)
    a, b = (p - p[parent]).ravel(), (v - v[parent]).ravel()
    key = keys.sense(RUN)
    for k in range(ticks):
        group.handle(key, encode(SenseAll(k, k, k * s.dt, a, b)))
        group.progress()
    done = [r.k for r in roles]
    assert done == [ticks] * host, f"the agents did not act on every tick: {done[:4]}"


def count(n: int, host: int, ticks: int) -> int:
    """Total instructions of a run of feed() under callgrind."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        # numpy's BLAS pool at one thread, as in a role process (its idle threads' spinning
        # would be counted with the ticks), and one hash seed (dicts and sets probe the same
        # slots in every run)
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
                        sys.executable, __file__, "--inner", str(n), str(host), str(ticks)],
                       check=True, capture_output=True, text=True,
                       env={**os.environ, **ROLE_THREADS, "PYTHONHASHSEED": "0"})
        m = re.search(r"^(?:summary|totals):\s*(\d+)", out.read_text(), re.M)
        assert m, "no totals in callgrind's output"
        return int(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=64, help="the swarm's size N")
    ap.add_argument("--host", type=int, nargs="+", default=[1, 32], help="agents fed, K")
    ap.add_argument("--ticks", type=int, nargs=2, default=[500, 1500], metavar=("T1", "T2"))
    ap.add_argument("--inner", type=int, nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.inner:
        feed(*args.inner)
        return
    if shutil.which("valgrind") is None:
        sys.exit("valgrind is not installed")
    t1, t2 = args.ticks
    feeding = count(args.agents, 0, t2) - count(args.agents, 0, t1)
    print(f"feeding (encoding the measurements): {feeding / (t2 - t1) / 1e3:.1f}k a tick")
    print("| agents fed (K) | instructions per agent tick |\n|---|---|")
    for k in args.host:
        if not 1 <= k < args.agents:
            sys.exit(f"--host {k}: expected 1 .. {args.agents - 1} (agents 2 .. K + 1)")
        work = count(args.agents, k, t2) - count(args.agents, k, t1)
        per = (work - feeding) / ((t2 - t1) * k)
        print(f"| {k} | {per / 1e3:.1f}k |", flush=True)


if __name__ == "__main__":
    main()
