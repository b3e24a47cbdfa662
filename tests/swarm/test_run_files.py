"""A run directory read back (swarm.apps.rundir, the one loader of swarm plot, view and
export): a damaged file is one line naming it and what is wrong with it, exit 2, through each
command; and frames.msgpack read back with and without ``strict``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from cli_checks import one_line, run_main, swarm
from swarm import config
from swarm.apps import rundir
from swarm.roles.recorder.recorder import read_journal
from swarm.scenario import Scenario
from swarm.wire.codec import encode
from swarm.wire.messages import Frame, Frames

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    """A short run of the paper's config, in process: config.toml, trajectory.npz,
    summary.json."""
    out = tmp_path_factory.mktemp("good") / "run"
    proc = swarm("up", PAPER, "--engine", "inprocess", "--out", out, "--no-plots", "--set",
                 "run.duration=0.05")
    assert proc.returncode == 0, proc.stderr
    return out


def _journal(run: Path, tail: bytes = b"", keep: int | None = None) -> None:
    """No trajectory.npz, the run's frames (its first ``keep``) as the recorder journals
    them, then ``tail``."""
    with np.load(run / "trajectory.npz") as z:
        frames = [Frame(k, float(z["t"][k]), z["p"][k], z["v"][k], z["u"][k])
                  for k in range(len(z["t"]))][:keep]
    (run / "trajectory.npz").unlink()
    (run / "frames.msgpack").write_bytes(
        b"".join(encode(Frames.join(frames[i:i + 16])) for i in range(0, len(frames), 16))
        + tail)


def _arrays(run: Path, **changed: np.ndarray) -> None:
    with np.load(run / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changed)
    for k, v in changed.items():
        if v is None:
            del arrays[k]
    np.savez(run / "trajectory.npz", **arrays)


def _cut(run: Path) -> None:
    data = (run / "trajectory.npz").read_bytes()
    (run / "trajectory.npz").write_bytes(data[: len(data) // 2])


def _pickled(run: Path) -> None:
    with np.load(run / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["u"] = np.array([{"u": 1}], dtype=object)
    np.savez(run / "trajectory.npz", **arrays)


def _npy(run: Path) -> None:
    with open(run / "trajectory.npz", "wb") as f:
        np.save(f, np.zeros(3))


def _random(run: Path) -> None:
    (run / "trajectory.npz").write_bytes(np.random.default_rng(0).bytes(5000))


def _other_agents(run: Path) -> None:
    with np.load(run / "trajectory.npz") as z:
        a = {k: z[k] for k in z.files}
    a.update(p=a["p"][:, :3], v=a["v"][:, :3], u=a["u"][:, :3], p_star=a["p_star"][:, :3],
             d=a["d"][:, :2], phi=a["phi"][:, :2], parent=a["parent"][:3])
    np.savez(run / "trajectory.npz", **a)


NPZ_UNREADABLE = "trajectory.npz: not a readable trajectory (truncated or not a .npz file)"
# name -> (damage, what the line says after the run directory's path, the commands it is for)
CASES: dict[str, tuple[Callable[[Path], None], str, tuple[str, ...]]] = {
    "truncated": (_cut, NPZ_UNREADABLE, ("plot", "view", "export")),
    "random-bytes": (_random, NPZ_UNREADABLE, ("plot", "view", "export")),  # was allow_pickle
    "an-npy": (_npy, NPZ_UNREADABLE, ("plot", "view", "export")),
    "python-objects": (_pickled, "trajectory.npz: u: expected numbers, got Python objects",
                       ("plot", "view", "export")),
    "missing-array": (lambda r: _arrays(r, u=None), "trajectory.npz: missing arrays u (a run's "
                      "trajectory has t, p, v, u, d, phi, p_star, parent, r)",
                      ("plot", "view", "export")),
    "wrong-shape": (lambda r: _arrays(r, v=np.zeros((51, 2, 3))),
                    "trajectory.npz: v: expected shape (51, 4, 3), got (51, 2, 3)",
                    ("plot", "view", "export")),
    "text-array": (lambda r: _arrays(r, t=np.array(["a"] * 51)),
                   "trajectory.npz: t: expected numbers, got an array of <U1",
                   ("plot", "view", "export")),
    "bad-parent": (lambda r: _arrays(r, parent=np.array([-1, 0, 3, 1])),
                   "trajectory.npz: parent: expected -1 for the leader and an earlier agent's "
                   "index for every follower, got [-1, 0, 3, 1]", ("plot", "view", "export")),
    "other-agents": (_other_agents, "trajectory.npz: not the trajectory of this run's config "
                     "(3 agents, config.toml 4)", ("plot", "view", "export")),
    "summary-not-json": (lambda r: (r / "summary.json").write_text('{"collided": tru'),
                         "summary.json: not valid JSON (Expecting value: line 1 column 14",
                         ("plot", "view", "export")),
    "summary-binary": (lambda r: (r / "summary.json").write_bytes(b"\xff\xfe\x00garbage"),
                       "summary.json: not valid JSON (not UTF-8 text)",
                       ("plot", "view", "export")),
    "summary-a-list": (lambda r: (r / "summary.json").write_text("[1, 2]"),
                       "summary.json: expected a JSON object, got list",
                       ("plot", "view", "export")),
    "config-damaged": (lambda r: (r / "config.toml").write_text("run = 3\n"),
                       "config.toml: not a run's config (run: expected a table, got 3)",
                       ("view", "export")),
    "config-no-agents": (lambda r: (r / "config.toml").write_text("agents = 3\n"),
                         "config.toml: not a run's config (no [[agents]] with their parents)",
                         ("plot",)),
    "journal-garbage": (lambda r: _journal(r, np.random.default_rng(1).bytes(3000)),
                        "frames.msgpack: not a readable frame journal (record 5 is",
                        ("view", "export")),
}


def _command(name: str, run: Path, tmp: Path) -> list[str]:
    if name == "plot":
        return ["plot", str(run), "--to", str(tmp / "figures")]
    if name == "view":
        from swarm.roles.viewer.viewer import missing

        if missing():
            pytest.skip(missing())
        return ["view", str(run), "--save", str(tmp / "run.rrd")]
    pytest.importorskip("mcap")
    return ["export", str(run), "--mcap", str(tmp / "run.mcap")]


@pytest.mark.slow
@pytest.mark.parametrize("case, command", [(c, cmd) for c, (_, _, cmds) in CASES.items()
                                           for cmd in cmds])
def test_a_damaged_file_is_one_line_naming_it(good_run: Path, tmp_path: Path, case: str,
                                              command: str) -> None:
    """Each was a traceback (BadZipFile, msgpack's, JSON's, an IndexError) or a message about
    allow_pickle; now one loader says which file and what is wrong, before anything is
    drawn, logged or written."""
    damage, says, _ = CASES[case]
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    damage(run)
    args = _command(command, run, tmp_path)
    line = one_line(run_main(args), 2)
    assert line.startswith(f"error: {run}/{says}"), line
    assert not (tmp_path / "figures").exists() and not (tmp_path / "run.rrd").exists()
    assert not list(tmp_path.glob("run.mcap*"))


def test_an_undamaged_run_reads_whole(good_run: Path) -> None:
    loaded = rundir.load(good_run)
    assert loaded.arrays["p"].shape == (51, 4, 3) and loaded.summary["ticks"] == 51
    assert loaded.config["run"]["duration"] == 0.05
    with np.load(good_run / "trajectory.npz") as z:
        for k in rundir.ARRAYS:
            assert np.array_equal(loaded.arrays[k], z[k])


def test_a_journal_stands_for_a_missing_trajectory(good_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    with np.load(run / "trajectory.npz") as z:
        want = {k: z[k] for k in ("t", "p", "v", "u")}
    _journal(run)
    got = rundir.load(run).arrays
    for k, v in want.items():
        assert np.array_equal(got[k], v), k


def test_a_damaged_journal_keeps_its_frames_unless_strict(good_run: Path, tmp_path: Path
                                                          ) -> None:
    """The supervisor reads the journal back at the end of a run: what came before damage
    is kept there (it was msgpack's exception); a replay is told instead (strict)."""
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    _journal(run, b"\xc1" * 64)  # 0xc1: never used by msgpack
    s = Scenario.from_config(config.load(run / "config.toml"))
    assert read_journal(run / "frames.msgpack", s).recorded == 51
    with pytest.raises(ValueError, match=r"frames.msgpack: not a readable frame journal "
                                         r"\(record 5 is not msgpack\)$"):
        read_journal(run / "frames.msgpack", s, strict=True)


def test_a_summary_is_read_as_a_json_object(tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"collided": False}))
    assert rundir.read_summary(path) == {"collided": False}
    path.write_text("[" * 100_000)
    with pytest.raises(rundir.RunFileError, match="summary.json: not valid JSON"):
        rundir.read_summary(path)


def _failed(run: Path) -> None:
    """The summary of a run that failed at its tick 50 of 51 (as the processes engine
    writes it: an agent lost, abort)."""
    summary = json.loads((run / "summary.json").read_text())
    summary.update(failure="world failed: AgentLost: agent 1 is gone at tick 50", verdict=
                   "unknown", collided=None, complete=False, ticks=51, ticks_expected=51)
    (run / "summary.json").write_text(json.dumps(summary))


def _journal_of_30(run: Path) -> None:
    """A run cut short at tick 30: the journal of its first 30 frames, no trajectory.npz and
    no summary.json."""
    _journal(run, keep=30)
    (run / "summary.json").unlink()


def _npz_of_30(run: Path) -> None:
    """trajectory.npz of the first 30 ticks and no summary.json."""
    with np.load(run / "trajectory.npz") as npz:
        arrays = {k: npz[k] if k in ("parent", "r") else npz[k][:30] for k in npz.files}
    np.savez(run / "trajectory.npz", **arrays)
    (run / "summary.json").unlink()


FAILED_SAYS = ("not the whole run: 51 of 51 ticks recorded, the run failed (world failed: "
               "AgentLost: agent 1 is gone at tick 50). ")
CUT_SAYS = ("not the whole run: 30 of 51 ticks recorded, and no summary.json (the run did not "
            "end). ")
CUT_SINCE_SAYS = ("not the whole run: 30 of the 51 ticks the run recorded are here (its "
                  "trajectory or journal was cut since). ")
HOLDS = {"plot": "Its figures hold", "view": "Its replay holds", "export": "Its messages hold"}


@pytest.mark.slow
@pytest.mark.parametrize("damage, says, command", [
    *((_failed, FAILED_SAYS, command) for command in HOLDS),
    *((_journal_of_30, CUT_SAYS, command) for command in ("view", "export")),  # (plot: npz)
    (_npz_of_30, CUT_SAYS, "plot"),  # (config.toml read as TOML only: its ticks are known)
    *((lambda r: _journal(r, keep=30), CUT_SINCE_SAYS, command) for command in ("view",
                                                                                "export"))])
def test_a_record_that_is_not_the_whole_run_is_said_so(good_run: Path, tmp_path: Path, damage,
                                                       says: str, command: str) -> None:
    """A failed run's figures, replay and MCAP file were made without a word that they hold
    part of the run, and a journal cut short was replayed as if it were the run."""
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    damage(run)
    holds = HOLDS[command]
    proc = run_main(_command(command, run, tmp_path))
    assert proc.returncode == 0, proc.stderr
    warned = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
    assert warned == [f"warning: {run}: {says}{holds} only the ticks recorded"], proc.stderr
    if command == "export":
        from mcap.reader import make_reader

        with open(tmp_path / "run.mcap", "rb") as f:
            bodies = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages()
                      if c.topic == "/config"]
        assert bodies[0]["incomplete"] == says[:-2]


def test_a_whole_run_is_not_marked(good_run: Path) -> None:
    assert rundir.load(good_run).incomplete == ""
    assert rundir.load(good_run, config=False).incomplete == ""


@pytest.mark.slow
def test_every_planned_tick_without_a_summary_is_a_whole_record(good_run: Path,
                                                                tmp_path: Path) -> None:
    """With config.toml the planned ticks are known: all of them recorded is no warning; with
    neither summary.json nor config.toml, the figures say that it is not known."""
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    (run / "summary.json").unlink()
    assert _plot_warnings(run, tmp_path) == []
    (run / "config.toml").unlink()
    assert _plot_warnings(run, tmp_path) == [
        f"warning: {run}: no summary.json: whether this is the whole run is not known (51 "
        f"ticks recorded). Its figures hold only the ticks recorded"]


def _plot_warnings(run: Path, tmp_path: Path) -> list[str]:
    proc = run_main(_command("plot", run, tmp_path))
    assert proc.returncode == 0, proc.stderr
    return [line for line in proc.stderr.splitlines() if line.startswith("warning:")]


def test_an_overlay_of_another_formation_is_refused_by_view_as_by_plot(good_run: Path,
                                                                       tmp_path: Path) -> None:
    """swarm view --overlay replayed a run of other neighbours beside the run, colour for
    colour as if they were the same agents; swarm plot refused it."""
    other = tmp_path / "other"
    shutil.copytree(good_run, other)
    text = (other / "config.toml").read_text()
    last = text.rindex("parent = 3")
    (other / "config.toml").write_text(text[:last] + "parent = 2" + text[last + 10:])
    _arrays(other, parent=np.array([-1, 0, 1, 1]))
    assert rundir.load(other).config["agents"][3]["parent"] == 2  # a run of its own, whole
    says = (f"error: --overlay {other}: agent 4 follows agent 2 there, agent 3 in the run "
            f"{good_run}; an overlay must be a run of the same formation")
    for args in (["plot", str(good_run), "--overlay", str(other), "--to", str(tmp_path / "f")],
                 _command("view", good_run, tmp_path) + ["--overlay", str(other)]):
        assert one_line(run_main(args), 2).startswith(says), args
    assert not (tmp_path / "f").exists() and not (tmp_path / "run.rrd").exists()


@pytest.mark.parametrize("command", ["view", "export"])
def test_a_record_without_ticks_is_one_error_line(good_run: Path, tmp_path: Path,
                                                  command: str) -> None:
    """A journal cut before its first frame gave '0 samples of 0 ticks', exit 0."""
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    _journal(run, keep=0)
    line = one_line(run_main(_command(command, run, tmp_path)), 2)
    assert line == (f"error: {run}: the run recorded no tick; there is nothing to draw, "
                    f"replay or export"), line


@pytest.mark.slow
def test_a_run_whose_law_file_is_gone_is_still_drawn(good_run: Path, tmp_path: Path) -> None:
    """swarm plot checks the trajectory against config.toml's agents without validating the
    rest: validating imported the user's controller.law, so a run copied to another machine
    (or whose law moved) could no longer be drawn."""
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    text = (run / "config.toml").read_text()
    assert 'law = "builtin"' in text
    (run / "config.toml").write_text(text.replace('law = "builtin"',
                                                  f'law = "{tmp_path}/gone.py:law"', 1))
    assert "gone.py: no such file" in one_line(run_main(_command("export", run, tmp_path)), 2)
    proc = run_main(_command("plot", run, tmp_path))
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert (tmp_path / "figures" / "distances.png").is_file()
