"""Names and folders: what a run name and a run id may hold, the run directory (--out) that
holds a run already, two runs in one folder, folders that cannot be written before or during
a run, and swarm sweep's --out (resumed on purpose, but locked).

The promise (README, Faults): a mistake exits 2 with one line before anything starts; a run
that cannot finish exits 4 with one line; nothing already recorded is lost.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import pytest
import typer
from cli_checks import one_line, run_main, swarm

from swarm import config, files
from swarm.apps import outdir, signals
from swarm.apps.commands import run as run_cmd
from swarm.roles.recorder.recorder import write_config

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
SHORT = ["--set", "run.duration=0.05"]





def up(out: Path, *extra: str, **kwargs) -> subprocess.CompletedProcess:
    return swarm("up", PAPER, "--engine", "inprocess", "--no-plots", "--out", out, *SHORT,
                 *extra, **kwargs)


@pytest.fixture(autouse=True)
def release_locks() -> Iterator[None]:
    """prepare_out() called here holds its folder's lock for the process: let go after."""
    yield
    outdir.release_locks()


def in_process_fails(call, capsys) -> tuple[int, str]:
    with pytest.raises(typer.Exit) as exc:
        call()
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    return exc.value.exit_code, err.strip()


# ---- names ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper", "Paper_2.v-1", "x" * 64, "-dash", "_", "9", "a..b"])
def test_names_that_are_accepted(name: str) -> None:
    assert config.name_problem(name) is None


@pytest.mark.parametrize("name", ["", ".", "..", ".hidden", "a*b", "a/b", "../../escaped",
                                  "/tmp/abs", "a b", "a$b", "a?b", "a#b", "a\\b", "caf\u00e9",
                                  "x" * 65, "a\nb", "a\0b", 3, None, ["a"]])
def test_names_that_are_refused(name) -> None:
    assert config.name_problem(name).startswith("expected a name of letters, digits")


@pytest.mark.slow
def test_a_wildcard_name_is_refused_before_zenoh_sees_it(tmp_path: Path) -> None:
    """`run.name = "a*b"` ended in a zenoh.ZError traceback (the processes engine); and
    '../../escaped' wrote the run outside runs/: both are refused, and nothing is made."""
    cases = [["--set", "run.name=a*b"], ["--set", "run.name=../../escaped"],
             ["--run-id", "a*b"]]
    work = tmp_path / "work"
    work.mkdir()
    with ThreadPoolExecutor(max_workers=len(cases)) as pool:
        procs = list(pool.map(lambda c: swarm("up", PAPER, "--no-live", "--no-plots", *SHORT,
                                              *c, cwd=work), cases))
    for case, proc in zip(cases, procs):
        what = "--run-id" if case[0] == "--run-id" else "run.name"
        one_line(proc, 2, f"{what}: expected a name of letters, digits")
    assert list(work.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["work"]


@pytest.mark.slow
def test_a_run_id_of_a_role_started_by_hand_is_checked() -> None:
    proc = swarm("agent", PAPER, "--id", "2", "--run-id", "demo/**")
    one_line(proc, 2, "--run-id: expected a name", "at most 80 characters", "'demo/**'")


def test_the_default_folder_is_under_runs_and_fresh(tmp_path, monkeypatch) -> None:
    """Two runs of one name started in the same second got the same folder."""
    monkeypatch.chdir(tmp_path)
    first = outdir.prepare_out(None, {"run": {"name": "paper"}})
    second = outdir.prepare_out(None, {"run": {"name": "paper"}})
    assert first != second and first.parent == second.parent == Path("runs")
    assert first.name.startswith("paper-") and second.name.startswith(first.name)


# ---- --out holding a run ----------------------------------------------------------------------


def written(path: Path, data: bytes = b"recorded") -> Path:
    """A file as swarm writes it: named in its folder's .swarm-files first."""
    files.claim(path).write_bytes(data)
    return path


@pytest.mark.parametrize("name", outdir.RUN_FILES)
def test_a_folder_holding_a_run_is_refused(tmp_path, capsys, name: str) -> None:
    written(tmp_path / name)
    code, err = in_process_fails(lambda: outdir.prepare_out(tmp_path, None), capsys)
    assert code == 2
    assert err == (f"error: --out {tmp_path}: holds a run already ({name}); use --force to "
                   f"replace it, or choose another --out")
    assert (tmp_path / name).read_bytes() == b"recorded"  # nothing lost


@pytest.mark.parametrize("name", outdir.RUN_FILES)
@pytest.mark.parametrize("force", [False, True])
def test_a_users_file_of_a_runs_name_is_refused_even_with_force(tmp_path, capsys, name: str,
                                                                 force: bool) -> None:
    """A file of a name a run writes that swarm did not write (a user's config.toml, notes
    named summary.json) was replaced by the run, or removed by --force."""
    (tmp_path / name).write_bytes(b"mine")
    written(tmp_path / ("errors.png" if name != "errors.png" else "summary.json"))
    code, err = in_process_fails(lambda: outdir.prepare_out(tmp_path, None, force=force), capsys)
    assert code == 2
    assert err == (f"error: --out {tmp_path}: {tmp_path / name} is not a file swarm wrote and "
                   f"a run would replace it; move it away or choose another --out")
    assert (tmp_path / name).read_bytes() == b"mine"
    assert len(files.present(tmp_path)) == 1  # and nothing of the old run removed either


def test_force_removes_every_file_swarm_wrote_and_nothing_else(tmp_path) -> None:
    """An old run's animation.gif and *-vs-*.png (swarm plot) were left beside the new run's
    files: --force removes every file swarm wrote in the folder, and keeps a user's files."""
    for name in [*outdir.RUN_FILES, "animation.gif", "errors-vs-nominal.png"]:
        written(tmp_path / name)
    for name in ["notes.txt", "errors-vs-mine.png", "animation-2.gif"]:
        (tmp_path / name).write_text("mine")
    assert outdir.prepare_out(tmp_path, None, force=True) == tmp_path
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [outdir.LOCK_FILE, "notes.txt", "errors-vs-mine.png", "animation-2.gif"])
    assert files.listed(tmp_path) == set()


def test_an_empty_folder_or_one_of_other_files_is_fine(tmp_path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert outdir.prepare_out(tmp_path / "empty", None) == tmp_path / "empty"
    assert outdir.prepare_out(tmp_path / "other", None) == tmp_path / "other"
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_a_prepared_folder_holding_only_the_config_being_run_is_fine(tmp_path, capsys) -> None:
    """What swarm sweep's processes engine does: write DIR/config.toml, swarm up it into DIR."""
    write_config(tmp_path, config.load(PAPER))
    assert outdir.prepare_out(tmp_path, None, config=tmp_path / "config.toml") == tmp_path
    outdir.release_locks()
    code, _ = in_process_fails(lambda: outdir.prepare_out(tmp_path, None, config=PAPER), capsys)
    assert code == 2  # another config into a folder holding one: refused
    written(tmp_path / "summary.json", b"{}")  # and once it holds results, refused too
    code, _ = in_process_fails(
        lambda: outdir.prepare_out(tmp_path, None, config=tmp_path / "config.toml"), capsys)
    assert code == 2


def test_a_users_config_run_into_its_own_folder_is_refused(tmp_path: Path) -> None:
    """`swarm up mine/config.toml --out mine` replaced the user's config (its comments) with
    the resolved one: refused, with or without --force, before anything starts."""
    mine = tmp_path / "mine"
    mine.mkdir()
    text = "# my notes\n" + PAPER.read_text()
    (mine / "config.toml").write_text(text)
    for extra in ([], ["--force"]):
        proc = run_main(["up", mine / "config.toml", "--engine", "inprocess", "--out", mine,
                         *SHORT, *extra])
        one_line(proc, 2, f"--out {mine}: {mine / 'config.toml'} is not a file swarm wrote and "
                          f"a run would replace it; move it away or choose another --out")
        assert (mine / "config.toml").read_text() == text
        assert sorted(p.name for p in mine.iterdir()) == ["config.toml"]  # nor a lock left


def test_out_that_is_a_file(tmp_path, capsys) -> None:
    (tmp_path / "f").write_text("")
    code, err = in_process_fails(lambda: outdir.prepare_out(tmp_path / "f", None), capsys)
    assert code == 2 and "expected a directory, found a file" in err


@pytest.mark.slow
def test_cli_refuses_a_run_directory_and_force_replaces_it(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert up(out).returncode == 0
    recorded = lambda: {p.name: p.read_bytes() for p in out.iterdir()  # noqa: E731
                        if p.name != outdir.LOCK_FILE}
    before = recorded()
    again = up(out, "--set", "controller.barrier=none")
    one_line(again, 2, f"--out {out}: holds a run already (config.toml, summary.json, "
                       f"trajectory.npz); use --force")
    assert recorded() == before  # nothing lost
    (out / "notes.txt").write_text("mine")
    forced = up(out, "--force", "--set", "controller.barrier=none")
    assert forced.returncode == 0, forced.stderr
    assert "barrier = \"none\"" in (out / "config.toml").read_text()
    assert (out / "notes.txt").read_text() == "mine"


# ---- one run per folder: the lock ------------------------------------------------------------


@contextlib.contextmanager
def held(folder: Path) -> Iterator[None]:
    """Hold ``folder``'s lock as a running swarm up does."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / outdir.LOCK_FILE, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.truncate(0)
        lock.write("4242\n")
        lock.flush()
        yield


@pytest.mark.slow
def test_a_folder_in_use_is_refused(tmp_path: Path) -> None:
    """Two runs started at once with one --out never share it: the second exits 2."""
    out = tmp_path / "run"
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 0.05\n[grid]\n"run.seed" = [1]\n')
    with held(out), ThreadPoolExecutor(max_workers=2) as pool:
        procs = list(pool.map(lambda call: call(), [
            lambda: up(out, "--force"),
            lambda: swarm("sweep", sweep_file, "--out", out, "--no-report")]))
    one_line(procs[0], 2, f"--out {out}: another swarm process (pid 4242) is using this "
                          f"folder; wait for it to end or choose another --out")
    one_line(procs[1], 2, f"--out {out}: another swarm process (pid 4242)")
    assert sorted(p.name for p in out.iterdir()) == [outdir.LOCK_FILE]  # nothing written


@pytest.mark.slow
def test_two_runs_started_at_once_never_share_a_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--engine",
                              "inprocess", "--no-plots", "--out", str(out), "--set",
                              "run.duration=60"], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "config.toml").exists():  # written once the folder is locked
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.01)
        second = up(out, "--force")
        one_line(second, 2, f"another swarm process (pid {first.pid}) is using this folder")
    finally:
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=60)
    assert first.returncode == 130, err
    assert not (out / outdir.LOCK_FILE).exists()  # Ctrl-C: the folder is free, and looks it


def _ends_by(proc: subprocess.Popen, ready, signum: int) -> int:
    """Wait (polling a file) until ``ready()``, then send ``signum`` to the command's process
    group (Ctrl-C in a terminal reaches the whole group); its exit code."""
    try:
        deadline = time.monotonic() + 120
        while not ready():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "never got going"
            time.sleep(0.02)
        os.killpg(proc.pid, signum)
        proc.communicate(timeout=120)
        return proc.returncode
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.slow
def test_the_lock_goes_after_ctrl_c_of_a_processes_run_and_sigterm_of_a_sweep(tmp_path
                                                                              ) -> None:
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                            "--no-live", "--no-plots", "--set", "run.duration=60"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    started = lambda: (out / "events.jsonl").exists() and (  # noqa: E731
        '"started"' in (out / "events.jsonl").read_text())
    assert _ends_by(run, started, signal.SIGINT) == 130
    assert (out / "summary.json").is_file() and not (out / outdir.LOCK_FILE).exists()
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 60\n[grid]\n"run.seed" = [1, 2]\n')
    folder = tmp_path / "sweep"
    sweep = subprocess.Popen([sys.executable, "-m", "swarm", "sweep", str(sweep_file), "--out",
                              str(folder), "--jobs", "1", "--engine", "inprocess"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    assert _ends_by(sweep, lambda: (folder / "runs").is_dir() and any(
        (d / "config.toml").exists() for d in (folder / "runs").iterdir()), signal.SIGTERM) == 143
    assert (folder / "sweep.toml").is_file() and not (folder / outdir.LOCK_FILE).exists()


def test_the_lock_is_removed_however_the_command_ends(tmp_path, monkeypatch) -> None:
    """.swarm.lock stayed in the folder after the run: it goes as the command ends, with 0,
    2 (a mistake found once the folder is locked), 4 (the run cannot finish), 130 (Ctrl-C)
    and 143 (SIGTERM, which ends a command as Ctrl-C does)."""
    from swarm.engines import inprocess

    real = inprocess.run
    ends = {0: real, 4: PermissionError(13, "Permission denied"), 130: KeyboardInterrupt(),
            143: KeyboardInterrupt()}

    def run(cfg, directory, **kwargs):
        end = ends[code]
        if code == 143:
            signals.terminated.append(signal.SIGTERM)
        if isinstance(end, BaseException):
            raise end
        return end(cfg, directory, **kwargs)

    monkeypatch.setattr(inprocess, "run", run)
    monkeypatch.setattr(signals, "exit_quietly", sys.exit)  # not os._exit: this is the test's
    for code in ends:
        out = tmp_path / str(code)
        done = run_main(["up", PAPER, "--engine", "inprocess", "--no-plots", "--out", out,
                         *SHORT])
        signals.terminated.clear()
        assert done.returncode == code, done.stderr
        assert (out / "config.toml").is_file() and not (out / outdir.LOCK_FILE).exists(), code
    mistake = tmp_path / "mistake"  # refused after the lock: a user's figure of a run's name
    mistake.mkdir()
    (mistake / "errors.png").write_text("mine")
    one_line(run_main(["up", PAPER, "--engine", "inprocess", "--out", mistake, *SHORT]), 2,
             "errors.png is not a file swarm wrote")
    assert sorted(p.name for p in mistake.iterdir()) == ["errors.png"]


def test_a_stale_lock_is_taken_and_then_removed(tmp_path: Path) -> None:
    """A lock left by a process killed outright (SIGKILL) is held by none: it is taken."""
    (tmp_path / outdir.LOCK_FILE).write_text("4242\n")
    outdir.lock_folder(tmp_path)
    assert (tmp_path / outdir.LOCK_FILE).read_text() == f"{os.getpid()}\n"
    outdir.release_locks()
    assert not (tmp_path / outdir.LOCK_FILE).exists()


def test_a_lock_removed_as_it_is_taken_is_taken_anew(tmp_path, monkeypatch) -> None:
    """The owner removes its lock file as it ends: a process that opened that file just
    before holds a lock on a file no longer there; it takes a new one instead, or two
    processes would each hold a lock of one folder."""
    path = tmp_path / outdir.LOCK_FILE
    real = fcntl.flock
    calls = []

    def flock(f, op):
        if not calls:  # the owner, ending between our open and our flock
            path.unlink()
            path.write_text("")
        calls.append(os.fstat(f.fileno()).st_ino)
        return real(f, op)

    monkeypatch.setattr(outdir.fcntl, "flock", flock)
    outdir.lock_folder(tmp_path)
    assert len(calls) == 2 and calls[1] == path.stat().st_ino != calls[0]
    monkeypatch.setattr(outdir.fcntl, "flock", real)
    with pytest.raises(typer.Exit):  # the lock held is the one there
        outdir.lock_folder(tmp_path)


def test_a_lock_file_replaced_meanwhile_is_not_removed(tmp_path: Path) -> None:
    """release_locks removes the lock file it holds, not one another process made since."""
    outdir.lock_folder(tmp_path)
    (tmp_path / outdir.LOCK_FILE).unlink()
    (tmp_path / outdir.LOCK_FILE).write_text("4343\n")
    outdir.release_locks()
    assert (tmp_path / outdir.LOCK_FILE).read_text() == "4343\n"


# ---- folders that cannot be written ------------------------------------------------------------


@contextlib.contextmanager
def unwritable(folder: Path) -> Iterator[None]:
    """No new file in ``folder``: mode 0555, or for root (who ignores modes) the immutable
    attribute."""
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
            pytest.skip("root, and chattr +i does not work here")
        try:
            yield
        finally:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
    else:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)


@pytest.mark.slow
def test_out_that_cannot_be_written_is_refused_before_the_start(tmp_path: Path) -> None:
    folder = tmp_path / "locked"
    folder.mkdir()
    with unwritable(folder):
        with ThreadPoolExecutor(max_workers=2) as pool:
            inside, below = pool.map(lambda out: up(out), [folder, folder / "sub"])
        one_line(inside, 2, f"--out {folder}: cannot write in it")
        one_line(below, 2, f"--out {folder / 'sub'}: cannot create it")
        assert list(folder.iterdir()) == []


def _file_size_limit(limit: int):
    def apply() -> None:  # in the child: a write past ``limit`` bytes fails with EFBIG
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.slow
def test_a_write_that_fails_mid_run_is_exit_4_and_one_line(tmp_path: Path) -> None:
    """The disk 'full' after the run started: its config.toml (a 2 KB file) is written, its
    trajectory.npz is not; exit 4, one line, and what was written stays."""
    out = tmp_path / "run"
    proc = up(out, "--set", "run.duration=1", preexec_fn=_file_size_limit(8000))
    one_line(proc, 4, f"cannot write in {out} (File too large); the run there is incomplete")
    assert "paper" in (out / "config.toml").read_text()


def test_an_oserror_while_writing_is_caught_by_the_cli(tmp_path, monkeypatch, capsys) -> None:
    """The in-process engine's end of run, made to fail as an unwritable folder does."""
    from swarm.engines import inprocess

    def denied(cfg, directory, **_):
        raise PermissionError(13, "Permission denied", str(directory / "trajectory.npz"))

    monkeypatch.setattr(inprocess, "run", denied)
    out = tmp_path / "run"
    with pytest.raises(typer.Exit) as exc:
        run_cmd.up(PAPER, engine=run_cmd.Engine.inprocess, out=out,
                   set_=["run.duration=0.05"], mode=None, fail_on_collision=False, plots=False,
                   live=False, run_id=None, listen=[], connect=[], external=[], force=False)
    assert exc.value.exit_code == 4
    assert capsys.readouterr().err.strip() == (
        f"error: cannot write {out / 'trajectory.npz'} (Permission denied); the run in {out} "
        f"is incomplete")
    assert (out / "config.toml").is_file()


@pytest.mark.slow
def test_out_made_unwritable_mid_run_processes(tmp_path: Path) -> None:
    """The processes engine, its folder made unwritable once frames are coming: the journal
    (already open) keeps growing, trajectory.npz cannot be made: exit 4, one line, and the
    journal and config stay."""
    out = tmp_path / "run"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                             "--no-live", "--no-plots", "--set", "run.duration=4"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        journal = out / "frames.msgpack"
        while not (journal.exists() and journal.stat().st_size > 0):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no frame within 60 s"
            time.sleep(0.01)
        with unwritable(out):
            stdout, stderr = proc.communicate(timeout=120)
            done = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
            one_line(done, 4, f"error: cannot write {out / 'trajectory.npz'}", "; the run in "
                     f"{out} is incomplete", alerts=True)
            assert journal.stat().st_size > 0 and (out / "config.toml").is_file()
            assert not (out / "trajectory.npz").exists()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.slow
def test_a_recorder_started_by_hand_needs_a_folder_it_can_write(tmp_path: Path) -> None:
    proc = swarm("recorder", PAPER, "--run-id", "demo", "--out", tmp_path / "nope")
    one_line(proc, 2, "--out", "expected a folder this process can write in")


# ---- swarm sweep --------------------------------------------------------------------------------


@pytest.mark.slow
def test_sweep_given_a_run_config_says_so(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    proc = swarm("sweep", PAPER, "--out", out)
    one_line(proc, 2, f"{PAPER}: this looks like a run config (it has run, controller, agents)",
             'a sweep file names its run config in base = "..."', "[grid]",
             f"swarm up {PAPER}")
    assert not out.exists()


@pytest.mark.slow
def test_sweep_out_that_cannot_be_written(tmp_path: Path) -> None:
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 0.05\n[grid]\n"run.seed" = [1]\n')
    folder = tmp_path / "locked"
    folder.mkdir()
    with unwritable(folder):
        proc = swarm("sweep", sweep_file, "--out", folder, "--no-report")
    one_line(proc, 2, f"--out {folder}: cannot write in it")


@pytest.mark.slow
def test_a_sweep_name_follows_the_run_name_rule(tmp_path: Path) -> None:
    """A sweep's name is printed through rich: '[/]' in it was a MarkupError traceback."""
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nname = "a [/] b"\nduration = 0.05\n'
                          f'[grid]\n"run.seed" = [1]\n')
    proc = swarm("sweep", sweep_file, "--out", tmp_path / "out", "--no-report")
    one_line(proc, 2, f"{sweep_file}: name: expected a name of letters", "got 'a [/] b'")
    assert not (tmp_path / "out").exists()


# ---- what swarm wrote: figures, reports, sweeps, recordings -------------------------------------


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A short in-process run, no figures: each test copies it."""
    out = tmp_path_factory.mktemp("recorded") / "run"
    done = run_main(["up", PAPER, "--engine", "inprocess", "--no-plots", "--out", out, *SHORT])
    assert done.returncode == 0, done.stderr
    return out


def a_run(recorded: Path, where: Path) -> Path:
    shutil.copytree(recorded, where)
    return where


@pytest.mark.slow
def test_swarm_plot_never_replaces_a_users_file(recorded, tmp_path) -> None:
    """swarm plot wrote its figures (and --to DIR its figures, --animate animation.gif) over
    files of those names whoever wrote them, and drew a run's figures into another run's."""
    run = a_run(recorded, tmp_path / "run")
    (run / "trajectories.png").write_text("mine")
    one_line(run_main(["plot", run]), 2,
             f"error: {run / 'trajectories.png'} is not a file swarm wrote and swarm plot would "
             f"replace it; move it away or write the figures elsewhere with --to DIR")
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "animation.gif").write_text("mine")
    one_line(run_main(["plot", run, "--to", figs, "--animate"]), 2,
             f"--to {figs}: {figs / 'animation.gif'} is not a file swarm wrote")
    other = a_run(recorded, tmp_path / "other")
    one_line(run_main(["plot", run, "--to", other]), 2,
             f"--to {other}: holds a run of its own (config.toml, summary.json, trajectory.npz)"
             f", whose figures would be {run}'s; choose another --to")
    assert (run / "trajectories.png").read_text() == (figs / "animation.gif").read_text() == \
        "mine"
    assert not any(p.suffix == ".png" for p in other.iterdir())
    assert run_main(["plot", run, "--to", figs]).returncode == 0  # a folder of its own: fine
    assert files.listed(figs) == {"trajectories.png", "distances.png", "errors.png"}
    assert run_main(["plot", run, "--to", figs]).returncode == 0  # and again: its own files


@pytest.mark.slow
def test_force_clears_the_old_runs_animation_and_overlays(recorded, tmp_path) -> None:
    """`swarm up --force --out D` kept the old run's animation.gif (swarm plot --animate) and
    *-vs-*.png (swarm plot --overlay) beside the new run's files."""
    run = a_run(recorded, tmp_path / "run")
    other = a_run(recorded, tmp_path / "nominal")
    assert run_main(["plot", run, "--animate", "--overlay", other]).returncode == 0
    (run / "notes.txt").write_text("mine")
    assert {"animation.gif", "errors-vs-nominal.png"} <= {p.name for p in run.iterdir()}
    done = run_main(["up", PAPER, "--engine", "inprocess", "--no-plots", "--out", run, *SHORT,
                     "--force", "--set", "controller.barrier=none"])
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in run.iterdir()) == [
        files.MANIFEST, "config.toml", "notes.txt", "summary.json", "trajectory.npz"]


def results(out: Path, rows: int = 2) -> Path:
    """A sweep's folder as swarm sweep leaves it: sweep.toml, results.csv."""
    out.mkdir()
    files.copy_in(PAPER, out / "sweep.toml")  # the text does not matter here
    (out / "sweep.toml").write_text('base = "paper.toml"\nrepeats = 2\n[initial]\n'
                                    'position_spread = 1.0\n')
    lines = ["run,seed,collided,min_d,converged,settling_time,qp_infeasible"]
    lines += [f"r{k},{k},False,{0.1 + 0.01 * k},True,3.0,0" for k in range(rows)]
    files.claim(out / "results.csv").write_text("\n".join(lines) + "\n")
    return out


def test_swarm_report_never_replaces_a_users_file(tmp_path) -> None:
    out = results(tmp_path / "sweep")
    (out / "report.md").write_text("my notes")
    one_line(run_main(["report", out]), 2,
             f"error: {out / 'report.md'} is not a file swarm wrote and swarm report would "
             f"replace it; move it away")
    assert (out / "report.md").read_text() == "my notes"


def test_a_report_removes_its_own_figures_it_no_longer_draws(tmp_path) -> None:
    """An earlier report's heatmap stayed beside a report that draws none (it read as this
    report's); one that swarm did not write stays."""
    from swarm.apps.report import report

    out = results(tmp_path / "sweep")
    written(out / "heatmap-collided.png")
    (out / "heatmap-min_d.png").write_text("mine")
    report(out)
    assert not (out / "heatmap-collided.png").exists()
    assert (out / "heatmap-min_d.png").read_text() == "mine"
    assert (out / "min-d-points.png").is_file() and "report.md" in files.listed(out)


def test_a_sweep_and_a_run_never_share_a_folder(tmp_path) -> None:
    """A sweep into a run's folder, or a run (even --force) into a sweep's, mixed their files
    (and --force would then remove the sweep's results with the run's)."""
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 0.05\n[grid]\n"run.seed" = [1]\n')
    run = tmp_path / "run"
    run.mkdir()
    written(run / "summary.json")
    one_line(run_main(["sweep", sweep_file, "--out", run]), 2,
             f"--out {run}: holds a run (summary.json); a sweep needs a folder of its own: "
             f"choose another --out")
    sweep = results(tmp_path / "sweep")
    one_line(run_main(["up", PAPER, "--engine", "inprocess", "--out", sweep, "--force"]), 2,
             f"--out {sweep}: holds a sweep (sweep.toml, results.csv); a run needs a folder of "
             f"its own")
    assert sorted(p.name for p in run.iterdir()) == [files.MANIFEST, "summary.json"]
    assert sorted(p.name for p in sweep.iterdir()) == [files.MANIFEST, "results.csv",
                                                       "sweep.toml"]


def test_a_sweep_never_replaces_a_users_file(tmp_path) -> None:
    from swarm.apps import sweep as sweep_mod

    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 0.05\n[grid]\n"run.seed" = [1]\n')
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "results.csv").write_text("my table")
    one_line(run_main(["sweep", sweep_file, "--out", mine]), 2,
             f"--out {mine}: {mine / 'results.csv'} is not a file swarm wrote and the sweep "
             f"would replace it")
    (mine / "results.csv").unlink()
    d = mine / "runs" / sweep_mod.load(sweep_file).runs[0].dirname
    d.mkdir(parents=True)
    (d / "config.toml").write_text("mine")
    one_line(run_main(["sweep", sweep_file, "--out", mine]), 2,
             f"--out {mine}: {d / 'config.toml'} is not a file swarm wrote and the sweep")
    assert (d / "config.toml").read_text() == "mine" and not (mine / "sweep.toml").exists()


def test_a_sweep_run_from_its_own_folder_keeps_its_file(tmp_path) -> None:
    """`swarm sweep D/sweep.toml --out D`: its copy would be itself; the file is left as it
    is (its comments too), and the sweep runs."""
    out = tmp_path / "sweep"
    out.mkdir()
    text = f'# my sweep\nbase = "{PAPER}"\nduration = 0.05\n[grid]\n"run.seed" = [1]\n'
    (out / "sweep.toml").write_text(text)
    done = run_main(["sweep", out / "sweep.toml", "--out", out, "--jobs", "1", "--no-report"])
    assert done.returncode == 0, done.stderr
    assert (out / "sweep.toml").read_text() == text and not (out / outdir.LOCK_FILE).exists()
    assert files.listed(out) == {"results.csv"}


def test_view_save_and_export_mcap_never_replace_a_file_unasked(recorded, tmp_path) -> None:
    """swarm view --save replaced an existing .rrd file without a word (swarm export asks for
    --force); a folder named like the file was a traceback or exit 4."""
    pytest.importorskip("rerun")
    pytest.importorskip("mcap")
    run = a_run(recorded, tmp_path / "run")
    rrd = tmp_path / "kept.rrd"
    rrd.write_text("mine")
    one_line(run_main(["view", run, "--save", rrd]), 2,
             f"--save {rrd}: already exists (use --force to overwrite)")
    assert rrd.read_text() == "mine"
    for option, name, command in (("--save", "dir.rrd", "view"),
                                  ("--mcap", "dir.mcap", "export")):
        (tmp_path / name).mkdir()
        one_line(run_main([command, run, option, tmp_path / name, "--force"]), 2,
                 f"{option} {tmp_path / name}: is a folder; expected the name of the file "
                 f"to write")


def test_a_recorder_started_by_hand_never_appends_to_a_users_file(tmp_path) -> None:
    (tmp_path / "frames.msgpack").write_bytes(b"mine")
    one_line(run_main(["recorder", PAPER, "--run-id", "demo", "--out", tmp_path]), 2,
             f"--out {tmp_path}: {tmp_path / 'frames.msgpack'} is not a file swarm wrote and "
             f"the recorder would replace it")
    assert (tmp_path / "frames.msgpack").read_bytes() == b"mine"


def test_a_sweeps_pruning_and_a_clusters_rewrite_remove_only_what_swarm_wrote(tmp_path
                                                                              ) -> None:
    """--keep-runs summary removed every file of a run directory, and a cluster sweep's
    client every file of one it wrote again, whoever wrote them (and the manifest)."""
    from swarm.apps import cluster
    from swarm.apps import sweep as sweep_mod

    d = tmp_path / "run"
    d.mkdir()
    for name in ("config.toml", "summary.json", "trajectory.npz", "frames.msgpack"):
        written(d / name)
    (d / "notes.txt").write_text("mine")
    sweep_mod.prune(d, "summary")
    assert sorted(p.name for p in d.iterdir()) == [files.MANIFEST, "config.toml", "notes.txt",
                                                   "summary.json"]
    assert files.listed(d) == {"config.toml", "summary.json"}
    cluster.write_run(d, {"config.toml": b"new", "summary.json": b"{}"})
    assert sorted(p.name for p in d.iterdir()) == [files.MANIFEST, "config.toml", "done",
                                                   "notes.txt", "summary.json"]
    assert (d / "config.toml").read_bytes() == b"new"


def test_an_empty_path_is_refused_not_taken_for_the_working_directory() -> None:
    """`--out $OUT` with OUT unset quoted: typer would take '' for '.'."""
    from swarm.apps.cli import empty_path

    assert empty_path(["up", "c.toml", "--out", ""]) == "--out"
    assert empty_path(["up", "c.toml", "--out="]) == "--out"
    assert empty_path(["export", "r", "--mcap", ""]) == "--mcap"
    assert empty_path(["up", "c.toml", "--out", "."]) is None
    assert empty_path(["up", "c.toml", "--set", ""]) is None
    assert empty_path(["up", "c.toml", "--out"]) is None  # (typer names the missing value)
