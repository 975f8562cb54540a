"""A run's ``scores.csv`` (one row per epoch, the paper's score: :class:`~sb3_kreg.callbacks.ScoreCallback`)
and its best model: ``best_model.zip`` and ``best.json``, the policy scored best so far (highest
``score_mean``, ties: the higher ``score_min``), kept as ``.best_model.pending.zip`` and ``.best.pending.json``
until that epoch's checkpoint exists (:func:`promote_best`).
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_kreg.common.atomic import atomic_write, atomic_write_text, fsync_dir
from sb3_kreg.config import ConfigError
from sb3_kreg.runs.run_folder import BEST, BEST_MODEL, BEST_PENDING, BEST_PENDING_MODEL, SCORES

__all__ = [
    "Scores",
    "ScoresError",
    "best_rank",
    "promote_best",
    "read_scores",
    "truncate_scores",
    "write_best_candidate",
    "write_scores",
]


class ScoresError(ConfigError):
    """A ``scores.csv`` that is not one (cut short, garbled, or another file); nothing was changed."""


@dataclass(frozen=True)
class Scores:
    """A run's ``scores.csv``: its header and rows, as written (numbers as text, so that rows written back
    are byte for byte the same).

    The row of epoch 0, when there is one, is the evaluation of the initial policy before any update (the
    prior's score when training starts from it): :meth:`initial` reads it, and the epochs, ``len()`` and
    :meth:`column` leave it out, so that the paper's metrics count trained epochs only.

    :param path: the file.
    :param header: its columns (``epoch``, ``timesteps``, ``score_mean``, ...); empty when it has none.
    :param rows: one tuple of fields per row, as written (epoch 0's included).
    """

    path: Path
    header: tuple[str, ...] = ()
    rows: tuple[tuple[str, ...], ...] = ()

    def __len__(self) -> int:
        """The number of epochs (epoch 0, the initial evaluation, not counted)."""
        return len(self.epoch_rows)

    @property
    def epoch_rows(self) -> tuple[tuple[str, ...], ...]:
        """The rows of epochs 1, 2, ...: without the initial evaluation."""
        return tuple(row for row in self.rows if int(row[0]) != 0)

    def initial(self) -> dict[str, float] | None:
        """The initial evaluation (epoch 0) as numbers by column, ``None`` when the run recorded none."""
        for row in self.rows:
            if int(row[0]) == 0:
                return {key: float(value) for key, value in zip(self.header, row, strict=True)}
        return None

    @property
    def last_epoch(self) -> int:
        """The number of the last epoch scored (0 before the first)."""
        return int(self.rows[-1][0]) if self.rows else 0

    def column(self, name: str) -> np.ndarray:
        """One column as floats, epoch 1 first (the initial evaluation left out: see :meth:`initial`).

        :param name: the column, e.g. ``"score_mean"``.
        :raises ScoresError: if the file has no such column.
        """
        if name not in self.header:
            raise ScoresError(f"{self.path} has no column {name!r} (its columns: {', '.join(self.header) or 'none'})")
        index = self.header.index(name)
        return np.array([float(row[index]) for row in self.epoch_rows], dtype=np.float64)

    def last(self) -> dict[str, float]:
        """The last row as numbers by column (empty before the first epoch)."""
        return {key: float(value) for key, value in zip(self.header, self.rows[-1], strict=True)} if self.rows else {}


def read_scores(source: str | os.PathLike) -> Scores:
    """Read a run's ``scores.csv``, checked: the one reader of score files in this package.

    A missing or empty file is a run with no epoch yet. Anything else that is not a CSV of epochs (a row cut
    short, a field that is not a number, another file) is refused with one error naming the file and the line.

    :param source: a run folder, or the CSV file itself.
    :raises ScoresError: naming the file, the line and what is wrong.
    """
    path = Path(source)
    if path.is_dir():
        path = path / SCORES
    if not path.is_file():
        return Scores(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ScoresError(f"{path} is not a scores CSV: it is not UTF-8 text") from None
    try:
        lines = list(csv.reader(io.StringIO(text)))
    except csv.Error as error:
        raise ScoresError(f"{path} is not a scores CSV: {error}") from None
    if not lines:
        return Scores(path)
    header, rows = tuple(lines[0]), [tuple(row) for row in lines[1:]]
    if not header or header[0] != "epoch":
        raise ScoresError(f"{path} is not a scores CSV: its header is {list(header)!r}, expected 'epoch' first")
    for number, row in enumerate(rows, start=2):
        if len(row) != len(header):
            raise ScoresError(
                f"{path}: line {number} has {len(row)} fields, the header {len(header)}: the file is cut short or "
                "garbled; restore it from a backup, or delete the run folder to start again"
            )
        for name, value in zip(header, row, strict=True):
            try:
                int(value) if name == "epoch" else float(value)
            except ValueError:
                expected = "an integer" if name == "epoch" else "a number"
                raise ScoresError(f"{path}: line {number}: {name} is {value!r}, expected {expected}") from None
    return Scores(path, header, tuple(rows))


def write_scores(path: Path, header: Sequence[str], rows: Iterable[Sequence[str]]) -> None:
    """Write a ``scores.csv`` atomically: a reader, or a crash, never sees half a row.

    :param path: the file.
    :param header: the columns.
    :param rows: the rows, fields as text.
    """
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_text(path, buffer.getvalue())


def truncate_scores(run_dir: Path, epoch: int) -> None:
    """Drop the rows of ``scores.csv`` after ``epoch``: they were scored after the checkpoint a run resumes.

    :param run_dir: the run folder.
    :param epoch: the checkpoint's epoch.
    :raises RuntimeError: if the file has fewer epochs than the checkpoint.
    """
    scores = read_scores(run_dir)
    if not scores.header:
        return
    kept = [row for row in scores.rows if int(row[0]) <= epoch]
    if len(kept) < epoch:
        raise RuntimeError(f"{scores.path} has {len(kept)} epochs, but the checkpoint was written after epoch {epoch}")
    if len(kept) != len(scores.rows):
        write_scores(scores.path, scores.header, kept)


# --- best model ---------------------------------------------------------------------------------------
def best_rank(run_dir: Path) -> tuple[float, float] | None:
    """``(score_mean, score_min)`` of the best policy kept so far (promoted or pending), ``None`` if none.

    :param run_dir: the run folder.
    """
    ranks = []
    for path in (run_dir / BEST, run_dir / BEST_PENDING):
        if path.is_file():
            best = json.loads(path.read_text())
            ranks.append((float(best["score_mean"]), float(best["score_min"])))
    return max(ranks) if ranks else None


def write_best_candidate(run_dir: Path, save: Callable[[Any], object], record: dict[str, Any]) -> None:
    """Keep an epoch's model as the pending best (see :func:`promote_best`).

    :param run_dir: the run folder.
    :param save: writes the model into an open binary file (``model.save``).
    :param record: its ``best.json`` (epoch, timesteps, scores).
    """
    atomic_write(run_dir / BEST_PENDING_MODEL, save)
    atomic_write_text(run_dir / BEST_PENDING, json.dumps(record, indent=1) + "\n")


def promote_best(run_dir: Path, checkpoint_epoch: int) -> None:
    """Make the pending best model (if any) ``best_model.zip``, once its epoch is checkpointed.

    A candidate from an epoch after ``checkpoint_epoch`` belongs to a stretch that a resume trains again:
    it is dropped. The model is moved before its record, so a kill between the two renames is finished
    by the next call (on resume).

    :param run_dir: the run folder.
    :param checkpoint_epoch: the epoch of the latest complete checkpoint.
    """
    pending, pending_model = run_dir / BEST_PENDING, run_dir / BEST_PENDING_MODEL
    if not pending.is_file():
        pending_model.unlink(missing_ok=True)
        return
    if json.loads(pending.read_text())["epoch"] > checkpoint_epoch:
        pending_model.unlink(missing_ok=True)
        pending.unlink()
        return
    if pending_model.is_file():
        os.replace(pending_model, run_dir / BEST_MODEL)
    os.replace(pending, run_dir / BEST)
    fsync_dir(run_dir)
