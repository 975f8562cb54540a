"""The exit statuses of the ``sb3-kreg`` command, which a sweep reads back from the runs it starts (processes
or Ray tasks).

======  ==============================================================================
status  meaning
======  ==============================================================================
0       success (a run finished, or was finished already)
1       a sweep with failed runs
2       a bad command line or config; nothing written
3       training stopped on a non-finite value (its last checkpoint is kept)
4       a sweep that left work for a later one (runs not started or stopped at its ``--time-limit``, runs another
        process trains, or its robustness step); nothing failed: rerun it to go on
74      a file cannot be written or read (disk full, read-only folder): ``EX_IOERR``
75      the run is busy: another process trains it (``EX_TEMPFAIL``)
130     interrupted (Ctrl-C); the run resumes from its last checkpoint
141     the reader of its output went away (``sb3-kreg ... | head``), as a shell reports SIGPIPE
======  ==============================================================================
"""

from __future__ import annotations

__all__ = [
    "EXIT_BROKEN_PIPE",
    "EXIT_BUSY",
    "EXIT_CONFIG",
    "EXIT_FAILED",
    "EXIT_INCOMPLETE",
    "EXIT_INTERRUPTED",
    "EXIT_IO",
    "EXIT_NON_FINITE",
    "EXIT_OK",
    "os_error_message",
    "result_exit_code",
]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_CONFIG = 2
EXIT_NON_FINITE = 3
EXIT_INCOMPLETE = 4
EXIT_IO = 74
EXIT_BUSY = 75
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141

_BY_STATUS = {
    "finished": EXIT_OK,
    "already_finished": EXIT_OK,
    "valid": EXIT_OK,
    "interrupted": EXIT_INTERRUPTED,
    "non_finite": EXIT_NON_FINITE,
}


def result_exit_code(status: str) -> int:
    """The exit status of a run that ended with ``status`` (:attr:`sb3_kreg.runs.runner.RunResult.status`).

    :param status: ``finished``, ``already_finished``, ``valid``, ``interrupted`` or ``non_finite``.
    :raises ValueError: for another status.
    """
    if status not in _BY_STATUS:
        raise ValueError(f"status: expected one of {list(_BY_STATUS)}, got {status!r}")
    return _BY_STATUS[status]


def os_error_message(error: OSError) -> str:
    """One line for an :class:`OSError` that ends a command (status 74): the file, the system's reason, and
    what to do.

    :param error: the error.
    """
    import errno

    where = f" {error.filename!r}" if error.filename else ""
    reason = error.strerror or str(error)
    advice = {
        errno.ENOSPC: "free disk space there, then run the same command again (a run resumes from its last checkpoint)",
        errno.EDQUOT: "free space within your disk quota, then run the same command again",
        errno.EROFS: "the file system is read-only: choose a writable folder (--run_dir, --root or --output)",
        errno.EACCES: "you may not write there: choose a folder you can write (--run_dir, --root or --output)",
        errno.EPERM: "you may not write there: choose a folder you can write (--run_dir, --root or --output)",
    }.get(error.errno or 0, "check the path and the disk, then run the same command again")
    return f"cannot access{where}: {reason}; {advice}"
