"""The kernel delay (network.delay, network.jitter: the delay hold) measured, run by hand (root,
Linux, iptables; not in CI):

    python benchmarks/bench_delay_hold.py [--delay 0 1 5 20] [--jitter 0] [--pings 2000]
                                          [--duration 5] [--out DIR]

For each delay D [ms]:

1. **the hold alone**: the run's namespaces (netns.RunNetwork) with agent 1's link delayed D
   and jittered --jitter, and a UDP ping-pong between the core's namespace and agent 1's:
   --pings round trips one after the other. Each crosses agent 1's port twice (to it and
   from it), so the hold should add 2 D; printed: the round trip's p50 and p99 against the
   undelayed one (D = 0, no hold).
2. **the paper's scenario in realtime**, --duration s: every agent's link delayed D in the
   kernel, the emulated links perfect (real), against the emulated links alone with the same
   latency, no namespaces (emulated: sense D, command D, neighbour input 2 D, the ports it
   crosses). Printed: the real run's ages on arrival (calibrate.measured_ages: the agents'
   median p50 and p99), the share of the world's ticks late, the share of a core the hold
   took (network.hold.cpu_s over the run's wall time) and how late it let packets go past
   their due time (network.hold.late_s, p99), and both runs' min d_i.

Writes results.json in --out (default benchmarks/results/delay-hold).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm import config, engines  # noqa: E402
from swarm.apps import calibrate  # noqa: E402
from swarm.engines.processes import netns  # noqa: E402

PAPER = ROOT / "configs" / "paper.toml"
PORT = 9999
SERVER = """import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind((sys.argv[1], int(sys.argv[2])))
print("ready", flush=True)
while True:
    data, peer = s.recvfrom(64)
    s.sendto(data, peer)
"""
CLIENT = """import json, socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.settimeout(5)
rtts = []
for k in range(int(sys.argv[3])):
    t = time.monotonic(); s.sendto(b"x", (sys.argv[1], int(sys.argv[2]))); s.recvfrom(64)
    rtts.append(time.monotonic() - t)
print(json.dumps(rtts))
"""


def pings(delay: float, jitter: float, count: int) -> dict:
    """Round trips [s] between the core's namespace and agent 1's, agent 1's link delayed."""
    sets = ["network.namespaces=true", f"agents[0].network.delay={delay}",
            f"agents[0].network.jitter={jitter if delay else 0}"]
    net = netns.RunNetwork(config.load(PAPER, sets))
    net.up()
    server = None
    try:
        address = net.host(("agent", 1))
        server = subprocess.Popen([*net.enter(("agent", 1)), sys.executable, "-c", SERVER,
                                   address, str(PORT)], stdout=subprocess.PIPE, text=True)
        assert server.stdout.readline().strip() == "ready"
        done = subprocess.run([*net.enter(("world", 0)), sys.executable, "-c", CLIENT, address,
                               str(PORT), str(count)], capture_output=True, text=True,
                              check=True)
        held = sum(h for h, _ in (net.held() or {}).values())
    finally:
        if server is not None:
            server.kill()
            server.wait()
        net.down()
    rtts = np.array(json.loads(done.stdout))
    return {"p50": float(np.percentile(rtts, 50)), "p99": float(np.percentile(rtts, 99)),
            "held": held}


def realtime(delay: float, jitter: float, duration: float, real: bool, out: Path) -> dict:
    raw = config.load(PAPER)
    raw["run"].update(mode="realtime", duration=duration)
    if real:
        raw["network"].update(namespaces=True, delay=delay, jitter=jitter)
    else:
        for cls, crossings in (("sense", 1), ("command", 1), ("peer", 2)):
            raw["links"][cls].update(latency=crossings * delay, jitter=crossings * jitter)
    outcome = engines.get("processes").run(config.validate(raw), out)
    if outcome.code:
        raise SystemExit(f"a run failed: {outcome.summary.get('failure')}")
    s = outcome.summary
    row = {"min_d": min(s["min_d"].values()), "late": s.get("late_ticks_fraction")}
    if real:
        row["ages"] = {cls: calibrate.measured_ages(s, cls) for cls in ("sense", "command")}
        hold = s["network"].get("hold", {"cpu_s": 0.0, "late_s": {"p50": 0.0, "p99": 0.0}})
        row["hold_cpu_share"] = hold["cpu_s"] / s["wall_time"]
        row["hold_late_s"] = hold["late_s"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--delay", type=float, nargs="+", default=[0, 1, 5, 20], help="ms")
    ap.add_argument("--jitter", type=float, default=0.0, help="ms")
    ap.add_argument("--pings", type=int, default=2000)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "delay-hold")
    args = ap.parse_args()
    problem = netns.problem(config.load(PAPER, ["network.namespaces=true",
                                                "network.delay=0.001"]))
    if problem:
        sys.exit(problem)
    rows = []
    print("| delay | ping p50 | ping p99 | sense p50, p99 | command p50, p99 | late | hold CPU "
          "| hold late p99 | min d real | min d emulated |\n" + "|---" * 10 + "|")
    for d_ms in args.delay:
        d, j = d_ms / 1e3, args.jitter / 1e3
        ping = pings(d, j, args.pings)
        with tempfile.TemporaryDirectory() as tmp:
            real = realtime(d, j, args.duration, True, Path(tmp) / "real")
            emulated = realtime(d, j, args.duration, False, Path(tmp) / "emulated")
        rows.append({"delay_ms": d_ms, "jitter_ms": args.jitter, "ping": ping, "real": real,
                     "emulated": emulated})
        ages = {c: f"{a['p50'] * 1e3:.2f}, {a['p99'] * 1e3:.2f} ms"
                for c, a in real["ages"].items()}
        late = f"{real['late'] * 100:.1f} %" if real["late"] is not None else "-"
        cpu, held = real["hold_cpu_share"] * 100, real["hold_late_s"]["p99"] * 1e3
        print(f"| {d_ms:g} ms | {ping['p50'] * 1e3:.2f} ms | {ping['p99'] * 1e3:.2f} ms | "
              f"{ages['sense']} | {ages['command']} | {late} | {cpu:.0f} % | {held:.2f} ms | "
              f"{real['min_d']:.3f} m | {emulated['min_d']:.3f} m |", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
