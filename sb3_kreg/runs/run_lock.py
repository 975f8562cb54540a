"""The lock of a run folder (``<run_dir>/.lock``): held by the process training the run, so that a second one
refuses to start (:class:`RunLock`, :class:`RunBusyError`).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from filelock import FileLock, Timeout

from sb3_kreg.runs.run_folder import LOCK

__all__ = ["RunBusyError", "RunLock"]


class RunBusyError(RuntimeError):
    """Another process holds the run folder's lock."""


class RunLock:
    """An exclusive lock on ``<run_dir>/.lock`` (the ``filelock`` package: ``flock`` on Unix, ``msvcrt`` locking
    on Windows), released when the process ends, even by SIGKILL. The holder writes its pid into the file, so
    that a process refused names it.

    :param run_dir: the run folder (must exist when the lock is taken).
    """

    def __init__(self, run_dir: Path):
        self.path = run_dir / LOCK
        self._lock = FileLock(str(self.path), timeout=0)

    def acquire(self) -> None:
        """Take the lock, or raise :class:`RunBusyError` naming the holder's pid."""
        if self.held:
            return
        try:
            self._lock.acquire(timeout=0)
        except Timeout:
            raise RunBusyError(
                f"run {str(self.path.parent)!r} is being trained by another process (pid {self.holder()})"
            ) from None
        # Best effort: where the lock bars writing to its file (Windows), the pid stays unknown.
        with contextlib.suppress(OSError), open(self.path, "r+") as file:
            file.truncate()
            file.write(str(os.getpid()))

    def holder(self) -> str:
        """The pid the holder wrote, ``?`` if it cannot be read."""
        try:
            return self.path.read_text().strip() or "?"
        except (OSError, UnicodeDecodeError):
            return "?"

    def release(self) -> None:
        """Release the lock (nothing happens if this object does not hold it)."""
        if self.held:
            self._lock.release(force=True)

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return bool(self._lock.is_locked)

    def locked_now(self) -> bool | None:
        """Whether some process holds the lock, read from the kernel's lock table without touching the lock
        (Linux ``/proc/locks``), so that a process about to take it is never refused because of the look.
        ``None`` where the table cannot be read (other systems): unknown. A lock file that does not exist is
        not held.
        """
        try:
            stat = self.path.stat()
        except FileNotFoundError:
            return False
        except OSError:
            return None
        try:
            table = Path("/proc/locks").read_text()
        except OSError:
            return None
        device = f"{os.major(stat.st_dev):02x}:{os.minor(stat.st_dev):02x}:{stat.st_ino}"
        return any(
            len(fields) > 5 and fields[1] == "FLOCK" and fields[5] == device
            for fields in (line.split() for line in table.splitlines())
        )

    def held_elsewhere(self) -> bool:
        """Whether another process holds the lock now (checked by taking and releasing it; the folder must exist)."""
        if self.held:
            return False
        try:
            self.acquire()
        except RunBusyError:
            return True
        self.release()
        return False
