"""``swarm plot --animate``: a GIF of a recorded run, the agents moving in 3-D beside d_i(t)
(the figures' loader, colours and box: swarm.apps.plot)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from swarm.apps.plot import MAX_LEGEND_AGENTS, agent_colors, finite_range, load_run, set_box_3d
from swarm.files import claim

ANIMATION_FILE = "animation.gif"


def animate_run(run_dir: Path, path: Path, frames: int = 90, fps: int = 10, dpi: int = 80
                ) -> Path:
    """A GIF of the run (matplotlib's PillowWriter): the agents moving in 3D with short
    trails and their edges drawn, beside d_i(t) traced up to the frame's time with the safety
    line d = 0. ``frames`` frames evenly over the run, played at ``fps``."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    run = load_run(Path(run_dir))
    if run.t.size < 2:
        raise ValueError(f"{run_dir}: the run recorded {run.t.size} tick; an animation needs "
                         f"at least 2")
    n = run.n
    colors = agent_colors(n)
    # Frames evenly over the agents' motion rather than over time (half of each): where the
    # swarm moves fast there are more of them, and the title says the time.
    speed = np.nan_to_num(np.linalg.norm(np.diff(run.p, axis=0), axis=-1).sum(axis=1))
    travel = np.concatenate([[0.0], np.cumsum(speed)])
    travel = travel / max(travel[-1], 1e-12) + np.linspace(0.0, 1.0, run.t.size)
    ticks = np.unique(np.searchsorted(travel, np.linspace(0.0, 2.0, frames)).clip(
        0, run.t.size - 1))
    trail = max(1, run.t.size // 12)  # the last twelfth of the run behind each agent
    fig = plt.figure(figsize=(9.6, 4.2))
    grid = fig.add_gridspec(1, 2, width_ratios=(1.5, 1.0))
    ax = fig.add_subplot(grid[0], projection="3d")
    ax_d = fig.add_subplot(grid[1])
    ax.computed_zorder = False
    set_box_3d(ax, np.concatenate([run.p[ticks].reshape(-1, 3), run.p_star[-1]]))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(3))
        axis.set_tick_params(labelsize=7)
    ax.scatter(*run.p_star[-1].T, marker="+", s=60, c=colors, depthshade=False)
    trails = [ax.plot([], [], [], color=colors[i], lw=1.0, alpha=0.6)[0] for i in range(n)]
    edges = [ax.plot([], [], [], color="0.4", lw=0.6)[0] for _ in range(n - 1)]
    dots = ax.scatter(*run.p[0].T, s=30 if n <= MAX_LEGEND_AGENTS else 10, c=colors,
                      edgecolors="k", linewidths=0.4, depthshade=False)
    low, high = finite_range(run.d)
    low = min(low, 0.0)
    pad = 0.06 * max(high - low, 1e-6)
    ax_d.set_xlim(run.t[0], run.t[-1])
    ax_d.set_ylim(low - pad, high + pad)
    ax_d.axhspan(low - pad, 0.0, color="red", alpha=0.07, lw=0)
    ax_d.axhline(0.0, color="k", ls="-.", lw=1.0)
    ax_d.set_xlabel("t [s]")
    ax_d.set_ylabel("$d_i$ [m]")
    ax_d.grid(alpha=0.3)
    curves = ([ax_d.plot([], [], color=colors[k + 1], lw=1.2)[0] for k in range(n - 1)]
              if n <= MAX_LEGEND_AGENTS else [ax_d.plot([], [], color="C0", lw=1.2)[0]])
    title = fig.suptitle("", fontsize=10)
    fig.subplots_adjust(left=0.0, right=0.98, bottom=0.13, top=0.9, wspace=0.12)
    kids, parents = np.arange(1, n), run.parent[1:]

    def draw(k: int) -> list:
        p = run.p[k]
        for i in range(n):
            seg = run.p[max(0, k - trail):k + 1:max(1, trail // 40), i]
            trails[i].set_data_3d(seg[:, 0], seg[:, 1], seg[:, 2])
        for line, a, b in zip(edges, kids, parents):
            line.set_data_3d(*(np.stack([p[a], p[b]]).T))
        dots._offsets3d = tuple(p.T)
        upto = slice(0, k + 1, max(1, k // 400 + 1))
        if len(curves) == n - 1:
            for j, line in enumerate(curves):
                line.set_data(run.t[upto], run.d[upto, j])
        else:  # a large swarm: the smallest d_i at each time
            curves[0].set_data(run.t[upto], np.nanmin(run.d[upto], axis=1))
        title.set_text(f"{run.name}, barrier = {run.barrier or 'unknown'}: t = {run.t[k]:.2f} s,"
                       f" min d_i so far {np.nanmin(run.d[:k + 1]):.3f} m")
        return [*trails, *edges, dots, *curves, title]

    anim = FuncAnimation(fig, draw, frames=ticks, blit=False)
    try:
        claim(path)
        anim.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    finally:
        plt.close(fig)
    return Path(path)
