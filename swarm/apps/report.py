"""`swarm report DIR`: the figures and the Markdown report of a sweep's results.csv.

It picks the axes from the swept keys: numeric keys are axes (a key naming latency first, then
one naming dropout), a key with text values (e.g. controller.barrier) splits the figures into
one panel per value. It draws heatmaps of collision rate and of the mean of min d over the two
axes, min d against the first axis with its spread over seeds, and writes a comparison table
and ``report.md`` embedding them.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from swarm import config as config_mod  # noqa: E402


def _num(x: str) -> float | None:
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def read_results(path: Path) -> list[dict[str, Any]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _swept(out: Path, rows: list[dict]) -> list[str]:
    sweep = config_mod.read_toml(out / "sweep.toml")
    keys = set(sweep.get("grid", {}))
    keys |= {k for p in sweep.get("points", []) for k in p}
    keys |= {k for k in sweep.get("random", {}) if k != "samples"}
    return sorted(k for k in keys if rows and k in rows[0])


def _axes(keys: list[str], rows: list[dict]) -> tuple[list[str], str | None]:
    numeric = [k for k in keys if all(_num(r[k]) is not None for r in rows)]
    text = [k for k in keys if k not in numeric]
    numeric.sort(key=lambda k: (0 if "latency" in k else 1 if "dropout" in k else 2, k))
    return numeric, (text[0] if text else None)


def _truth(x: str) -> bool:
    return str(x).lower() == "true"


def report(out: Path) -> Path:
    """Write the figures and report.md into OUT; returns the report's path."""
    rows = read_results(out / "results.csv")
    if not rows:
        raise ValueError(f"{out / 'results.csv'}: no results yet")
    keys = _swept(out, rows)
    numeric, facet = _axes(keys, rows)
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups[r[facet] if facet else "all"].append(r)
    figures: list[Path] = []
    if len(numeric) >= 2:
        figures.append(_heatmaps(out, groups, numeric[0], numeric[1], "collided",
                                 "collision rate", facet))
        figures.append(_heatmaps(out, groups, numeric[0], numeric[1], "min_d",
                                 "mean of min d [m]", facet))
    if numeric:
        figures.append(_min_d_against(out, groups, numeric[0], facet))
    table = _table(groups, facet)
    sweep_text = (out / "sweep.toml").read_text() if (out / "sweep.toml").exists() else ""
    lines = [f"# Sweep report: {out.name}", "",
             f"{len(rows)} runs; swept: {', '.join(keys) or '(initial conditions only)'}.", "",
             "## Settings", "", "```toml", sweep_text.strip(), "```", "",
             "## Comparison", "", *table, ""]
    for fig in figures:
        lines += [f"![{fig.stem}]({fig.name})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _grid(rows: list[dict], kx: str, ky: str, metric: str) -> tuple[list, list, np.ndarray]:
    xs = sorted({float(r[kx]) for r in rows})
    ys = sorted({float(r[ky]) for r in rows})
    acc: dict[tuple[float, float], list[float]] = defaultdict(list)
    for r in rows:
        v = float(_truth(r[metric])) if metric == "collided" else _num(r[metric])
        if v is not None and not math.isnan(v):
            acc[(float(r[kx]), float(r[ky]))].append(v)
    z = np.full((len(ys), len(xs)), np.nan)
    for (x, y), vals in acc.items():
        z[ys.index(y), xs.index(x)] = float(np.mean(vals))
    return xs, ys, z


def _heatmaps(out: Path, groups: dict, kx: str, ky: str, metric: str, label: str,
              facet: str | None) -> Path:
    names = sorted(groups)
    from matplotlib.colors import Normalize, TwoSlopeNorm

    fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names) + 1.2, 4.2),
                             squeeze=False)
    if metric == "collided":
        cmap, norm = "Reds", Normalize(0.0, 1.0)
    else:
        # Diverging around d = 0: green is safe, red is a collision.
        vals = [float(r[metric]) for g in groups.values() for r in g
                if _num(r[metric]) is not None and not math.isnan(float(r[metric]))]
        lo, hi = (min(vals), max(vals)) if vals else (-1.0, 1.0)
        lo, hi = min(lo, -1e-6), max(hi, 1e-6)
        cmap, norm = "RdYlGn", TwoSlopeNorm(vcenter=0.0, vmin=lo, vmax=hi)
    for ax, name in zip(axes[0], names):
        xs, ys, z = _grid(groups[name], kx, ky, metric)
        im = ax.imshow(z, origin="lower", aspect="auto", cmap=cmap, norm=norm)
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs], rotation=60, fontsize=7)
        ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys], fontsize=7)
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        ax.set_title(f"{facet} = {name}" if facet else label, fontsize=9)
        fig.colorbar(im, ax=ax, label=label)
    fig.suptitle(f"{label} over {kx} x {ky}", fontsize=10)
    fig.tight_layout()
    path = out / f"heatmap-{metric}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _min_d_against(out: Path, groups: dict, kx: str, facet: str | None) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for name in sorted(groups):
        by: dict[float, list[float]] = defaultdict(list)
        for r in groups[name]:
            v = _num(r["min_d"])
            if v is not None and not math.isnan(v):
                by[float(r[kx])].append(v)
        xs = sorted(by)
        mean = [np.mean(by[x]) for x in xs]
        lo = [np.min(by[x]) for x in xs]
        hi = [np.max(by[x]) for x in xs]
        line, = ax.plot(xs, mean, marker="o", label=name if facet else "mean over runs")
        ax.fill_between(xs, lo, hi, alpha=0.2, color=line.get_color())
    ax.axhline(0.0, color="k", ls="-.", lw=1, label="d = 0 (collision)")
    ax.set_xlabel(kx)
    ax.set_ylabel("min over edges and time of d_i [m]")
    ax.set_title(f"min d against {kx}\n(band: min to max over seeds and the other swept keys)",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "min-d.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _table(groups: dict, facet: str | None) -> list[str]:
    head = [facet or "group", "runs", "collision rate", "mean min d [m]", "worst min d [m]",
            "converged", "median settling [s]", "QP infeasible"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in sorted(groups):
        g = groups[name]
        md = [float(r["min_d"]) for r in g if _num(r["min_d"]) is not None]
        st = [float(r["settling_time"]) for r in g if _num(r["settling_time"]) is not None]
        inf = sum(int(float(r.get("qp_infeasible") or 0)) for r in g)
        lines.append("| " + " | ".join([
            name, str(len(g)),
            f"{np.mean([_truth(r['collided']) for r in g]):.2f}",
            f"{np.mean(md):.3f}" if md else "-", f"{np.min(md):.3f}" if md else "-",
            f"{sum(_truth(r['converged']) for r in g)}/{len(g)}",
            f"{np.median(st):.2f}" if st else "-", str(inf)]) + " |")
    return lines
