"""Benchmarks of the processes engine, run by hand (not in CI):

    python benchmarks/bench_emulator.py [--rounds 3] [--duration 5] [--out benchmarks/results]

In one run, alternating so that machine noise hits both alike:
1. lockstep: configs/paper.toml under `swarm up` (processes, lockstep) against the raw Zenoh
   fan-out/fan-in loop with the same number of repliers (4 agents: 4 repliers), as ticks/s and
   their ratio (goal: >= 70 %); with the C backend (swarm/_fast.c, if built) and, in the
   same rounds, without them (SWARM_PURE_PYTHON=1);
2. realtime at dt = 1 ms: tick lateness and command-age percentiles, late-tick fraction;
3. start-up: time from `swarm up` to the first tick (the supervisor's `startup_s`), and the RSS
   of every process.
Prints a Markdown table and writes the raw numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from raw_fanout import measure  # noqa: E402
from swarm import native  # noqa: E402


def swarm_up(config: Path, out: Path, *sets: str, pure: bool = False) -> dict:
    args = [sys.executable, "-m", "swarm", "up", str(config), "--out", str(out), "--no-plots",
            "--no-live"]
    for s in sets:
        args += ["--set", s]
    env = dict(os.environ, SWARM_PURE_PYTHON="1" if pure else "0")
    proc = subprocess.run(args, capture_output=True, text=True, timeout=900, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"swarm up failed ({proc.returncode}): {proc.stderr[-800:]}")
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=5.0, help="sim seconds per lockstep run")
    ap.add_argument("--realtime-duration", type=float, default=10.0)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "paper.toml")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    ticks = int(args.duration / 0.001)
    built = native._fast is not None
    if not built:
        print("the C backend (swarm._fast) is not built: both swarm arms run pure Python",
              flush=True)
    raw, ours, pure, startup, rss = [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            raw.append(measure(4, ticks, shared=False))
            arms = [False, True] if r % 2 == 0 else [True, False]  # which goes first alternates
            for py in arms:
                s = swarm_up(args.config, Path(tmp) / f"lock{r}{py}",
                             f"run.duration={args.duration}", pure=py)
                (pure if py else ours).append(s["ticks_per_second"])
                if not py:
                    startup.append(s["startup_s"])
                    rss.append(s["rss_mb"])
            print(f"round {r}: raw {raw[-1]:.0f} ticks/s, swarm lockstep {ours[-1]:.0f} "
                  f"ticks/s ({ours[-1] / raw[-1]:.0%}), pure Python {pure[-1]:.0f} ticks/s "
                  f"({pure[-1] / raw[-1]:.0%}), start-up {startup[-1]:.2f} s", flush=True)
        rt = swarm_up(args.config, Path(tmp) / "rt", "run.mode=realtime",
                      f"run.duration={args.realtime_duration}")
    ages = {k: v["age_s"] for k, v in rt["links"]["command"].items() if "age_s" in v}
    result = {
        "when": time.strftime("%Y-%m-%d %H:%M"), "rounds": args.rounds,
        "c_built": built,
        "lockstep": {"raw_fanout_4_repliers": raw, "swarm_paper": ours,
                     "ratio_median": statistics.median(o / r for o, r in zip(ours, raw)),
                     "swarm_paper_pure_python": pure,
                     "ratio_median_pure_python": statistics.median(
                         o / r for o, r in zip(pure, raw))},
        "startup_s": startup, "rss_mb": rss[-1],
        "realtime": {"duration": args.realtime_duration, "ticks_per_second":
                     rt["ticks_per_second"], "lateness_s": rt["lateness_s"],
                     "late_ticks_fraction": rt["late_ticks_fraction"], "command_age_s": ages,
                     "collided": rt["collided"], "ticks_checked":
                     rt["monitor"]["ticks_checked"], "ticks": rt["ticks"]},
    }
    (args.out / "emulator.json").write_text(json.dumps(result, indent=2))
    lk = result["lockstep"]
    print("\n| measure | value |\n|---|---|")
    print(f"| raw fan-out, 4 repliers (median) | {statistics.median(raw):.0f} ticks/s |")
    print(f"| swarm up paper.toml, lockstep (median) | {statistics.median(ours):.0f} ticks/s |")
    print(f"| ratio (median of per-round ratios) | {lk['ratio_median']:.0%} |")
    print(f"| the same without C (SWARM_PURE_PYTHON=1), median | {statistics.median(pure):.0f} "
          f"ticks/s, {lk['ratio_median_pure_python']:.0%} |")
    print(f"| start-up to first tick (median) | {statistics.median(startup):.2f} s |")
    print(f"| RSS per process | {', '.join(f'{k} {v:.0f} MB' for k, v in rss[-1].items())} |")
    lat = rt["lateness_s"]
    print(f"| realtime ticks/s | {rt['ticks_per_second']:.0f} |")
    print(f"| realtime lateness p50 / p90 / p99 / max | {lat['p50'] * 1e3:.2f} / "
          f"{lat['p90'] * 1e3:.2f} / {lat['p99'] * 1e3:.2f} / {lat['max'] * 1e3:.2f} ms |")
    print(f"| realtime late ticks (> dt) | {rt['late_ticks_fraction']:.1%} |")
    a2 = ages.get("2", {})
    if a2:
        print(f"| realtime command age, agent 2, p50 / p99 | {a2['p50'] * 1e3:.1f} / "
              f"{a2['p99'] * 1e3:.1f} ms |")


if __name__ == "__main__":
    main()
