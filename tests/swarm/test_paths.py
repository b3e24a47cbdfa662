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
from swarm import config
from swarm.apps import cli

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
    cli.release_locks()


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


def test_a_run_id_of_a_role_started_by_hand_is_checked() -> None:
    proc = swarm("agent", PAPER, "--id", "2", "--run-id", "demo/**")
    one_line(proc, 2, "--run-id: expected a name", "at most 80 characters", "'demo/**'")


def test_the_default_folder_is_under_runs_and_fresh(tmp_path, monkeypatch) -> None:
    """Two runs of one name started in the same second got the same folder."""
    monkeypatch.chdir(tmp_path)
    first = cli.prepare_out(None, {"run": {"name": "paper"}})
    second = cli.prepare_out(None, {"run": {"name": "paper"}})
    assert first != second and first.parent == second.parent == Path("runs")
    assert first.name.startswith("paper-") and second.name.startswith(first.name)


# ---- --out holding a run ----------------------------------------------------------------------


@pytest.mark.parametrize("name", cli.RUN_FILES)
def test_a_folder_holding_a_run_is_refused(tmp_path, capsys, name: str) -> None:
    (tmp_path / name).write_bytes(b"recorded")
    code, err = in_process_fails(lambda: cli.prepare_out(tmp_path, None), capsys)
    assert code == 2
    assert err == (f"error: --out {tmp_path}: holds a run already ({name}); use --force to "
                   f"replace it, or choose another --out")
    assert (tmp_path / name).read_bytes() == b"recorded"  # nothing lost


def test_force_removes_the_runs_files_and_nothing_else(tmp_path) -> None:
    for name in cli.RUN_FILES:
        (tmp_path / name).write_text("old")
    (tmp_path / "notes.txt").write_text("mine")
    assert cli.prepare_out(tmp_path, None, force=True) == tmp_path
    assert sorted(p.name for p in tmp_path.iterdir()) == [cli.LOCK_FILE, "notes.txt"]


def test_an_empty_folder_or_one_of_other_files_is_fine(tmp_path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert cli.prepare_out(tmp_path / "empty", None) == tmp_path / "empty"
    assert cli.prepare_out(tmp_path / "other", None) == tmp_path / "other"
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_a_prepared_folder_holding_only_the_config_being_run_is_fine(tmp_path, capsys) -> None:
    """What swarm sweep's processes engine does: write DIR/config.toml, swarm up it into DIR."""
    (tmp_path / "config.toml").write_text(PAPER.read_text())
    assert cli.prepare_out(tmp_path, None, config=tmp_path / "config.toml") == tmp_path
    cli.release_locks()
    code, _ = in_process_fails(lambda: cli.prepare_out(tmp_path, None, config=PAPER), capsys)
    assert code == 2  # another config into a folder holding one: refused
    (tmp_path / "summary.json").write_text("{}")  # and once it holds results, refused too
    code, _ = in_process_fails(
        lambda: cli.prepare_out(tmp_path, None, config=tmp_path / "config.toml"), capsys)
    assert code == 2


def test_out_that_is_a_file(tmp_path, capsys) -> None:
    (tmp_path / "f").write_text("")
    code, err = in_process_fails(lambda: cli.prepare_out(tmp_path / "f", None), capsys)
    assert code == 2 and "expected a directory, found a file" in err


@pytest.mark.slow
def test_cli_refuses_a_run_directory_and_force_replaces_it(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert up(out).returncode == 0
    recorded = lambda: {p.name: p.read_bytes() for p in out.iterdir()  # noqa: E731
                        if p.name != cli.LOCK_FILE}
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
    with open(folder / cli.LOCK_FILE, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.truncate(0)
        lock.write("4242\n")
        lock.flush()
        yield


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
    assert sorted(p.name for p in out.iterdir()) == [cli.LOCK_FILE]  # nothing written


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
    assert not (out / cli.LOCK_FILE).exists()  # Ctrl-C: the folder is free, and looks it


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
    assert (out / "summary.json").is_file() and not (out / cli.LOCK_FILE).exists()
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 60\n[grid]\n"run.seed" = [1, 2]\n')
    folder = tmp_path / "sweep"
    sweep = subprocess.Popen([sys.executable, "-m", "swarm", "sweep", str(sweep_file), "--out",
                              str(folder), "--jobs", "1", "--engine", "inprocess"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    assert _ends_by(sweep, lambda: (folder / "runs").is_dir() and any(
        (d / "config.toml").exists() for d in (folder / "runs").iterdir()), signal.SIGTERM) == 143
    assert (folder / "sweep.toml").is_file() and not (folder / cli.LOCK_FILE).exists()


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
            cli._terminated.append(signal.SIGTERM)
        if isinstance(end, BaseException):
            raise end
        return end(cfg, directory, **kwargs)

    monkeypatch.setattr(inprocess, "run", run)
    monkeypatch.setattr(cli, "_exit_quietly", sys.exit)  # not os._exit: this is the test's
    for code in ends:
        out = tmp_path / str(code)
        done = run_main(["up", PAPER, "--engine", "inprocess", "--no-plots", "--out", out,
                         *SHORT])
        cli._terminated.clear()
        assert done.returncode == code, done.stderr
        assert (out / "config.toml").is_file() and not (out / cli.LOCK_FILE).exists(), code


def test_a_stale_lock_is_taken_and_then_removed(tmp_path: Path) -> None:
    """A lock left by a process killed outright (SIGKILL) is held by none: it is taken."""
    (tmp_path / cli.LOCK_FILE).write_text("4242\n")
    cli.lock_folder(tmp_path)
    assert (tmp_path / cli.LOCK_FILE).read_text() == f"{os.getpid()}\n"
    cli.release_locks()
    assert not (tmp_path / cli.LOCK_FILE).exists()


def test_a_lock_removed_as_it_is_taken_is_taken_anew(tmp_path, monkeypatch) -> None:
    """The owner removes its lock file as it ends: a process that opened that file just
    before holds a lock on a file no longer there; it takes a new one instead, or two
    processes would each hold a lock of one folder."""
    path = tmp_path / cli.LOCK_FILE
    real = fcntl.flock
    calls = []

    def flock(f, op):
        if not calls:  # the owner, ending between our open and our flock
            path.unlink()
            path.write_text("")
        calls.append(os.fstat(f.fileno()).st_ino)
        return real(f, op)

    monkeypatch.setattr(cli.fcntl, "flock", flock)
    cli.lock_folder(tmp_path)
    assert len(calls) == 2 and calls[1] == path.stat().st_ino != calls[0]
    monkeypatch.setattr(cli.fcntl, "flock", real)
    with pytest.raises(typer.Exit):  # the lock held is the one there
        cli.lock_folder(tmp_path)


def test_a_lock_file_replaced_meanwhile_is_not_removed(tmp_path: Path) -> None:
    """release_locks removes the lock file it holds, not one another process made since."""
    cli.lock_folder(tmp_path)
    (tmp_path / cli.LOCK_FILE).unlink()
    (tmp_path / cli.LOCK_FILE).write_text("4343\n")
    cli.release_locks()
    assert (tmp_path / cli.LOCK_FILE).read_text() == "4343\n"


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
        cli.up(PAPER, engine=cli.Engine.inprocess, out=out, set_=["run.duration=0.05"],
               mode=None, fail_on_collision=False, plots=False, live=False, run_id=None,
               listen=[], connect=[], external=[], force=False)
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


def test_a_recorder_started_by_hand_needs_a_folder_it_can_write(tmp_path: Path) -> None:
    proc = swarm("recorder", PAPER, "--run-id", "demo", "--out", tmp_path / "nope")
    one_line(proc, 2, "--out", "expected a folder this process can write in")


# ---- swarm sweep --------------------------------------------------------------------------------


def test_sweep_given_a_run_config_says_so(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    proc = swarm("sweep", PAPER, "--out", out)
    one_line(proc, 2, f"{PAPER}: this looks like a run config (it has run, controller, agents)",
             'a sweep file names its run config in base = "..."', "[grid]",
             f"swarm up {PAPER}")
    assert not out.exists()


def test_sweep_out_that_cannot_be_written(tmp_path: Path) -> None:
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nduration = 0.05\n[grid]\n"run.seed" = [1]\n')
    folder = tmp_path / "locked"
    folder.mkdir()
    with unwritable(folder):
        proc = swarm("sweep", sweep_file, "--out", folder, "--no-report")
    one_line(proc, 2, f"--out {folder}: cannot write in it")


def test_a_sweep_name_follows_the_run_name_rule(tmp_path: Path) -> None:
    """A sweep's name is printed through rich: '[/]' in it was a MarkupError traceback."""
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{PAPER}"\nname = "a [/] b"\nduration = 0.05\n'
                          f'[grid]\n"run.seed" = [1]\n')
    proc = swarm("sweep", sweep_file, "--out", tmp_path / "out", "--no-report")
    one_line(proc, 2, f"{sweep_file}: name: expected a name of letters", "got 'a [/] b'")
    assert not (tmp_path / "out").exists()
