"""A sweep's results.csv: a row per run done, from its summary.json (swarm.apps.sweep)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarm import files
from swarm.apps.rundir import RunFileError, read_result

if TYPE_CHECKING:
    from swarm.apps.sweep import Run, Sweep


def row(sweep: Sweep, run: Run, summary: dict) -> dict[str, Any]:
    """One line of results.csv."""
    point = dict(run.point)
    out: dict[str, Any] = {k: point.get(k, "") for k in sweep.swept}
    out["seed"] = run.seed
    out["run"] = run.dirname
    out["verdict"] = summary.get("verdict")
    out["collided"] = summary.get("collided")  # True, False or empty: unknown (swarm.safety)
    min_d = summary.get("min_d", {})
    out["min_d"] = min(min_d.values()) if min_d else ""  # (blank: no tick judged)
    for k, v in min_d.items():
        out[f"min_d_{k}"] = v
    for k in ("min_pair_distance", "settling_time", "final_tracking_error", "peak_u"):
        out[k] = summary.get(k)
    sp = summary.get("set_points", {})
    out["edges_unstable"] = sum(1 for v in sp.values() if v == "unstable")
    out["edges_inside_r_between_ticks"] = len(summary.get("inside_r_between_ticks") or {})
    # blank where the record does not reach the run's end (no set points: Recorder.finish)
    out["converged"] = all(v == "desired" for v in sp.values()) if sp else ""
    for cls in ("sense", "command", "peer"):
        out[f"dropped_{cls}"] = sum(s.get("dropped", 0) for s in
                                    summary.get("links", {}).get(cls, {}).values())
    ctl = summary.get("controller", {})
    out["qp_infeasible"] = sum(c.get("qp_infeasible", 0) for c in ctl.values())
    out["qp_solves"] = sum(c.get("qp_solves", 0) for c in ctl.values())
    out["wall_time"] = summary.get("wall_time")
    return out


def write_results(sweep: Sweep, out: Path) -> Path:
    rows = []
    for run in sweep.runs:
        summary = _result(out / "runs" / run.dirname)  # (None: cut short, or damaged)
        # a failed run's partial record is no result
        if summary is not None and not summary.get("failure"):
            rows.append(row(sweep, run, summary))
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    path = files.claim(out / "results.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    return path


class StaleRun(RunFileError):
    """A run done in a sweep's or margin search's folder from another config than the one
    its point resolves to now (the base config, or a file it names, was edited since)."""


def check_same(d: Path, cfg: dict) -> bool:
    """Whether the run done in folder ``d`` can be reused: True if it ran ``cfg``, False if its
    config.toml does not read (a damaged run, to run again, as a damaged summary.json is);
    StaleRun if it ran another config. Run folders are named by their point and seed alone,
    so a run of an edited base would be taken for this one's (a barrier switched off in the
    base still read 'safe' from the runs already there)."""
    import tomllib

    from swarm import config as config_mod

    ours = tomllib.loads(config_mod.dumps(cfg))
    try:
        theirs = tomllib.loads((d / "config.toml").read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        theirs = None
    if theirs == ours:
        return True
    if not isinstance(theirs, dict):
        return False
    raise StaleRun(f"{config_mod.clip_path(d)}: not a run of this file as it resolves now "
                   f"({_first_difference(theirs, ours)}): the base config or a file it names "
                   f"changed since the run, or this swarm resolves the point otherwise; "
                   f"choose another --out")


def _first_difference(a: Any, b: Any, path: str = "") -> str:
    """The first key whose values differ, with both ('controller.barrier: 'none' there,
    'divergent_flow' now')."""
    from swarm import config as config_mod

    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k, _GONE) != b.get(k, _GONE):
                return _first_difference(a.get(k, _GONE), b.get(k, _GONE), f"{path}.{k}"
                                         if path else k)
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{path}[{i}]")

    def shown(v: Any) -> str:
        return "unset" if v is _GONE else config_mod.clip(repr(v), 60)
    return f"{path}: {shown(a)} there, {shown(b)} now"


_GONE = object()


def done(d: Path) -> bool:
    """Whether the run in folder ``d`` is done: its marker and a summary.json that reads (a
    damaged one makes it a run to do again)."""
    return _result(d) is not None


def _result(d: Path) -> dict[str, Any] | None:
    """The summary of the run in folder ``d`` if it is done, else None."""
    if not ((d / "done").exists() and (d / "summary.json").exists()):
        return None
    try:
        return read_result(d / "summary.json")
    except RunFileError:
        return None
