"""swarm report on results.csv files written here: a sweep of [grid] and [[points]] together
(keys blank where a point does not set them) names every group and draws what fits; a full
grid gets its heatmaps."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from swarm.apps.report import report

FIELDS = ["run", "seed", "collided", "min_d", "converged", "settling_time", "qp_infeasible"]


def _sweep(out: Path, toml: str, points: list[dict], seeds: int = 2) -> Path:
    out.mkdir(parents=True)
    (out / "sweep.toml").write_text(toml)
    keys = sorted({k for p in points for k in p})
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS + keys)
        w.writeheader()
        for j, p in enumerate(points):
            for seed in range(seeds):
                d = 0.1 - 0.05 * j + 0.01 * seed
                w.writerow({"run": f"r{j}-{seed}", "seed": seed, "collided": d <= 0,
                            "min_d": d, "converged": True, "settling_time": 3.0,
                            "qp_infeasible": 0, **{k: p.get(k, "") for k in keys}})
    return out


MIXED = """base = "../paper.toml"
[grid]
"controller.flow_source" = ["velocity", "range"]
"sensing.position_noise" = [0.0, 0.01]
[[points]]
"controller.predict" = "none"
"links.sense.latency" = 0.033
[[points]]
"controller.predict" = "constant_velocity"
"links.sense.latency" = 0.033
"""


def test_grid_and_points_together_name_every_group_and_draw_what_fits(tmp_path: Path) -> None:
    points = [{"controller.flow_source": f, "sensing.position_noise": n}
              for f in ("velocity", "range") for n in (0.0, 0.01)]
    points += [{"controller.predict": p, "links.sense.latency": 0.033}
               for p in ("none", "constant_velocity")]
    out = _sweep(tmp_path / "mixed", MIXED, points)
    said: list[str] = []
    text = report(out, say=said.append).read_text()
    assert said and said[0].startswith("report: no heatmap: links.sense.latency and "
                                       "sensing.position_noise never vary together")
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert not any(line.startswith("|  |") for line in rows), text  # no blank label
    for name in ("flow_source=range", "flow_source=velocity", "predict=none",
                 "predict=constant_velocity", "flow_source=range, position_noise=0.01",
                 "predict=none, latency=0.033"):
        assert f"| {name} | 2 |" in text or f"| {name} | 4 |" in text, name
    assert "(min-d-points.png)" in text and (out / "min-d-points.png").stat().st_size > 5000
    assert "(min-d.png)" in text and not (out / "heatmap-min_d.png").exists()
    assert "No heatmap:" in text


@pytest.mark.slow
def test_a_full_grid_gets_heatmaps_and_one_text_key_keeps_its_name(tmp_path: Path) -> None:
    toml = """base = "../paper.toml"
[grid]
"links.sense.latency" = [0.0, 0.05]
"links.sense.dropout" = [0.0, 0.3]
"controller.barrier" = ["divergent_flow", "none"]
"""
    points = [{"links.sense.latency": lat, "links.sense.dropout": dr, "controller.barrier": b}
              for lat in (0.0, 0.05) for dr in (0.0, 0.3) for b in ("divergent_flow", "none")]
    out = _sweep(tmp_path / "grid", toml, points, seeds=1)
    said: list[str] = []
    text = report(out, say=said.append).read_text()
    assert said == []
    assert "| controller.barrier | runs |" in text and "| none | 4 |" in text
    for png in ("heatmap-collided.png", "heatmap-min_d.png", "min-d.png"):
        assert f"({png})" in text and (out / png).exists()
    assert "min-d-points.png" not in text


def test_initial_conditions_only_draw_the_spread_of_min_d(tmp_path: Path) -> None:
    out = _sweep(tmp_path / "mc", 'base = "../paper.toml"\nrepeats = 5\n[initial]\n'
                 'position_spread = 1.0\n', [{}], seeds=5)
    said: list[str] = []
    text = report(out, say=said.append).read_text()
    assert "| all | 5 |" in text and "(min-d-points.png)" in text
    assert said == ["report: no heatmap: it needs two numeric swept keys, and the sweep has "
                    "none"]


def test_a_results_table_that_is_none_is_one_line(tmp_path: Path) -> None:
    """Binary garbage was 'error: 'utf-8' codec can't decode ...' without the file's name,
    a table of other columns a KeyError traceback."""
    from cli_checks import one_line, run_main

    out = _sweep(tmp_path / "s", MIXED, [{"controller.predict": "none"}])
    csv_path = out / "results.csv"
    csv_path.write_bytes(b"\xff\xfe\x00" * 100)
    assert one_line(run_main(["report", str(out)]), 2) == (
        f"error: {csv_path}: not a results table of swarm sweep (not UTF-8 text)")
    csv_path.write_text("a,b\n1,2\n")
    assert one_line(run_main(["report", str(out)]), 2) == (
        f"error: {csv_path}: not a results table of swarm sweep (no column collided, min_d, "
        f"converged, settling_time)")
    assert not (out / "report.md").exists()


def test_a_damaged_row_is_named_and_nothing_is_drawn_from_it(tmp_path: Path) -> None:
    """A row cut short, a text cell in a numeric column, a verdict that is no verdict: the
    report used to draw what it could read of them without a word."""
    from cli_checks import one_line, run_main

    out = _sweep(tmp_path / "s", MIXED, [{"controller.predict": "none"}])
    csv_path = out / "results.csv"
    good = csv_path.read_text()
    lines = good.splitlines()
    for damaged, problem in (
            (lines[:2] + [lines[2][:3]], "row 3: 1 cell, the header has 8"),
            (lines + [lines[2] + ",1,2"], "row 4: 10 cells, the header has 8"),
            ([lines[0], lines[1].replace("0.1", "abc", 1), lines[2]],
             "row 2: min_d 'abc': expected a number or blank"),
            ([lines[0], lines[1], lines[2].replace("False", "maybe", 1)],
             "row 3: collided 'maybe': expected 'True' or 'False' or ''")):
        csv_path.write_text("\n".join(damaged) + "\n")
        assert one_line(run_main(["report", str(out)]), 2) == (
            f"error: {csv_path}, {problem} (a damaged table: swarm sweep with its file and "
            f"this --out writes it again from the runs)")
        assert not (out / "report.md").exists()
    csv_path.write_text(good)
    assert report(out).exists()


def test_random_samples_of_two_keys_draw_no_heatmap(tmp_path: Path) -> None:
    """[random] gives every run values of its own: the heatmap was 6 x 6 cells, 6 filled."""
    toml = """base = "../paper.toml"
[random]
samples = 6
"links.sense.latency" = [0.0, 0.05]
"links.sense.dropout" = [0.0, 0.3]
"""
    points = [{"links.sense.latency": 0.01 * k, "links.sense.dropout": 0.05 * k + 0.01}
              for k in range(6)]
    out = _sweep(tmp_path / "random", toml, points, seeds=1)
    said: list[str] = []
    text = report(out, say=said.append).read_text()
    assert not (out / "heatmap-min_d.png").exists() and "(min-d-points.png)" in text
    assert said and said[0].startswith("report: no heatmap: links.sense.latency and "
                                       "links.sense.dropout never vary together"), said


def test_runs_that_give_no_min_d_or_convergence_are_counted_apart(tmp_path: Path) -> None:
    """One run diverged at tick 0 (min_d nan) made the group's 'mean min d nan | worst min d
    nan'; a diverged run read as converged (its set points where it stopped)."""
    out = _sweep(tmp_path / "s", "base = \"../paper.toml\"\n[grid]\n\"run.seed\" = [1, 2, 3]\n",
                 [{}], seeds=3)
    rows = list(csv.DictReader(open(out / "results.csv")))
    rows[0].update(min_d="nan", converged="", settling_time="")  # as written before, and now
    rows[1].update(min_d="", converged="", settling_time="")
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    text = report(out).read_text()
    line = next(x for x in text.splitlines() if x.startswith("| all |"))
    assert "| 0.120 (1 of 3 runs) | 0.120 | 1/1 (1 of 3 runs) | 3.00 |" in line, line


@pytest.mark.slow
def test_a_diverged_run_gives_no_figure_of_its_end(tmp_path: Path) -> None:
    """settling_time 9.04 and every set point 'desired' were read from where a run that
    diverged stopped, and results.csv said converged."""
    from swarm import config
    from swarm.apps import results
    from swarm.engines import inprocess
    from swarm.roles.recorder.recorder import END_FIGURES

    law = tmp_path / "late.py"
    law.write_text("def law(x):\n    return [float('nan'), 0.0, 0.0] if x.tick >= 40 "
                   "else [0.0, 0.0, 0.0]\n")
    paper = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
    runs = {}
    for name, sets in (("whole", []), ("diverged", [f"controller.law={law}:law"])):
        (tmp_path / name).mkdir()
        runs[name] = inprocess.run(config.load(paper, ["run.duration=0.05", *sets]),
                                   tmp_path / name)
    assert runs["diverged"]["verdict"] == "diverged"
    assert not set(END_FIGURES) & set(runs["diverged"]) and set(END_FIGURES) <= set(
        runs["whole"])

    class Run:
        point, seed, dirname = {}, 1, "r"

    class Sweep:
        swept: list[str] = []

    assert results.row(Sweep(), Run(), runs["diverged"])["converged"] == ""
    assert results.row(Sweep(), Run(), runs["whole"])["converged"] in (True, False)
