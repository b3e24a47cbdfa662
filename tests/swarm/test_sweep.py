"""Tests of swarm/apps/sweep.py, swarm/apps/report.py and the `swarm sweep` / `swarm report` commands.

* Parsing (in process, through sweep.load): the grid product, [[points]], [random], seeds,
  repeats, duration and [set], and [initial] random starts.
* Validation: every mistake is a ConfigError naming its key path, raised before anything runs,
  and through the CLI exits 2 with one line "error: ..." and no traceback.
* Running (the real CLI as a subprocess, tiny runs of configs/paper.toml): results.csv, the
  report, resuming after a run's directory is removed and after an interrupt (SIGINT to the
  process group), with no process left behind.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cli_checks import group_alive
from deadlines import deadline as scaled
from swarm.apps import sweep as sweep_mod
from swarm.config import ConfigError

pytestmark = pytest.mark.slow  # whole sweeps, some in subprocesses: not the fast tier

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
BASE = f'base = "{PAPER.as_posix()}"\n'
LAT, DROP = "links.sense.latency", "links.sense.dropout"


def write(tmp_path: Path, body: str, base: bool = True, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text((BASE if base else "") + body, encoding="utf-8")
    return path


def load(tmp_path: Path, body: str, **kw) -> sweep_mod.Sweep:
    return sweep_mod.load(write(tmp_path, body, **kw))


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout)


def assert_cli_error(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error:"), lines[0]
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


# ---- parsing ---------------------------------------------------------------------------------


def test_grid_is_the_full_product_times_repeats(tmp_path):
    sw = load(tmp_path, f"""repeats = 2
[grid]
"{LAT}" = [0.0, 0.01, 0.02]
"controller.barrier" = ["none", "divergent_flow"]
""")
    assert len(sw.runs) == 3 * 2 * 2
    assert sw.swept == sorted([LAT, "controller.barrier"])
    assert [r.index for r in sw.runs] == list(range(12))
    assert len({r.dirname for r in sw.runs}) == 12
    got = {(dict(r.point)[LAT], dict(r.point)["controller.barrier"], r.seed) for r in sw.runs}
    want = {(lat, b, s) for lat in (0.0, 0.01, 0.02) for b in ("none", "divergent_flow")
            for s in (1, 2)}  # paper.toml has run.seed = 1: seeds 1, 2
    assert got == want
    for run in sw.runs:
        cfg = sweep_mod.resolve(sw, run)
        assert cfg["links"]["sense"]["latency"] == dict(run.point)[LAT]
        assert cfg["controller"]["barrier"] == dict(run.point)["controller.barrier"]
        assert cfg["run"]["seed"] == run.seed


def test_explicit_points_added_to_the_grid(tmp_path):
    sw = load(tmp_path, f"""repeats = 3
[grid]
"{LAT}" = [0.0, 0.05]
[[points]]
"{DROP}" = 0.3
[[points]]
"{DROP}" = 0.1
"{LAT}" = 0.02
""")
    assert len(sw.runs) == (2 + 2) * 3
    assert sw.swept == sorted([LAT, DROP])
    points = [dict(r.point) for r in sw.runs[::3]]
    assert points == [{LAT: 0.0}, {LAT: 0.05}, {DROP: 0.3}, {DROP: 0.1, LAT: 0.02}]
    cfg = sweep_mod.resolve(sw, sw.runs[6])
    assert cfg["links"]["sense"]["dropout"] == 0.3
    assert cfg["links"]["sense"]["latency"] == 0.0  # the base's


def test_points_only(tmp_path):
    sw = load(tmp_path, f'[[points]]\n"{LAT}" = 0.01\n[[points]]\n"{LAT}" = 0.03\n')
    assert [(dict(r.point), r.seed) for r in sw.runs] == [({LAT: 0.01}, 1), ({LAT: 0.03}, 1)]


RANDOM = f"""[random]
samples = 9
"{LAT}" = [0.01, 0.08]
"{DROP}" = [0.1, 0.4]
"""


def test_random_samples_within_range_and_reproducible(tmp_path):
    sw = load(tmp_path, RANDOM)
    assert len(sw.runs) == 9
    assert sw.swept == sorted([LAT, DROP])
    pts = [dict(r.point) for r in sw.runs]
    for p in pts:
        assert 0.01 <= p[LAT] <= 0.08 and 0.1 <= p[DROP] <= 0.4
        assert isinstance(p[LAT], float)
    assert len({p[LAT] for p in pts}) == 9  # really random, not one value
    again = load(tmp_path, RANDOM, name="again.toml")
    assert [r.point for r in again.runs] == [r.point for r in sw.runs]
    assert [r.dirname for r in again.runs] == [r.dirname for r in sw.runs]
    other = load(tmp_path, "sample_seed = 3\n" + RANDOM, name="other.toml")
    assert [r.point for r in other.runs] != [r.point for r in sw.runs]


def test_random_degenerate_range(tmp_path):
    sw = load(tmp_path, f'[random]\nsamples = 3\n"{LAT}" = [0.02, 0.02]\n')
    assert [dict(r.point)[LAT] for r in sw.runs] == [0.02] * 3


def test_seeds_list(tmp_path):
    sw = load(tmp_path, f'seeds = [3, 7, 11]\n[grid]\n"{LAT}" = [0.0, 0.01]\n')
    assert [(dict(r.point)[LAT], r.seed) for r in sw.runs] == [
        (0.0, 3), (0.0, 7), (0.0, 11), (0.01, 3), (0.01, 7), (0.01, 11)]
    assert [sweep_mod.resolve(sw, r)["run"]["seed"] for r in sw.runs] == [3, 7, 11] * 2


def test_repeats_count_from_the_base_seed(tmp_path):
    sw = load(tmp_path, f'repeats = 4\n[grid]\n"{LAT}" = [0.0]\n')
    assert [r.seed for r in sw.runs] == [1, 2, 3, 4]
    # Same point, different seeds: different directories.
    assert len({r.dirname for r in sw.runs}) == 4


def test_duration_and_set_apply_to_every_run(tmp_path):
    sw = load(tmp_path, f"""duration = 0.5
repeats = 2
[set]
"controller.a_max" = 20.0
"controller.barrier" = "cbf_qp"
[grid]
"{LAT}" = [0.0, 0.01]
"{DROP}" = [0.0, 0.2]
""")
    assert len(sw.runs) == 8
    assert sw.swept == sorted([LAT, DROP])  # fixed keys are not swept
    for run in sw.runs:
        cfg = sweep_mod.resolve(sw, run)
        assert cfg["run"]["duration"] == 0.5
        assert cfg["controller"]["a_max"] == 20.0
        assert cfg["controller"]["barrier"] == "cbf_qp"
        assert cfg["links"]["sense"]["latency"] == dict(run.point)[LAT]
        assert cfg["links"]["sense"]["dropout"] == dict(run.point)[DROP]


INITIAL = """seeds = [{seeds}]
[initial]
position_spread = 1.5
velocity_spread = 0.5
min_gap = 0.5
"""


def starts(cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([a["p0"] for a in cfg["agents"]]),
            np.array([a["v0"] for a in cfg["agents"]]))


def test_a_spread_not_given_moves_nothing(tmp_path):
    """velocity_spread alone moved every start by up to 1 m (position_spread's default)."""
    sw = load(tmp_path, "[initial]\nvelocity_spread = 0.3\n")
    base = tomllib.loads(PAPER.read_text())
    p, v = starts(sweep_mod.resolve(sw, sw.runs[0]))
    assert np.array_equal(p, np.array([a["p0"] for a in base["agents"]]))
    assert not np.array_equal(v[1:], np.array([a["v0"] for a in base["agents"]])[1:])


def test_initial_random_starts(tmp_path):
    seeds = list(range(40))
    sw = load(tmp_path, INITIAL.format(seeds=", ".join(map(str, seeds))))
    assert len(sw.runs) == len(seeds)  # [initial] alone: one point
    base = tomllib.loads(PAPER.read_text())
    p_base = np.array([a["p0"] for a in base["agents"]])
    v_base = np.array([a["v0"] for a in base["agents"]])
    r = base["controller"]["r"]
    seen = set()
    for run in sw.runs:
        cfg = sweep_mod.resolve(sw, run)
        p, v = starts(cfg)
        np.testing.assert_array_equal(p[0], p_base[0])  # the leader stays
        np.testing.assert_array_equal(v[0], v_base[0])
        assert np.all(np.abs(p[1:] - p_base[1:]) <= 1.5)
        assert np.all(np.abs(v[1:] - v_base[1:]) <= 0.5)
        for i, a in enumerate(cfg["agents"][1:], start=1):
            d0 = np.linalg.norm(p[i] - p[a["parent"] - 1]) - r
            assert d0 >= 0.5, (run.seed, i, d0)
        seen.add(p.tobytes())
    assert len(seen) == len(seeds)  # every seed its own start
    # Reproducible: the same seed gives the same start.
    again = load(tmp_path, INITIAL.format(seeds="0, 5"), name="again.toml")
    for run in again.runs:
        np.testing.assert_array_equal(starts(sweep_mod.resolve(again, run))[0],
                                      starts(sweep_mod.resolve(sw, sw.runs[run.seed]))[0])


def test_initial_impossible_gap_is_an_error(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load(tmp_path, "[initial]\nposition_spread = 0.0\nmin_gap = 5.0\n")
    assert exc.value.path == "initial"
    assert "min_gap" in str(exc.value)


# ---- validation ------------------------------------------------------------------------------

GRID = f'[grid]\n"{LAT}" = [0.0]\n'
#: 8 keys of 10 values: 10^8 points
GRID_1E8 = "[grid]\n" + "".join(
    f'"agents[{i}].gains.{k}" = {[float(v) for v in range(1, 11)]}\n'
    for k, i in [(k, i) for k in ("kp", "kv", "ko") for i in (1, 2, 3)][:8])

ERRORS = {
    "unknown-top-level": (BASE + "bogus = 1\n" + GRID, "bogus", ["bogus", "unknown key"]),
    "empty-grid-list": (BASE + f'[grid]\n"{LAT}" = []\n', f"grid.'{LAT}'", ["non-empty"]),
    "grid-not-a-list": (BASE + f'[grid]\n"{LAT}" = 0.1\n', f"grid.'{LAT}'", ["list"]),
    "missing-base": (GRID, "base", ["missing"]),
    "no-points": (BASE + "repeats = 2\n", "grid", ["no points"]),
    "not-a-config-key": (BASE + '[grid]\n"links.sense.latencyy" = [0.0, 0.01]\n',
                         "links.sense.latencyy", ["unknown key", "in the sweep point",
                                                  "'links.sense.latencyy': 0.0"]),
    "bad-grid-value": (BASE + f'[grid]\n"{DROP}" = [0.0, 2.0]\n', DROP,
                       ["in the sweep point", f"'{DROP}': 2.0"]),
    "repeats-zero": (BASE + "repeats = 0\n" + GRID, "repeats", ["integer >= 1", "0"]),
    "repeats-float": (BASE + "repeats = 2.5\n" + GRID, "repeats", ["integer >= 1"]),
    "repeats-and-seeds": (BASE + "repeats = 2\nseeds = [1]\n" + GRID, "repeats",
                          ["either repeats or seeds"]),
    "set-not-a-table": (BASE + "set = 3\n", "set", ["expected a table"]),
    "seeds-and-a-seed-in-a-point": (BASE + "seeds = [1]\n" + '[[points]]\n"run.seed" = 3\n',
                                    "seeds", ["either seeds = [...] or a run.seed"]),
    "a-seed-that-is-no-integer": (BASE + '[grid]\n"run.seed" = ["x"]\n', "run.seed",
                                  ["expected an integer"]),
    "seeds-empty": (BASE + "seeds = []\n" + GRID, "seeds", ["non-empty list"]),
    "random-reversed": (BASE + f'[random]\nsamples = 3\n"{LAT}" = [0.1, 0.0]\n',
                        f"random.'{LAT}'", ["low <= high"]),
    "random-one-bound": (BASE + f'[random]\nsamples = 3\n"{LAT}" = [0.1]\n',
                         f"random.'{LAT}'", ["[low, high]"]),
    "random-text": (BASE + f'[random]\nsamples = 3\n"{LAT}" = ["a", "b"]\n',
                    f"random.'{LAT}'", ["[low, high]"]),
    "random-no-samples": (BASE + f'[random]\n"{LAT}" = [0.0, 0.1]\n', "random.samples",
                          ["integer >= 1"]),
    "random-no-keys": (BASE + "[random]\nsamples = 3\n", "random", ["dotted.key"]),
    "random-range-outside-valid": (BASE + f'[random]\nsamples = 5\n"{DROP}" = [0.5, 3.0]\n',
                                   DROP, ["in the sweep point"]),
    "initial-unknown": (BASE + "[initial]\nspread = 1.0\n", "initial.spread", ["unknown key"]),
    "bad-duration": (BASE + "duration = -1.0\n" + GRID, "run.duration", ["in the sweep point"]),
    "bad-set": (BASE + '[set]\n"controller.a_max" = -2.0\n' + GRID, "controller.a_max", []),
    "set-not-a-table": (BASE + 'set = 3\n' + GRID, "set", ["table"]),
    # an OverflowError in the receive window's arithmetic, and numpy's, once
    "latency-past-its-bound": (BASE + f'[grid]\n"{LAT}" = [1e308]\n', LAT,
                               ["expected a number >= 0 and <= 3600, got 1e+308",
                                "in the sweep point"]),
    "initial-spread-past-its-bound": (BASE + "[initial]\nposition_spread = 1e308\n",
                                      "initial.position_spread",
                                      ["expected a number >= 0 and <= 1e+06, got 1e+308"]),
    "initial-spread-text": (BASE + '[initial]\nvelocity_spread = "wide"\n',
                            "initial.velocity_spread", ["expected a number >= 0", "'wide'"]),
    "random-range-overflows": (BASE + f'[random]\nsamples = 2\n"{LAT}" = [-1e308, 1e308]\n',
                               f"random.'{LAT}'", ["less than the largest float apart"]),
    "random-infinite": (BASE + f'[random]\nsamples = 2\n"{LAT}" = [0.0, inf]\n',
                        f"random.'{LAT}'", ["two finite numbers", "inf"]),
    "sample-seed-negative": (BASE + f'sample_seed = -1\n[random]\nsamples = 2\n"{LAT}" = [0, 1]\n',
                             "sample_seed", ["expected an integer >= 0", "got -1"]),
    # refused before a point is made: each was a MemoryError after minutes
    "repeats-a-billion": (BASE + "repeats = 1000000000\n" + GRID, "",
                          ["s.toml: expected at most 100000 runs (--max-runs), got 1000000000 "
                           "(1 point x 1000000000 seeds)"]),
    "random-samples-1e8": (BASE + f'[random]\nsamples = 100000000\n"{LAT}" = [0.0, 0.1]\n',
                           "", ["got 100000000 (100000000 points x 1 seed)"]),
    "grid-of-1e8": (BASE + "seeds = [1, 2]\n" + GRID_1E8, "",
                    ["got 200000000 (100000000 points x 2 seeds)"]),
}


@pytest.mark.parametrize("name", list(ERRORS))
def test_validation_error(tmp_path, name):
    body, path, fragments = ERRORS[name]
    with pytest.raises(ConfigError) as exc:
        sweep_mod.load(write(tmp_path, body, base=False))
    assert exc.value.path == path, str(exc.value)
    assert str(exc.value).startswith(path), str(exc.value)
    for f in fragments:
        assert f in str(exc.value), (f, str(exc.value))


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "sweeps").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_shipped_sweeps_load(path):
    """Every file in configs/sweeps/ loads: a sweep, or a latency-margin search (swarm margin)."""
    if "controllers" in tomllib.loads(path.read_text()):
        from swarm.apps import margin

        assert margin.load(path).controllers
        return
    sw = sweep_mod.load(path)
    assert sw.runs
    assert len({r.dirname for r in sw.runs}) == len(sw.runs)


def test_max_runs_is_the_limit(tmp_path):
    path = write(tmp_path, f'repeats = 3\n[grid]\n"{LAT}" = [0.0, 0.01]\n')
    assert len(sweep_mod.load(path, max_runs=6).runs) == 6
    with pytest.raises(ConfigError, match=r"expected at most 5 runs \(--max-runs\), got 6 "
                                          r"\(2 points x 3 seeds\)$"):
        sweep_mod.load(path, max_runs=5)


def test_initial_starts_of_a_base_that_is_no_config_are_its_errors(tmp_path):
    """[initial] drew around the base's p0 and r before validate() read them: a TypeError."""
    base = tmp_path / "base.toml"
    base.write_text(PAPER.read_text().replace("r = 0.3", 'r = "wide"'))
    with pytest.raises(ConfigError) as exc:
        sweep_mod.load(write(tmp_path, f'base = "{base}"\n[initial]\n', base=False))
    assert exc.value.path == "controller.r", str(exc.value)


def test_files_with_a_byte_order_mark_load(tmp_path):
    bom = b"\xef\xbb\xbf"
    (tmp_path / "base.toml").write_bytes(bom + PAPER.read_bytes())
    (tmp_path / "s.toml").write_bytes(bom + f'base = "base.toml"\n{GRID}'.encode())
    assert len(sweep_mod.load(tmp_path / "s.toml").runs) == 1


def test_missing_base_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        sweep_mod.load(write(tmp_path, 'base = "nowhere.toml"\n' + GRID, base=False))


def test_base_relative_to_the_sweep_file(tmp_path):
    (tmp_path / "configs").mkdir()
    shutil.copy(PAPER, tmp_path / "configs" / "p.toml")
    (tmp_path / "sweeps").mkdir()
    sw = sweep_mod.load(write(tmp_path / "sweeps", 'base = "../configs/p.toml"\n' + GRID,
                              base=False))
    assert len(sw.runs) == 1


def test_point_error_names_the_key_once(tmp_path):
    body = '[grid]\n"links.sense.latencyy" = [0.0]\n'
    with pytest.raises(ConfigError) as exc:
        load(tmp_path, body)
    assert str(exc.value).count("links.sense.latencyy:") == 1, str(exc.value)


def test_random_samples_boolean_is_an_error(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load(tmp_path, f'[random]\nsamples = true\n"{LAT}" = [0.0, 0.1]\n')
    assert exc.value.path == "random.samples"


CLI_ERRORS = ["unknown-top-level", "empty-grid-list", "missing-base", "not-a-config-key",
              "repeats-zero", "random-reversed"]


@pytest.mark.parametrize("name", CLI_ERRORS)
def test_cli_sweep_error(tmp_path, name):
    body, path, fragments = ERRORS[name]
    sweep_file = write(tmp_path, body, base=False)
    out = tmp_path / "out"
    line = assert_cli_error(cli("sweep", sweep_file, "--out", out, "--jobs", "1"),
                            path, *fragments)
    assert line.startswith(f"error: {sweep_file}: {path}"), line
    assert not out.exists()  # failed before anything ran or was written


def test_cli_sweep_too_many_runs(tmp_path):
    """One line naming the count and the limit, before anything is made or written."""
    sweep_file = write(tmp_path, "repeats = 1000000000\n" + GRID)
    out = tmp_path / "out"
    assert_cli_error(cli("sweep", sweep_file, "--out", out),
                     f"error: {sweep_file}: expected at most 100000 runs (--max-runs), got "
                     f"1000000000 (1 point x 1000000000 seeds)")
    assert_cli_error(cli("sweep", write(tmp_path, "repeats = 3\n" + GRID), "--out", out,
                         "--max-runs", "2"), "expected at most 2 runs", "got 3")
    assert_cli_error(cli("sweep", sweep_file, "--out", out, "--max-runs", "0"),
                     "--max-runs 0: expected an integer >= 1")
    assert not out.exists()


def test_cli_sweep_bad_jobs(tmp_path):
    sweep_file = write(tmp_path, "duration = 0.05\n" + GRID)
    assert_cli_error(cli("sweep", sweep_file, "--out", tmp_path / "out", "--jobs", "0"),
                     "--jobs")
    assert not (tmp_path / "out" / "runs").exists()


def test_cli_sweep_file_missing(tmp_path):
    assert_cli_error(cli("sweep", tmp_path / "none.toml", "--out", tmp_path / "out"),
                     "no such file")


def test_cli_report_without_results(tmp_path):
    assert_cli_error(cli("report", tmp_path), "results.csv")
    assert_cli_error(cli("report", tmp_path / "missing"), "results.csv")


def test_cli_report_with_empty_results(tmp_path):
    (tmp_path / "results.csv").write_text("")
    (tmp_path / "sweep.toml").write_text(BASE + GRID)
    assert_cli_error(cli("report", tmp_path), "no results")
    assert not (tmp_path / "report.md").exists()


# ---- running, results, report, resume --------------------------------------------------------

SMALL = f"""duration = 0.05
repeats = 1
[grid]
"{LAT}" = [0.0, 0.01]
"{DROP}" = [0.0, 0.2]
"""

COLUMNS = ["seed", "collided", "min_d", "min_d_2", "min_d_3", "min_d_4", "min_pair_distance",
           "settling_time", "final_tracking_error", "peak_u", "dropped_sense", "wall_time"]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 2 x 2 sweep of 0.05 s runs, through the CLI; returns (sweep file, out dir, process)."""
    tmp = tmp_path_factory.mktemp("sweep")
    sweep_file = write(tmp, SMALL)
    out = tmp / "out"
    proc = cli("sweep", sweep_file, "--out", out, "--jobs", "1")
    return sweep_file, out, proc


def run_dirs(out: Path) -> list[Path]:
    return sorted(p for p in (out / "runs").iterdir() if p.is_dir())


def read_rows(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_sweep_runs_everything(small):
    sweep_file, out, proc = small
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "4 runs done now, 0 already done" in proc.stdout
    sw = sweep_mod.load(sweep_file)
    dirs = run_dirs(out)
    assert [d.name for d in dirs] == [r.dirname for r in sw.runs]
    for d, run in zip(dirs, sw.runs):
        for f in ("done", "summary.json", "config.toml", "trajectory.npz"):
            assert (d / f).is_file(), (d, f)
        cfg = tomllib.loads((d / "config.toml").read_text())
        assert cfg["run"]["duration"] == 0.05
        assert cfg["links"]["sense"]["latency"] == dict(run.point)[LAT]
        assert cfg["links"]["sense"]["dropout"] == dict(run.point)[DROP]
    assert (out / "sweep.toml").read_text() == sweep_file.read_text()


def test_results_csv(small):
    sweep_file, out, _ = small
    rows = read_rows(out)
    assert len(rows) == 4
    header = list(rows[0])
    for col in [DROP, LAT] + COLUMNS:
        assert col in header, (col, header)
    sw = sweep_mod.load(sweep_file)
    points = {(float(r[LAT]), float(r[DROP])) for r in rows}
    assert points == {(lat, dr) for lat in (0.0, 0.01) for dr in (0.0, 0.2)}
    for row, run in zip(rows, sw.runs):
        assert row["run"] == run.dirname
        assert int(row["seed"]) == 1
        summary = json.loads((out / "runs" / run.dirname / "summary.json").read_text())
        assert float(row["min_d"]) == pytest.approx(min(summary["min_d"].values()))
        for k, v in summary["min_d"].items():
            assert float(row[f"min_d_{k}"]) == pytest.approx(v)
        assert row["collided"] == str(summary["collided"])
        assert float(row["peak_u"]) == pytest.approx(summary["peak_u"])
        dropped = sum(s.get("dropped", 0) for s in summary["links"]["sense"].values())
        assert int(row["dropped_sense"]) == dropped
        if float(row[DROP]) == 0.0:
            assert dropped == 0
        assert float(row["wall_time"]) > 0


def test_report(small, tmp_path):
    _, out, proc = small
    assert "report:" in proc.stdout  # the sweep wrote one at the end
    out = Path(shutil.copytree(out, tmp_path / "copy"))
    for f in ["report.md", "heatmap-collided.png", "heatmap-min_d.png", "min-d.png"]:
        (out / f).unlink()
    p = cli("report", out)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    assert str(out / "report.md") in p.stdout
    text = (out / "report.md").read_text()
    for png in ["heatmap-collided.png", "heatmap-min_d.png", "min-d.png"]:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
        assert f"({png})" in text
    assert "4 runs" in text
    assert LAT in text and DROP in text
    assert "| all | 4 |" in text


def test_batch_and_inprocess_engines_agree(small, tmp_path):
    """The default engine (batch) claims the in-process engine's results bit for bit."""
    sweep_file, out, _ = small
    other = tmp_path / "inprocess"
    p = cli("sweep", sweep_file, "--out", other, "--jobs", "1", "--engine", "inprocess",
            "--no-report")
    assert p.returncode == 0, p.stderr
    assert "4 runs done now, 0 already done" in p.stdout
    rows_b, rows_i = read_rows(out), read_rows(other)
    assert [r["run"] for r in rows_b] == [r["run"] for r in rows_i]
    for rb, ri in zip(rows_b, rows_i):
        rb.pop("wall_time"), ri.pop("wall_time")
        assert rb == ri
    for d in run_dirs(out):
        with np.load(d / "trajectory.npz") as zb, \
                np.load(other / "runs" / d.name / "trajectory.npz") as zi:
            assert sorted(zb.files) == sorted(zi.files)
            for k in zb.files:
                np.testing.assert_array_equal(zb[k], zi[k], err_msg=f"{d.name}: {k}")


def tree_mtimes(out: Path, names: list[str]) -> dict[str, int]:
    return {n: (out / "runs" / n / "summary.json").stat().st_mtime_ns for n in names}


@pytest.mark.parametrize("remove", ["dir", "done", "summary.json", "damaged summary.json"])
def test_resume_reruns_only_the_missing_run(small, tmp_path, remove):
    """... and a run whose summary.json does not read (it was a JSONDecodeError traceback)."""
    sweep_file, out, _ = small
    out = Path(shutil.copytree(out, tmp_path / "copy"))
    names = [d.name for d in run_dirs(out)]
    victim, others = names[2], names[:2] + names[3:]
    before = tree_mtimes(out, others)
    if remove == "dir":
        shutil.rmtree(out / "runs" / victim)
    elif remove == "damaged summary.json":
        (out / "runs" / victim / "summary.json").write_text('{"collided": tru')
    else:
        (out / "runs" / victim / remove).unlink()
    p = cli("sweep", sweep_file, "--out", out, "--jobs", "1", "--no-report")
    assert p.returncode == 0, p.stderr
    assert "1 runs done now, 3 already done" in p.stdout
    assert tree_mtimes(out, others) == before
    assert (out / "runs" / victim / "done").is_file()
    assert (out / "runs" / victim / "summary.json").is_file()
    assert [r["run"] for r in read_rows(out)] == names
    if remove == "dir":
        p = cli("sweep", sweep_file, "--out", out, "--jobs", "1", "--no-report")
        assert p.returncode == 0, p.stderr
        assert "0 runs done now, 4 already done" in p.stdout
        assert tree_mtimes(out, names)[others[0]] == before[others[0]]


# ---- interrupt and resume --------------------------------------------------------------------

LONG = f"""duration = 1.0
repeats = 2
[grid]
"{LAT}" = [0.0, 0.01]
"{DROP}" = [0.0, 0.2]
"""


def done_runs(out: Path) -> dict[str, int]:
    if not (out / "runs").exists():
        return {}
    return {d.name: (d / "summary.json").stat().st_mtime_ns for d in run_dirs(out)
            if (d / "done").is_file() and (d / "summary.json").is_file()}


def interrupt(tmp_path: Path, jobs: int, sig: int) -> tuple[Path, Path, int, str, dict]:
    """Start a sweep of 8 runs, signal its process group once a run is done; returns
    (sweep file, out dir, exit code, stderr, the runs done by then: name -> summary mtime)."""
    sweep_file = write(tmp_path, LONG)
    out = tmp_path / "out"
    # --engine inprocess: the runs finish one by one (the batch engine finishes a group at once).
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "sweep", str(sweep_file), "--out",
                             str(out), "--jobs", str(jobs), "--engine", "inprocess",
                             "--no-report"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    pgid = proc.pid
    try:
        deadline = time.monotonic() + scaled(60)
        while not done_runs(out):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no run finished within deadline(60)"
            time.sleep(0.01)
        os.killpg(pgid, sig)
        _, err = proc.communicate(timeout=scaled(30))
    finally:
        if proc.poll() is None:
            os.killpg(pgid, signal.SIGKILL)
            proc.wait()
    deadline = time.monotonic() + scaled(15)
    while (left := group_alive(pgid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not left, f"processes left after the interrupt: {left}"
    return sweep_file, out, proc.returncode, err, done_runs(out)


@pytest.mark.parametrize("jobs, sig", [(1, signal.SIGINT), (2, signal.SIGINT),
                                       (1, signal.SIGTERM)], ids=["j1-INT", "j2-INT", "j1-TERM"])
def test_interrupted_sweep_resumes(tmp_path, jobs, sig):
    sweep_file, out, code, err, done = interrupt(tmp_path, jobs, sig)
    assert "Traceback" not in err, err
    assert code == (130 if sig == signal.SIGINT else -signal.SIGTERM) or code == 143, (code, err)
    assert 1 <= len(done) < 8, "the interrupt came after the sweep had finished"
    # results.csv has the runs done before the interrupt (it had none: the sweep never wrote it)
    assert sorted(r["run"] for r in read_rows(out)) == sorted(done)
    p = cli("sweep", sweep_file, "--out", out, "--jobs", "1", "--engine", "inprocess",
            "--no-report")
    assert p.returncode == 0, p.stderr
    assert f"{8 - len(done)} runs done now, {len(done)} already done" in p.stdout
    after = done_runs(out)
    assert len(after) == 8
    assert {k: after[k] for k in done} == done  # not run again
    assert len(read_rows(out)) == 8


def test_interrupted_sweep_says_so(tmp_path):
    _, _, code, err, _ = interrupt(tmp_path, 1, signal.SIGINT)
    assert code == 130
    assert "error: interrupted" in err, repr(err)


def proc_status(pid: int, field: str) -> str:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return line.split(":", 1)[1].strip()
    raise KeyError(field)


def test_pool_workers_leave_ctrl_c_to_the_parent(tmp_path):
    """With --jobs >= 2, Ctrl-C (sent to the whole process group) must be the parent's alone:
    a worker that took the KeyboardInterrupt printed a traceback, and one killed while holding a
    pool queue lock deadlocked Pool.terminate() (seen before the fix, about 1 in 20 tries)."""
    sweep_file = write(tmp_path, LONG)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "sweep", str(sweep_file), "--out",
                             str(out), "--jobs", "2", "--engine", "inprocess", "--no-report"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + scaled(60)
        while not ((out / "runs").exists() and any((out / "runs").iterdir())):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.01)
        workers = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                if int(proc_status(int(entry.name), "PPid")) != proc.pid:
                    continue
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                ignored = int(proc_status(int(entry.name), "SigIgn"), 16)
            except (OSError, KeyError, ValueError):
                continue
            if "spawn_main" in cmd:
                workers.append((entry.name, bool(ignored & (1 << (signal.SIGINT - 1)))))
        _, err = proc.communicate(timeout=scaled(60))  # let it finish: no interrupt, no race
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    assert workers, "no pool worker found"
    assert all(ign for _, ign in workers), workers


# ---- failed runs -----------------------------------------------------------------------------

FAILING_LAWS = """
import os, sys
def exits(x):
    if x.tick >= 20:
        sys.exit(0)
    return [0.0, 0.0, 0.0]
def ends(x):
    if x.tick >= 20:
        os._exit(0)
    return [0.0, 0.0, 0.0]
def fine(x):
    return [0.0, 0.0, 0.0]
"""


@pytest.mark.parametrize("jobs, engine", [(1, "inprocess"), (2, "inprocess"), (2, "batch")])
def test_failing_laws_are_named_the_others_done_and_the_sweep_exits_4(tmp_path, jobs, engine):
    """A law that calls sys.exit(0) or os._exit(0) (which used to end a --jobs 1 sweep with
    exit 0 after 0 runs, and to hang a --jobs 2 one) fails its runs: each is named once with
    its point and seed (the batch engine's reference said it a second time), the others are
    done, results.csv has them alone, and the exit is 4."""
    laws = tmp_path / "laws.py"
    laws.write_text(FAILING_LAWS)
    specs = [f"{laws}:exits", f"{laws}:ends", f"{laws}:fine"]
    sweep_file = write(tmp_path, f'duration = 0.05\nrepeats = 2\n[grid]\n"controller.law" = '
                                 f'{json.dumps(specs)}\n')
    out = tmp_path / "out"
    p = cli("sweep", sweep_file, "--out", out, "--jobs", jobs, "--engine", engine,
            "--no-report", timeout=300)
    assert p.returncode == 4, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    assert "2 runs done now, 0 already done, 4 failed" in p.stdout
    named = [line for line in p.stderr.splitlines() if line.startswith("error: run ")]
    assert len(named) == 4, p.stderr
    assert len([line for line in p.stderr.splitlines() if line.startswith("error: ")]) == 5
    for seed in (1, 2):
        assert any(f"seed {seed}): agent 2's law ({laws}:exits) called sys.exit(0) at tick 20"
                   in line for line in named), named
        assert any(f"seed {seed}): agent 2's law ({laws}:ends) ended its process at tick 20: "
                   f"exited with code 0" in line for line in named), named
    assert p.stderr.splitlines()[-1].startswith("error: 4 of 6 runs failed")
    rows = read_rows(out)
    assert sorted(r["controller.law"] for r in rows) == [specs[2]] * 2
    for d in run_dirs(out):
        s = json.loads((d / "summary.json").read_text())
        if s.get("failure"):  # what the failed run recorded is kept, and it is run again
            assert s["ticks"] == 20 and not (d / "done").exists()
            assert len(np.load(d / "trajectory.npz")["t"]) == 20


def test_a_failed_processes_run_is_not_done(tmp_path):
    """Under --engine processes a run whose swarm up exits 4 (a law that raised) is a failed
    run named with its cause, not a done one (its partial summary.json was taken as done)."""
    laws = tmp_path / "laws.py"
    laws.write_text("def bad(x):\n    if x.tick >= 20:\n        1 / 0\n    return [0.0, 0.0, 0.0]\n"
                    "def fine(x):\n    return [0.0, 0.0, 0.0]\n")
    specs = [f"{laws}:bad", f"{laws}:fine"]
    sweep_file = write(tmp_path, f'duration = 0.05\n[grid]\n"controller.law" = '
                                 f'{json.dumps(specs)}\n')
    out = tmp_path / "out"
    p = cli("sweep", sweep_file, "--out", out, "--jobs", 1, "--engine", "processes",
            "--no-report", timeout=300)
    assert p.returncode == 4, (p.returncode, p.stdout, p.stderr)
    # (the stderr too: why a run failed is said there)
    assert "1 runs done now, 0 already done, 1 failed" in p.stdout, (p.stdout, p.stderr)
    named = [line for line in p.stderr.splitlines() if line.startswith("error: run ")]
    assert len(named) == 1, p.stderr
    cause = named[0].partition("seed 1): ")[2]  # any follower may be the first to report
    assert cause in [f"agent {i}'s law ({laws}:bad) raised ZeroDivisionError at tick 20: "
                     f"division by zero" for i in (2, 3, 4)], named
    assert [r["controller.law"] for r in read_rows(out)] == [specs[1]]


def dies_on_b(item: tuple, keep: str) -> list:
    """A work function for run_items whose worker dies on item 'b' (module level: the pool's
    workers import it)."""
    if item[1][1] == "b":
        os._exit(1)
    return [(item[1][1], None)]


def test_a_dying_worker_does_not_hang_the_pool_and_is_named():
    """A worker process that dies breaks the pool: the items not done run again one at a
    time, the one that kills its worker is named failed, the others are done."""
    got: dict[str, str | None] = {}
    items = [("one", ("", name, "inprocess")) for name in ("a", "b", "c", "d")]
    sweep_mod.run_items(items, 2, on_result=lambda d, why: got.__setitem__(d, why),
                        work=dies_on_b)
    assert sorted(got) == ["a", "b", "c", "d"]
    assert got["b"] is not None and "worker process died" in got["b"]
    assert [got[k] for k in "acd"] == [None, None, None]


def test_a_grid_over_run_seed_runs_those_seeds(tmp_path) -> None:
    """Each run's seed is set after its point's keys: a point's run.seed is where its repeats
    start (the repeats' seeds replaced it, and a grid over it ran one seed again and again)."""
    sw = sweep_mod.load(write(tmp_path, 'repeats = 2\n[grid]\n"run.seed" = [10, 20]\n'))
    assert [r.seed for r in sw.runs] == [10, 11, 20, 21]
    assert [sweep_mod.resolve(sw, r)["run"]["seed"] for r in sw.runs] == [10, 11, 20, 21]


@pytest.mark.parametrize("kind, name", [("sweep", "sweep.toml"),
                                        ("margin search", "margin.toml")])
def test_a_folder_of_another_file_is_not_resumed(tmp_path, kind, name) -> None:
    """Runs are named by their points alone: another file's runs in --out would be taken for
    this one's (a margin search of 1 s runs read 2.5 s ones). The same file, even reformatted,
    resumes; another one is refused, one line."""
    import typer

    from swarm import files
    from swarm.apps.outdir import prepare_out, release_locks

    out = tmp_path / "out"
    first = write(tmp_path, 'duration = 2.5\n[grid]\n"links.sense.latency" = [0.0]\n',
                  name="a.toml")
    prepare_out(out, None, config=first, kind=kind)
    files.copy_in(first, out / name)
    release_locks()  # (as at the end of that command)
    same = write(tmp_path, 'duration   =   2.5   # the same\n[grid]\n"links.sense.latency" '
                           '= [0.0]\n', name="b.toml")
    prepare_out(out, None, config=same, kind=kind)
    release_locks()
    other = write(tmp_path, 'duration = 1.0\n[grid]\n"links.sense.latency" = [0.0]\n',
                  name="c.toml")
    try:
        with pytest.raises(typer.Exit) as exit_:
            prepare_out(out, None, config=other, kind=kind)
    finally:
        release_locks()
    assert exit_.value.exit_code == 2


@pytest.mark.parametrize("damage", [{"min_d": "oops"}, {"collided": "no"}, {"verdict": None},
                                    {"peak_u": "big"}, {"links": {"sense": {"2": 3}}}])
def test_a_run_whose_summary_is_not_what_swarm_writes_is_run_again(tmp_path, damage) -> None:
    """Resuming a sweep reads each done run's summary.json into results.csv: a figure there
    that is not what swarm writes (a damaged or hand-edited file) made a traceback, or went
    into results.csv as it was. Such a run is one to do again."""
    sweep_file = write(tmp_path, 'duration = 0.02\n[grid]\n"links.sense.latency" = [0.0, 0.01]\n')
    out = tmp_path / "out"
    first = cli("sweep", sweep_file, "--out", out, "--engine", "inprocess", "--no-report")
    assert first.returncode == 0, first.stderr
    [d, _] = run_dirs(out)
    summary = json.loads((d / "summary.json").read_text())
    (d / "summary.json").write_text(json.dumps({**summary, **damage}))
    again = cli("sweep", sweep_file, "--out", out, "--engine", "inprocess", "--no-report")
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr
    assert "1 runs done now, 1 already done" in again.stdout, again.stdout
    assert json.loads((d / "summary.json").read_text())["min_d"] == summary["min_d"]
    assert len(read_rows(out)) == 2


def test_a_resume_after_the_base_config_changed_is_refused(tmp_path) -> None:
    """Run folders are named by point and seed: after the barrier was switched off in the
    base, a resume read 'safe' from the runs already there, where a fresh --out collided."""
    from cli_checks import one_line

    base = tmp_path / "base.toml"
    base.write_text(PAPER.read_text())
    sweep_file = write(tmp_path, 'base = "base.toml"\nduration = 0.02\n[grid]\n'
                       '"links.sense.latency" = [0.0, 0.01]\n', base=False)
    out = tmp_path / "out"
    first = cli("sweep", sweep_file, "--out", out, "--engine", "inprocess", "--no-report")
    assert first.returncode == 0, first.stderr
    rows = (out / "results.csv").read_text()
    base.write_text(PAPER.read_text().replace('barrier = "divergent_flow"', 'barrier = "none"'))
    assert 'barrier = "none"' in base.read_text()
    [d, _] = run_dirs(out)
    line = one_line(cli("sweep", sweep_file, "--out", out, "--engine", "inprocess",
                        "--no-report"), 2)
    assert line == (f"error: {d}: not a run of this file as it resolves now "
                    f"(controller.barrier: 'divergent_flow' there, 'none' now): the base "
                    f"config or a file it names changed since the run, or this swarm "
                    f"resolves the point otherwise; choose another --out")
    (d / "config.toml").write_text("garbage [")  # damaged: run again, as a damaged summary
    assert sweep_mod.check_same(d, sweep_mod.resolve(sweep_mod.load(sweep_file),
                                                     sweep_mod.load(sweep_file).runs[0])) \
        is False
    assert (out / "results.csv").read_text() == rows  # nothing recorded is lost
    base.write_text(PAPER.read_text())  # as it was: the runs there are this file's again,
    again = cli("sweep", sweep_file, "--out", out, "--engine", "inprocess", "--no-report")
    assert again.returncode == 0 and "1 runs done now, 1 already done" in again.stdout  # but
    assert (d / "config.toml").read_text() != "garbage ["  # the damaged one, run again
