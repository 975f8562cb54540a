"""Crash-safe file writes: a reader, or a process killed mid-write, never sees half a file.

- :func:`atomic_write`: write a file through a callback into a temporary file next to it, ``fsync`` it,
  then ``os.replace`` it over the target, and ``fsync`` the folder.
- :func:`atomic_write_text`: the same for a string.
- :func:`atomic_write_folder`: the same for a folder of files (a checkpoint).
- :func:`write_synced`: write a file and ``fsync`` it (the files inside such a folder).
- :func:`fsync_dir`: make a rename in a folder durable.

The temporary file (or folder) lives in the target's folder (a rename is atomic only within one file system)
and is named ``.<name>.tmp-<pid>``; one left behind by a killed process is harmless and ignored by readers.

Example:

>>> import tempfile, pathlib
>>> folder = pathlib.Path(tempfile.mkdtemp())
>>> atomic_write_text(folder / "done", "finished\\n")
>>> (folder / "done").read_text()
'finished\\n'
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_write",
    "atomic_write_folder",
    "atomic_write_text",
    "fsync_dir",
    "remove_folder",
    "temporary_name",
    "write_synced",
]


def temporary_name(path: Path) -> Path:
    """The temporary file :func:`atomic_write` uses for ``path`` in this process.

    :param path: the target file.
    """
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (renames, new files) to disk; a no-op where folders cannot be opened.

    :param folder: the folder.
    """
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_synced(path: str | os.PathLike, write: Callable[[Any], object]) -> None:
    """Write a file through a callback and ``fsync`` it (not atomic by itself: see :func:`atomic_write`).

    :param path: the file.
    :param write: called with the file opened for binary writing.
    """
    with open(path, "wb") as file:
        write(file)
        file.flush()
        os.fsync(file.fileno())


def atomic_write(path: str | os.PathLike, write: Callable[[Any], object]) -> None:
    """Write ``path`` atomically: ``write(file)`` fills a temporary file, which then replaces ``path``.

    If ``write`` raises (or the process dies), ``path`` keeps its previous content and the temporary file is
    removed (a killed process's stays, under its own name).

    :param path: the target file; its folder must exist.
    :param write: called with the temporary file opened for binary writing.
    """
    target = Path(path)
    tmp = temporary_name(target)
    try:
        write_synced(tmp, write)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(target.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically (UTF-8).

    :param path: the target file; its folder must exist.
    :param text: the content.
    """
    data = text.encode("utf-8")
    atomic_write(path, lambda file: file.write(data))


def remove_folder(path: str | os.PathLike) -> None:
    """Delete a folder so that no one ever sees it half deleted: it is first renamed to a hidden name next to
    it (one atomic step), then removed. A process killed in between leaves only that hidden folder.

    :param path: the folder (nothing happens if it does not exist).
    """
    import shutil

    target = Path(path)
    if not target.exists():
        return
    trash = target.with_name(f".{target.name}.trash-{os.getpid()}")
    if trash.exists():
        shutil.rmtree(trash, ignore_errors=True)
    os.replace(target, trash)
    shutil.rmtree(trash, ignore_errors=True)


def atomic_write_folder(path: str | os.PathLike, fill: Callable[[Path], object]) -> None:
    """Write the folder ``path`` atomically: ``fill(folder)`` writes its files (with :func:`write_synced`) into a
    temporary folder next to it, which then replaces ``path``.

    If ``fill`` raises (or the process dies), ``path`` is as it was and the temporary folder is removed. An
    existing ``path`` is deleted just before the rename (a folder cannot be renamed over a full one).

    :param path: the target folder; its parent must exist.
    :param fill: called with the temporary folder, empty.
    """
    import shutil

    target = Path(path)
    tmp = temporary_name(target)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        fill(tmp)
        fsync_dir(tmp)
        remove_folder(target)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(target.parent)
