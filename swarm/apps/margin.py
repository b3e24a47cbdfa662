"""The latency margin: per controller and sense dropout rate, the largest latency at which no
seed collides, found by bisection (``swarm margin FILE --out DIR``).

A margin file (TOML) names a base config (relative to the file) and what to search::

    base = "../paper.toml"
    seeds = 5                  # run.seed + 0 .. seeds - 1 at every latency tried
    duration = 5.0             # run.duration of every run [s]
    tolerance = 0.005          # s: a search ends when its bracket is this narrow
    max_latency = 0.4          # s: the largest latency tried
    axes = ["sense", "command", "both"]    # which link's latency: both = half on each
    dropout = [0.0, 0.3]       # links.sense.dropout
    [set]                      # fixed overrides of every run
    "controller.a_max" = 20.0
    [controllers]              # name = overrides
    divergent_flow = {}
    "divergent_flow + model" = { "controller.predict" = "model" }

Each search keeps a bracket: lo, the largest latency found safe (no seed collided), and hi, the
smallest found unsafe (some seed collided). Each round tries g points evenly spaced inside the
bracket (the first round: 0 .. max_latency in g steps): g = 1 (bisection) for controllers that
run in process, g = 3 for those the batch engine vectorizes (more runs per batch cost little),
until hi - lo <= tolerance. The margin is lo. In-process points run seed 0 first and the other
seeds only if it did not collide (a point is unsafe as soon as one seed collides). It assumes that a latency above one
that collides also collides; a safe point found above hi is reported (``non_monotone``).

Every run is written under ``DIR/runs/`` as ``swarm up`` would write it, and a run already
done is not run again, so an interrupted search resumes. ``DIR/margin.csv``, ``margin.md``
(the table) and ``margin.png`` (the figure) hold the result.
"""

from __future__ import annotations

import copy
import csv
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from swarm import config as config_mod
from swarm.apps.rundir import RunFileError, read_summary
from swarm.config import ConfigError
from swarm.files import claim, copy_in
from swarm.errors import RunFailure

MARGIN_KEYS = {"base", "name", "seeds", "duration", "tolerance", "max_latency", "axes",
               "dropout", "set", "controllers"}
AXES = ("sense", "command", "both")
#: What a margin search writes in its folder (besides runs/).
FILES = ("margin.toml", "margin.csv", "margin.md", "margin.png")
#: Points tried per round inside a bracket, by where the runs go.
POINTS_BATCHED, POINTS_IN_PROCESS = 3, 1


@dataclass
class Search:
    controller: str
    dropout: float
    axis: str
    batched: bool
    tried: dict[float, bool] = field(default_factory=dict)  # latency -> some seed collided

    @property
    def lo(self) -> float | None:
        hi = self.hi
        safe = [x for x, bad in self.tried.items() if not bad and (hi is None or x < hi)]
        return max(safe) if safe else None

    @property
    def hi(self) -> float | None:
        bad = [x for x, b in self.tried.items() if b]
        return min(bad) if bad else None

    def done(self, tolerance: float) -> bool:
        if not self.tried:
            return False
        lo, hi = self.lo, self.hi
        return lo is None or hi is None or hi - lo <= tolerance

    def next_points(self, max_latency: float) -> list[float]:
        g = POINTS_BATCHED if self.batched else POINTS_IN_PROCESS
        if not self.tried:
            return [round(max_latency * j / g, 9) for j in range(g + 1)]
        lo, hi = self.lo, self.hi
        assert lo is not None and hi is not None
        return [round(lo + (hi - lo) * j / (g + 1), 9) for j in range(1, g + 1)]

    def row(self, max_latency: float) -> dict[str, Any]:
        lo, hi = self.lo, self.hi
        return {"controller": self.controller, "dropout": self.dropout, "axis": self.axis,
                "margin_s": 0.0 if lo is None else lo, "lo_s": lo, "hi_s": hi,
                "beyond_max": hi is None, "latencies_tried": len(self.tried),
                "non_monotone": any(not b and hi is not None and x > hi
                                    for x, b in self.tried.items())}


@dataclass
class Margin:
    path: Path
    name: str
    base: dict
    seeds: int
    duration: float
    tolerance: float
    max_latency: float
    axes: list[str]
    dropout: list[float]
    fixed: dict[str, Any]
    controllers: dict[str, dict[str, Any]]
    order: list[str] = field(default_factory=list)  # every controller of the file
    all_axes: list[str] = field(default_factory=list)  # every axis of the file


#: The narrowest bracket a search may aim at [s]: run directories are named by the latency
#: in microseconds, and the points of a round must differ there.
MIN_TOLERANCE = 1e-5
NUMBERS = {  # key: (checker, default)
    "duration": (config_mod.number(0.0, high=config_mod.MAX_DURATION), 5.0),
    "tolerance": (config_mod.number(MIN_TOLERANCE, strict=False, high=config_mod.MAX_DELAY),
                  0.005),
    "max_latency": (config_mod.number(0.0, high=config_mod.MAX_DELAY), 0.4),
}


def _number(doc: dict, key: str) -> float:
    check, default = NUMBERS[key]
    return check(key, doc.get(key, default))


def _chosen(option: str, what: str, names: list[str], chosen: list[str] | None) -> list[str]:
    """``names`` restricted to ``chosen`` (None: all), in the file's order."""
    for name in chosen or []:
        if name not in names:
            raise ConfigError(option, f"expected {what} of the file ({', '.join(names)}), "
                                      f"got {name!r}")
    return [n for n in names if not chosen or n in chosen]


def load(path: str | Path, only: list[str] | None = None,
         axes_only: list[str] | None = None) -> Margin:
    """Read and check a margin file; every controller's config is validated here. ``only``,
    ``axes_only``: keep these controllers, these axes of the file."""
    path = Path(path)
    doc = config_mod.read_toml(path)
    unknown = sorted(set(doc) - MARGIN_KEYS)
    if unknown:
        raise ConfigError(unknown[0], f"unknown key (known keys: {', '.join(sorted(MARGIN_KEYS))})")
    if not isinstance(doc.get("base"), str):
        raise ConfigError("base", "expected the path of the base config (relative to this file)")
    base = config_mod.read_toml(path.parent / doc["base"])
    seeds = doc.get("seeds", 5)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= 100:
        raise ConfigError("seeds", f"expected an integer from 1 to 100, got "
                                   f"{config_mod.clip(repr(seeds))}")
    axes = doc.get("axes", list(AXES))
    if not isinstance(axes, list) or not axes or any(a not in AXES for a in axes):
        raise ConfigError("axes", f"expected a list of {', '.join(AXES)}, got "
                                  f"{config_mod.clip(repr(axes))}")
    all_axes = list(axes)
    axes = _chosen("--axis", "an axis", axes, axes_only)
    dropout = doc.get("dropout", [0.0])
    if not isinstance(dropout, list) or not dropout or any(
            isinstance(x, bool) or not isinstance(x, (int, float)) or not 0 <= x < 1
            for x in dropout):
        raise ConfigError("dropout", f"expected a list of rates in [0, 1), got "
                                     f"{config_mod.clip(repr(dropout))}")
    controllers = doc.get("controllers")
    if not isinstance(controllers, dict) or not controllers or not all(
            isinstance(v, dict) for v in controllers.values()):
        raise ConfigError("controllers", "expected a table of name = { dotted key = value }")
    order = list(controllers)
    folders: dict[str, str] = {}
    for name in order:  # a controller's runs are in folders named by its letters and digits
        slug, where = _slug(name), f"controllers.{config_mod.clip(name)}"
        if not slug or len(slug) > config_mod.NAME_MAX:
            raise ConfigError(where, f"expected a name with 1 to {config_mod.NAME_MAX} letters "
                                     f"and digits (its runs' folders are named by them)")
        if slug in folders:
            raise ConfigError(where, f"expected a name that differs from "
                                     f"{config_mod.clip(repr(folders[slug]))} in its letters "
                                     f"and digits (the runs of both would share the folders "
                                     f"{slug}-...)")
        folders[slug] = name
    controllers = {k: controllers[k] for k in _chosen("--only", "a controller", order, only)}
    fixed = doc.get("set", {})
    if not isinstance(fixed, dict):
        raise ConfigError("set", "expected a table of dotted key = value")
    for where, table in [("set", fixed), *((f"controllers.{config_mod.clip(name)}", t)
                                          for name, t in controllers.items())]:
        for key in table:
            if key in SEARCH_SETS:  # resolve() would overwrite it without a word
                raise ConfigError(f"{where}.{config_mod.clip(key)}", f"the search sets it "
                                  f"itself: give it as the margin file's {SEARCH_SETS[key]}")
    m = Margin(path=path, name=str(doc.get("name", path.stem)), base=base, seeds=seeds,
               duration=_number(doc, "duration"), tolerance=_number(doc, "tolerance"),
               max_latency=_number(doc, "max_latency"), axes=axes,
               dropout=[float(x) for x in dropout], fixed=fixed, controllers=controllers,
               order=order, all_axes=all_axes)
    for name in controllers:
        try:
            resolve(m, name, m.dropout[-1], m.axes[-1], m.max_latency, 0)
        except ConfigError as exc:
            raise ConfigError(f"controllers.{name}", str(exc)) from None
    return m


#: The keys every run of a search gets from the margin file's own keys (resolve), never from
#: [set] or a controller's table.
SEARCH_SETS = {"run.duration": "duration", "links.sense.dropout": "dropout",
               "links.sense.latency": "axes (the latency searched)",
               "links.command.latency": "axes (the latency searched)"}


def resolve(m: Margin, controller: str, dropout: float, axis: str, latency: float,
            seed: int) -> dict:
    """The validated config of one run of a search."""
    doc = copy.deepcopy(m.base)
    sets = {**m.fixed, **m.controllers[controller], "run.duration": m.duration,
            "links.sense.dropout": dropout}
    sense = {"sense": latency, "command": 0.0, "both": latency / 2}[axis]
    command = {"sense": 0.0, "command": latency, "both": latency / 2}[axis]
    sets["links.sense.latency"] = sense
    sets["links.command.latency"] = command
    for key, value in sets.items():
        config_mod.set_path(doc, key, value)
    doc["run"]["seed"] = doc["run"].get("seed", 0) + seed
    return config_mod.validate(doc)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-")


def run_dir(out: Path, s: Search, latency: float, seed: int) -> Path:
    return (out / "runs" / f"{_slug(s.controller)}-d{s.dropout:g}-{s.axis}"
            / f"{latency * 1000:.3f}ms-s{seed}")


def check(m: Margin) -> None:
    """Refused (swarm.engines) unless the in-process engine, which runs every search, runs
    each controller's config (a [set] run.mode = 'realtime' is refused): before any run."""
    from swarm import engines

    for c in m.controllers:
        for d in m.dropout:
            for a in m.axes:
                try:
                    engines.get("inprocess").check(resolve(m, c, d, a, 0.0, 0))
                except engines.Refused as exc:
                    raise engines.Refused(f"controller {c!r}: {exc}; swarm margin runs every "
                                          f"search in process") from None


def execute(m: Margin, out: Path, jobs: int | None = None,
            say: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Run every search to its tolerance; returns the rows of margin.csv (and writes them).
    The caller checks ``m`` first (:func:`check`: swarm margin does, before --out is made)."""
    from swarm import engines
    from swarm.apps import sweep as sweep_mod

    share_key = engines.get("batch").share_key

    _earlier(m, out)  # an unreadable margin.csv of an earlier search: said before any run
    searches = [Search(c, d, a, share_key(resolve(m, c, d, a, 0.0, 0)) is not None)
                for c in m.controllers for d in m.dropout for a in m.axes]
    out.mkdir(parents=True, exist_ok=True)
    copy_in(m.path, out / "margin.toml")
    jobs = jobs or os.cpu_count() or 1
    rounds = 0
    while True:
        active = [s for s in searches if not s.done(m.tolerance)]
        if not active:
            break
        rounds += 1
        wanted = [(s, x) for s in active for x in s.next_points(m.max_latency)]
        say(f"round {rounds}: {len(active)} searches, {len(wanted)} latencies")
        # Batched searches run every seed at once (a batch costs little more for more runs);
        # in-process ones run seed 0 first, and the other seeds only where it did not collide.
        first = [(s, x, seed) for s, x in wanted
                 for seed in (range(m.seeds) if s.batched else [0])]
        _run_all(sweep_mod, _todo(m, out, first), jobs)
        rest = [(s, x, seed) for s, x in wanted if not s.batched
                and not _collided(run_dir(out, s, x, 0)) for seed in range(1, m.seeds)]
        _run_all(sweep_mod, _todo(m, out, rest), jobs)
        for s, x in wanted:
            s.tried[x] = any(_collided(run_dir(out, s, x, seed)) for seed in range(m.seeds)
                             if (run_dir(out, s, x, seed) / "summary.json").exists())
    rows = [s.row(m.max_latency) for s in searches]
    write(m, out, rows)
    return rows


def _todo(m: Margin, out: Path, runs: list[tuple[Search, float, int]]
          ) -> list[tuple[str, str, str]]:
    """The runs not already done, as swarm.apps.sweep's work items."""
    from swarm.apps.results import check_same, done

    todo = []
    for s, x, seed in runs:
        d = run_dir(out, s, x, seed)
        cfg = resolve(m, s.controller, s.dropout, s.axis, x, seed)
        if not (done(d) and check_same(d, cfg)):  # (StaleRun: an edited base's run)
            todo.append((config_mod.dumps(cfg), str(d), "inprocess"))
    return todo


def _run_all(sweep_mod, todo: list[tuple[str, str, str]], jobs: int) -> None:
    """Run the items (sweep.run_items); RunFailure naming the first run that failed: a
    margin cannot be bisected past a run that has no result."""
    failed: list[tuple[str, str]] = []

    def on_result(d: str, why: str | None) -> None:
        if why is not None:
            failed.append((d, why))

    items = sweep_mod.plan(todo, "batch", jobs)
    if items:
        sweep_mod.run_items(items, jobs, on_result=on_result)
    if failed:
        d, why = failed[0]
        more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
        raise RunFailure(f"run {d} failed{more}: {why}")


def _collided(d: Path) -> bool:
    """Whether the run is not shown safe: it collided, diverged or has no verdict."""
    return read_summary(d / "summary.json").get("verdict") != "safe"


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x * 1000:.0f}"


def cell(r: dict[str, Any], max_latency: float) -> str:
    """A margin as the table shows it [ms]: '0*' when the controller collides at zero
    latency, '>= max' when nothing collided up to max_latency."""
    if r["lo_s"] is None:
        return "0*"
    if r["beyond_max"]:
        return f">= {_ms(max_latency)}"
    return _ms(r["margin_s"]) + ("~" if r["non_monotone"] else "")


def _earlier(m: Margin, out: Path) -> list[dict[str, Any]]:
    """Rows of margin.csv from an earlier search (--only) of the file's other controllers."""
    path = out / "margin.csv"
    if not path.exists():
        return []

    def typed(r: dict[str, str]) -> dict[str, Any]:
        f = {k: (None if r[k] == "" else float(r[k])) for k in ("margin_s", "lo_s", "hi_s")}
        return {**r, **f, "dropout": float(r["dropout"]), "beyond_max": r["beyond_max"] == "True",
                "latencies_tried": int(r["latencies_tried"]),
                "non_monotone": r["non_monotone"] == "True"}

    try:
        with open(path, newline="", encoding="utf-8") as f:
            return [typed(r) for r in csv.DictReader(f)
                    if r["controller"] in m.order and r["axis"] in m.all_axes
                    and not (r["controller"] in m.controllers and r["axis"] in m.axes)]
    except (KeyError, TypeError, ValueError, csv.Error) as exc:  # UnicodeDecodeError too
        why = f"no column {exc}" if isinstance(exc, KeyError) else type(exc).__name__
        raise RunFileError(f"{config_mod.clip_path(path)}: not a table of swarm margin ({why}): "
                           f"remove it, or search into another --out") from None


def write(m: Margin, out: Path, rows: list[dict[str, Any]]) -> None:
    """margin.csv, margin.md and margin.png of these rows and of the file's other controllers
    an earlier search (--only) left in margin.csv."""
    rows = _earlier(m, out) + rows
    names = [c for c in m.order if any(r["controller"] == c for r in rows)]
    rows.sort(key=lambda r: names.index(r["controller"]))
    with open(claim(out / "margin.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    by = {(r["controller"], r["dropout"], r["axis"]): r for r in rows}
    axes = [a for a in m.all_axes if any(r["axis"] == a for r in rows)]
    head = [f"{a} d={d:g}" for a in axes for d in m.dropout]
    lines = [f"Latency margin [ms] of {m.base.get('run', {}).get('name', 'the base config')}"
             f" ({m.seeds} seeds, {m.duration:g} s, tolerance {_ms(m.tolerance)} ms, "
             f"searched up to {_ms(m.max_latency)} ms; d = sense dropout; both = half on "
             f"each link, total shown; 0* = collides at zero latency; - = not searched)", "",
             "| controller | " + " | ".join(head) + " |",
             "|---|" + "---:|" * len(head)]
    for c in names:
        cells = [cell(by[(c, d, a)], m.max_latency) if (c, d, a) in by else "-"
                 for a in axes for d in m.dropout]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    claim(out / "margin.md").write_text("\n".join(lines) + "\n")
    figure(m, names, axes, rows, claim(out / "margin.png"))


def figure(m: Margin, names: list[str], axes: list[str], rows: list[dict[str, Any]],
           path: Path) -> None:
    """Horizontal bars per controller (one per axis), a panel per dropout rate; the whiskers
    span the bracket (lo, hi) the search ended with."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(r["controller"], r["dropout"], r["axis"]): r for r in rows}
    fig, axs = plt.subplots(1, len(m.dropout), figsize=(max(7.0, 4.6 * len(m.dropout) + 2.4),
                                                         0.6 * len(names) + 1.8),
                            sharey=True, squeeze=False)
    colors = {"sense": "#1f77b4", "command": "#ff7f0e", "both": "#2ca02c"}
    height = 0.8 / len(axes)
    top = m.max_latency * 1000
    for ax, d in zip(axs[0], m.dropout):
        for j, a in enumerate(axes):
            ys, vals, err = [], [], [[], []]
            for i, c in enumerate(names):
                if (c, d, a) not in by:
                    continue  # not searched
                ys.append(i + (j - (len(axes) - 1) / 2) * height)
                r = by[(c, d, a)]
                v = r["margin_s"] * 1000
                hi = top if r["hi_s"] is None else r["hi_s"] * 1000
                vals.append(v)
                err[0].append(0.0)
                err[1].append(hi - v)
            ax.barh(ys, vals, height=height * 0.9, color=colors[a], label=a,
                    xerr=err, error_kw={"elinewidth": 0.8, "capsize": 2, "ecolor": "0.3"})
        ax.set_title(f"sense dropout {d:g}")
        ax.set_xlabel("largest latency with no collision [ms]")
        ax.set_xlim(0, top * 1.02)
        ax.grid(axis="x", alpha=0.3)
    axs[0][0].set_yticks(range(len(names)), names)
    axs[0][0].invert_yaxis()
    axs[0][-1].legend(title="latency on", loc="upper right", fontsize=8, framealpha=0.9)
    fig.suptitle(f"Latency margin: {m.seeds} seeds, {m.duration:g} s runs, tolerance "
                 f"{_ms(m.tolerance)} ms\nbar: largest latency safe; whisker: up to the "
                 f"smallest that collided", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
