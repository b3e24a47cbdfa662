"""Load a run's trajectory.npz and plot one edge: its gap d_i, its length |e_i| against the
safety distance r, and the divergent flow phi_i.

    python examples/plot_edge.py                      # runs/paper (made first if missing), edge 2
    python examples/plot_edge.py runs/paper --edge 3  # agent 3 and its neighbour

Writes RUN_DIR/edge-<i>.png and prints the edge's smallest gap. Only numpy and matplotlib
read the file: trajectory.npz holds t (T,); p, v, u (T, N, 3); d, phi (T, N-1) for the edges
of agents 2..N; p_star (T, N, 3); parent (N,) (0-based, -1 for the leader); r.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", nargs="?", type=Path, default=Path("runs/paper"))
    ap.add_argument("--edge", type=int, default=2, help="the follower i of edge i (2..N)")
    args = ap.parse_args()
    if not (args.run_dir / "trajectory.npz").is_file():  # make the paper's run, in process
        print(f"{args.run_dir} holds no run: running configs/paper.toml there first")
        subprocess.run([sys.executable, "-m", "swarm", "up", str(ROOT / "configs/paper.toml"),
                        "--engine", "inprocess", "--no-plots", "--out", str(args.run_dir)],
                       check=True)
    run = np.load(args.run_dir / "trajectory.npz")
    t, p, parent, r = run["t"], run["p"], run["parent"], float(run["r"])
    i = args.edge
    if not 2 <= i <= p.shape[1]:
        sys.exit(f"error: --edge {i}: expected a follower id in 2..{p.shape[1]}")
    j = int(parent[i - 1]) + 1  # the neighbour's id
    e = p[:, i - 1] - p[:, j - 1]  # e_i = p_i - p_j
    d, phi = run["d"][:, i - 2], run["phi"][:, i - 2]  # column i - 2 is agent i's edge

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax1.plot(t, np.linalg.norm(e, axis=1), label=f"$|e_{i}|$ = |p{i} - p{j}|")
    ax1.plot(t, d, label=f"$d_{i} = |e_{i}| - r$")
    ax1.axhline(r, color="0.5", ls=":", label=f"r = {r:g} m")
    ax1.axhline(0.0, color="k", ls="-.", lw=1)
    ax1.set_ylabel("[m]")
    ax1.legend(fontsize=8)
    ax1.set_title(f"edge {i}-{j}: smallest d_{i} = {d.min():.3f} m at t = {t[d.argmin()]:.2f} s",
                  fontsize=10)
    ax2.plot(t, phi, color="C2")
    ax2.set_ylabel(f"$\\phi_{i} = g^T \\nu / d$ [1/s]")
    ax2.set_xlabel("t [s]")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = args.run_dir / f"edge-{i}.png"
    fig.savefig(out, dpi=110)
    print(f"edge {i}-{j}: min d = {d.min():.4f} m at t = {t[d.argmin()]:.3f} s -> {out}")


if __name__ == "__main__":
    main()
