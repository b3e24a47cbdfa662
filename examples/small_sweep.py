"""Run a small sweep from Python and read its results.csv with the standard library.

    python examples/small_sweep.py                  # into runs/example-sweep

The sweep: the paper's scenario with and without the divergent flow, at 0 and 50 ms of sense
latency, 2 seeds, 4 s runs (8 runs, the batch engine). It runs `swarm sweep` as a command
(the same as on a terminal), then groups results.csv's rows by controller and latency: how
many runs collided (some d_i <= 0) and the worst min d.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SWEEP = f"""# written by examples/small_sweep.py
base = "{(ROOT / 'configs' / 'paper.toml').as_posix()}"
repeats = 2
duration = 4.0
[grid]
"controller.barrier" = ["divergent_flow", "none"]
"links.sense.latency" = [0.0, 0.05]
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/example-sweep"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    sweep_file = args.out / "small.toml"
    sweep_file.write_text(SWEEP)
    # Run again with the same --out and it resumes: runs already done are not repeated.
    subprocess.run([sys.executable, "-m", "swarm", "sweep", str(sweep_file), "--out",
                    str(args.out), "--no-report"], check=True)

    groups: dict[tuple[str, float], list[dict]] = defaultdict(list)
    with open(args.out / "results.csv", newline="") as f:
        for row in csv.DictReader(f):  # one row per run; every value is a string
            groups[(row["controller.barrier"], float(row["links.sense.latency"]))].append(row)
    print(f"{'controller':<16}{'latency [s]':>12}{'runs':>6}{'collided':>10}{'worst min d':>13}")
    for (barrier, latency), rows in sorted(groups.items()):
        collided = sum(row["collided"] == "True" for row in rows)
        judged = [float(row["min_d"]) for row in rows if row["min_d"]]  # blank: no tick judged
        worst = f"{min(judged):.3f}" if judged else "-"
        print(f"{barrier:<16}{latency:>12g}{len(rows):>6}{collided:>10}{worst:>13}")


if __name__ == "__main__":
    main()
