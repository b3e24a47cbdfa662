"""Experiments: one base config run over many points of dotted keys, with seeds as repeats.

A sweep file (TOML) names a base config (relative to the sweep file) and the points::

    base = "../paper.toml"
    repeats = 5                   # seeds per point: run.seed + 0 .. repeats - 1
    duration = 10.0               # optional: run.duration of every run
    [set]                         # optional: fixed overrides of every run
    "controller.a_max" = 20.0
    [grid]                        # the full product of these lists
    "links.sense.latency" = [0.0, 0.01, 0.02]
    "controller.barrier" = ["divergent_flow", "none"]
    [[points]]                    # and/or an explicit list of points
    "links.sense.dropout" = 0.3
    [random]                      # and/or random samples, uniform in [low, high]
    samples = 20
    "links.sense.latency" = [0.0, 0.1]
    [initial]                     # random initial conditions for every run
    position_spread = 1.0         # m: each follower's p0 moved uniformly in a cube of this half-width
    velocity_spread = 0.5         # m/s: same for v0
    min_gap = 0.05                # m: redrawn until every d_i(0) >= min_gap

Every run gets its own directory under ``OUT/runs/``, as ``swarm up`` writes it; a run whose
summary.json exists is not run again, so an interrupted sweep resumes where it stopped.
``OUT/results.csv`` has one row per run.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarm import config as config_mod
from swarm.apps import signals
from swarm.apps.results import check_same, done, write_results
from swarm.config import ConfigError
from swarm import files
from swarm.errors import RunFailure

SWEEP_KEYS = {"base", "name", "repeats", "seeds", "grid", "points", "random", "initial",
              "duration", "set", "sample_seed"}


@dataclass(frozen=True)
class Run:
    """One run of a sweep: the point's overrides (dotted key -> value) and its seed."""

    index: int
    point: tuple[tuple[str, Any], ...]
    seed: int

    @property
    def key(self) -> str:
        text = json.dumps([list(self.point), self.seed], sort_keys=True, default=str)
        return hashlib.sha1(text.encode()).hexdigest()[:10]

    @property
    def dirname(self) -> str:
        return f"{self.index:05d}-{self.key}"


@dataclass
class Sweep:
    path: Path
    name: str
    base: dict  # the raw base document
    swept: list[str]
    runs: list[Run]
    initial: dict | None


#: The most runs a sweep may have unless told otherwise (``swarm sweep --max-runs``): every
#: run is checked and listed before the first starts, and each leaves a directory.
MAX_RUNS = 100_000
SPREADS = {"position_spread": config_mod.MAX_LENGTH, "velocity_spread": config_mod.MAX_SPEED,
           "min_gap": config_mod.MAX_LENGTH}


def _expect(cond: bool, path: str, message: str) -> None:
    if not cond:
        raise ConfigError(path, message)


def _shown(value: Any) -> str:
    return config_mod.clip(repr(value))


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def load(path: str | Path, max_runs: int = MAX_RUNS) -> Sweep:
    """Read and validate a sweep file, and every config it will run (before anything runs).
    A sweep of more than ``max_runs`` runs is refused, counted before any point is made."""
    path = Path(path)
    doc = config_mod.read_toml(path)
    unknown = sorted(set(doc) - SWEEP_KEYS)
    _expect(not unknown, unknown[0] if unknown else "",
            f"unknown key (known keys: {', '.join(sorted(SWEEP_KEYS))})")
    _expect("base" in doc, "base", "missing (the config this sweep varies, relative to the "
                                   "sweep file)")
    _expect(isinstance(doc["base"], str), "base", "expected a path string")
    base_path = (path.parent / doc["base"]).resolve()
    base = config_mod.read_toml(base_path)
    grid = doc.get("grid", {})
    _expect(isinstance(grid, dict), "grid", "expected a table of dotted keys to lists")
    for key, values in grid.items():
        _expect(isinstance(values, list) and len(values) > 0, f"grid.{key!r}",
                "expected a non-empty list of values")
    explicit = doc.get("points", [])
    _expect(isinstance(explicit, list) and all(isinstance(p, dict) for p in explicit),
            "points", "expected an array of tables [[points]]")
    rand = doc.get("random")
    if rand is not None:
        _check_random(rand, doc)
    repeats = doc.get("repeats", 1)
    _expect(_integer(repeats) and repeats >= 1, "repeats",
            f"expected an integer >= 1, got {_shown(repeats)}")
    seeds = doc.get("seeds")
    if seeds is not None:
        _expect(isinstance(seeds, list) and seeds and all(_integer(s) for s in seeds),
                "seeds", "expected a non-empty list of integers")
        _expect("repeats" not in doc, "repeats", "expected either repeats or seeds, not both "
                                                 "(seeds names every seed of a point)")
    fixed = doc.get("set", {})
    _expect(isinstance(fixed, dict), "set", "expected a table of \"dotted.key\" = value "
                                            "applied to every run")
    n_points = (math.prod(len(v) for v in grid.values()) if grid else 0) + len(explicit) \
        + (rand["samples"] if rand is not None else 0)
    n_points = n_points or (1 if "initial" in doc else 0)
    n_seeds = len(seeds) if seeds is not None else repeats
    if n_points * n_seeds > max_runs:
        raise ConfigError("", f"{config_mod.clip_path(path)}: expected at most {max_runs} runs "
                              f"(--max-runs), got {n_points * n_seeds} ("
                              f"{_count(n_points, 'point')} x {_count(n_seeds, 'seed')})")
    points: list[dict[str, Any]] = []
    if grid:
        names = list(grid)
        for combo in itertools.product(*(grid[n] for n in names)):
            points.append(dict(zip(names, combo)))
    points += [dict(p) for p in explicit]
    if rand is not None:
        points += _random_points(rand, doc)
    if not points and "initial" in doc:
        points = [{}]
    _expect(bool(points), "grid", "the sweep has no points: give a non-empty [grid], "
                                  "[[points]], [random] or [initial]")
    extra = {"run.duration": doc["duration"]} if "duration" in doc else {}
    extra.update(fixed)
    swept = sorted({k for p in points for k in p})
    runs = []
    for point in points:
        items = {**extra, **point}
        for seed in _point_seeds(base, items, seeds, repeats):
            runs.append(Run(len(runs), tuple(sorted(items.items())), seed))
    sweep = Sweep(path, doc.get("name", path.stem), base, swept, runs,
                  _initial(doc.get("initial")))
    for run in runs:  # every point must be a valid config: fail before the first run
        try:
            resolve(sweep, run)
        except ConfigError as exc:
            detail = str(exc)[len(exc.path) + 2:] if exc.path else str(exc)
            raise ConfigError(exc.path, f"{detail} (in the sweep point "
                                        f"{config_mod.clip(str(dict(run.point)), 200)}, "
                                        f"seed {run.seed})") from None
    return sweep


def _point_seeds(base: dict, items: dict, seeds: list[int] | None, repeats: int
                 ) -> list[int]:
    """The seeds of one point: the sweep's ``seeds`` if it names them, else ``repeats`` from
    the point's own run.seed (a grid over it) or the base config's. (Each run's seed is set
    after its point's keys: a point's run.seed must be where its seeds start, or a grid over
    it would run one seed again and again.)"""
    if "run.seed" not in items:
        if seeds is not None:
            return seeds
        first = base.get("run", {}).get("seed", 0)
        first = first if _integer(first) else 0
    else:
        first = items["run.seed"]
        _expect(_integer(first), "run.seed", f"expected an integer, got {_shown(first)}")
        _expect(seeds is None, "seeds", "expected either seeds = [...] or a run.seed in the "
                                        "points or in [set], not both")
    return [first + r for r in range(repeats)]


def _initial(initial: Any) -> dict | None:
    """The sweep's [initial] table checked: the spreads of each run's random start."""
    if initial is None:
        return None
    _expect(isinstance(initial, dict), "initial", "expected a table")
    bad = sorted(set(initial) - set(SPREADS))
    _expect(not bad, f"initial.{bad[0]}" if bad else "", "unknown key (known: "
            "position_spread, velocity_spread, min_gap)")
    return {k: config_mod.number(0.0, strict=False, high=high)(f"initial.{k}", initial[k])
            for k, high in SPREADS.items() if k in initial}


def _check_random(rand: Any, doc: dict) -> None:
    """[random]: samples = n, then "dotted.key" = [low, high] of finite numbers; and the
    sweep's sample_seed."""
    _expect(isinstance(rand, dict), "random", "expected a table")
    n = rand.get("samples")
    _expect(_integer(n) and n >= 1, "random.samples",
            f"expected an integer >= 1, got {_shown(n)}")
    ranges = {k: v for k, v in rand.items() if k != "samples"}
    _expect(bool(ranges), "random", "expected at least one \"dotted.key\" = [low, high]")
    for k, v in ranges.items():
        ok = isinstance(v, list) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and config_mod._finite(x)
            for x in v)
        _expect(ok and v[0] <= v[1], f"random.{k!r}", "expected [low, high] with low <= high, "
                                                      f"two finite numbers, got {_shown(v)}")
        _expect(math.isfinite(float(v[1]) - float(v[0])), f"random.{k!r}",
                f"expected [low, high] less than the largest float apart, got {_shown(v)}")
    seed = doc.get("sample_seed", 0)
    _expect(_integer(seed) and 0 <= seed <= config_mod.MAX_SEED, "sample_seed",
            f"expected an integer >= 0 and <= {config_mod.MAX_SEED}, got {_shown(seed)}")


def _random_points(rand: dict, doc: dict) -> list[dict[str, Any]]:
    ranges = {k: v for k, v in rand.items() if k != "samples"}
    rng = np.random.default_rng(np.random.SeedSequence([doc.get("sample_seed", 0), 99]))
    return [{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}
            for _ in range(rand["samples"])]


def resolve(sweep: Sweep, run: Run) -> dict:
    """The validated config of one run."""
    doc = copy.deepcopy(sweep.base)
    for key, value in run.point:
        config_mod.set_path(doc, key, value)
    config_mod.set_path(doc, "run.seed", run.seed)
    if sweep.initial is not None:
        _random_start(doc, sweep.initial, run.seed)
    return config_mod.validate(doc)


def check_engine(sweep: Sweep, engine: str) -> None:
    """Refused (swarm.engines) with the first run the engine cannot run, before any runs."""
    from swarm import engines

    runner = engines.get(engine)
    for run in sweep.runs:
        try:
            runner.check(resolve(sweep, run))
        except engines.Refused as exc:
            raise engines.Refused(f"run {run.dirname} (point {dict(run.point)}): {exc}"
                                  ) from None


def _random_start(doc: dict, spec: dict, seed: int) -> None:
    """Move every follower's start at random, redrawing until every d_i(0) >= min_gap; a
    spread not given is 0 (velocity_spread alone moves no start)."""
    try:  # the base's starts, r and neighbours, as validate() reads them
        agents = doc["agents"]
        r = config_mod.LENGTH("", doc.get("controller", {}).get("r", 0.0))
        base = [(config_mod.POSITION("", a.get("p0", [0.0, 0.0, 0.0])),
                 config_mod.VELOCITY("", a.get("v0", [0.0, 0.0, 0.0]))) for a in agents]
        parents = [int(a.get("parent", i)) - 1 if i else -1 for i, a in enumerate(agents)]
    except (ConfigError, KeyError, TypeError, AttributeError, ValueError, OverflowError):
        return  # not a config to move the starts of: validate() will say what is wrong
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    ps, vs = spec.get("position_spread", 0.0), spec.get("velocity_spread", 0.0)
    gap = spec.get("min_gap", 0.05)
    for _ in range(1000):
        p0 = [np.asarray(p, float) + (rng.uniform(-ps, ps, 3) if i else 0.0)
              for i, (p, _) in enumerate(base)]
        if all(np.linalg.norm(p0[i] - p0[parents[i]]) - r >= gap
               for i in range(1, len(agents)) if 0 <= parents[i] < len(agents)):
            break
    else:
        raise ConfigError("initial", f"could not draw a start with every d_i(0) >= {gap:g} in "
                                     f"1000 tries: lower position_spread or min_gap")
    for i, a in enumerate(agents):
        a["p0"] = [float(x) for x in p0[i]]
        if i and vs:
            a["v0"] = [float(x) for x in np.asarray(base[i][1], float) + rng.uniform(-vs, vs, 3)]


# ---- running ---------------------------------------------------------------------------------


#: What ``--keep-runs summary`` keeps of a run directory (with its ``done`` marker).
SUMMARY_FILES = ("config.toml", "summary.json")
#: What a sweep writes in its folder (besides runs/ and the report's files).
FILES = ("sweep.toml", "results.csv")


def prune(out: Path, keep: str) -> None:
    """With ``keep == "summary"``, remove every file the run wrote but SUMMARY_FILES."""
    if keep == "summary":
        files.clear(out, keep=SUMMARY_FILES)


def run_chunk(items: list[tuple[str, str]], keep: str = "all") -> int:
    """Worker: run configs of one batch group together with the batch engine."""
    import tomllib

    from swarm import engines

    cfgs = [config_mod.validate(tomllib.loads(text)) for text, _ in items]
    outs = [Path(d) for _, d in items]
    quiet = engines.RunOptions(say=lambda line: None)  # (the sweep names a failed run)
    for out, outcome in zip(outs, engines.get("batch").run_many(cfgs, outs, quiet)):
        if outcome.code:  # the batch engine's runs cannot fail but in the reference's hands
            raise RunFailure(outcome.failure or f"the run ended with code {outcome.code}")
    for out in outs:
        prune(out, keep)
        files.claim(out / "done").write_text("")
    return len(items)


def _ignore_sigint() -> None:
    """Pool workers leave Ctrl-C to the parent, which ends the pool (a worker interrupted
    inside a queue lock can deadlock Pool.terminate())."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _work(item: tuple, keep: str = "all") -> list[tuple[str, str | None]]:
    """Worker: run a work item; returns (run directory, None or why it failed) for each of its
    runs. A run that fails (RunFailure: a user's law, a processes run that exited non-zero)
    keeps what it recorded and gets no ``done`` marker: a later sweep runs it again."""
    if item[0] == "chunk":
        run_chunk(item[1], keep)
        return [(d, None) for _, d in item[1]]
    try:
        run_one(item[1], keep)
    except RunFailure as exc:
        return [(item[1][1], str(exc))]
    return [(item[1][1], None)]


def _dirs(item: tuple) -> list[str]:
    return [d for _, d in item[1]] if item[0] == "chunk" else [item[1][1]]


def run_items(items: list[tuple], jobs: int, keep: str = "all",
              on_result: Any = lambda d, why: None, work: Any = None) -> None:
    """Run work items, ``jobs`` at a time in worker processes (in this one with 1 job or 1
    item); ``on_result(run directory, None or why it failed)`` for each run as it ends.

    A worker process that dies (a crash, an os._exit, the OOM killer) breaks the pool: the
    items that were not done are run again one at a time, each in a pool of its own, so that
    the one that kills its worker again is named failed and the others are done. ``work``:
    what runs an item (default _work; a module-level function, for the workers)."""
    work = work or _work
    if jobs == 1 or len(items) == 1:
        for item in items:
            for d, why in work(item, keep):
                on_result(d, why)
        return
    left = _pooled(items, min(jobs, len(items)), keep, on_result, work)
    for item in left:  # after a broken pool: alone, to tell which one breaks it
        if _pooled([item], 1, keep, on_result, work):
            for d in _dirs(item):
                on_result(d, "its worker process died (it was killed, crashed or exited)")


def _pooled(items: list[tuple], workers: int, keep: str, on_result: Any, work: Any
            ) -> list[tuple]:
    """Run items in a pool of ``workers`` spawned processes; returns those not done when a
    worker died (the pool is then broken), else []."""
    import concurrent.futures as cf
    import multiprocessing as mp
    import signal

    ctx = mp.get_context("spawn")  # never fork: children may open Zenoh sessions
    # Workers inherit an ignored SIGINT from their first instruction on (an exec keeps
    # SIG_IGN); the parent gets its handler back once they exist.
    main = threading_main()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        pool = cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_ignore_sigint)
        futures = {pool.submit(work, item, keep): item for item in items}
        pool_processes = list(getattr(pool, "_processes", {}).values())
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    left: list[tuple] = []
    try:
        for fut in cf.as_completed(futures):
            try:
                results = fut.result()
            except cf.process.BrokenProcessPool:
                left.append(futures[fut])
                continue
            for d, why in results:
                on_result(d, why)
    except BaseException:  # an interrupt: end the workers now, not after their runs
        _end_workers(pool, pool_processes)
        raise
    pool.shutdown(wait=True)
    return left


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _end_workers(pool: Any, known: list) -> None:
    """Terminate a pool's worker processes and reap them (an interrupted sweep)."""
    procs = {id(p): p for p in [*known, *getattr(pool, "_processes", {}).values()]}
    for proc in procs.values():
        if proc.is_alive():
            proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs.values():
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
            proc.join()


def plan(todo: list[tuple[str, str, str]], engine: str, jobs: int) -> list[tuple]:
    """Work items: runs the engine can run together (its share_key) are grouped (split in
    ``jobs`` chunks or more, at most MAX_BATCH each); the others run one by one."""
    import tomllib

    from swarm import engines

    share_key = engines.get(engine).share_key
    groups: dict[str, list[tuple[str, str]]] = {}
    items: list[tuple] = []
    for text, out, _ in todo:
        key = share_key(config_mod.validate(tomllib.loads(text)))
        if key is None:
            items.append(("one", (text, out, engine)))
        else:
            groups.setdefault(key, []).append((text, out))
    for members in groups.values():
        size = min(MAX_BATCH, max(1, math.ceil(len(members) / jobs)))
        items += [("chunk", members[i:i + size]) for i in range(0, len(members), size)]
    return items


MAX_BATCH = 50


def run_one(args: tuple[str, str, str], keep: str = "all") -> dict:
    """Worker: run one config in its engine and return its summary; RunFailure if it failed.
    The engine's lines to its user are kept to the failure's one line, which the sweep shows
    with the run's point and seed."""
    cfg_text, out_dir, engine = args
    import tomllib

    from swarm import engines

    cfg = config_mod.validate(tomllib.loads(cfg_text))
    out = Path(out_dir)
    # a run interrupted mid-way left its partial files: it runs again from the start
    if out.exists():
        files.clear(out)
    outcome = engines.get(engine).run(cfg, out, engines.RunOptions(say=lambda line: None))
    if outcome.code == engines.FAILED:
        raise RunFailure(config_mod.clip(" ".join(str(outcome.failure).split()), 500))
    if outcome.code:  # interrupted: the sweep ends, with the signal's exit code
        signals.took(outcome.code)
        raise KeyboardInterrupt
    prune(out, keep)
    files.claim(out / "done").write_text("")
    return outcome.summary


def pending(sweep: Sweep, out: Path, engine: str) -> list[tuple[str, str, str]]:
    """(config text, run directory, engine) of every run not done yet in ``out``, which gets
    the sweep file's copy."""
    out.mkdir(parents=True, exist_ok=True)
    files.copy_in(sweep.path, out / "sweep.toml")
    todo = []
    for run in sweep.runs:
        d = out / "runs" / run.dirname
        cfg = resolve(sweep, run)
        if done(d) and check_same(d, cfg):  # (StaleRun: refused before any run starts)
            continue
        todo.append((config_mod.dumps(cfg), str(d), engine))
    return todo


def progress_columns(name: str, *extra: Any) -> list:
    """The sweep's progress bar: its name, the bar, runs done of all, ``extra``, times."""
    from rich.progress import (BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    return [TextColumn(f"sweep {name}"), BarColumn(), MofNCompleteColumn(), *extra,
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]


def execute(sweep: Sweep, out: Path, jobs: int | None = None, engine: str = "inprocess",
            progress: bool = True, keep: str = "all") -> tuple[int, int, int]:
    """Run every run not already done; returns (ran now, skipped as done, failed). Each
    failed run is named on stderr with its point and seed as it ends; the others go on."""
    todo = pending(sweep, out, engine)
    skipped = len(sweep.runs) - len(todo)
    jobs = jobs or os.cpu_count() or 1
    try:  # results.csv has the runs done, however the sweep ends (an interrupt too)
        return _execute(sweep, out, todo, skipped, jobs, engine, progress, keep)
    finally:
        write_results(sweep, out)


def _execute(sweep: Sweep, out: Path, todo: list, skipped: int, jobs: int, engine: str,
             progress: bool, keep: str) -> tuple[int, int, int]:
    import sys

    if not todo:
        return 0, skipped, 0
    from rich.progress import Progress

    runs = {run.dirname: run for run in sweep.runs}
    columns = progress_columns(sweep.name)
    items = plan(todo, engine, jobs)
    failed = 0
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("runs", total=len(todo))

        def on_result(d: str, why: str | None) -> None:
            nonlocal failed
            if why is not None:
                failed += 1
                run = runs[Path(d).name]
                print(f"error: run {run.dirname} failed (point {dict(run.point)}, seed "
                      f"{run.seed}): {why}", file=sys.stderr, flush=True)
            bar.advance(task, 1)

        run_items(items, jobs, keep, on_result)
    return len(todo) - failed, skipped, failed
