"""A sweep's small result files copied into a results folder, for committing (``sb3-kreg collect``).

:func:`collect_results` copies, from every run folder below a sweep folder (or from one run folder, or a
robustness output folder), ``config.yml``, ``scores.csv``, ``best.json`` and ``done``, and the sweep's
``sweep.yml``, ``experiment.yml`` and ``robustness.csv``; never models, replay buffers, checkpoints or
TensorBoard events. From each run's TensorBoard events it writes ``training.csv`` (the critic's value
estimate, critic loss and distance to the prior per epoch: :mod:`sb3_kreg.runs.training_log`). Rerun it as runs
finish; ``sb3-kreg plot`` and ``sb3-kreg report`` (``make results``) then draw every figure and table from the
results folder alone.

**Crash-safe.** Every input is read and checked before anything is written, so a corrupt input (a
``scores.csv`` cut short, a ``config.yml`` that is not YAML) raises one error and leaves the results folder as
it was. Each file is then replaced atomically (:func:`~sb3_kreg.common.atomic.atomic_write`): a process killed
while collecting leaves every result file whole, old or new. Nothing in the results folder is ever deleted, and
a file whose content is unchanged is not rewritten.

Temporary and trash entries (names starting with ``.``, see :mod:`sb3_kreg.common.atomic`) and ``checkpoints/``
folders are skipped.

**Back into a runs folder.** :func:`restore_results` is the way back (``sb3-kreg restore``): on a machine whose
run folders are gone it puts the finished runs of a results folder into a new sweep folder, so that the same
``sb3-kreg sweep`` trains only the runs that had not finished.
"""

from __future__ import annotations

import errno
import functools
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from sb3_kreg.common.atomic import atomic_write, fsync_dir, temporary_name, write_synced
from sb3_kreg.config import ConfigError
from sb3_kreg.config.safe_yaml import YamlError, load_yaml_file
from sb3_kreg.runs.run_folder import (
    BEST,
    CHECKPOINTS,
    CONFIG,
    DONE,
    EXPERIMENT_COPY,
    MARKER,
    ROBUSTNESS_CSV,
    SCORES,
    SWEEP_FILE,
    TRAINING_LOG,
    is_finished,
    read_sweep_record,
    write_run_marker,
)
from sb3_kreg.runs.run_lock import RunBusyError, RunLock
from sb3_kreg.runs.run_state import inspect_run
from sb3_kreg.runs.scores import read_scores
from sb3_kreg.runs.training_log import read_training_log, training_csv_text

__all__ = ["COLLECTED_FILES", "RestoreSummary", "collect_results", "restore_results"]

#: The files copied as they are, wherever they are below the runs folder.
COLLECTED_FILES = (CONFIG, SCORES, BEST, DONE, SWEEP_FILE, EXPERIMENT_COPY, ROBUSTNESS_CSV)
#: Those of them that a run folder holds.
_RUN_FILES = (CONFIG, SCORES, BEST, DONE)


@dataclass(frozen=True)
class _Write:
    """One result file to write: its content, and the file it is a copy of (``None``: made here)."""

    destination: Path
    content: bytes
    source: Path | None


def _skipped(relative: Path) -> bool:
    """Whether a path below the runs folder is a checkpoint's or a temporary/trash entry's."""
    return any(part == CHECKPOINTS or part.startswith(".") for part in relative.parts)


def _check_folders(runs_dir: Path, results_dir: Path) -> None:
    """Refuse a runs folder that is missing, and a results folder that is the runs folder, inside it, or holds
    runs (the arguments swapped)."""
    if not runs_dir.exists():
        raise ConfigError(f"runs folder {str(runs_dir)!r} does not exist: expected a sweep, run or robustness folder")
    if not runs_dir.is_dir():
        raise ConfigError(f"runs folder {str(runs_dir)!r} is not a folder: expected a sweep, run or robustness folder")
    _check_destination(results_dir, "results", runs_dir, "runs")
    _refuse_runs_in(results_dir, first="runs")


def _check_destination(destination: Path, kind: str, source: Path, source_kind: str) -> None:
    """Refuse a destination folder that is a file, the source folder, or inside it."""
    if destination.exists() and not destination.is_dir():
        raise ConfigError(f"{kind} folder {str(destination)!r} exists and is not a folder")
    resolved, inside = destination.resolve(), source.resolve()
    if resolved == inside or inside in resolved.parents:
        raise ConfigError(
            f"{kind} folder {str(destination)!r} is {str(source)!r} or inside it: expected a folder outside the "
            f"{source_kind} folder (e.g. {kind}/<sweep>)"
        )


def _refuse_runs_in(results_dir: Path, first: str) -> None:
    """Refuse a results folder that holds runs: the two folders given the other way round."""
    if results_dir.is_dir() and any(results_dir.rglob(MARKER)):
        raise ConfigError(
            f"results folder {str(results_dir)!r} holds runs ({MARKER} files): it is a runs folder, not a results "
            f"folder; are the two arguments swapped? (the {first} folder comes first)"
        )


def _epoch_steps(config: Path) -> int:
    """``hyperparams.epoch_steps`` of a run's ``config.yml``, checked."""
    try:
        data = load_yaml_file(config)
    except YamlError as error:
        raise ConfigError(str(error)) from None
    hyperparams = data.get("hyperparams") if isinstance(data, dict) else None
    value = hyperparams.get("epoch_steps") if isinstance(hyperparams, dict) else None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{config}: hyperparams.epoch_steps is {value!r}, expected an integer >= 1 (a run config)")
    return value


def _plan(
    runs_dir: Path, results_dir: Path, echo: Callable[[str], object] | None, finished_only: bool = False
) -> tuple[list[_Write], int]:
    """Read and check every input: the files to write, and the number of run folders they come from (with
    ``finished_only``, an unfinished run's folder gives only its ``config.yml`` and is not counted)."""
    writes: list[_Write] = []
    run_dirs: set[Path] = set()
    for path in sorted(runs_dir.rglob("*")):
        relative = path.relative_to(runs_dir)
        if path.name not in COLLECTED_FILES or not path.is_file() or _skipped(relative):
            continue
        if finished_only and path.name in _RUN_FILES and not is_finished(path.parent):
            if path.name == CONFIG:  # a sweep plans every run's config: the record of what it will train
                writes.append(_Write(results_dir / relative, path.read_bytes(), path))
            continue
        if path.name == SCORES:
            read_scores(path)  # a corrupt scores.csv is refused before anything is written
        if path.name in (CONFIG, SCORES):
            run_dirs.add(path.parent)
        writes.append(_Write(results_dir / relative, path.read_bytes(), path))
    for run_dir in sorted(run_dirs):
        state = inspect_run(run_dir, strict=False)  # what the folder holds, read once
        if not state.scored or state.config is None:
            continue
        epoch_steps = _epoch_steps(state.config)
        try:
            text = training_csv_text(run_dir, epoch_steps)
        except FileNotFoundError as error:  # no TensorBoard events (yet), or a restored run's
            own = run_dir / TRAINING_LOG
            if own.is_file() and not own.is_symlink():  # a restored run keeps the training.csv it came with
                writes.append(_Write(results_dir / run_dir.relative_to(runs_dir) / TRAINING_LOG, own.read_bytes(), own))
            elif echo is not None:
                echo(f"no {TRAINING_LOG} for {run_dir}: {error}")
            continue
        destination = results_dir / run_dir.relative_to(runs_dir) / TRAINING_LOG
        writes.append(_Write(destination, text.encode("utf-8"), None))
    return writes, len(run_dirs)


def _write_bytes(content: bytes, file: BinaryIO) -> None:
    file.write(content)


def collect_results(
    runs_dir: Path,
    results_dir: Path,
    echo: Callable[[str], object] | None = print,
    finished_only: bool = False,
) -> int:
    """Copy the small result files of a sweep (or run, or robustness) folder into a results folder.

    See the module docstring for the files. Rerunning it is safe: unchanged files are left alone, changed ones
    replaced, nothing deleted.

    :param runs_dir: the sweep folder (e.g. ``runs/fig2-cpu``), a run folder, or a robustness output folder.
    :param results_dir: the folder to copy into (e.g. ``results/fig2-cpu``); made if missing.
    :param echo: where the note on a run without TensorBoard events (no ``training.csv`` yet) goes; ``None``:
        nowhere.
    :param finished_only: copy only the finished runs' files, and of the others only their ``config.yml``, so
        that a study's runs can be committed as they finish while others train (what an earlier collect copied
        of a run still training stays).
    :return: the number of run folders collected (a folder with a ``config.yml`` or ``scores.csv``; with
        ``finished_only``, a finished one).
    :raises ConfigError: when ``runs_dir`` is missing or holds no result file, when ``results_dir`` is inside it
        or holds runs, or when an input is corrupt (nothing is written then).
    """
    runs_dir, results_dir = Path(runs_dir), Path(results_dir)
    _check_folders(runs_dir, results_dir)
    writes, n_runs = _plan(runs_dir, results_dir, echo, finished_only)
    if not writes:
        raise ConfigError(
            f"runs folder {str(runs_dir)!r} holds no result file ({', '.join(COLLECTED_FILES)}): expected a sweep "
            "folder, a run folder or a robustness output folder"
        )
    for write in writes:
        if write.destination.is_file() and write.destination.read_bytes() == write.content:
            continue
        write.destination.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(write.destination, functools.partial(_write_bytes, write.content))
        if write.source is not None:
            shutil.copystat(write.source, write.destination)  # as a copy keeps them: times, mode
    return n_runs


#: What a finished run folder gets back from its results folder (``done`` last, so a run is finished only once
#: its other files are there); the sweep's own files (:data:`SWEEP_FILE`, :data:`EXPERIMENT_COPY`) go to its root.
RESTORED_FILES = (CONFIG, SCORES, BEST, TRAINING_LOG, DONE)


@dataclass(frozen=True)
class RestoreSummary:
    """What :func:`restore_results` did.

    :param restored: the run folders it wrote (finished runs), including folders a sweep had only planned.
    :param kept: finished run folders that were already in the runs folder, left as they were.
    :param resuming: unfinished run folders already in the runs folder with progress of their own (scores or a
        checkpoint) or busy in a sweep, left as they were: they resume, and a later ``collect`` replaces the
        committed run with theirs.
    :param unfinished: run folders of the results folder without ``done``: not restored (their checkpoints are
        not in a results folder, so the sweep trains them from the start).
    :param other_config: run folders a sweep has planned with another config than the finished run's (a changed
        experiment), left as they were: the sweep trains them.
    """

    restored: tuple[Path, ...]
    kept: tuple[Path, ...]
    resuming: tuple[Path, ...]
    unfinished: tuple[Path, ...]
    other_config: tuple[Path, ...] = ()


@dataclass(frozen=True)
class _FinishedRun:
    """A finished run of a results folder, read and checked: its folder (relative) and its files' contents."""

    relative: Path
    files: dict[str, bytes]


#: The files a finished run of a results folder must have (the others of :data:`RESTORED_FILES` are optional).
_REQUIRED = (CONFIG, SCORES, DONE)


def _read_result_file(path: Path, where: str) -> bytes:
    """The bytes of one result file, refused when it is not a regular file or cannot be read."""
    if not path.is_file():
        raise ConfigError(f"{where}: {path} is not a regular file: expected the file collect writes")
    try:
        return path.read_bytes()
    except OSError as error:
        raise ConfigError(f"{where}: {path} cannot be read ({error.strerror or type(error).__name__})") from None


def _check_json_record(path: Path, content: bytes, what: str) -> None:
    """Refuse a JSON record (``done``, ``best.json``) that is not a JSON object."""
    import json

    try:
        record = json.loads(content.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as error:
        raise ConfigError(f"{path}: cannot be read ({type(error).__name__}): expected {what}") from None
    if not isinstance(record, dict):
        raise ConfigError(f"{path}: expected {what} (a JSON object)")


def _check_training_log(path: Path, content: bytes) -> None:
    """Refuse a ``training.csv`` that is not the CSV :mod:`sb3_kreg.runs.training_log` writes."""
    try:
        read_training_log(content.decode("utf-8-sig"), str(path))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text: expected a training log") from None
    except ValueError as error:
        raise ConfigError(str(error)) from None


def _finished_results(results_dir: Path) -> tuple[list[_FinishedRun], list[Path]]:
    """The run folders of a results folder, read and checked: the finished runs (with their files' contents)
    and the unfinished ones (relative)."""
    from sb3_kreg.config import RunSpec

    where = f"results folder {str(results_dir)!r}"
    for path in results_dir.rglob("*"):
        if path.is_symlink():
            raise ConfigError(f"{where}: {path} is a symbolic link: expected only the files collect writes")
    finished: list[_FinishedRun] = []
    unfinished: list[Path] = []
    for config in sorted(results_dir.rglob(CONFIG)):
        relative = config.parent.relative_to(results_dir)
        if _skipped(relative) or not config.is_file():
            continue
        if relative == Path("."):
            raise ConfigError(f"{where} holds one run's files, not a sweep's: restore puts a sweep's runs back")
        try:
            RunSpec.from_file(config)  # a config that is not a run's is refused before anything is written
        except ConfigError as error:
            raise ConfigError(f"{where}: {error}") from None
        run_dir = config.parent
        if not os.path.lexists(run_dir / DONE):
            if os.path.lexists(run_dir / SCORES):  # a run planned but not started has none
                _read_result_file(run_dir / SCORES, where)  # readable, a regular file
            read_scores(run_dir / SCORES)
            unfinished.append(relative)
            continue
        files: dict[str, bytes] = {}
        for name in RESTORED_FILES:
            path = run_dir / name
            if not os.path.lexists(path):
                if name in _REQUIRED:
                    raise ConfigError(f"{where}: {relative} has {DONE} but no {name}")
                continue
            files[name] = _read_result_file(path, where)
        read_scores(run_dir / SCORES)
        _check_json_record(run_dir / DONE, files[DONE], "a run's done record")
        if BEST in files:
            _check_json_record(run_dir / BEST, files[BEST], "a run's best-epoch record")
        if TRAINING_LOG in files:
            _check_training_log(run_dir / TRAINING_LOG, files[TRAINING_LOG])
        finished.append(_FinishedRun(relative, files))
    return finished, unfinished


def restore_results(results_dir: Path, runs_dir: Path) -> RestoreSummary:
    """Put the finished runs of a results folder back into a sweep folder, so that a sweep resumed there
    trains only the runs that had not finished (the way back of :func:`collect_results`, for a machine whose
    run folders are gone).

    Each finished run (a folder with ``done``) gets its :data:`RESTORED_FILES` and a run marker; the sweep
    folder gets ``sweep.yml`` and ``experiment.yml`` where it has none. A restored run has no models,
    checkpoints, TensorBoard events or ``train.log``: ``plot``, ``report`` and a later ``collect`` work with it
    (a ``collect`` keeps its ``training.csv``), but nothing that needs its model (``evaluate``,
    ``export-prior``); ``sweep --list`` and ``--time-limit`` take its training time from its ``done``. Unfinished runs
    are not restored. A run folder that is already there is left as it is when it is finished, busy or has
    progress of its own (scores or a checkpoint); one that a sweep has only planned is replaced. Every input is
    read and checked before anything is written; each run folder is written whole into a temporary folder and
    renamed into place, so rerunning it is safe.

    :param results_dir: the results folder of a sweep (e.g. ``results/fig2-cpu``).
    :param runs_dir: the sweep folder to restore into (e.g. ``runs/fig2-cpu``); made if missing.
    :return: what was restored, kept and left out.
    :raises ConfigError: when ``results_dir`` is missing, has no ``sweep.yml``, holds runs (``.sb3-kreg-run``
        files: the arguments swapped?), no run or one run's files only, a symbolic link, a file that is not a
        regular one or a corrupt file, or comes from a sweep with a robustness step (it scores every run's
        model); when ``runs_dir`` is inside it or holds it, is not a folder, holds another experiment's or
        preset's sweep, or has something other than a run folder where a run goes.
    """
    results_dir, runs_dir = Path(results_dir), Path(runs_dir)
    if not results_dir.is_dir():
        raise ConfigError(f"results folder {str(results_dir)!r} is not a folder: expected one written by collect")
    _check_destination(runs_dir, "runs", results_dir, "results")
    _check_destination(results_dir, "results", runs_dir, "runs")
    _refuse_runs_in(results_dir, first="results")
    finished, unfinished = _finished_results(results_dir)
    if not finished and not unfinished:
        raise ConfigError(
            f"results folder {str(results_dir)!r} holds no run ({CONFIG}): expected one written by collect"
        )
    record = read_sweep_record(results_dir)
    if record is None:
        raise ConfigError(
            f"results folder {str(results_dir)!r} has no {SWEEP_FILE}: expected the results of a sweep, written by "
            "collect"
        )
    if record.get("robustness"):
        raise ConfigError(
            f"results folder {str(results_dir)!r} is of a sweep with a robustness step, which scores every run's "
            "model, and a restored run has none: run that sweep in full instead"
        )
    existing = read_sweep_record(runs_dir) if runs_dir.is_dir() else None
    if existing is not None:
        theirs, ours = ({key: data.get(key) for key in ("experiment", "preset")} for data in (existing, record))
        if theirs != ours:
            raise ConfigError(
                f"runs folder {str(runs_dir)!r} holds another sweep ({theirs}) than {str(results_dir)!r} ({ours}): "
                "restore into that sweep's own folder"
            )
    sweep_files = {name: _read_result_file(results_dir / name, "results folder") for name in (SWEEP_FILE,)}
    if (results_dir / EXPERIMENT_COPY).exists():
        sweep_files[EXPERIMENT_COPY] = _read_result_file(results_dir / EXPERIMENT_COPY, "results folder")
    to_write: list[tuple[_FinishedRun, Path, bool]] = []  # (run, target, a folder is there to replace)
    kept: list[Path] = []
    resuming: list[Path] = []
    other_config: list[Path] = []
    for run in finished:
        target = runs_dir / run.relative
        for path, what in ((target.parent, "an arm folder"), (target, "a run folder")):
            if path.is_symlink() or (os.path.lexists(path) and not path.is_dir()):
                raise ConfigError(
                    f"runs folder {str(runs_dir)!r}: {path} exists and is not a folder: expected {what} or nothing "
                    "there"
                )
        state = inspect_run(target, strict=False)  # busy: read from the lock table, without touching the lock
        if state.problem:
            raise ConfigError(f"runs folder {str(runs_dir)!r}: {state.problem}")
        if state.finished:
            kept.append(target)
        elif state.busy is True or state.scored or state.latest is not None or state.damage:
            resuming.append(target)
        elif state.config is not None and _planned_otherwise(state.config, results_dir / run.relative / CONFIG):
            other_config.append(target)
        else:  # missing, empty, or planned by a sweep with this config: nothing of its own to lose
            to_write.append((run, target, target.exists()))
    runs_dir.mkdir(parents=True, exist_ok=True)
    for name, content in sweep_files.items():
        if not (runs_dir / name).exists():
            atomic_write(runs_dir / name, functools.partial(_write_bytes, content))
    restored: list[Path] = []
    for run, target, present in to_write:
        target.parent.mkdir(parents=True, exist_ok=True)
        outcome = _restore_run(run, target, present)
        {"restored": restored, "kept": kept, "busy": resuming}[outcome].append(target)
    return RestoreSummary(
        tuple(restored),
        tuple(kept),
        tuple(resuming),
        tuple(runs_dir / relative for relative in unfinished),
        tuple(other_config),
    )


def _planned_otherwise(planned: Path, finished: Path) -> bool:
    """Whether a run folder's planned ``config.yml`` is of another run than the finished run's (a changed
    experiment: the sweep trains the planned one); a planned config that cannot be read is not (a sweep plans it
    again)."""
    from sb3_kreg.config import RunSpec

    try:
        mine = RunSpec.from_file(planned).identity()
    except ConfigError:
        return False
    return mine != RunSpec.from_file(finished).identity()


def _restore_run(run: _FinishedRun, target: Path, present: bool) -> str:
    """Write one finished run's folder whole: its files into a temporary folder beside ``target``, renamed into
    place, in place of the (planned or empty) folder there when ``present``, which is moved aside under the run's
    lock and deleted only once the finished run is in place.

    :return: ``"restored"``; ``"kept"`` when another process filled ``target`` meanwhile; ``"busy"`` when a
        process took the run's lock meanwhile (both left as they are).
    """
    tmp = temporary_name(target)
    aside = target.with_name(f".{target.name}.planned-{os.getpid()}")
    for leftover in (tmp, aside):
        if leftover.exists():
            shutil.rmtree(leftover)  # this process's own leftovers
    lock = RunLock(target) if present else None
    tmp.mkdir()
    try:
        write_run_marker(tmp)
        for name in RESTORED_FILES:
            if name in run.files:
                write_synced(tmp / name, functools.partial(_write_bytes, run.files[name]))
        fsync_dir(tmp)
        if lock is not None:
            try:
                lock.acquire()  # a sweep that starts the run now waits for none of this: it is refused or refuses
            except RunBusyError:
                return "busy"
            except FileNotFoundError:  # the folder went meanwhile (another restore): write in its place
                lock = None
        moved = False
        try:
            if lock is not None:
                try:
                    os.rename(target, aside)
                    moved = True
                except FileNotFoundError:
                    pass
            os.rename(tmp, target)  # refuses a target that another process has filled meanwhile
        except BaseException as error:
            if moved and not os.path.lexists(target):
                os.rename(aside, target)  # the planned folder back, as it was
                moved = False
            if moved:
                raise ConfigError(
                    f"cannot restore {target}: it was filled meanwhile; the folder that was there is kept as {aside}"
                ) from None
            if isinstance(error, OSError) and error.errno in (errno.ENOTEMPTY, errno.EEXIST):
                return "kept"
            if isinstance(error, OSError):
                raise ConfigError(f"cannot restore {target}: {error.strerror or error}") from None
            raise
        if moved:
            shutil.rmtree(aside, ignore_errors=True)
    finally:
        if lock is not None:
            lock.release()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    fsync_dir(target.parent)
    return "restored"
