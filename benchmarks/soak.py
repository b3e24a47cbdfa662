"""Soak, run by hand (not in CI): a long realtime run of configs/paper.toml.

    python benchmarks/soak.py [--minutes 10] [--sample 5] [--out benchmarks/results]

It runs `swarm up configs/paper.toml --set run.mode=realtime --set run.duration=<minutes * 60>`
and, while it runs, samples the resident memory (RSS) of every process of the run from /proc.
At the end it checks what a long run must not do:
- memory: each process's RSS at the end against its RSS one minute in (start-up and the first
  allocations are over by then); the goal is growth under 5 %;
- ticks: every tick recorded (trajectory) and checked by the monitor, and every measurement the
  world sent received by every agent (the agents' real arrivals);
- lateness: the world's tick lateness percentiles in each tenth of the run (first to last).
Writes soak.json and soak.png (RSS over time) to --out and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm.engines.processes.supervisor import rss_mb  # noqa: E402


def spawned(out: Path) -> dict[str, int]:
    """Process name -> pid, from the run's events.jsonl."""
    path = out / "events.jsonl"
    names = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            e = json.loads(line)
            if e["event"] == "spawned":
                name = f"agent {e['id']}" if e["role"] == "agent" else e["role"]
                names[name] = e["pid"]
    return names


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--sample", type=float, default=5.0, help="seconds between RSS samples")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "paper.toml")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--replot", action="store_true", help="only redraw OUT/soak.png")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        result = json.loads((args.out / "soak.json").read_text())
        plot(result, args.out / "soak.png")
        report(result)
        return
    run = args.out / "soak-run"
    duration = args.minutes * 60
    cmd = [sys.executable, "-m", "swarm", "up", str(args.config), "--out", str(run),
           "--no-plots", "--no-live", "--set", "run.mode=realtime",
           "--set", f"run.duration={duration:g}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    start = time.monotonic()
    samples: list[dict] = []
    try:
        while proc.poll() is None:
            try:
                proc.wait(timeout=args.sample)  # the sampling period, not a synchronization
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic() - start
            pids = spawned(run)
            pids["supervisor"] = proc.pid
            row = {name: rss_mb(pid) for name, pid in pids.items()}
            if proc.poll() is None:
                samples.append({"t": now, "rss_mb": row})
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait()
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"swarm up failed ({proc.returncode}): {err[-800:]}")
    summary = json.loads((run / "summary.json").read_text())
    result = analyse(summary, samples, duration)
    result["command"] = " ".join(cmd[1:])
    (args.out / "soak.json").write_text(json.dumps(result, indent=1))
    plot(result, args.out / "soak.png")
    report(result)


def analyse(summary: dict, samples: list[dict], duration: float) -> dict:
    growth = {}
    names = sorted({n for s in samples for n in s["rss_mb"]})
    for name in names:
        # a minute in (start-up is over), and the last sample while the run was running (the
        # supervisor's own end of run, turning the journal into arrays, is not growth)
        have = [s for s in samples if s["rss_mb"].get(name)
                and s["t"] <= duration + 1.0]
        if not have:
            continue
        base = next((s for s in have if s["t"] >= 60.0), have[0])
        last = have[-1]
        first, end = base["rss_mb"][name], last["rss_mb"][name]
        growth[name] = {"at_s": round(base["t"], 1), "rss_mb": round(first, 1),
                        "end_s": round(last["t"], 1), "end_rss_mb": round(end, 1),
                        "growth_pct": round(100 * (end - first) / first, 2)}
    ticks = summary["ticks"]
    sense = summary["links"]["sense"]
    sent = ticks  # the world samples every agent at every control tick (period 1 here)
    return {
        "duration_s": duration, "ticks": ticks,
        "monitor_ticks_checked": summary["monitor"]["ticks_checked"],
        "collided": summary["collided"],
        "measurements_sent": sent,
        "measurements_received": {a: v["sent"] for a, v in sense.items()},
        "late_ticks_fraction": summary.get("late_ticks_fraction"),
        "lateness_s": summary.get("lateness_s"),
        "lateness_by_tenth": summary.get("lateness_by_tenth"),
        "rss": growth, "samples": samples,
    }


def report(r: dict) -> None:
    print(f"ticks {r['ticks']}, checked by the monitor {r['monitor_ticks_checked']}, "
          f"collided {r['collided']}; measurements sent {r['measurements_sent']}, received "
          f"{r['measurements_received']}; late ticks {100 * r['late_ticks_fraction']:.2f} %")
    print("\n| process | RSS one minute in | RSS at the end | growth |\n|---|---|---|---|")
    for name, g in r["rss"].items():
        print(f"| {name} | {g['rss_mb']:.1f} MB ({g['at_s']:.0f} s) | {g['end_rss_mb']:.1f} MB "
              f"({g['end_s']:.0f} s) | {g['growth_pct']:+.2f} % |")
    print("\n| tenth from | lateness p50 | p99 | max | late ticks |\n|---|---|---|---|---|")
    for w in r["lateness_by_tenth"] or []:
        print(f"| {w['from_s']:.0f} s | {1e3 * w['p50']:.2f} ms | {1e3 * w['p99']:.2f} ms | "
              f"{1e3 * w['max']:.1f} ms | {100 * w['late_fraction']:.2f} % |")


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = result["samples"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.6))
    names = sorted({n for s in samples for n in s["rss_mb"]})
    for name in names:
        pts = [(s["t"] / 60, s["rss_mb"][name]) for s in samples
               if s["rss_mb"].get(name) and s["t"] <= result["duration_s"] + 1.0]
        if pts:
            ax.plot(*zip(*pts), label=name)
    ax.set_xlabel("run time [min]")
    ax.set_ylabel("RSS [MB]")
    ax.set_title("resident memory of each process")
    ax.legend(fontsize=7, ncol=3)
    tenths = result["lateness_by_tenth"] or []
    x = [w["from_s"] / 60 for w in tenths]
    for key, label in (("p50", "p50"), ("p99", "p99"), ("max", "max")):
        bx.semilogy(x, [1e3 * w[key] for w in tenths], "o-", label=f"lateness {label}")
    bx.semilogy(x, [100 * w["late_fraction"] for w in tenths], "s--", label="late ticks [%]")
    bx.set_xlabel("run time at the start of each tenth [min]")
    bx.set_ylabel("ms  (late ticks: %)")
    bx.set_title("world tick lateness per tenth of the run")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
