"""What swarm wrote in a folder, so that it replaces or removes those files and no other.

Every file that swarm writes into a folder of results (a run directory, a sweep's or a margin
search's folder, the folder of ``swarm plot --to``) is first named in that folder's manifest,
``.swarm-files``, one name a line, by :func:`claim`. A file of that name which is there and
not named in the manifest is someone else's (a user's config, notes, a figure): no writer
replaces it (:func:`claim` raises NotOurs, and the commands refuse it before they start), and
:func:`clear` (``swarm up --force``) leaves it where it is."""

from __future__ import annotations

import errno
import os
from collections.abc import Iterable
from pathlib import Path

#: The manifest of a folder: the names of the files swarm wrote there, one a line.
MANIFEST = ".swarm-files"


class NotOurs(FileExistsError):
    """A file of the name a writer is about to write is there, and swarm did not write it."""

    def __init__(self, path: Path):
        super().__init__(errno.EEXIST, "a file swarm did not write", str(path))

    def __reduce__(self):  # raised in a sweep's worker process, it travels back whole
        return type(self), (self.filename,)


def listed(folder: Path) -> set[str]:
    """The names ``folder``'s manifest lists (none if it has no manifest)."""
    try:
        text = (Path(folder) / MANIFEST).read_text()
    except (FileNotFoundError, NotADirectoryError):
        return set()
    return {line for line in text.splitlines() if line}


def present(folder: Path) -> list[str]:
    """The listed names that are in ``folder`` now, sorted."""
    return sorted(name for name in listed(folder) if os.path.lexists(Path(folder) / name))


def foreign(folder: Path, names: Iterable[str]) -> list[str]:
    """Those of ``names`` that are in ``folder`` but not listed: files swarm did not write."""
    mine = listed(folder)
    return [name for name in names
            if name not in mine and os.path.lexists(Path(folder) / name)]


def claim(path: Path) -> Path:
    """Name ``path`` in its folder's manifest, before it is written; returns ``path``. Raises
    NotOurs if a file is there under that name that the manifest does not list."""
    path = Path(path)
    folder, name = path.parent, path.name
    if name in listed(folder):
        return path
    if os.path.lexists(path):
        raise NotOurs(path)
    with open(folder / MANIFEST, "a") as f:  # one short append: whole, beside other writers
        f.write(name + "\n")
    return path


def discard(path: Path) -> None:
    """Remove ``path`` if the manifest of its folder lists it (a file of that name that swarm
    did not write stays)."""
    path = Path(path)
    if path.name in listed(path.parent):
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def clear(folder: Path, keep: Iterable[str] = ()) -> list[str]:
    """Remove every listed file of ``folder`` but those named in ``keep``; the manifest then
    lists the kept ones that are there. Returns the names removed. Raises OSError (its
    ``filename`` the file) if one cannot be removed."""
    folder = Path(folder)
    keep = set(keep)
    removed, kept = [], []
    for name in sorted(listed(folder)):
        path = folder / name
        if name in keep:
            if os.path.lexists(path):
                kept.append(name)
            continue
        try:
            path.unlink()
            removed.append(name)
        except FileNotFoundError:
            pass
    manifest = folder / MANIFEST
    if kept:
        part = folder / f"{MANIFEST}.part"
        part.write_text("".join(f"{name}\n" for name in kept))
        part.replace(manifest)
    else:
        try:
            manifest.unlink()
        except FileNotFoundError:
            pass
    return removed


def copy_in(source: Path, path: Path) -> Path:
    """``path`` gets the text of ``source`` (a sweep's or a margin search's file, kept beside
    its results), named in the manifest; nothing is written where ``path`` is ``source``
    itself (a file run from the folder it writes in)."""
    path = Path(path)
    try:
        if path.samefile(source):
            return path
    except OSError:
        pass
    claim(path).write_text(Path(source).read_text())
    return path
