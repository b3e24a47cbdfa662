"""`swarm sweep --cluster` against the local path, run by hand (not in CI):

    python benchmarks/bench_cluster.py [--parts local-vs-cluster,scaling,overhead,localcluster]
                                       [--scaling-duration 20] [--out benchmarks/results]

Every Dask process is started here on 127.0.0.1 (tests/dask_loopback.py: `dask scheduler` and
`dask worker --nthreads 1 --no-nanny`) and stopped by pid at the end of its part.

* local-vs-cluster: configs/sweeps/paper-latency-dropout.toml (100 runs of 20 s), wall time of
  `swarm sweep --jobs 2` against `swarm sweep --cluster` with 2 workers, and their results.csv
  compared (every column but wall_time); the bytes a run sends back (all files, or summary).
  cluster-vs-local: the same, the cluster first.
* scaling: the same grid with 10 seeds (1,000 runs), 1 worker against 2 workers, the ratio;
  ``--scaling-duration`` shortens each run (the issue's figure is 20 s).
* overhead: Dask's own cost per task on this machine: 2,000 no-op tasks through the scheduler
  and 2 workers, and a task that returns 4 MB (what a 20 s run's directory weighs).
* localcluster: configs/sweeps/smoke.toml (16 runs of 5 s) with `--jobs 2` (a process pool)
  against the same CLI sweep sent to a Dask LocalCluster of 2 processes started for it, its
  start-up included, in alternating rounds: what `--jobs N` would cost on one Dask code path.

Writes cluster.json in --out and prints the figures.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from dask_loopback import ENV, DaskCluster  # noqa: E402

from swarm.apps import cluster as cluster_mod  # noqa: E402
from swarm.apps import sweep as sweep_mod  # noqa: E402

PAPER_GRID = ROOT / "configs" / "sweeps" / "paper-latency-dropout.toml"
SMOKE = ROOT / "configs" / "sweeps" / "smoke.toml"


def sweep(*args) -> float:
    """Wall time of one `swarm sweep ... --no-report`."""
    start = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "swarm", "sweep", *map(str, args), "--no-report"],
                       cwd=ROOT, env=ENV, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if p.returncode != 0:
        raise SystemExit(f"swarm sweep {args} failed: {p.stderr[-2000:]}")
    return wall


def table(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(f)]


def run_bytes(out: Path) -> dict:
    sizes = [sum(f.stat().st_size for f in d.iterdir() if f.name != "done")
             for d in (out / "runs").iterdir()]
    summary = [sum((d / f).stat().st_size for f in sweep_mod.SUMMARY_FILES)
               for d in (out / "runs").iterdir()]
    return {"all_mean_bytes": sum(sizes) / len(sizes), "summary_mean_bytes":
            sum(summary) / len(summary)}


def local_vs_cluster(tmp: Path, cluster_first: bool = False) -> dict:
    """One round of each, local first (or the cluster first: the machine is shared, and which
    runs first meets other load)."""
    walls = {}

    def local() -> None:
        walls["local_jobs2_s"] = sweep(PAPER_GRID, "--out", tmp / "local", "--jobs", "2")

    def on_cluster() -> None:
        c = DaskCluster(tmp / "dask")
        try:
            c.start(workers=2)
            walls["cluster_2workers_s"] = sweep(PAPER_GRID, "--out", tmp / "cluster",
                                                "--cluster", c.address)
        finally:
            c.stop()

    for part in ((on_cluster, local) if cluster_first else (local, on_cluster)):
        part()
    # plan() with 2 worker threads: the batch group in 2 chunks of 50, one per worker
    return {"runs": len(table(tmp / "local")), "order": "cluster first" if cluster_first
            else "local first", **walls, "tasks": 2,
            "same_results": table(tmp / "local") == table(tmp / "cluster"),
            **run_bytes(tmp / "cluster")}


def scaling(tmp: Path, duration: float) -> dict:
    body = PAPER_GRID.read_text().replace('base = "../paper.toml"',
                                          f'base = "{(ROOT / "configs" / "paper.toml").as_posix()}"')
    body = body.replace("repeats = 1", f"repeats = 10\nduration = {duration}")
    sweep_file = tmp / "thousand.toml"
    sweep_file.write_text(body)
    assert len(sweep_mod.load(sweep_file).runs) == 1000
    walls = {}
    for n in (1, 2):
        c = DaskCluster(tmp / f"dask{n}")
        try:
            c.start(workers=n)
            walls[n] = sweep(sweep_file, "--out", tmp / f"w{n}", "--cluster", c.address,
                             "--keep-runs", "summary")
        finally:
            c.stop()
    return {"runs": 1000, "duration_s": duration, "one_worker_s": walls[1],
            "two_workers_s": walls[2], "ratio": walls[1] / walls[2],
            "same_results": table(tmp / "w1") == table(tmp / "w2")}


def _noop(x):
    return x


def _payload(n):
    return b"x" * n


def overhead(tmp: Path) -> dict:
    import distributed

    c = DaskCluster(tmp / "dask")
    try:
        c.start(workers=2)
        client = c.client
        n = 2000
        start = time.perf_counter()
        futs = client.map(_noop, range(n), pure=False)
        for _ in distributed.as_completed(futs, loop=client.loop):
            pass
        noop = (time.perf_counter() - start) / n
        del futs
        start = time.perf_counter()
        big = [client.submit(_payload, 4_000_000, pure=False) for _ in range(20)]
        for f in distributed.as_completed(big, loop=client.loop):
            f.result()
        payload = (time.perf_counter() - start) / 20
    finally:
        c.stop()
    return {"noop_tasks": n, "noop_per_task_s": noop, "four_mb_result_per_task_s": payload}


def localcluster(tmp: Path, rounds: int = 2) -> dict:
    """Alternating rounds (the machine is shared): the process pool, then a LocalCluster
    started for the sweep (its start-up counted) with the same CLI sweep sent to it."""
    import distributed

    pool, lc, startup = [], [], []
    for k in range(rounds):
        pool.append(sweep(SMOKE, "--out", tmp / f"pool{k}", "--jobs", "2"))
        start = time.perf_counter()
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                      worker_dashboard_address="127.0.0.1:0") as cluster:
            startup.append(time.perf_counter() - start)
            sweep(SMOKE, "--out", tmp / f"lc{k}", "--cluster", cluster.scheduler_address)
        lc.append(time.perf_counter() - start)
    return {"runs": 16, "rounds": rounds, "pool_jobs2_s": pool, "localcluster_total_s": lc,
            "localcluster_startup_s": startup,
            "same_results": all(table(tmp / f"pool{k}") == table(tmp / f"lc{k}")
                                for k in range(rounds))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="local-vs-cluster,scaling,overhead,localcluster")
    ap.add_argument("--scaling-duration", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args()
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-cluster-") as tmp:
        tmp = Path(tmp)
        for part in args.parts.split(","):
            (tmp / part).mkdir()
            if part == "local-vs-cluster":
                results[part] = local_vs_cluster(tmp / part)
            elif part == "cluster-vs-local":
                results[part] = local_vs_cluster(tmp / part, cluster_first=True)
            elif part == "scaling":
                results[part] = scaling(tmp / part, args.scaling_duration)
            elif part == "overhead":
                results[part] = overhead(tmp / part)
            elif part == "localcluster":
                results[part] = localcluster(tmp / part)
            else:
                raise SystemExit(f"unknown part {part!r}")
            print(part, json.dumps(results[part], indent=1), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "cluster.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    path.write_text(json.dumps({**previous, **results}, indent=1) + "\n")
    print(f"written: {path}")


if __name__ == "__main__":
    main()
