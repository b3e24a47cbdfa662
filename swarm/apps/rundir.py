"""Reading a run directory back: ``trajectory.npz``, ``summary.json``, ``config.toml`` and the
journal ``frames.msgpack``, each checked against what a run writes (see
swarm/roles/recorder/recorder.py). Every command that reads a run goes through here (``swarm
plot``, ``swarm view``, ``swarm export``, the margin search's results): a file that is not what
a run leaves is a :class:`RunFileError` whose str() is one line naming the file and what is
wrong with it, e.g. ``runs/x/trajectory.npz: not a readable trajectory (truncated or not a
.npz file)``."""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarm import config as config_mod
from swarm.config import ConfigError, clip, clip_path
from swarm.roles.recorder.recorder import JOURNAL, read_journal
from swarm.safety import OUTCOMES

TRAJECTORY = "trajectory.npz"
SUMMARY = "summary.json"
CONFIG = "config.toml"
#: The arrays of trajectory.npz (README, "file in the run directory").
ARRAYS = ("t", "p", "v", "u", "d", "phi", "p_star", "parent", "r")


class RunFileError(ValueError):
    """A file of a run directory that cannot be read as what a run writes there."""


@dataclass
class RunDir:
    """What a run directory holds: its resolved config (None if not asked for), its
    trajectory arrays (ARRAYS; from trajectory.npz, or from the journal of a run cut short
    before it was written) and its summary ({} if there is none)."""

    path: Path
    config: dict | None
    arrays: dict[str, np.ndarray]
    summary: dict[str, Any]
    #: why the record is not the whole run ('' if it is): what every reader of it says
    incomplete: str = ""


def read_summary(path: Path) -> dict[str, Any]:
    """summary.json as a dict; RunFileError unless it is a JSON object."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
        summary = json.loads(text)
    except OSError as exc:
        raise RunFileError(f"{clip_path(path)}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise RunFileError(f"{clip_path(path)}: not valid JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as exc:
        raise RunFileError(f"{clip_path(path)}: not valid JSON ({exc})") from None
    except (ValueError, RecursionError) as exc:  # nesting, huge integers
        raise RunFileError(f"{clip_path(path)}: not valid JSON ({type(exc).__name__})") from None
    if not isinstance(summary, dict):
        raise RunFileError(f"{clip_path(path)}: expected a JSON object, got "
                           f"{type(summary).__name__}")
    return summary


def read_result(path: Path) -> dict[str, Any]:
    """summary.json as read_summary gives it, with the figures a sweep's results.csv takes
    of it as swarm writes them; RunFileError naming the first that is not (a damaged or
    hand-edited summary: its run is one to do again)."""
    summary = read_summary(path)

    def number(v: Any) -> bool:
        return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))

    def table(v: Any, ok: Any) -> bool:  # a table whose values are all ok
        return isinstance(v, dict) and all(ok(x) for x in v.values())

    def counts(*keys: str) -> Any:  # a table whose ``keys`` are numbers where present
        return lambda v: isinstance(v, dict) and all(number(v.get(k, 0)) for k in keys)

    checks = {"verdict": lambda v: v in OUTCOMES, "collided": lambda v: v in (True, False, None),
              "min_d": lambda v: table(v, lambda x: x is not None and number(x)),
              "set_points": lambda v: table(v, lambda x: isinstance(x, str)),
              "links": lambda v: table(v, lambda c: table(c, counts("dropped"))),
              "controller": lambda v: table(v, counts("qp_infeasible", "qp_solves")),
              **{k: number for k in ("min_pair_distance", "settling_time",
                                     "final_tracking_error", "peak_u", "wall_time")}}
    for key, ok in checks.items():
        if key in summary and not ok(summary[key]) or key == "verdict" and key not in summary:
            raise RunFileError(f"{clip_path(path)}: {key} is not what swarm writes")
    return summary


def read_config(path: Path) -> dict:
    """config.toml, validated as any config is; RunFileError naming the file otherwise."""
    try:
        return config_mod.load(path)
    except ConfigError as exc:
        text = str(exc)
        if not exc.path:  # read_toml's messages start with the file already
            raise RunFileError(text) from None
        raise RunFileError(f"{clip_path(path)}: not a run's config ({clip(text, 200)})") from None


def read_trajectory(path: Path) -> dict[str, np.ndarray]:
    """trajectory.npz's arrays (never unpickling anything), their shapes checked against
    each other: t (T,); p, v, u, p_star (T, N, 3) with N >= 2; d, phi (T, N-1); parent (N,),
    -1 then an earlier agent's index; r ()."""
    shown = clip_path(path)
    unreadable = RunFileError(f"{shown}: not a readable trajectory (truncated or not a .npz "
                              f"file)")
    arrays: dict[str, np.ndarray] = {}
    try:
        with open(path, "rb") as f:
            try:
                npz = np.load(f, allow_pickle=False)
            except ValueError:  # neither a zip nor an array: np.load took it for a pickle
                raise unreadable from None
            if not isinstance(npz, np.lib.npyio.NpzFile):  # a bare .npy array
                raise unreadable
            with npz:
                missing = [k for k in ARRAYS if k not in npz.files]
                if missing:
                    raise RunFileError(f"{shown}: missing arrays {', '.join(missing)} (a "
                                       f"run's trajectory has {', '.join(ARRAYS)})")
                for k in ARRAYS:
                    try:
                        arrays[k] = np.asarray(npz[k])
                    except ValueError as exc:
                        if "allow_pickle" not in str(exc):
                            raise
                        raise RunFileError(f"{shown}: {k}: expected numbers, got Python "
                                           f"objects (which are not read)") from None
    except RunFileError:
        raise
    except OSError as exc:
        if exc.strerror:
            raise RunFileError(f"{shown}: cannot read ({exc.strerror})") from None
        raise unreadable from None
    except (ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError,
            NotImplementedError, RuntimeError):
        # a truncated zip, a member torn or compressed otherwise
        raise unreadable from None
    for k, a in arrays.items():
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            raise RunFileError(f"{shown}: {k}: expected numbers, got an array of {a.dtype}")
    t, p = arrays["t"], arrays["p"]
    if t.ndim != 1:
        raise RunFileError(f"{shown}: t: expected shape (T,), got {t.shape}")
    steps = t.size
    if p.ndim != 3 or p.shape[0] != steps or p.shape[2] != 3 or p.shape[1] < 2:
        raise RunFileError(f"{shown}: p: expected shape ({steps}, N >= 2, 3), got {p.shape}")
    n = p.shape[1]
    expected = {"v": (steps, n, 3), "u": (steps, n, 3), "p_star": (steps, n, 3),
                "d": (steps, n - 1), "phi": (steps, n - 1), "parent": (n,), "r": ()}
    for k, shape in expected.items():
        if arrays[k].shape != shape:
            raise RunFileError(f"{shown}: {k}: expected shape {shape}, got {arrays[k].shape}")
    parent = arrays["parent"]
    if not np.all(np.isfinite(parent)) or np.any(parent != np.round(parent)) or \
            parent[0] != -1 or any(not 0 <= parent[i] < i for i in range(1, n)):
        raise RunFileError(f"{shown}: parent: expected -1 for the leader and an earlier "
                           f"agent's index for every follower, got "
                           f"{clip(str(parent.tolist()))}")
    arrays["parent"] = parent.astype(int)
    return arrays


def load(run_dir: Path, config: bool = True) -> RunDir:
    """A run directory, checked. ``config``: read (and need) its config.toml, the trajectory
    from the journal if trajectory.npz is not there (a run cut short before it was written),
    and check that the trajectory is of the config's agents."""
    run_dir = Path(run_dir)
    cfg = read_config(run_dir / CONFIG) if config else None
    npz, journal = run_dir / TRAJECTORY, run_dir / JOURNAL
    if npz.is_file():
        arrays = read_trajectory(npz)
    elif cfg is not None and journal.is_file():
        from swarm.scenario import Scenario

        try:
            arrays = read_journal(journal, Scenario.from_config(cfg), strict=True).arrays()
        except OSError as exc:
            raise RunFileError(f"{clip_path(journal)}: cannot read ({exc.strerror})") from None
        except ValueError as exc:
            raise RunFileError(str(exc)) from None
    else:
        raise RunFileError(f"{clip_path(run_dir)}: no {TRAJECTORY} in this run directory")
    if cfg is not None:
        _same_agents(npz, arrays, [-1] + [a["parent"] - 1 for a in cfg["agents"][1:]])
    if len(arrays["t"]) == 0:
        raise RunFileError(f"{clip_path(run_dir)}: the run recorded no tick; there is nothing "
                           f"to draw, replay or export")
    summary = read_summary(run_dir / SUMMARY) if (run_dir / SUMMARY).is_file() else {}
    planned = None
    if cfg is not None:
        from swarm.scenario import Scenario

        planned = Scenario.from_config(cfg).ticks
    return RunDir(run_dir, cfg, arrays, summary, incomplete(arrays, summary, planned))


def _same_agents(npz: Path, arrays: dict[str, np.ndarray], want: list[int]) -> None:
    """RunFileError unless the trajectory's agents and neighbours are ``want`` (config.toml's:
    -1 for the leader, each follower's neighbour's index)."""
    got = arrays["parent"].tolist()
    if got != want:
        what = (f"{len(got)} agents, config.toml {len(want)}" if len(got) != len(want)
                else f"parent {clip(str(got))}, config.toml's agents {clip(str(want))}")
        raise RunFileError(f"{clip_path(npz)}: not the trajectory of this run's config "
                           f"({what})")


def check_agents(run: RunDir) -> RunDir:
    """The run checked against config.toml where there is one, read as TOML only: a figure
    needs no more of it, and validating it would import a user's controller.law (a run whose
    law file is gone could no longer be drawn). Its trajectory must be of the config's
    agents; the run returned knows how many ticks the config planned (RunDir.incomplete).
    RunFileError."""
    from dataclasses import replace

    from swarm.scenario import tick_count

    path = run.path / CONFIG
    if not path.is_file():
        return run
    try:
        doc = config_mod.read_toml(path)
        agents = doc.get("agents")
        want = [-1] + [int(a.get("parent", i)) - 1 for i, a in enumerate(agents) if i]
    except (ConfigError, AttributeError, TypeError, ValueError):
        raise RunFileError(f"{clip_path(path)}: not a run's config (no [[agents]] with their "
                           f"parents)") from None
    _same_agents(run.path / TRAJECTORY, run.arrays, want)
    try:
        planned = tick_count(float(doc["run"]["duration"]), float(doc["run"]["dt"]))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError):
        return run  # (what it planned is not known: incomplete() says so)
    return replace(run, incomplete=incomplete(run.arrays, run.summary, planned))


def incomplete(arrays: dict[str, np.ndarray], summary: dict[str, Any], planned: int | None
               ) -> str:
    """Why a record may not be the whole run, as a sentence, or '' if it is: the run failed
    or was interrupted, or its journal lost frames (summary.json says so); or it has no
    summary.json (the run did not end, or this is no run's folder), with the ticks its
    config ``planned`` (None: no config), how many of them it holds."""
    rows = len(arrays["t"])
    whole = INCOMPLETE
    recorded = summary.get("ticks")
    if isinstance(recorded, int) and rows < recorded:  # cut since the run wrote its summary
        return (f"{whole}: {rows} of the {recorded} ticks the run recorded are here (its "
                f"trajectory or journal was cut since)")
    if summary:
        if not summary.get("failure") and summary.get("complete", True) is not False:
            return ""
        expected = summary.get("ticks_expected")
        held = f"{rows} of {expected} ticks recorded" if isinstance(expected, int) else \
            f"{rows} ticks recorded"
        lost = summary.get("frames_missing")
        lost = sum(v for v in lost.values() if isinstance(v, int)) \
            if isinstance(lost, dict) else 0
        failure = summary.get("failure")
        why = (f"the run failed ({clip(str(failure), 200)})" if failure
               else "the run was interrupted" if summary.get("interrupted")
               else f"{lost} frames lost on their way" if lost else "its checks are partial")
        return f"{whole}: {held}, {why}"
    if planned is not None:
        if rows < planned:
            return f"{whole}: {rows} of {planned} ticks recorded, and no {SUMMARY} (the run " \
                   f"did not end)"
        return ""  # every tick of its config is here
    return f"no {SUMMARY}: whether this is the whole run is not known ({rows} ticks recorded)"


#: How incomplete() begins where the record is known to be less than the run.
INCOMPLETE = "not the whole run"


def incomplete_warning(run: RunDir, holds: str) -> str:
    """The line a command that reads ``run`` says when its record may not be the whole run;
    ``holds``: what it makes of it, with its verb ('the figures hold')."""
    return (f"warning: {clip_path(run.path)}: {run.incomplete}. {holds[0].upper()}"
            f"{holds[1:]} only the ticks recorded")


class OverlayError(ValueError):
    """A run drawn or replayed over another that is not of the same formation."""


def overlay_problem(run_dir: Path, parent: np.ndarray, overlay: Path, other: np.ndarray
                    ) -> str:
    """Why the run in ``overlay`` (its agents' neighbours ``other``) cannot be drawn over the
    run in ``run_dir`` (``parent``), or '': colours and edge labels are per agent id, so both
    must be runs of the same formation, the same agents and neighbours."""
    if len(other) == len(parent) and np.array_equal(other, parent):
        return ""
    if len(other) != len(parent):
        what = f"has {len(other)} agents, the run {clip_path(run_dir)} has {len(parent)}"
    else:
        k = int(np.nonzero(other != parent)[0][0])
        what = (f"agent {k + 1} follows agent {other[k] + 1} there, agent {parent[k] + 1} in "
                f"the run {clip_path(run_dir)}")
    return (f"--overlay {clip_path(overlay)}: {what}; an overlay must be a run of the same "
            f"formation (the same agents and neighbours)")
