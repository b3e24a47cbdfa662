"""swarm margin (swarm/apps/margin.py): the bracket logic, the file's checks, and one tiny
search end to end (slow)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from swarm.apps import margin
from swarm.apps.rundir import RunFileError
from swarm.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]
PAPER = (ROOT / "configs" / "paper.toml").as_posix()


def test_bisection_brackets_the_first_collision():
    s = margin.Search("c", 0.0, "sense", batched=False)
    truth = 0.0731  # collides from here on
    while not s.done(0.005):
        for x in s.next_points(0.3):
            s.tried[x] = x >= truth
    assert s.lo < truth <= s.hi and s.hi - s.lo <= 0.005
    assert len(s.tried) == 2 + 6  # 0 and 0.3, then 6 halvings of 300 ms to under 5 ms
    row = s.row(0.3)
    assert row["margin_s"] == s.lo and not row["beyond_max"] and not row["non_monotone"]


def test_batched_search_tries_more_points_per_round():
    s = margin.Search("c", 0.0, "sense", batched=True)
    assert s.next_points(0.3) == [0.0, 0.1, 0.2, 0.3]
    for x in s.next_points(0.3):
        s.tried[x] = x > 0.15
    assert s.next_points(0.3) == [0.125, 0.15, 0.175]


def test_edges_of_the_search():
    s = margin.Search("c", 0.0, "sense", batched=False)
    s.tried = {0.0: True, 0.3: True}
    assert s.done(0.005) and s.row(0.3)["lo_s"] is None
    assert margin.cell(s.row(0.3), 0.3) == "0*"
    s.tried = {0.0: False, 0.3: False}
    assert s.done(0.005) and margin.cell(s.row(0.3), 0.3) == ">= 300"
    s.tried = {0.0: False, 0.1: True, 0.2: False, 0.05: False, 0.06: True}
    assert s.row(0.3)["non_monotone"] and s.lo == 0.05 and s.hi == 0.06


def test_shipped_file_loads():
    m = margin.load(ROOT / "configs" / "sweeps" / "latency-margin.toml")
    assert list(m.controllers) == ["none", "divergent_flow", "divergent_flow + constant_velocity",
                                   "divergent_flow + model", "cbf_qp", "cbf_qp + model"]
    assert m.seeds == 5 and m.dropout == [0.0, 0.3] and m.axes == ["sense", "command", "both"]
    cfg = margin.resolve(m, "cbf_qp + model", 0.3, "both", 0.1, 2)
    assert cfg["links"]["sense"]["latency"] == cfg["links"]["command"]["latency"] == 0.05
    assert cfg["links"]["sense"]["dropout"] == 0.3 and cfg["run"]["seed"] == 3
    assert cfg["controller"]["predict"] == "model" and cfg["controller"]["a_max"] == 20.0


@pytest.mark.parametrize("body, where", [
    ('seeds = 0\n[controllers]\na = {}\n', "seeds"),
    ('axes = ["up"]\n[controllers]\na = {}\n', "axes"),
    ('[controllers]\na = { "controller.barrier" = "nope" }\n', "controllers.a"),
    ('tolerance = -1\n[controllers]\na = {}\n', "tolerance"),
    ('grid = 1\n[controllers]\na = {}\n', "grid"),
    # an OverflowError once (1e308 s), and a search that never narrowed to its tolerance
    ('max_latency = 1e308\n[controllers]\na = {}\n',
     "max_latency: expected a number > 0 and <= 3600, got 1e+308"),
    ('tolerance = 1e-300\n[controllers]\na = {}\n',
     "tolerance: expected a number >= 1e-05 and <= 3600, got 1e-300"),
    ('duration = 1e308\n[controllers]\na = {}\n',
     "duration: expected a number > 0 and <= 1e+06, got 1e+308"),
    ('dropout = [0.5, "high"]\n[controllers]\na = {}\n', "dropout"),
    # two controllers whose runs would share folders, one whose runs would have none
    ('[controllers]\n"a+b" = {}\n"a-b" = {}\n', "controllers.a-b: expected a name that differs "
                                                "from 'a+b' in its letters and digits"),
    ('[controllers]\n"+" = {}\n', "controllers.+: expected a name with 1 to 64 letters"),
    # keys the search sets itself were overwritten without a word
    ('[set]\n"links.sense.dropout" = 0.5\n[controllers]\na = {}\n',
     "set.links.sense.dropout: the search sets it itself: give it as the margin file's "
     "dropout"),
    ('[set]\n"links.command.latency" = 0.03\n[controllers]\na = {}\n',
     "set.links.command.latency: the search sets it itself: give it as the margin file's axes"),
    ('[controllers]\na = { "run.duration" = 0.5 }\n',
     "controllers.a.run.duration: the search sets it itself: give it as the margin file's "
     "duration"),
])
def test_mistakes_name_their_key(tmp_path, body, where):
    path = tmp_path / "m.toml"
    path.write_text(f'base = "{PAPER}"\n' + body)
    with pytest.raises(ConfigError) as err:
        margin.load(path)
    assert str(err.value).startswith(where), str(err.value)


def test_the_issue_s_margin_file_is_one_line(tmp_path):
    """max_latency = 1e308 in a margin file: an OverflowError traceback once."""
    from cli_checks import one_line, run_main

    path = tmp_path / "m.toml"
    path.write_text(f'base = "{PAPER}"\nmax_latency = 1e308\n[controllers]\na = {{}}\n')
    line = one_line(run_main(["margin", str(path), "--out", str(tmp_path / "out")]), 2)
    assert line == (f"error: {path}: max_latency: expected a number > 0 and <= 3600, got "
                    f"1e+308")
    assert not (tmp_path / "out").exists()


def test_a_file_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "m.toml"
    path.write_bytes(b"\xef\xbb\xbf" + f'base = "{PAPER}"\n[controllers]\na = {{}}\n'.encode())
    assert list(margin.load(path).controllers) == ["a"]


def test_a_damaged_table_of_an_earlier_search_is_said_before_any_run(tmp_path):
    """An earlier search's margin.csv is merged into the new table at the end: a damaged one
    was a KeyError after the whole search."""
    from cli_checks import one_line, run_main

    path = tmp_path / "m.toml"
    path.write_text(f'base = "{PAPER}"\n[controllers]\na = {{}}\n')
    from swarm.files import claim

    out = tmp_path / "out"
    out.mkdir()
    claim(out / "margin.csv").write_text("not,a\nmargin,table\n")  # written, then damaged
    line = one_line(run_main(["margin", str(path), "--out", str(out)]), 2)
    assert line.startswith(f"error: {out / 'margin.csv'}: not a table of swarm margin (no "
                           f"column 'controller')"), line
    assert not (out / "runs").exists()


def test_a_damaged_summary_of_a_run_names_it(tmp_path):
    (tmp_path / "summary.json").write_text("{")
    with pytest.raises(RunFileError, match="summary.json: not valid JSON"):
        margin._collided(tmp_path)


@pytest.mark.slow
def test_tiny_search_end_to_end(tmp_path):
    """Two controllers, 1 s runs, 2 seeds: the nominal law alone collides at zero latency;
    the divergent flow does not; a table, a csv and a figure are written."""
    path = tmp_path / "m.toml"
    path.write_text(f'base = "{PAPER}"\nseeds = 2\nduration = 1.0\ntolerance = 0.05\n'
                    f'max_latency = 0.1\naxes = ["sense"]\ndropout = [0.0]\n'
                    f'[set]\n"controller.a_max" = 20.0\n[controllers]\n'
                    f'none = {{ "controller.barrier" = "none" }}\ndivergent_flow = {{}}\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "swarm", "margin", str(path), "--out",
                           str(out), "--jobs", "1"], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    rows = {r["controller"]: r for r in csv.DictReader(open(out / "margin.csv"))}
    assert rows["none"]["lo_s"] == ""  # collides at 0
    assert float(rows["divergent_flow"]["margin_s"]) >= 0.0
    assert "| none | 0* |" in (out / "margin.md").read_text()
    assert (out / "margin.png").stat().st_size > 10_000


@pytest.mark.slow  # draws the figure
def test_searches_of_some_controllers_merge_into_one_table(tmp_path):
    """--only: a later search of other controllers keeps the earlier rows, in file order."""
    path = ROOT / "configs" / "sweeps" / "latency-margin.toml"
    out = tmp_path / "out"
    out.mkdir()

    def rows(m):
        return [margin.Search(c, d, a, False, {0.0: False, 0.1: True}).row(m.max_latency)
                for c in m.controllers for d in m.dropout for a in m.axes]

    later = margin.load(path, ["cbf_qp"], ["sense"])
    margin.write(later, out, rows(later))
    first = margin.load(path, ["none", "divergent_flow"])
    margin.write(first, out, rows(first))
    table = (out / "margin.md").read_text()
    assert table.index("| none |") < table.index("| divergent_flow |") < table.index("| cbf_qp |")
    assert "| cbf_qp | 0 | 0 | - | - | - | - |" in table  # only its sense axis searched
    with pytest.raises(ConfigError, match="--only"):
        margin.load(path, ["nope"])
    with pytest.raises(ConfigError, match="--axis"):
        margin.load(path, None, ["up"])


def test_a_resume_after_the_base_config_changed_is_refused(tmp_path):
    """As for a sweep: the runs of a margin search are named by controller, latency and
    seed, so those of an edited base were read as this one's."""
    from cli_checks import run_main

    base = tmp_path / "base.toml"
    paper = Path(PAPER).read_text()
    base.write_text(paper)
    path = tmp_path / "m.toml"
    path.write_text('base = "base.toml"\nseeds = 1\nduration = 0.05\ntolerance = 0.05\n'
                    'max_latency = 0.1\naxes = ["sense"]\n[controllers]\na = {}\n')
    out = tmp_path / "out"
    first = run_main(["margin", str(path), "--out", str(out), "--jobs", "1"])
    assert first.returncode == 0, first.stderr
    table = (out / "margin.md").read_text()
    base.write_text(paper.replace("\nr = 0.3", "\nr = 0.2"))
    again = run_main(["margin", str(path), "--out", str(out), "--jobs", "1"])
    assert again.returncode == 2 and "Traceback" not in again.stderr, again.stderr
    line = again.stderr.strip().splitlines()[-1]  # (after the round's progress line)
    assert line.startswith("error: ") and "not a run of this file as it resolves now "\
        "(controller.r: 0.3 there, 0.2 now)" in line, line
    assert (out / "margin.md").read_text() == table


def test_a_mode_the_search_cannot_run_is_one_line_before_any_run(tmp_path):
    """[set] run.mode = 'realtime' ended the search with the engine's traceback."""
    from cli_checks import one_line, run_main

    path = tmp_path / "m.toml"
    path.write_text(f'base = "{PAPER}"\n[set]\n"run.mode" = "realtime"\n[controllers]\n'
                    f'df = {{}}\n')
    line = one_line(run_main(["margin", str(path), "--out", str(tmp_path / "out")]), 2)
    assert line == (f"error: {path}: controller 'df': run.mode = 'realtime' needs the "
                    f"processes engine (the inprocess engine runs lockstep only); swarm margin "
                    f"runs every search in process")
    assert not (tmp_path / "out").exists()
