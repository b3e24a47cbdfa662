"""Runs across a lossy network, run by hand as root (not in CI): the README's two-machine recipe
in two Linux network namespaces joined by a veth pair, with nftables dropping a share of the
packets on both ends of the veth as they arrive (``--hooks output`` drops them as they leave
too, which TCP takes for local congestion).

    sudo python benchmarks/bench_network.py [--loss 0 5 10 30] [--mode realtime lockstep]
                                            [--duration 5] [--tune | --no-tune]

Namespace A holds the supervisor, the world, the monitor, the recorder and the agents that are
not remote; namespace B the remote agents (--remote, default 3 4), started by hand with
``swarm agent --connect``, as tests/e2e/test_netns.py does. Every link of a remote agent
crosses the veth, and so loses packets; the others stay on A's loopback. ``--tune`` gives the
veth's route in each namespace a low TCP retransmission floor and quick ACKs
(swarm.bus.kernel.tune_route) and caps TCP's backoff in both namespaces
(swarm.bus.kernel.tune_namespace) before the runs.

For each loss and mode it prints: whether the run ended (exit code), the start-up (s to the
first tick), ticks/s, in realtime the share of the world's ticks that were late (past dt) and
the lateness p99, in lockstep whether the trajectory equals the in-process run bit for bit, and
what TCP did in both namespaces meanwhile: segments sent again, retransmission timeouts, tail
loss probes.
Everything made (namespaces, which take the veth and the nft tables with them, processes) is
removed in a ``finally``. All traffic stays inside the two namespaces.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm.bus.kernel import (RTO_MIN_MS, namespace_settings, tune_namespace,  # noqa: E402
                              tune_route)

CONFIG = ROOT / "configs" / "paper.toml"
PORT = 7447
COUNTERS = ("RetransSegs", "TCPTimeouts", "TCPLossProbes")


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(list(args), capture_output=True, text=True, timeout=60)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip()}")
    return r


class TwoHosts:
    """Two namespaces joined by a veth: 10.232.<k>.1 in A, .2 in B; deleted by close()."""

    def __init__(self) -> None:
        tag = secrets.token_hex(3)
        self.a, self.b = f"bna-{tag}", f"bnb-{tag}"
        self.dev_a, self.dev_b = f"na{tag}", f"nb{tag}"
        k = int(tag[:2], 16) % 250 + 1
        self.subnet = f"10.232.{k}.0/24"
        self.addr_a = f"10.232.{k}.1"
        self.made: list[str] = []
        for ns in (self.a, self.b):
            sh("ip", "netns", "add", ns)
            self.made.append(ns)
        sh("ip", "link", "add", self.dev_a, "type", "veth", "peer", "name", self.dev_b)
        sh("ip", "link", "set", self.dev_a, "netns", self.a)
        sh("ip", "link", "set", self.dev_b, "netns", self.b)
        for ns, dev, host in ((self.a, self.dev_a, 1), (self.b, self.dev_b, 2)):
            self.ns(ns, "ip", "addr", "add", f"10.232.{k}.{host}/24", "dev", dev)
            self.ns(ns, "ip", "link", "set", dev, "up")
            self.ns(ns, "ip", "link", "set", "lo", "up")

    def ns(self, ns: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return sh("ip", "netns", "exec", ns, *args, check=check)

    def ends(self) -> list[tuple[str, str]]:
        return [(self.a, self.dev_a), (self.b, self.dev_b)]

    def set_loss(self, percent: int, hooks: tuple[str, ...] = ("input",)) -> None:
        """Drop ``percent`` % of the packets leaving (hook output) and entering (input) each end
        of the veth."""
        for ns, dev in self.ends():
            self.ns(ns, "nft", "delete", "table", "inet", "swarmloss", check=False)
            if percent <= 0:
                continue
            self.ns(ns, "nft", "add", "table", "inet", "swarmloss")
            for chain, hook, match in (("o", "output", "oifname"), ("i", "input", "iifname")):
                if hook not in hooks:
                    continue
                self.ns(ns, "nft", "add", "chain", "inet", "swarmloss", chain,
                        f"{{ type filter hook {hook} priority 0; }}")
                self.ns(ns, "nft", "add", "rule", "inet", "swarmloss", chain, match, dev,
                        "numgen", "random", "mod", "100", "<", str(percent), "drop")

    def tune(self, rto_min_ms: int) -> list[list[str]]:
        ran = []
        for ns, dev in self.ends():
            prefix = ["ip", "netns", "exec", ns]
            ran += [tune_route(prefix, self.subnet, dev, rto_min_ms), *tune_namespace(prefix)]
        return ran

    def tcp_counters(self) -> dict[str, int]:
        """TCP's counters of both namespaces, summed: segments sent again, retransmission
        timeouts, tail loss probes (/proc/net/snmp and /proc/net/netstat)."""
        total: dict[str, int] = {}
        for ns, _ in self.ends():
            text = self.ns(ns, "cat", "/proc/net/snmp", "/proc/net/netstat").stdout
            lines = text.splitlines()
            for names, values in zip(lines[::2], lines[1::2]):
                for name, value in zip(names.split()[1:], values.split()[1:]):
                    if name in COUNTERS and value.lstrip("-").isdigit():
                        total[name] = total.get(name, 0) + int(value)
        return total

    def close(self) -> None:
        for ns in self.made:
            sh("ip", "netns", "del", ns, check=False)
        self.made = []


def spawn(ns: str, args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "swarm", *args],
                            cwd=ROOT, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def run_split(hosts: TwoHosts, tmp: Path, sets: list[str], remote: list[int],
              timeout: float) -> tuple[list[int | None], Path]:
    """The split recipe; the exit codes (supervisor first; None: killed at the timeout)."""
    out = tmp / "split"
    hub = f"tcp/{hosts.addr_a}:{PORT}"
    run_id = f"bench-{secrets.token_hex(3)}"
    setargs = [x for s in sets for x in ("--set", s)]
    external = [x for i in remote for x in ("--external", f"agent:{i}")]
    procs = [spawn(hosts.a, ["up", str(CONFIG), "--out", str(out), "--no-plots", "--no-live",
                             "--listen", hub, "--run-id", run_id, *external, *setargs],
                   tmp / "up.log")]
    try:
        for i in remote:
            procs.append(spawn(hosts.b, ["agent", str(CONFIG), "--id", str(i), "--run-id",
                                         run_id, "--connect", hub, *setargs],
                               tmp / f"agent{i}.log"))
        end = time.monotonic() + timeout
        for p in procs:
            try:
                p.wait(timeout=max(1.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    return [p.returncode if p.returncode >= 0 else None for p in procs], out


def inprocess(tmp: Path, sets: list[str]) -> Path:
    out = tmp / "ref"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = [sys.executable, "-m", "swarm", "up", str(CONFIG), "--engine", "inprocess", "--out",
            str(out), "--no-plots"]
    subprocess.run(args + [x for s in sets for x in ("--set", s)], cwd=ROOT, env=env,
                   check=True, capture_output=True, timeout=600)
    return out


def equal(x: Path, y: Path) -> bool:
    a, b = np.load(x / "trajectory.npz"), np.load(y / "trajectory.npz")
    return all(np.array_equal(a[k], b[k]) for k in ("t", "p", "v", "u"))


def measure(hosts: TwoHosts, loss: int, mode: str, args: argparse.Namespace,
            ref: dict[float, Path], tmp: Path) -> dict:
    sets = [f"run.duration={args.duration}", f"run.mode={mode}"]
    work = Path(tempfile.mkdtemp(dir=tmp, prefix=f"{mode}-{loss}-"))
    hosts.set_loss(loss, tuple(args.hooks))
    began, before = time.monotonic(), hosts.tcp_counters()
    codes, out = run_split(hosts, work, sets, args.remote, args.timeout)
    after = hosts.tcp_counters()
    row: dict = {"loss": loss, "mode": mode, "codes": codes,
                 "wall_s": round(time.monotonic() - began, 1),
                 "tcp": {k: after.get(k, 0) - before.get(k, 0) for k in COUNTERS}}
    summary = out / "summary.json"
    if summary.exists():
        s = json.loads(summary.read_text())
        row.update(startup_s=s.get("startup_s"), ticks_per_second=s.get("ticks_per_second"),
                   late=s.get("late_ticks_fraction"),
                   p99=(s.get("lateness_s") or {}).get("p99"),
                   frames_dropped=s.get("frames_dropped"))
        if mode == "lockstep" and codes == [0] * len(codes):
            row["exact"] = equal(out, ref[args.duration])
    if codes[0] != 0:
        tail = (work / "up.log").read_text().strip().splitlines()[-3:]
        row["why"] = " | ".join(tail)
    if args.keep:
        row["dir"] = str(work)
    return row


def show(row: dict) -> str:
    def f(key: str, fmt: str) -> str:
        v = row.get(key)
        return "-" if v is None else format(v, fmt)

    late = "-" if row.get("late") is None else f"{100 * row['late']:.1f} %"
    p99 = "-" if row.get("p99") is None else f"{1000 * row['p99']:.1f} ms"
    exact = {True: "yes", False: "NO"}.get(row.get("exact"), "-")
    codes = ",".join("killed" if c is None else str(c) for c in row["codes"])
    tcp = "/".join(str(row["tcp"][k]) for k in COUNTERS)
    line = (f"| {row['loss']:>3} % | {row['mode']:<8} | {codes:<9} | {f('startup_s', '.2f'):>6} "
            f"| {f('ticks_per_second', '.0f'):>6} | {late:>7} | {p99:>9} | {exact:>5} "
            f"| {tcp:>16} |")
    return line + (f" {row['why']}" if row.get("why") else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--loss", type=int, nargs="+", default=[0, 5, 10, 30],
                    help="percent of packets dropped on each end of the veth")
    ap.add_argument("--mode", nargs="+", choices=["realtime", "lockstep"],
                    default=["realtime", "lockstep"])
    ap.add_argument("--duration", type=float, default=5.0, help="run.duration [s]")
    ap.add_argument("--remote", type=int, nargs="+", default=[3, 4],
                    help="the agents started in the other namespace")
    ap.add_argument("--hooks", nargs="+", choices=["output", "input"], default=["input"],
                    help="where on each end the packets are dropped: as they arrive (input, "
                         "the default: lost on the way, as network.loss does) and/or as they "
                         "leave (output: the sender's TCP sees its own send fail, local "
                         "congestion, which it retries after 200 ms whatever rto_min says)")
    ap.add_argument("--tune", action=argparse.BooleanOptionalAction, default=False,
                    help="swarm.bus.kernel.tune_route on the veth's route and tune_namespace "
                         "in both namespaces")
    ap.add_argument("--rto-min", type=int, default=RTO_MIN_MS, metavar="MS",
                    help=f"the retransmission floor --tune sets (default {RTO_MIN_MS} ms)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each loss and mode")
    ap.add_argument("--timeout", type=float, default=900.0, help="s before a run is killed")
    ap.add_argument("--keep", action="store_true", help="keep the run directories (printed)")
    args = ap.parse_args()
    if os.geteuid() != 0 or not shutil.which("ip") or not shutil.which("nft"):
        print("bench_network: needs root, iproute2 (ip) and nftables (nft)", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="bench-network-"))
    hosts = None
    try:
        ref = {args.duration: inprocess(tmp, [f"run.duration={args.duration}"])} \
            if "lockstep" in args.mode else {}
        hosts = TwoHosts()
        if args.tune:
            for cmd in hosts.tune(args.rto_min):
                print("tuned:", " ".join(cmd))
        tuned = (f"rto_min {args.rto_min} ms, quickack, {namespace_settings()}" if args.tune
                 else "no")
        print(f"paper.toml, run.duration = {args.duration} s, agents {args.remote} in the other "
              f"namespace, drops at {'+'.join(args.hooks)}, tune = {tuned}, "
              f"load {os.getloadavg()[0]:.2f}")
        print("| loss  | mode     | exit      | start  | tick/s |  late   | late p99  | exact "
              "| rtx/rto/probes   |")
        print("|------:|----------|-----------|-------:|-------:|--------:|----------:|------:"
              "|-----------------:|")
        rows = []
        for loss in args.loss:
            for mode in args.mode:
                for _ in range(args.repeat):
                    row = measure(hosts, loss, mode, args, ref, tmp)
                    rows.append(row)
                    print(show(row), flush=True)
        (tmp / "rows.json").write_text(json.dumps(rows, indent=1))
        return 0
    finally:
        if hosts is not None:
            hosts.close()
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            print(f"kept {tmp}")


if __name__ == "__main__":
    sys.exit(main())
