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
"""

from __future__ import annotations

import functools
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from sb3_kreg.common.atomic import atomic_write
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
)
from sb3_kreg.runs.run_state import inspect_run
from sb3_kreg.runs.scores import read_scores
from sb3_kreg.runs.training_log import training_csv_text

__all__ = ["COLLECTED_FILES", "collect_results"]

#: The files copied as they are, wherever they are below the runs folder.
COLLECTED_FILES = (CONFIG, SCORES, BEST, DONE, SWEEP_FILE, EXPERIMENT_COPY, ROBUSTNESS_CSV)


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
    if results_dir.exists() and not results_dir.is_dir():
        raise ConfigError(f"results folder {str(results_dir)!r} exists and is not a folder")
    runs, results = runs_dir.resolve(), results_dir.resolve()
    if results == runs or runs in results.parents:
        raise ConfigError(
            f"results folder {str(results_dir)!r} is {str(runs_dir)!r} or inside it: expected a folder outside the "
            "runs folder (e.g. results/<sweep>)"
        )
    if results_dir.is_dir() and any(results_dir.rglob(MARKER)):
        raise ConfigError(
            f"results folder {str(results_dir)!r} holds runs ({MARKER} files): it is a runs folder, not a results "
            "folder; are the two arguments swapped? (the runs folder comes first)"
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


def _plan(runs_dir: Path, results_dir: Path, echo: Callable[[str], object] | None) -> tuple[list[_Write], int]:
    """Read and check every input: the files to write, and the number of run folders they come from."""
    writes: list[_Write] = []
    run_dirs: set[Path] = set()
    for path in sorted(runs_dir.rglob("*")):
        relative = path.relative_to(runs_dir)
        if path.name not in COLLECTED_FILES or not path.is_file() or _skipped(relative):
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
        except FileNotFoundError as error:  # no TensorBoard events (yet)
            if echo is not None:
                echo(f"no {TRAINING_LOG} for {run_dir}: {error}")
            continue
        destination = results_dir / run_dir.relative_to(runs_dir) / TRAINING_LOG
        writes.append(_Write(destination, text.encode("utf-8"), None))
    return writes, len(run_dirs)


def _write_bytes(content: bytes, file: BinaryIO) -> None:
    file.write(content)


def collect_results(runs_dir: Path, results_dir: Path, echo: Callable[[str], object] | None = print) -> int:
    """Copy the small result files of a sweep (or run, or robustness) folder into a results folder.

    See the module docstring for the files. Rerunning it is safe: unchanged files are left alone, changed ones
    replaced, nothing deleted.

    :param runs_dir: the sweep folder (e.g. ``runs/fig2-cpu``), a run folder, or a robustness output folder.
    :param results_dir: the folder to copy into (e.g. ``results/fig2-cpu``); made if missing.
    :param echo: where the note on a run without TensorBoard events (no ``training.csv`` yet) goes; ``None``:
        nowhere.
    :return: the number of run folders collected (a folder with a ``config.yml`` or ``scores.csv``).
    :raises ConfigError: when ``runs_dir`` is missing or holds no result file, when ``results_dir`` is inside it
        or holds runs, or when an input is corrupt (nothing is written then).
    """
    runs_dir, results_dir = Path(runs_dir), Path(results_dir)
    _check_folders(runs_dir, results_dir)
    writes, n_runs = _plan(runs_dir, results_dir, echo)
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
