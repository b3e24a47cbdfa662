"""The safety check's pair backends side by side in one run (run by hand, not in CI):

    python benchmarks/bench_safety.py [--agents 64 256 1000] [--ticks 40] [--rounds 3]

For each N, ms per tick of SafetyMonitor.check_positions with the reference pair check
(``backend="all"``, every pair's distance) and the spatial one (``"near"``, a k-d tree per
tick), on the same ticks:

- ``one tick``: one tick per call, as the live monitor checks each frame;
- ``chunks``: check_trajectory's chunks of many ticks per call, as the recorder judges a run.

The formation: N agents on a cubic grid of spacing 2 r, each a little off its place and drifting
a little each tick, parent(i) the agent before it on the grid; a few agents (one in 50) sit next
to an agent that is no neighbour, at 0.7 r to 1.3 r, so that some pairs cross r in and out.
Rounds alternate the order of the backends, so that machine noise hits both alike; the table
shows the median of each over rounds and the ratio all / near. Both backends' alerts and
readings are checked to be the same on the way (an AssertionError otherwise).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm import safety  # noqa: E402

R = 0.3  # r [m]


def formation(n: int, ticks: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """parent (N,), t (ticks,), p (ticks, N, 3): the grid formation described above."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    home = grid * 2.0 * R + rng.normal(0, 0.05 * R, (n, 3))
    for i in range(2, n, 50):  # next to a non-neighbour, about r away
        home[i] = home[i - 2] + [rng.uniform(0.7, 1.3) * R, 0.0, 0.0]
    drift = np.cumsum(rng.normal(0, 0.02 * R, (ticks, n, 3)), axis=0)
    parent = np.arange(-1, n - 1)
    return parent, np.arange(ticks) * 0.001, home + drift


def one_tick(mon: safety.SafetyMonitor, t: np.ndarray, p: np.ndarray) -> None:
    for k in range(len(t)):
        mon.check_positions(k, t[k:k + 1], p[k:k + 1])


def chunks(mon: safety.SafetyMonitor, t: np.ndarray, p: np.ndarray) -> None:
    n = p.shape[1]
    chunk = max(1, safety.CHUNK_ELEMENTS // max(1, n * (n - 1) // 2 * 3))
    for k in range(0, len(t), chunk):
        mon.check_positions(k, t[k:k + chunk], p[k:k + chunk])


def readings(mon: safety.SafetyMonitor) -> tuple:
    return ([a.as_dict() for a in mon.alerts], mon.min_pair, mon.min_pair_at,
            safety.verdict(mon, complete=True))


def measure(n: int, ticks: int, rounds: int) -> dict[tuple[str, str], float]:
    """Median ms per tick of each (mode, backend) over the rounds."""
    parent, t, p = formation(n, ticks)
    times: dict[tuple[str, str], list[float]] = {}
    for k in range(rounds):
        for mode, run in (("one tick", one_tick), ("chunks", chunks)):
            seen = []
            for backend in ("all", "near")[::1 if k % 2 == 0 else -1]:
                mon = safety.SafetyMonitor(parent, R, backend=backend)
                start = time.perf_counter()
                run(mon, t, p)
                times.setdefault((mode, backend), []).append(
                    (time.perf_counter() - start) / ticks * 1e3)
                seen.append(readings(mon))
            assert seen[0] == seen[1], f"N = {n}, {mode}: the backends' readings differ"
    return {key: statistics.median(v) for key, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[64, 256, 1000])
    ap.add_argument("--ticks", type=int, default=40, help="ticks per run")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"ms per tick, median of {args.rounds} rounds of {args.ticks} ticks, r = {R} m; "
          f"SPATIAL_FROM = {safety.SPATIAL_FROM}")
    print(f"{'N':>6} | {'one tick: all':>13} {'near':>8} {'all/near':>8} | "
          f"{'chunks: all':>11} {'near':>8} {'all/near':>8}")
    for n in args.agents:
        m = measure(n, args.ticks, args.rounds)
        cells = []
        for mode in ("one tick", "chunks"):
            a, b = m[(mode, "all")], m[(mode, "near")]
            cells.append(f"{a:>{13 if mode == 'one tick' else 11}.3f} {b:>8.3f} {a / b:>8.2f}")
        print(f"{n:>6} | {cells[0]} | {cells[1]}", flush=True)


if __name__ == "__main__":
    main()
