"""Why model-based prediction stops helping: d_i(t) and the prediction error against the true
relative state, for configs/paper.toml with a_max = 20 and predict = "model" at a few sense
latencies (run by hand, not in CI):

    python benchmarks/prediction_error.py [--latency 0.1 0.2] [--dropout 0.3] [--out FIG]

For each run it rebuilds what follower i predicted at every control tick, with the same
function the agent calls (agents.predict), from the recorded truth: the measurement held at
that tick (the run's seeded sense schedule), the follower's own input as the world applied it,
and the neighbour's input as the distributed nominal law knows it (u*_{i-1} = 0 here). It
plots the error of that prediction, |e_hat - e_i(T)| at the time T the command acts, next to
the error of acting on the stale measurement itself, |e_m - e_i(T)|.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.predict import InputHistory  # noqa: E402
from swarm import config  # noqa: E402
from swarm.engines import inprocess  # noqa: E402
from swarm.wire.links import held_seqs  # noqa: E402
from swarm.scenario import Scenario  # noqa: E402


def prediction_errors(cfg: dict, traj) -> tuple[np.ndarray, np.ndarray]:
    """(model error, stale error) [m], (T, N-1), NaN where there is no measurement yet."""
    sc = Scenario.from_config(cfg)
    p, v, u = traj["p"], traj["v"], traj["u"]
    T, N = len(p), sc.n
    model = np.full((T, N - 1), np.nan)
    stale = np.full((T, N - 1), np.nan)
    dt = sc.dt
    for i in range(1, N):
        par = sc.parent[i]
        fates = sc.receiver("sense", i).model.schedule((T - 1) // sc.period + 1)
        held = held_seqs(fates, sc.period, T)
        hist = InputHistory((), 0.0, T + 1)  # the applied input, tick by tick, all of it
        for k in range(T - 1):
            hist.record(k * dt, u[k, i])
            if held[k] < 0:
                continue
            km = held[k] * sc.period
            e_m, nu_m = p[km, i] - p[km, par], v[km, i] - v[km, par]
            # the command acts at k (no command latency here): carry to k, where the history
            # holds the applied inputs of ticks < k (recorded above, the last one at k itself
            # acts over [k, k+1) and does not enter the window)
            e_hat, _ = hist.predict(e_m, nu_m, km * dt, k * dt, np.zeros(3))
            e_true = p[k, i] - p[k, par]
            model[k, i - 1] = np.linalg.norm(e_hat - e_true)
            stale[k, i - 1] = np.linalg.norm(e_m - e_true)
    return model, stale


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--latency", type=float, nargs="+", default=[0.1, 0.2])
    ap.add_argument("--dropout", type=float, default=0.3)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" /
                    "prediction-error.png")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(len(args.latency), 2, figsize=(10, 3.0 * len(args.latency)),
                            squeeze=False, sharex=True)
    for row, lat in zip(axs, args.latency):
        cfg = config.load(ROOT / "configs" / "paper.toml", [
            f"run.duration={args.duration}", "controller.a_max=20", "controller.predict=model",
            f"links.sense.latency={lat}", f"links.sense.dropout={args.dropout}",
            f"run.seed={args.seed}"])
        with tempfile.TemporaryDirectory() as tmp:
            summary = inprocess.run(cfg, Path(tmp))
            traj = dict(np.load(Path(tmp) / "trajectory.npz"))
        model, stale = prediction_errors(cfg, traj)
        t, d = traj["t"], traj["d"]
        for j in range(d.shape[1]):
            row[0].plot(t, d[:, j], label=f"d{j + 2}")
            # (floored at 1e-6 to be seen: edge 2's is 0, its neighbour the static leader)
            line, = row[1].semilogy(t, np.maximum(model[:, j], 1e-6),
                                    label=f"edge {j + 2}: model")
            row[1].semilogy(t, stale[:, j], color=line.get_color(), alpha=0.35, lw=0.8,
                            label=f"edge {j + 2}: stale measurement")
        row[0].axhline(0, color="k", lw=0.8)
        row[0].set_ylabel("d_i [m]")
        verdict = "collides" if summary["collided"] else "no collision"
        row[0].set_title(f"sense latency {lat * 1000:g} ms, dropout {args.dropout:g}: "
                         f"{verdict} (min d {min(summary['min_d'].values()):.3f} m)", fontsize=9)
        row[1].set_ylabel("|e_hat - e_i(T)| [m]")
        row[1].set_ylim(5e-7, 2)
        row[1].set_title("prediction error against the truth", fontsize=9)
        row[0].grid(alpha=0.3)
        row[1].grid(alpha=0.3, which="both")
        for j in range(model.shape[1]):
            print(f"latency {lat:g} s edge {j + 2}: model error max {np.nanmax(model[:, j]):.4f} m"
                  f", stale error max {np.nanmax(stale[:, j]):.4f} m, "
                  f"min d {d[:, j].min():.4f} m")
    axs[0][0].legend(fontsize=7, loc="upper right")
    axs[0][1].legend(fontsize=6, loc="upper right", ncol=2)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("configs/paper.toml, a_max = 20, predict = model: d_i(t) and the prediction "
                 "error (distributed law: u*_{i-1} = 0 stands for the neighbour's input)",
                 fontsize=9)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(args.out)


if __name__ == "__main__":
    main()
