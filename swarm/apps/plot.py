"""Figures of a recorded run, after the paper's Fig. 5 (trajectories), Fig. 6 (distances d_i)
and Fig. 7 (state errors).

``plot_run(run_dir)`` reads ``trajectory.npz`` and (if present) ``summary.json`` from a run
directory and writes ``trajectories.png``, ``distances.png`` and ``errors.png``. An ``overlay``
run (typically the same scenario with ``controller.barrier = "none"``) is drawn dashed on top,
as in the paper where dashed lines are the nominal controller without the divergent flow.

Symbols (paper, Sec. III): e_i = p_i - p_j and nu_i = v_i - v_j for agent i and its neighbour
j = parent(i); d_i = |e_i| - r (the safety distance r); e*_i = p*_i - p*_j and nu*_i = de*_i/dt.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import matplotlib

# Plots are written from headless runs, workers and tests: never ask for a display.
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from swarm import safety  # noqa: E402
from matplotlib.colors import Normalize, to_rgba  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator, NullLocator  # noqa: E402

from swarm.apps.rundir import (INCOMPLETE, OverlayError, RunDir,  # noqa: E402
                               check_agents, incomplete_warning, load, overlay_problem)
from swarm.files import claim  # noqa: E402

TRAJECTORY_FILE = "trajectory.npz"
SUMMARY_FILE = "summary.json"
MAX_POINTS = 2000  # per plotted series; more is invisible at dpi 120 and slow to render
MAX_LEGEND_AGENTS = 12  # beyond this, per-agent legends and per-edge lines become unreadable
DPI = 120
#: Metres (and m/s) beyond which a value is not drawn (a run that ran away; its summary says).
DRAWABLE = 1e12

RUN_STYLE = "-"
OVERLAY_STYLE = "--"


@dataclass(frozen=True)
class Run:
    """One recorded run: arrays as in ``trajectory.npz`` plus the labels the figures need."""

    name: str
    barrier: str | None
    collided: bool | None  # summary.json's: None when unknown (diverged, incomplete)
    t: np.ndarray  # (T,) [s]
    p: np.ndarray  # (T, N, 3) position [m, world frame]
    v: np.ndarray  # (T, N, 3) velocity [m/s, world frame]
    d: np.ndarray  # (T, N-1) d_i = |e_i| - r [m], edges of agents 2..N
    p_star: np.ndarray  # (T, N, 3) desired position [m]
    parent: np.ndarray  # (N,) 0-based neighbour index, -1 for the leader
    r: float  # safety distance [m]
    incomplete: str = ""  # why the record is not the whole run (swarm.apps.rundir)

    @property
    def n(self) -> int:
        return self.p.shape[1]

    @property
    def label(self) -> str:
        """Legend text: the barrier law, since that is what overlays are compared by."""
        return self.barrier if self.barrier is not None else self.name


def load_dir(run_dir: Path) -> RunDir:
    """One run directory, or its trajectory.npz, read (swarm.apps.rundir: every file
    checked, a RunFileError, a ValueError, names a damaged one), the trajectory checked
    against config.toml's agents where there is one (rundir.check_agents)."""
    run_dir = Path(run_dir)
    if run_dir.name == TRAJECTORY_FILE:  # accept the file itself as well as its directory
        run_dir = run_dir.parent
    return check_agents(load(run_dir, config=False))


def load_run(run_dir: Path | RunDir) -> Run:
    """What the figures need of a run directory (load_dir) or of one already read."""
    loaded = run_dir if isinstance(run_dir, RunDir) else load_dir(run_dir)
    run_dir = loaded.path
    arrays = dict(loaded.arrays)
    t = arrays["t"].astype(float)
    parent = arrays["parent"]
    for key in ("p", "v", "d", "p_star"):
        # A run whose numbers grew past any physical scale (a law's 1e308) is not drawn there:
        # as NaN it is skipped by nan-aware reductions, instead of axis limits and 3-D
        # projections failing on inf or on a 1e300 m box.
        x = arrays[key].astype(float)
        arrays[key] = np.where(np.abs(x) < DRAWABLE, x, np.nan)
    summary = loaded.summary
    config = summary.get("config") if isinstance(summary.get("config"), dict) else {}
    table = {k: v if isinstance(v, dict) else {} for k, v in config.items()}
    name = table.get("run", {}).get("name") or run_dir.name
    barrier = table.get("controller", {}).get("barrier")
    d = arrays["d"]
    collided = summary.get("collided")
    if "verdict" not in summary:
        # Without a summary, the rule (swarm.safety) over the gaps on the record.
        collided = bool(np.any(safety.inside(d)))
    return Run(name=str(name), barrier=None if barrier is None else str(barrier),
               collided=collided, t=t, p=arrays["p"], v=arrays["v"], d=d,
               p_star=arrays["p_star"], parent=parent, r=float(arrays["r"]),
               incomplete=loaded.incomplete)


# ---- derived signals -------------------------------------------------------------------------

def tracking_error(run: Run) -> np.ndarray:
    """|p_i - p*_i| per agent, (T, N) [m]."""
    return np.linalg.norm(run.p - run.p_star, axis=-1)


def relative_state_errors(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """|e_i - e*_i| [m] and |nu_i - nu*_i| [m/s] per edge, each (T, N-1).

    The recording has no desired velocities, so nu*_i = de*_i/dt is taken by finite
    differences of p*; that is exact for the static formation of Sec. IV and accurate to
    O(dt^2) for a rotating one.
    """
    kids = np.arange(1, run.n)
    parents = run.parent[1:]
    e_err = (run.p[:, kids] - run.p[:, parents]) - (run.p_star[:, kids] - run.p_star[:, parents])
    nu = run.v[:, kids] - run.v[:, parents]
    e_star = run.p_star[:, kids] - run.p_star[:, parents]
    if run.t.size >= 2:
        nu_star = np.gradient(e_star, run.t, axis=0)
    else:
        nu_star = np.zeros_like(e_star)
    return np.linalg.norm(e_err, axis=-1), np.linalg.norm(nu - nu_star, axis=-1)


def finite_range(*arrays: np.ndarray, default: tuple[float, float] = (0.0, 1.0)
                  ) -> tuple[float, float]:
    """Smallest and largest finite value over all arrays; ``default`` when there is none."""
    finite = [a[np.isfinite(a)] for a in arrays]
    finite = [f for f in finite if f.size]
    if not finite:
        return default
    return (min(float(f.min()) for f in finite), max(float(f.max()) for f in finite))


def _column_minima(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index and value of each column's minimum, ignoring NaN (value NaN for an all-NaN
    column, where np.nanargmin would raise)."""
    filled = np.where(np.isnan(values), np.inf, values)
    arg = filled.argmin(axis=0)
    mins = filled[arg, np.arange(values.shape[1])]
    return arg, np.where(np.isinf(mins) & np.isnan(values).all(axis=0), np.nan, mins)


# ---- decimation ------------------------------------------------------------------------------

def _sample_index(n_steps: int, keep: Sequence[int] = (), max_points: int = MAX_POINTS
                  ) -> np.ndarray:
    """Evenly strided indices plus the last one and any ``keep`` (e.g. each minimum), so that
    decimation never hides the extreme a figure is about."""
    stride = max(1, int(np.ceil(n_steps / max_points)))
    idx = np.arange(0, n_steps, stride)
    return np.unique(np.concatenate([idx, [n_steps - 1], np.asarray(keep, dtype=int)]))


def _bucket(t: np.ndarray, y: np.ndarray, reduce: Any, max_points: int = MAX_POINTS
            ) -> tuple[np.ndarray, np.ndarray]:
    """Reduce (T,) y over consecutive buckets (np.nanmin for a lower envelope, np.nanmax for an
    upper one); unlike striding, a short dip survives."""
    n_steps = t.size
    size = max(1, int(np.ceil(n_steps / max_points)))
    if size == 1:
        return t, y
    pad = (-n_steps) % size
    yp = np.concatenate([y, np.full(pad, np.nan)]).reshape(-1, size)
    return t[::size], reduce(yp, axis=1)


def _lower_upper(t: np.ndarray, values: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-time min, median, max over the columns of (T, K) values, decimated as envelopes."""
    tb, lo = _bucket(t, np.nanmin(values, axis=1), np.nanmin)
    _, hi = _bucket(t, np.nanmax(values, axis=1), np.nanmax)
    idx = _sample_index(t.size)
    med = np.interp(tb, t[idx], np.nanmedian(values[idx], axis=1))
    return tb, lo, med, hi


# ---- shared pieces ---------------------------------------------------------------------------

def agent_colors(n: int) -> list[Any]:
    """One colour per agent, the same in every figure; edge i takes the colour of agent i.
    Up to MAX_LEGEND_AGENTS the colours are qualitative (told apart through the legend);
    beyond, a colour map read through a colour bar."""
    if n <= MAX_LEGEND_AGENTS:
        # tab10 plus two that none of its ten resemble.
        palette = [plt.get_cmap("tab10")(k) for k in range(10)] + [to_rgba("navy"),
                                                                   to_rgba("magenta")]
        return palette[:n]
    return [plt.get_cmap("viridis")(x) for x in np.linspace(0.0, 0.92, n)]


def _labels(run: Run, overlay: Run | None) -> tuple[str, str]:
    """Legend labels for the two runs: the barrier, made unique by the run name if needed."""
    def tag(r: Run) -> str:
        return f"{r.label} (collided)" if r.collided else r.label
    if overlay is None:
        return tag(run), ""
    if run.label == overlay.label:
        a, b = f"{run.label}: {run.name}", f"{overlay.label}: {overlay.name}"
        if a == b:
            b += " (overlay)"
        return (a + " (collided)" if run.collided else a,
                b + " (collided)" if overlay.collided else b)
    return tag(run), tag(overlay)


def _title(what: str, run: Run, overlay: Run | None) -> str:
    """A figure's title; a record that is not the whole run is marked (its reason, without
    the failure's own words: the summary and the terminal have them)."""
    line = f"{what}: {run.name}, barrier = {run.barrier or 'unknown'}"
    if overlay is not None:
        line += (f"\nsolid: this run; dashed: {overlay.name}, "
                 f"barrier = {overlay.barrier or 'unknown'}")
    for r in (run, overlay):
        if r is not None and r.incomplete:
            mark = r.incomplete.split(" (")[0].replace(INCOMPLETE, INCOMPLETE.upper(), 1)
            line += f"\n{f'{r.name}: ' if overlay else ''}{mark}"
    return line


def _edge_name(run: Run, k: int) -> str:
    """Edge k (0-based) joins agent k+2 to its neighbour, in 1-based agent ids."""
    return f"$d_{{{k + 2}}}$ ({k + 2}→{run.parent[k + 1] + 1})"


def _style_handles(labels: tuple[str, str], overlay: Run | None) -> list[Line2D]:
    handles = [Line2D([], [], color="k", ls=RUN_STYLE, label=labels[0])]
    if overlay is not None:
        handles.append(Line2D([], [], color="k", ls=OVERLAY_STYLE, label=labels[1]))
    return handles


def _band_handles(runs: list[tuple[Run, str, Any]], labels: tuple[str, str], top: str | None,
                  middle: str, spread: str) -> list[Any]:
    """Legend entries of banded figures (above MAX_LEGEND_AGENTS), each in the colour its
    band is drawn in: each run's line style and colour, then what the thick line (``top``),
    the thin line and the band mean, in the first run's colour."""
    handles: list[Any] = [Line2D([], [], color=color, ls=style, lw=1.5, label=label)
                          for (_, style, color), label in zip(runs, labels)]
    color = runs[0][2]
    if top:
        handles.append(Line2D([], [], color=color, lw=1.3, label=top))
    handles += [Line2D([], [], color=color, lw=0.8, alpha=0.7, label=middle),
                plt.Rectangle((0, 0), 1, 1, color=color, alpha=0.18, lw=0, label=spread)]
    return handles


def _save(fig: Any, path: Path, tight: bool = False) -> Path:
    try:
        claim(path)
        # A 3D box's tick labels can fall outside the figure; a tight bbox keeps them in.
        fig.savefig(path, dpi=DPI, **({"bbox_inches": "tight", "pad_inches": 0.15} if tight
                                      else {}))
    finally:
        plt.close(fig)
    return path


def _last_finite(p: np.ndarray) -> np.ndarray:
    """(N, 3) last finite position of each agent: where a run diverged, the final marker goes
    where its line ends (NaN if it never was finite)."""
    ok = np.isfinite(p).all(axis=2)  # (T, N)
    last = p.shape[0] - 1 - np.argmax(ok[::-1], axis=0)
    out = p[last, np.arange(p.shape[1])]
    out[~ok.any(axis=0)] = np.nan
    return out


# ---- Fig. 5: trajectories --------------------------------------------------------------------

def set_box_3d(ax: Any, points: np.ndarray) -> None:
    """Each axis spans its points (a flat one at least a twentieth of the longest span); the
    box's sides follow the spans but none is shorter than half the longest, so that paths
    along one axis still show their sideways motion (the scales then differ: read the
    ticks), and the box fills the figure instead of lying in it as a thin bar."""
    ok = np.isfinite(points).all(axis=1)
    if ok.any():
        lo, hi = points[ok].min(axis=0), points[ok].max(axis=0)
    else:
        lo, hi = np.zeros(3), np.ones(3)
    span = hi - lo
    big = max(float(span.max()), 1e-6)
    span = np.maximum(span, 0.05 * big) * 1.08
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
    ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
    ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
    ax.set_box_aspect(tuple(np.maximum(span, 0.5 * span.max())), zoom=1.1)


def plot_trajectories(run: Run, overlay: Run | None, path: Path) -> Path:
    """3D paths, rings at p(0), filled disks at p(T), crosses at p*(T) (paper Fig. 5); an
    overlay dashed, on top of this run's lines (drawn lighter then)."""
    n = run.n
    colors = agent_colors(n)
    few = n <= MAX_LEGEND_AGENTS
    marker_size = 40 if few else 14
    fig = plt.figure(figsize=(10.5, 6.5))
    # The legend (and colour bar) get their own cell: inside or beside a 3D box they land on
    # its panes or its axis labels.
    grid = fig.add_gridspec(1, 2, width_ratios=(4.0, 1.3), wspace=0.3)
    ax = fig.add_subplot(grid[0], projection="3d")
    side = fig.add_subplot(grid[1])
    side.axis("off")
    # Draw in call order so the markers sit on top of the lines and, when a run converges,
    # the desired-position cross stays visible over the final-position disks.
    ax.computed_zorder = False
    clouds = []
    for r, style in ((run, RUN_STYLE), (overlay, OVERLAY_STYLE)):
        if r is None:
            continue
        idx = _sample_index(r.t.size)
        lighter = r is run and overlay is not None  # the dashed run stays visible on it
        for i in range(n):
            xyz = r.p[idx, i]
            ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], ls=style, color=colors[i],
                    lw=(1.4 if few else 0.7) * (1.0 if r is run else 1.2),
                    alpha=0.45 if lighter else 1.0)
        clouds.append(r.p[idx].reshape(-1, 3))
    if overlay is not None:
        ax.scatter(*_last_finite(overlay.p).T, marker="D", s=marker_size * 1.2, c=colors,
                   edgecolors="k", linewidths=0.5, depthshade=False)
    ax.scatter(*_last_finite(run.p).T, marker="o", s=marker_size, c=colors, edgecolors="k",
               linewidths=0.5, depthshade=False)
    # The start rings after the end disks and wider: an agent that ends where it started (a
    # static leader) shows both.
    ax.scatter(*run.p[0].T, marker="o", s=marker_size * 2.2, facecolors="none",
               edgecolors=colors, linewidths=1.3, depthshade=False)
    ax.scatter(*run.p_star[-1].T, marker="+", s=marker_size * 6, c=colors,
               linewidths=1.5 if few else 1.0, depthshade=False)
    clouds.append(run.p_star[-1])
    set_box_3d(ax, np.concatenate(clouds))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    # Extra label padding: on a foreshortened 3D axis the label otherwise sits on a tick label.
    ax.set_xlabel("x [m]", labelpad=14)
    ax.set_ylabel("y [m]", labelpad=14)
    ax.set_zlabel("z [m]", labelpad=8)

    labels = _labels(run, overlay)
    handles = _style_handles(labels, overlay)
    handles += [
        Line2D([], [], ls="", marker="o", ms=9, mfc="none", mec="k", label="initial position"),
        Line2D([], [], ls="", marker="o", mfc="0.5", mec="k",
               label="final position" + (", solid run" if overlay is not None else "")),
    ]
    if overlay is not None:
        handles.append(Line2D([], [], ls="", marker="D", mfc="0.5", mec="k",
                              label="final position, dashed run"))
    handles.append(Line2D([], [], ls="", marker="+", ms=10, mew=1.6, color="k",
                          label="desired final position $p^*(T)$"))
    if few:
        handles += [Line2D([], [], color=colors[i],
                           label=f"agent {i + 1}" + (" (leader)" if i == 0 else ""))
                    for i in range(n)]
    else:
        mappable = plt.cm.ScalarMappable(norm=Normalize(1, n), cmap="viridis")
        fig.colorbar(mappable, cax=side.inset_axes((0.05, 0.08, 0.08, 0.42)),
                     label="agent id (line colour)")
    side.legend(handles=handles, loc="upper left" if not few else "center left", fontsize=8,
                framealpha=0.85, borderaxespad=0.0)
    ax.set_title(_title("Trajectories", run, overlay), fontsize=10)
    return _save(fig, path, tight=True)


# ---- Fig. 6: distances -----------------------------------------------------------------------

def _edge_lines(ax: Any, r: Run, style: str, colors: list[Any], labelled: bool,
                other_min: np.ndarray | None = None) -> None:
    """One line per edge with its minimum marked; ``labelled`` lines carry the legend entry
    (edge and minimum, then ``other_min`` of the overlay)."""
    arg, mins = _column_minima(r.d)
    idx = _sample_index(r.t.size, keep=arg)
    for k in range(r.n - 1):
        text = None
        if labelled:
            text = f"{_edge_name(r, k)}  min {mins[k]:.3g}"
            if other_min is not None:
                text += f" / {other_min[k]:.3g}"
        color = colors[k + 1]
        ax.plot(r.t[idx], r.d[idx, k], ls=style, color=color, lw=1.4, label=text)
        if np.isfinite(mins[k]):
            ax.plot(r.t[arg[k]], mins[k], ls="", marker="v", ms=7, mec=color,
                    mfc=color if style == RUN_STYLE else "white", mew=1.3, zorder=5,
                    clip_on=False)


def _edge_band(ax: Any, r: Run, style: str, color: Any, label: str) -> None:
    """Min over edges as a line and the min-max spread as a band; the global minimum marked."""
    tb, lo, med, hi = _lower_upper(r.t, r.d)
    ax.fill_between(tb, lo, hi, color=color, alpha=0.18, lw=0)
    ax.plot(tb, med, ls=style, color=color, lw=0.8, alpha=0.7)
    arg, mins = _column_minima(r.d)
    if np.isnan(mins).all():
        ax.plot(tb, lo, ls=style, color=color, lw=1.5, label=f"{label}: no finite d")
        return
    k = int(np.nanargmin(mins))
    step = int(arg[k])
    ax.plot(tb, lo, ls=style, color=color, lw=1.5,
            label=f"{label}: min over edges\nlowest {mins[k]:.3g} on {_edge_name(r, k)}")
    ax.plot(r.t[step], mins[k], ls="", marker="v", ms=8, mec=color,
            mfc=color if style == RUN_STYLE else "white", mew=1.3, zorder=5, clip_on=False)


def plot_distances(run: Run, overlay: Run | None, path: Path) -> Path:
    """d_i(t) per edge with the safety line d = 0 (paper Fig. 6)."""
    labels = _labels(run, overlay)
    fig, ax = plt.subplots(figsize=(11.5, 5.2))
    runs = [run] + ([overlay] if overlay is not None else [])
    if run.n <= MAX_LEGEND_AGENTS:
        colors = agent_colors(run.n)
        other = _column_minima(overlay.d)[1] if overlay is not None else None
        _edge_lines(ax, run, RUN_STYLE, colors, True, other)
        if overlay is not None:
            _edge_lines(ax, overlay, OVERLAY_STYLE, colors, False)
        handles, _ = ax.get_legend_handles_labels()
        note = (f"min: {labels[0]} / {labels[1]}" if overlay is not None
                else f"min: {labels[0]}")
        handles = _style_handles(labels, overlay) + handles
        handles.append(Line2D([], [], ls="", marker="v", color="k", label=note))
    else:
        _edge_band(ax, run, RUN_STYLE, "C0", labels[0])
        if overlay is not None:
            _edge_band(ax, overlay, OVERLAY_STYLE, "C1", labels[1])
        handles, _ = ax.get_legend_handles_labels()
        handles += _band_handles([(run, RUN_STYLE, "C0")], labels, None, "median over edges",
                                 "min-max over edges")[1:]
        handles.append(Line2D([], [], ls="", marker="v", color="C0", label="lowest point"))

    # The y range always holds 0 and every minimum, so a crossing in either run is visible.
    low, high = finite_range(*(r.d for r in runs))
    low = min(low, 0.0)
    pad = 0.06 * max(high - low, 1e-6)
    ax.set_ylim(low - pad, high + pad)
    # Black dash-dot, not red: red is also an agent colour in tab10.
    ax.axhspan(low - pad, 0.0, color="red", alpha=0.07, lw=0)
    ax.axhline(0.0, color="k", ls="-.", lw=1.3)
    handles.append(Line2D([], [], color="k", ls="-.", lw=1.3,
                          label=f"safety: $d = 0$ ($|e_i| = r$ = {run.r:g} m)"))
    handles.append(plt.Rectangle((0, 0), 1, 1, color="red", alpha=0.07,
                                 label="collision: $d < 0$"))
    ax.set_xlim(min(r.t[0] for r in runs), max(r.t[-1] for r in runs))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$d_i = |p_i - p_j| - r$ [m]")
    ax.grid(alpha=0.3)
    # Outside the axes: inside, any corner can hide a minimum marker.
    ax.legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(_title("Distances", run, overlay), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


# ---- Fig. 7: errors --------------------------------------------------------------------------

def plot_errors(run: Run, overlay: Run | None, path: Path) -> Path:
    """|p_i - p*_i|, |e_i - e*_i| and |nu_i - nu*_i| over time, log scale (paper Fig. 7)."""
    labels = _labels(run, overlay)
    runs = [(run, RUN_STYLE, "C0")] + ([(overlay, OVERLAY_STYLE, "C1")] if overlay else [])
    fig, axes = plt.subplots(3, 1, figsize=(11.5, 9.0), sharex=True)
    signals = [(tracking_error(r)[:, 1:], *relative_state_errors(r)) for r, *_ in runs]
    panels = [
        ("$|p_i - p_i^*|$ [m]", "tracking error (followers)"),
        ("$|e_i - e_i^*|$ [m]", "relative position error"),
        ("$|\\nu_i - \\nu_i^*|$ [m/s]", "relative velocity error"),
    ]
    few = run.n <= MAX_LEGEND_AGENTS
    colors = agent_colors(run.n)
    for j, (ax, (ylabel, what)) in enumerate(zip(axes, panels)):
        series = [(r, style, color, sig[j]) for (r, style, color), sig in zip(runs, signals)]
        peak = max(finite_range(*(s for *_, s in series), default=(1.0, 1.0))[1], 1e-12)
        smallest = finite_range(*(s[s > 0] for *_, s in series), default=(peak, peak))[0]
        # Log scale shows convergence over decades, down to the smallest error of either run
        # (a run without the barrier converges to rounding), so no curve leaves the axes;
        # only below 1e-16 of the peak, rounding's own noise, is left out.
        floor = max(peak * 1e-16, smallest / 2)
        ax.set_yscale("log", nonpositive="mask")
        for r, style, color, s in series:
            if few:
                idx = _sample_index(r.t.size)
                for k in range(s.shape[1]):
                    ax.plot(r.t[idx], s[idx, k], ls=style, color=colors[k + 1], lw=1.3)
            else:
                tb, lo, med, hi = _lower_upper(r.t, s)
                ax.fill_between(tb, lo, hi, color=color, alpha=0.18, lw=0)
                ax.plot(tb, hi, ls=style, color=color, lw=1.3)
                ax.plot(tb, med, ls=style, color=color, lw=0.8, alpha=0.7)
        ax.set_ylim(bottom=min(floor, peak / 10), top=peak * 2)
        # Minor log ticks are never labelled here but cost most of the render time.
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.set_title(what, loc="left", fontsize=9)  # above the axes: never on a curve
    if few:
        handles = _style_handles(labels, overlay)
        handles += [Line2D([], [], color=colors[i], label=f"agent {i + 1}")
                    for i in range(1, run.n)]
    else:  # the legend in the colours of the bands
        handles = _band_handles(runs, labels, "max over followers", "median over followers",
                                "min-max over followers")
    axes[0].legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1].set_xlim(min(r.t[0] for r, *_ in runs), max(r.t[-1] for r, *_ in runs))
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(_title("State errors", run, overlay), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


FIGURES = ("trajectories", "distances", "errors")


def figure_names(overlay: Path | None) -> list[str]:
    """The file names of a run's figures: trajectories.png, ...; drawn over an ``overlay``,
    trajectories-vs-<overlay's folder name>.png, ..., so that they never replace the run's
    own."""
    if overlay is None:
        return [f"{name}.png" for name in FIGURES]
    tag = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(overlay).resolve().name)[:60] or "overlay"
    return [f"{name}-vs-{tag}.png" for name in FIGURES]


def plot_run(run_dir: Path, overlay: Path | None = None, out_dir: Path | None = None,
             say: Callable[[str], Any] = lambda line: None) -> list[Path]:
    """Write the three figures of ``run_dir`` (with ``overlay`` drawn dashed, under the names
    of figure_names) into ``out_dir`` (default ``run_dir``); returns the written paths.
    Raises ValueError (one line) for a run that cannot be drawn or an overlay of another
    formation. ``say`` gets a warning for each run whose record is not the whole run (the
    figures are marked too)."""
    loaded = [load_dir(Path(d)) for d in (run_dir, overlay) if d is not None]
    run, other = [load_run(d) for d in loaded] + [None] * (2 - len(loaded))
    problem = overlay_problem(run_dir, run.parent, overlay, other.parent) if other else ""
    if problem:
        raise OverlayError(problem)
    for d in loaded:
        if d.incomplete:
            say(incomplete_warning(d, "its figures hold"))
    out = Path(out_dir) if out_dir is not None else Path(run_dir)
    if out.name == TRAJECTORY_FILE:
        out = out.parent
    out.mkdir(parents=True, exist_ok=True)
    names = figure_names(overlay)
    with warnings.catch_warnings():
        # A diverged stretch (NaN in every column) is expected in a barrier-off run.
        warnings.filterwarnings("ignore", message="All-NaN slice", category=RuntimeWarning)
        return [
            plot_trajectories(run, other, out / names[0]),
            plot_distances(run, other, out / names[1]),
            plot_errors(run, other, out / names[2]),
        ]

