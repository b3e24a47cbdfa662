"""`swarm report DIR`: the figures and the Markdown report of a sweep's results.csv.

It picks the axes from the swept keys: numeric keys are axes (a key naming latency first, then
one naming dropout); the keys with text values (e.g. controller.barrier) together name the
variant a run belongs to, and the figures get one panel or one line per variant. Where two
numeric keys vary together over a grid it draws heatmaps of collision rate and of the mean of
min d over them; min d against the first numeric key with its spread over seeds; and where no
heatmap fits, min d of every point with its spread over seeds (or says why it draws none). A
key that a point does not set (a sweep of [grid] and [[points]] together) is blank in
results.csv; such a run is left out of the figures over that key, and its variant's name
leaves that key out.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from swarm import config as config_mod  # noqa: E402
from swarm.files import claim, discard  # noqa: E402

#: Above this many points, the figure of min d per point would be unreadable.
MAX_POINT_ROWS = 40
REPORT_FILE = "report.md"
MIN_D_FILE = "min-d.png"
POINTS_FILE = "min-d-points.png"


def heatmap_file(metric: str) -> str:
    return f"heatmap-{metric}.png"


#: Every file a report may write in its folder: report.md and its figures.
FILES = (REPORT_FILE, heatmap_file("collided"), heatmap_file("min_d"), MIN_D_FILE, POINTS_FILE)


def _save(fig: Any, path: Path) -> Path:
    try:
        fig.savefig(claim(path), dpi=110)
    finally:
        plt.close(fig)
    return path


def _num(x: str) -> float | None:
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def _set(x: Any) -> bool:
    """A swept key's cell holds a value (not blank: the point does not set that key)."""
    return x is not None and str(x).strip() != ""


#: The columns of results.csv the report reads (swarm.apps.results.row writes every one).
COLUMNS = ("collided", "min_d", "converged", "settling_time")


def read_results(path: Path) -> list[dict[str, Any]]:
    """results.csv's rows; a RunFileError (a ValueError) naming the file unless it is a
    table with COLUMNS."""
    from swarm.apps.rundir import RunFileError

    what = f"{config_mod.clip_path(path)}: not a results table of swarm sweep"
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            fields = reader.fieldnames or []
    except UnicodeDecodeError:
        raise RunFileError(f"{what} (not UTF-8 text)") from None
    except csv.Error as exc:
        raise RunFileError(f"{what} ({exc})") from None
    missing = [c for c in COLUMNS if c not in fields]
    if rows and missing:
        raise RunFileError(f"{what} (no column {', '.join(missing)})")
    for line, r in enumerate(rows, start=2):
        problem = _row_problem(r, len(fields))
        if problem:
            raise RunFileError(f"{config_mod.clip_path(path)}, row {line}: {problem} (a "
                               f"damaged table: swarm sweep with its file and this --out "
                               f"writes it again from the runs)")
    return rows


#: What each column the report reads may hold, as results.row writes it (None: blank).
_CELLS = {"collided": ("True", "False", ""), "converged": ("True", "False", "")}


def _row_problem(r: dict, width: int) -> str:
    """What makes a row of results.csv unreadable, or '': a row cut short or too long, or a
    cell of COLUMNS that results.row could not have written (csv.DictReader fills a short
    row with None and puts a long row's rest under None)."""
    if None in r or any(v is None for v in r.values()):
        given = len(r) - (None in r) - sum(v is None for v in r.values()) \
            + len(r.get(None) or ())
        return f"{given} cell{'s' * (given != 1)}, the header has {width}"
    for column, allowed in _CELLS.items():
        if r[column] not in allowed:
            expected = " or ".join(map(repr, allowed))
            return f"{column} {config_mod.clip(r[column])!r}: expected {expected}"
    for column, blank in (("min_d", True), ("settling_time", True)):
        if not (blank and r[column] == "") and _num(r[column]) is None:
            return (f"{column} {config_mod.clip(r[column])!r}: expected a number"
                    + (" or blank" if blank else ""))
    return ""


def _swept(out: Path, rows: list[dict]) -> list[str]:
    sweep = config_mod.read_toml(out / "sweep.toml")

    def tables(key: str) -> list[dict]:  # (sweep.load checked the file; it may be edited since)
        value = sweep.get(key, {})
        value = value if isinstance(value, list) else [value]
        return [t for t in value if isinstance(t, dict)]

    keys = {k for t in tables("grid") + tables("points") for k in t}
    keys |= {k for t in tables("random") for k in t if k != "samples"}
    return sorted(k for k in keys if rows and k in rows[0])


def _axes(keys: list[str], rows: list[dict]) -> tuple[list[str], list[str]]:
    """The numeric keys (every value set is a number), latency first, then dropout; and the
    text keys."""
    numeric = [k for k in keys if any(_set(r[k]) for r in rows)
               and all(_num(r[k]) is not None for r in rows if _set(r[k]))]
    text = [k for k in keys if k not in numeric]
    numeric.sort(key=lambda k: (0 if "latency" in k else 1 if "dropout" in k else 2, k))
    return numeric, text


def _namer(keys: list[str]) -> Callable[[dict], str]:
    """A row's name over ``keys``: its value alone for one key; 'key=value, ...' (the last
    part of each dotted key, the whole key where two share it) over several, keys the row
    does not set left out; 'all' for none."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    short = [s if last.count(s) == 1 else k for k, s in zip(keys, last)]

    def name(r: dict) -> str:
        if len(keys) == 1 and _set(r[keys[0]]):
            return str(r[keys[0]])
        parts = [f"{s}={r[k]}" for k, s in zip(keys, short) if _set(r[k])]
        return ", ".join(parts) or "all"
    return name


def _finite(rows: list[dict], column: str) -> list[float]:
    """The finite numbers of ``column`` in ``rows`` (a blank or 'nan' cell is not known)."""
    return [v for r in rows if (v := _num(r[column])) is not None and math.isfinite(v)]


def _of(known: list, rows: list) -> str:
    """' (k of n runs)' where only k of the n runs of a group give a cell a value."""
    return f" ({len(known)} of {len(rows)} runs)" if len(known) < len(rows) else ""


def _truth(x: str) -> bool:
    return str(x).lower() == "true"


def _collided(x: str) -> float:
    """results.csv's collided as a number: 1, 0, or NaN where it is unknown (a run that
    diverged or whose record is incomplete: swarm.safety.verdict)."""
    text = str(x).lower()
    return 1.0 if text == "true" else 0.0 if text == "false" else math.nan


def _rate(values: list[float]) -> str:
    known = [v for v in values if not math.isnan(v)]
    unknown = len(values) - len(known)
    rate = f"{np.mean(known):.2f}" if known else "-"
    return rate + (f" ({unknown} unknown)" if unknown else "")


def _heatmap_axes(numeric: list[str], rows: list[dict]) -> tuple[str, str] | None:
    """The first two numeric keys that vary together over a grid: at least 2 x 2 values over
    the runs that set both, and at least half the cells of their product filled ([random]
    samples give every run values of its own: an N x N map of N cells)."""
    for a in range(len(numeric)):
        for b in range(a + 1, len(numeric)):
            both = [r for r in rows if _set(r[numeric[a]]) and _set(r[numeric[b]])]
            xs, ys = {r[numeric[a]] for r in both}, {r[numeric[b]] for r in both}
            cells = {(r[numeric[a]], r[numeric[b]]) for r in both}
            if min(len(xs), len(ys)) >= 2 and 2 * len(cells) >= len(xs) * len(ys):
                return numeric[a], numeric[b]
    return None


def report(out: Path, say: Callable[[str], Any] | None = None) -> Path:
    """Write the figures and report.md into OUT; returns the report's path. ``say`` gets a
    line for every figure that could not be drawn, and why. A figure of an earlier report
    that this one does not draw is removed (swarm.files: if swarm wrote it)."""
    rows = read_results(out / "results.csv")
    if not rows:
        raise ValueError(f"{out / 'results.csv'}: no results yet")
    keys = _swept(out, rows)
    numeric, text = _axes(keys, rows)
    variant = _namer(text)
    facet = (text[0] if len(text) == 1 else "variant") if text else None
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups[variant(r)].append(r)
    figures: list[Path] = []
    notes: list[str] = []
    pair = _heatmap_axes(numeric, rows)
    if pair:
        kx, ky = pair
        sub = {name: [r for r in g if _set(r[kx]) and _set(r[ky])] for name, g in groups.items()}
        sub = {name: g for name, g in sub.items() if g}
        figures.append(_heatmaps(out, sub, kx, ky, "collided", "collision rate", facet))
        figures.append(_heatmaps(out, sub, kx, ky, "min_d", "mean of min d [m]", facet))
    else:
        notes.append("no heatmap: " + (
            f"{' and '.join(numeric)} never vary together over a grid (no 2 x 2 values set in "
            f"the same runs)" if len(numeric) >= 2 else
            f"it needs two numeric swept keys, and the sweep has "
            f"{f'one ({numeric[0]})' if numeric else 'none'}"))
    if numeric:
        kx = numeric[0]
        sub = {name: [r for r in g if _set(r[kx])] for name, g in groups.items()}
        figures.append(_min_d_against(out, {n: g for n, g in sub.items() if g}, kx, facet))
    point = _namer(keys)
    points: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        points[point(r)].append(r)
    if not pair:
        if len(points) <= MAX_POINT_ROWS:
            figures.append(_min_d_per_point(out, points))
        else:
            notes.append(f"no figure of min d per point: {len(points)} points, more than "
                         f"{MAX_POINT_ROWS} rows")
    table = _table(groups, facet)
    sweep_text = (out / "sweep.toml").read_text() if (out / "sweep.toml").exists() else ""
    lines = [f"# Sweep report: {out.name}", "",
             f"{len(rows)} runs; swept: {', '.join(keys) or '(initial conditions only)'}.", "",
             "## Settings", "", "```toml", sweep_text.strip(), "```", "",
             "## Comparison", "", *table, ""]
    if not pair and 1 < len(points) <= MAX_POINT_ROWS and len(points) != len(groups):
        lines += ["## Every point", "", *_table(points, "point"), ""]
    lines += [f"{note[0].upper()}{note[1:]}." for note in notes]
    lines += [""] if notes else []
    for fig in figures:
        lines += [f"![{fig.stem}]({fig.name})", ""]
    path = claim(out / REPORT_FILE)
    path.write_text("\n".join(lines))
    for name in FILES[1:]:  # an earlier report's figure that this one does not draw
        if name not in {fig.name for fig in figures}:
            discard(out / name)
    for note in notes:
        if say:
            say(f"report: {note}")
    return path


def _grid(rows: list[dict], kx: str, ky: str, metric: str) -> tuple[list, list, np.ndarray]:
    xs = sorted({float(r[kx]) for r in rows})
    ys = sorted({float(r[ky]) for r in rows})
    acc: dict[tuple[float, float], list[float]] = defaultdict(list)
    for r in rows:
        v = _collided(r[metric]) if metric == "collided" else _num(r[metric])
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
    return _save(fig, out / heatmap_file(metric))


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
    return _save(fig, out / MIN_D_FILE)


def _min_d_per_point(out: Path, points: dict[str, list[dict]]) -> Path:
    """Min d of every point of the sweep, in the sweep's order: the mean over its seeds, the
    bar from the lowest to the highest; red where a run of it collided."""
    names = list(points)
    fig, ax = plt.subplots(figsize=(8.5, 1.2 + 0.34 * len(names)))
    for y, name in enumerate(names):
        vals = [v for r in points[name] if (v := _num(r["min_d"])) is not None
                and not math.isnan(v)]
        if not vals:
            continue
        hit = any(_truth(r["collided"]) for r in points[name])
        color = "tab:red" if hit else "tab:green"
        ax.plot([min(vals), max(vals)], [y, y], color=color, lw=5, alpha=0.35,
                solid_capstyle="butt")
        ax.plot(np.mean(vals), y, "o", color=color)
    ax.axvline(0.0, color="k", ls="-.", lw=1)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_ylim(len(names) - 0.5, -0.5)
    ax.set_xlabel("min over edges and time of d_i [m]")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title("min d of each point: mean over seeds (dot), lowest to highest (bar); red: "
                 "a run collided", fontsize=9)
    fig.tight_layout()
    return _save(fig, out / POINTS_FILE)


def _table(groups: dict, facet: str | None) -> list[str]:
    head = [facet or "group", "runs", "collision rate", "mean min d [m]", "worst min d [m]",
            "converged", "median settling [s]", "QP infeasible"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in sorted(groups):
        g = groups[name]
        md, st = _finite(g, "min_d"), _finite(g, "settling_time")  # (blank: not known)
        known = [r["converged"] for r in g if r["converged"] != ""]
        inf = sum(int(v) for r in g if (v := _num(r.get("qp_infeasible"))) is not None
                  and math.isfinite(v))
        lines.append("| " + " | ".join([
            name, str(len(g)),
            _rate([_collided(r["collided"]) for r in g]),
            (f"{np.mean(md):.3f}" + _of(md, g)) if md else "-",
            f"{np.min(md):.3f}" if md else "-",
            f"{sum(map(_truth, known))}/{len(known)}" + _of(known, g),
            f"{np.median(st):.2f}" if st else "-", str(inf)]) + " |")
    return lines
