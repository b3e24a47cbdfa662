"""Two source trees side by side, run by hand (not in CI):

    python benchmarks/ab.py TREE_A TREE_B [--rounds 6] [--duration 5] [--config configs/paper.toml]

Each round runs the raw Zenoh fan-out loop (4 repliers) once and `swarm up CONFIG` (processes
engine, lockstep) from each tree, in alternating order, so that the machine's noise hits both
alike. A tree is a checkout of this project with its C backend built in place
(`python setup.py build_ext --inplace`); it is put first on PYTHONPATH for its runs (and for the
processes they spawn). Prints each round and the medians of the ticks/s and of the ratios to
the raw loop, and how often B was faster than A.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from raw_fanout import measure  # noqa: E402


def swarm_up(tree: Path, config: Path, out: Path, duration: float) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.run([sys.executable, "-m", "swarm", "up", str(config), "--out", str(out),
                           "--no-plots", "--no-live", "--set", f"run.duration={duration}"],
                          capture_output=True, text=True, timeout=900, env=env, cwd=tree)
    if proc.returncode != 0:
        raise RuntimeError(f"swarm up in {tree} failed ({proc.returncode}): "
                           f"{proc.stderr[-800:]}")
    return json.loads((out / "summary.json").read_text())["ticks_per_second"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--duration", type=float, default=5.0, help="sim seconds per run")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "paper.toml")
    args = ap.parse_args()
    ticks = int(args.duration / 0.001)
    raw: list[float] = []
    got: dict[str, list[float]] = {"a": [], "b": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            raw.append(measure(4, ticks, shared=False))
            for arm in ("a", "b") if r % 2 == 0 else ("b", "a"):
                tree = (args.a if arm == "a" else args.b).resolve()
                got[arm].append(swarm_up(tree, args.config.resolve(),
                                         Path(tmp) / f"{arm}{r}", args.duration))
            print(f"round {r}: raw {raw[-1]:.0f}, A {got['a'][-1]:.0f} "
                  f"({got['a'][-1] / raw[-1]:.0%}), B {got['b'][-1]:.0f} "
                  f"({got['b'][-1] / raw[-1]:.0%}) ticks/s", flush=True)
    ratio = {arm: statistics.median(x / y for x, y in zip(v, raw)) for arm, v in got.items()}
    faster = sum(b > a for a, b in zip(got["a"], got["b"]))
    change = statistics.median(b / a - 1 for a, b in zip(got["a"], got["b"]))
    print(f"\nraw loop median {statistics.median(raw):.0f} ticks/s")
    print(f"A {args.a}: median {statistics.median(got['a']):.0f} ticks/s, ratio {ratio['a']:.1%}")
    print(f"B {args.b}: median {statistics.median(got['b']):.0f} ticks/s, ratio {ratio['b']:.1%}")
    print(f"B faster in {faster} of {args.rounds} rounds, median change {change:+.1%}")


if __name__ == "__main__":
    main()
