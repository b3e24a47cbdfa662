"""A command's folder: made (runs/<name>-<time> by default), locked for the command's whole
life (.swarm.lock), refused where it would replace what swarm did not write or mix a run with
a sweep, cleared with --force of only what swarm wrote there (swarm.files)."""

from __future__ import annotations

import errno
import fcntl
import os
from datetime import datetime
from pathlib import Path
from typing import Optional

from swarm.apps.console import fail
from swarm.config import clip_path

#: What a run writes in its directory: a folder holding one of these holds a run.
RUN_FILES = ("config.toml", "config.toml.part", "summary.json", "trajectory.npz", "frames.msgpack",
             "events.jsonl", "trajectories.png", "distances.png", "errors.png")
#: The lock file a swarm up (or sweep) holds in its directory for its whole run.
LOCK_FILE = ".swarm.lock"
_locks: list = []  # (path, open file, pid) of the locks held until this process ends


def _fresh_default(name: str) -> Path:
    """runs/<name>-<time>, made now; -2, -3, ... appended if that folder exists (two runs of
    one name started in the same second never share a folder)."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{name}-{stamp}"
    for k in range(1, 1000):
        out = base if k == 1 else base.with_name(f"{base.name}-{k}")
        try:
            out.mkdir(parents=True)
            return out
        except FileExistsError:
            continue
        except OSError as exc:
            fail(f"cannot create the run directory {clip_path(out)} ({exc.strerror}); "
                 f"choose one with --out")
    fail(f"cannot find a free run directory name {clip_path(base)}-<k>; choose one with --out")
    raise AssertionError  # unreachable: fail() exits


def lock_folder(out: Path, what: str = "--out") -> None:
    """Take the folder for this process's whole life: an exclusive lock (flock) on
    ``out/.swarm.lock``, which holds the owner's pid, removed by release_locks() as the
    process ends (a lock left by a process killed outright is stale: not held, it is taken
    again). Exit 2 if the folder cannot be written or another swarm process holds it (two
    runs started at once with one --out)."""
    shown = clip_path(out)
    path = out / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            fail(f"{what} {shown}: cannot write in it ({exc.strerror})")
        lock = os.fdopen(fd, "r+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                fail(f"{what} {shown}: cannot lock {LOCK_FILE} in it ({exc.strerror})")
            owner = lock.read(32).strip()
            lock.close()
            who = f" (pid {owner})" if owner.isdigit() else ""
            fail(f"{what} {shown}: another swarm process{who} is using this folder; wait for "
                 f"it to end or choose another {what}")
        if _same_file(path, lock):
            break
        lock.close()  # its owner removed it as it ended, between our open and our lock: anew
    if not os.access(out, os.W_OK | os.X_OK):  # the lock file may be older than a chmod
        lock.close()
        fail(f"{what} {shown}: cannot write in it (Permission denied)")
    try:
        lock.truncate(0)
        lock.write(f"{os.getpid()}\n")
        lock.flush()
    except OSError as exc:
        lock.close()
        fail(f"{what} {shown}: cannot write in it ({exc.strerror})")
    _locks.append((path, lock, os.getpid()))


def _same_file(path: Path, f) -> bool:
    """``path`` is (still) the file open as ``f``."""
    try:
        there, mine = os.stat(path, follow_symlinks=False), os.fstat(f.fileno())
    except OSError:
        return False
    return (there.st_dev, there.st_ino) == (mine.st_dev, mine.st_ino)


def release_locks() -> None:
    """Remove the lock files this process holds (removed while held, then let go: a process
    that opened one meanwhile finds it gone once it has the lock, and takes a new one)."""
    while _locks:
        path, lock, pid = _locks.pop()
        if pid == os.getpid() and _same_file(path, lock):
            try:
                path.unlink()
            except OSError:
                pass
        lock.close()


def _same_file_resumed(out: Path, name: str, config: Optional[Path]) -> None:
    """Exit 2 if ``out`` holds the copy (``name``) of another sweep or margin file than
    ``config``: its runs are named by their points alone, so another file's would be taken
    for this one's (a margin search of 1 s runs read the 2.5 s ones already there)."""
    import tomllib

    kept = out / name
    if config is None or not kept.is_file():
        return
    try:
        same = tomllib.loads(kept.read_text()) == tomllib.loads(Path(config).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        same = False
    if not same:
        fail(f"--out {clip_path(out)}: holds the results of another file (its {name} is not "
             f"{clip_path(Path(config))}); choose another --out, or give that file to resume")


def run_files(out: Path) -> list[str]:
    """The files of a run that ``out`` holds: of RUN_FILES, and every other file swarm wrote
    there (swarm.files: its figures over another run, its animation)."""
    from swarm import files

    mine = files.present(out)
    return [name for name in RUN_FILES if name in mine] + [name for name in mine
                                                           if name not in RUN_FILES]


def _kinds() -> dict[str, tuple[str, ...]]:
    """The files that make a folder a run's, a sweep's or a margin search's."""
    from swarm.apps import margin, sweep

    return {"run": RUN_FILES, "sweep": sweep.FILES, "margin search": margin.FILES}


def check_writes(folder: Path, names, what: str, where: str, instead: Optional[str],
                 source: Optional[Path] = None) -> None:
    """Exit 2 if ``folder`` holds a file of one of ``names`` that swarm did not write (not in
    its .swarm-files), which ``what`` would replace: ``where`` starts the line (an option and
    its value), ``instead`` ends it (what to do). ``source``, the file being run, may be there
    under its own name (a sweep's sweep.toml, copied onto itself: nothing is written)."""
    from swarm import files

    for name in files.foreign(folder, names):
        path = folder / name
        try:
            if source is not None and path.samefile(source):
                continue
        except OSError:
            pass
        fail(f"{where}{clip_path(path)} is not a file swarm wrote and {what} would replace it; "
             f"move it away{f' or {instead}' if instead else ''}")


def _listed(names: list[str], most: int = 6) -> str:
    return ", ".join(names[:most]) + (f", and {len(names) - most} more" if len(names) > most
                                      else "")


def prepare_out(out: Optional[Path], cfg: Optional[dict], force: bool = False,
                config: Optional[Path] = None, kind: str = "run", writes: tuple = ()) -> Path:
    """The directory of a run (or of a sweep or a margin search: ``kind``), made, locked for
    this process and checked writable (exit 2 if not). Refused, with or without ``force``: a
    folder holding a file of a name the command writes (the kind's, and ``writes``) that
    swarm did not write (a user's config.toml; swarm.files), or a folder of another kind (a
    run into a sweep's folder).
    A run's folder that holds a run already (files swarm wrote there) is refused unless
    ``force``, which removes every file swarm wrote there first, and only those; a folder of
    other files only is fine, and so is one whose only file swarm wrote is ``config`` itself
    (a run directory prepared and never run, as a sweep's processes engine makes). A sweep's
    or margin search's folder is resumed: what is there stays."""
    from swarm import files

    if out is None:
        out = _fresh_default(cfg["run"]["name"] if cfg else "run")
    else:
        shown = clip_path(out)
        if out.exists() and not out.is_dir():
            fail(f"--out {shown}: expected a directory, found a file")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            fail(f"--out {shown}: cannot create it ({exc.strerror})")
    lock_folder(out)
    kinds = _kinds()
    check_writes(out, (*kinds[kind], *writes), "a run" if kind == "run" else f"the {kind}",
                 f"--out {clip_path(out)}: ", "choose another --out",
                 source=config if kind != "run" else None)
    mine = files.present(out)
    for other, names in kinds.items():
        found = [name for name in names if name in mine]
        if other != kind and found:
            fail(f"--out {clip_path(out)}: holds a {other} ({_listed(found)}); a {kind} needs "
                 f"a folder of its own: choose another --out")
    if kind != "run":
        _same_file_resumed(out, kinds[kind][0], config)
        return out
    found = run_files(out)
    if found == ["config.toml"] and config is not None:
        try:
            if (out / "config.toml").samefile(config):
                found = []
        except OSError:
            pass
    if found and not force:
        fail(f"--out {clip_path(out)}: holds a run already ({_listed(found)}); use --force "
             f"to replace it, or choose another --out")
    if found:
        try:
            files.clear(out)
        except OSError as exc:
            fail(f"--out {clip_path(out)}: cannot remove {Path(exc.filename or '?').name} of "
                 f"the run there ({exc.strerror})")
    return out
