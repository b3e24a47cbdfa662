"""Scaling with the number of agents, run by hand (not in CI):

    python benchmarks/bench_scale.py [--sizes 2 4 8 16 32 64] [--ticks 500] [--rounds 3]
                                     [--hosted N:K ...] [--out benchmarks/results]

For each N, in one run: the raw Zenoh fan-out ceiling with N repliers; `swarm up` lockstep on a
`swarm new --shape grid` config with zero latency and with 2 ms of sense and command latency
(two ticks of lookahead); realtime at 100 Hz (dt = 10 ms) with its late-tick fraction and
lateness percentiles; start-up time to the first tick and RSS per process. All of these use
the default topology (sparse, see swarm/engines/processes/topology.py); the zero-latency lockstep run is repeated
in the gossip mesh (``transport.topology = 'mesh'``) for its ticks/s, start-up and RSS. The
ticks/s measures run ``--rounds`` times, alternating, and the table shows their medians (a
single run of each on a shared 2-core machine moves by 15 % or more); realtime runs once. Writes
scale.json and scale.png (each measure against N) and prints a Markdown table.

``--hosted 256:1 256:32 1000:64`` (``--sizes`` with no value skips the part above): for each N
agents in processes of K agents (``run.agents_per_process``; K = 1 is one process per agent),
at dt = control_dt = 0.01: a ``--hosted-seconds`` lockstep run (time to the first tick,
ticks/s, process count, RSS per process and in total) compared bit for bit with the in-process
engine's trajectory, and a realtime run at 100 Hz (late fraction, lateness p99). Writes
hosted.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import tomli_w  # noqa: E402

from raw_fanout import measure  # noqa: E402
from swarm.apps import new  # noqa: E402


def up(cfg_path: Path, out: Path, *sets: str, options: tuple[str, ...] = ()) -> dict:
    args = [sys.executable, "-m", "swarm", "up", str(cfg_path), "--out", str(out),
            "--no-plots", "--no-live", *options]
    for s in sets:
        args += ["--set", s]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    if proc.returncode not in (0,):
        raise RuntimeError(f"swarm up failed ({proc.returncode}): {proc.stderr[-600:]}")
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[2, 4, 8, 16, 32, 64])
    ap.add_argument("--ticks", type=int, default=500, help="lockstep ticks per run")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternating rounds of the ticks/s measures (medians are shown)")
    ap.add_argument("--realtime-seconds", type=float, default=5.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--replot", action="store_true", help="only redraw OUT/scale.png")
    ap.add_argument("--hosted", nargs="*", default=[], metavar="N:K",
                    help="N agents in processes of K agents (dt = 0.01)")
    ap.add_argument("--hosted-seconds", type=float, default=2.0,
                    help="duration of each --hosted run, lockstep and realtime")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.hosted:
        hosted(args.hosted, args.hosted_seconds, args.out)
    if not args.sizes:
        return
    if args.replot:
        _plot(json.loads((args.out / "scale.json").read_text()), args.out / "scale.png")
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            cfg = Path(tmp) / f"grid-{n}.toml"
            cfg.write_text(tomli_w.dumps(new.make(n, "grid", "chain", duration=1.0)))
            dur = f"run.duration={(args.ticks - 1) * 0.001:g}"
            raws, locks, aheads, meshes = [], [], [], []
            for r in range(max(1, args.rounds)):
                raws.append(measure(n, args.ticks * 2, shared=True))
                locks.append(up(cfg, Path(tmp) / f"l{n}-{r}", dur))
                aheads.append(up(cfg, Path(tmp) / f"a{n}-{r}", dur, "links.sense.latency=0.002",
                                 "links.command.latency=0.002"))
                meshes.append(up(cfg, Path(tmp) / f"m{n}-{r}", dur, "transport.topology=mesh"))
            raw = statistics.median(raws)
            lock = _median_run(locks)
            ahead = _median_run(aheads)
            mesh = _median_run(meshes)
            rt = up(cfg, Path(tmp) / f"r{n}", "run.mode=realtime", "run.dt=0.01",
                    f"run.duration={args.realtime_seconds:g}")
            agents = [v for k, v in lock["rss_mb"].items() if k.startswith("agent") and v]
            row = {
                "n": n, "raw_ticks_per_second": raw, "rounds": len(raws),
                "raw_runs": raws, "lockstep_runs": [x["ticks_per_second"] for x in locks],
                "lockstep_2ms_runs": [x["ticks_per_second"] for x in aheads],
                "lockstep_ticks_per_second": lock["ticks_per_second"],
                "lockstep_2ms_ticks_per_second": ahead["ticks_per_second"],
                "lockstep_checked": all(x["monitor"]["ticks_checked"] == x["ticks"]
                                        for x in locks + aheads),
                "realtime_late_fraction": rt["late_ticks_fraction"],
                "realtime_lateness_s": rt["lateness_s"],
                "realtime_checked": rt["monitor"]["ticks_checked"] == rt["ticks"],
                "startup_s": lock["startup_s"],
                "rss_agent_mb_max": max(agents), "rss_mb": lock["rss_mb"],
                "collided": lock["collided"], "verdict": lock["verdict"],
                "topology": lock["topology"],
                "mesh_runs": [x["ticks_per_second"] for x in meshes],
                "mesh_ticks_per_second": mesh["ticks_per_second"],
                "mesh_startup_s": mesh["startup_s"],
                "mesh_rss_agent_mb_max": max(v for k, v in mesh["rss_mb"].items()
                                             if k.startswith("agent") and v),
                "mesh_checked": all(x["monitor"]["ticks_checked"] == x["ticks"] for x in meshes),
            }
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "rss_mb"}), flush=True)
    (args.out / "scale.json").write_text(json.dumps(rows, indent=2))
    _plot(rows, args.out / "scale.png")
    print("\n| N | raw fan-out | lockstep | ratio | lockstep, 2 ms latency | vs raw "
          "| realtime 100 Hz late | lateness p99 | start-up | agent RSS "
          "| mesh: lockstep | start-up | agent RSS |"
          "\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['raw_ticks_per_second']:.0f} | "
              f"{r['lockstep_ticks_per_second']:.0f} | "
              f"{r['lockstep_ticks_per_second'] / r['raw_ticks_per_second']:.0%} | "
              f"{r['lockstep_2ms_ticks_per_second']:.0f} | "
              f"{r['lockstep_2ms_ticks_per_second'] / r['raw_ticks_per_second']:.0%} | "
              f"{r['realtime_late_fraction']:.1%} | "
              f"{r['realtime_lateness_s']['p99'] * 1e3:.1f} ms | {r['startup_s']:.1f} s | "
              f"{r['rss_agent_mb_max']:.1f} MB | {r['mesh_ticks_per_second']:.0f} | "
              f"{r['mesh_startup_s']:.1f} s | {r['mesh_rss_agent_mb_max']:.1f} MB |")


def hosted(pairs: list[str], seconds: float, out: Path) -> None:
    """The --hosted runs (see the module's docstring): one of each, in the order given."""
    import numpy as np

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for pair in pairs:
            n, k = (int(x) for x in pair.split(":"))
            cfg = Path(tmp) / f"grid-{n}.toml"
            cfg.write_text(tomli_w.dumps(new.make(n, "grid", "chain", duration=seconds)))
            sets = ("run.dt=0.01", f"run.agents_per_process={k}")
            lock = up(cfg, Path(tmp) / f"h{n}-{k}", *sets)
            ref = Path(tmp) / f"i{n}"
            if not ref.exists():
                up(cfg, ref, "run.dt=0.01", options=("--engine", "inprocess"))
            with np.load(Path(tmp) / f"h{n}-{k}" / "trajectory.npz") as a, \
                    np.load(ref / "trajectory.npz") as b:
                equal = all(np.array_equal(a[x], b[x]) for x in b.files)
            rt = up(cfg, Path(tmp) / f"r{n}-{k}", *sets, "run.mode=realtime")
            agents = [v for c, v in lock["rss_mb"].items() if c.startswith("agent") and v]
            row = {"n": n, "k": k, "ticks": lock["ticks"],
                   "startup_s": lock["startup_s"],
                   "lockstep_ticks_per_second": lock["ticks_per_second"],
                   "equals_inprocess": equal, "verdict": lock["verdict"],
                   "process_count": lock["process_count"],
                   "rss_process_mb_max": max(agents), "rss_mb_total": lock["rss_mb_total"],
                   "pss_process_mb_max": max((v for c, v in lock["pss_mb"].items()
                                              if c.startswith("agent")), default=None),
                   "pss_mb_total": lock.get("pss_mb_total"),
                   "realtime_startup_s": rt["startup_s"],
                   "realtime_late_fraction": rt["late_ticks_fraction"],
                   "realtime_lateness_s": rt["lateness_s"],
                   "realtime_checked": rt["monitor"]["ticks_checked"] == rt["ticks"]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    (out / "hosted.json").write_text(json.dumps(rows, indent=2))
    print("\n| N | agents per process | processes | start-up | lockstep ticks/s "
          "| equals in-process | RSS per agent process | RSS summed | PSS per agent process "
          "| PSS summed | realtime 100 Hz late | lateness p99 |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|")

    def mb(x: float | None) -> str:
        return "-" if x is None else f"{x:.0f} MB"

    for r in rows:
        print(f"| {r['n']} | {r['k']} | {r['process_count']} | {r['startup_s']:.1f} s | "
              f"{r['lockstep_ticks_per_second']:.1f} | {'yes' if r['equals_inprocess'] else 'NO'}"
              f" | {mb(r['rss_process_mb_max'])} | {mb(r['rss_mb_total'])} | "
              f"{mb(r['pss_process_mb_max'])} | {mb(r['pss_mb_total'])} | "
              f"{r['realtime_late_fraction']:.1%} | "
              f"{r['realtime_lateness_s']['p99'] * 1e3:.0f} ms |")


def _median_run(summaries: list[dict]) -> dict:
    """The summary whose ticks/s is the median (the lower middle one for an even count)."""
    ranked = sorted(summaries, key=lambda x: x["ticks_per_second"])
    return ranked[(len(ranked) - 1) // 2]


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    ax[0].loglog(n, [r["raw_ticks_per_second"] for r in rows], "o-", label="raw fan-out")
    ax[0].loglog(n, [r["lockstep_ticks_per_second"] for r in rows], "o-", label="lockstep")
    ax[0].loglog(n, [r["lockstep_2ms_ticks_per_second"] for r in rows], "o-",
                 label="lockstep, 2 ms latency")
    ax[0].set_title("ticks/s")
    ax[0].legend(fontsize=8)
    ax[1].semilogx(n, [100 * r["realtime_late_fraction"] for r in rows], "o-")
    ax[1].axhline(1.0, color="k", ls="--", lw=1)
    ax[1].set_title("realtime 100 Hz: % of late ticks")
    ax[2].semilogx(n, [r["startup_s"] for r in rows], "o-", label="start-up [s]")
    ax[2].semilogx(n, [r["rss_agent_mb_max"] / 10 for r in rows], "o-",
                   label="agent RSS [10 MB]")
    if all("mesh_startup_s" in r for r in rows):
        ax[2].semilogx(n, [r["mesh_startup_s"] for r in rows], "o--", label="start-up, mesh")
        ax[2].semilogx(n, [r["mesh_rss_agent_mb_max"] / 10 for r in rows], "o--",
                       label="agent RSS, mesh")
    ax[2].axhline(5.0, color="k", ls=":", lw=1)  # 50 MB
    ax[2].legend(fontsize=8)
    ax[2].set_title("start-up and memory")
    for a in ax:
        a.set_xscale("log", base=2)
        a.set_xticks(n, [str(x) for x in n])
        a.minorticks_off()
        a.set_xlabel("agents N")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
