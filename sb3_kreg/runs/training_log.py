"""A run's training diagnostics per epoch, read from its TensorBoard events, as a small CSV to commit.

TensorBoard event files are not committed (they are large and many), but two of their series explain much
of what a run's score does: the actor loss, whose negative is the critic's value estimate of the current
policy on replay states (a critic that overestimates shows as a value estimate far above the returns the
task can give), and the distance to the prior θᴷ. :func:`training_log_rows` averages them over each epoch;
:func:`write_training_csv` writes them next to ``scores.csv`` (:func:`training_csv_text`: the same as text).

``training.csv`` columns: ``epoch``, ``timesteps`` (at the epoch's end), ``q_estimate`` (the mean of
``-train/actor_loss`` over the epoch's logged points), ``critic_loss``, ``prior_distance`` (empty when the
run logged no such point in the epoch, e.g. during the warm-up or without a prior).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.runs.run_folder import SCORES, TENSORBOARD, TRAINING_LOG
from sb3_kreg.runs.scores import read_scores

__all__ = [
    "TRAINING_COLUMNS",
    "TRAINING_LOG",
    "read_scalars",
    "read_training_log",
    "training_csv_text",
    "training_log_rows",
    "write_training_csv",
]

TRAINING_COLUMNS = ("epoch", "timesteps", "q_estimate", "critic_loss", "prior_distance")
# column -> (TensorBoard tag, sign)
_SERIES = {
    "q_estimate": ("train/actor_loss", -1.0),
    "critic_loss": ("train/critic_loss", 1.0),
    "prior_distance": ("train/prior_distance", 1.0),
}


def read_scalars(
    run_dir: str | Path, tags: tuple[str, ...], epoch_steps: int | None = None
) -> dict[str, dict[int, float]]:
    """The points ``{step: value}`` of scalar tags in the TensorBoard event files below ``run_dir/tb``.

    A resumed run writes one event file per process, and the process it replaced may have logged past the
    checkpoint it resumed from. The files are read in the order they were written (their first event's
    wall time); with ``epoch_steps``, each file first drops the earlier files' points after the epoch
    boundary it resumed from (the last multiple of ``epoch_steps`` below its first step), so only the
    trajectory the run kept counts. A step logged twice keeps the later file's value.

    :param run_dir: the run folder.
    :param tags: the scalar tags to read.
    :param epoch_steps: training steps per epoch (runs resume at epoch boundaries); ``None``: keep every
        point.
    :return: the points by tag (an absent tag has none).
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = []
    for path in Path(run_dir, TENSORBOARD).glob("**/events.out.tfevents.*"):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        present = set(events.Tags().get("scalars", []))
        series = {tag: events.Scalars(tag) for tag in tags if tag in present}
        if any(series.values()):
            start = min(event.wall_time for scalars in series.values() for event in scalars)
            files.append((start, str(path), series))
    points: dict[str, dict[int, float]] = {tag: {} for tag in tags}
    for _, _, series in sorted(files, key=lambda file: file[:2]):
        if epoch_steps is not None:
            first = min(int(event.step) for scalars in series.values() for event in scalars)
            boundary = (first - 1) // epoch_steps * epoch_steps
            for kept in points.values():
                for step in [step for step in kept if step > boundary]:
                    del kept[step]
        for tag, scalars in series.items():
            points[tag].update({int(event.step): float(event.value) for event in scalars})
    return points


def training_log_rows(run_dir: str | Path, n_epochs: int, epoch_steps: int) -> list[dict[str, float | int | str]]:
    """Per epoch, the mean of each series over the points logged within it (steps ``((k-1)·E, k·E]``).

    Non-finite points are left out (a run stops at the first non-finite loss, see
    :class:`~sb3_kreg.common.errors.NonFiniteError`).

    :param run_dir: the run folder (with ``tb/``).
    :param n_epochs: the epochs (rows) wanted, e.g. the rows of the run's ``scores.csv``.
    :param epoch_steps: training steps per epoch.
    :return: one row per epoch with :data:`TRAINING_COLUMNS` (``""`` where an epoch has no point).
    """
    if n_epochs < 0 or epoch_steps < 1:
        raise ValueError(f"expected n_epochs >= 0 and epoch_steps >= 1, got {n_epochs} and {epoch_steps}")
    points = read_scalars(run_dir, tuple(tag for tag, _ in _SERIES.values()), epoch_steps)
    rows: list[dict[str, float | int | str]] = []
    for epoch in range(1, n_epochs + 1):
        low, high = (epoch - 1) * epoch_steps, epoch * epoch_steps
        row: dict[str, float | int | str] = {"epoch": epoch, "timesteps": high}
        for column, (tag, sign) in _SERIES.items():
            values = [value for step, value in points[tag].items() if low < step <= high and math.isfinite(value)]
            row[column] = f"{sign * float(np.mean(values)):.6g}" if values else ""
        rows.append(row)
    return rows


def training_csv_text(run_dir: str | Path, epoch_steps: int) -> str:
    """A run's :data:`TRAINING_LOG` as text (one row per row of its ``scores.csv``), as
    :func:`write_training_csv` writes it.

    :param run_dir: the run folder (with ``scores.csv`` and ``tb/``).
    :param epoch_steps: training steps per epoch.
    :raises FileNotFoundError: when the run has no ``scores.csv`` or no TensorBoard events.
    """
    run_dir = Path(run_dir)
    scores = run_dir / SCORES
    if not scores.is_file():
        raise FileNotFoundError(f"{str(scores)!r} does not exist")
    if not any((run_dir / TENSORBOARD).glob("**/events.out.tfevents.*")):
        raise FileNotFoundError(f"{str(run_dir / TENSORBOARD)!r} holds no TensorBoard event file")
    n_epochs = len(read_scores(scores))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, TRAINING_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(training_log_rows(run_dir, n_epochs, epoch_steps))
    return buffer.getvalue()


def read_training_log(text: str, source: str) -> dict[str, np.ndarray]:
    """The columns of a :data:`TRAINING_LOG`, as floats (NaN for an empty cell): the one reader of the file,
    for ``collect``'s check and the report's value estimates.

    :param text: the file's text.
    :param source: where it comes from, for the error.
    :return: ``{column: values}``, one value per row, for every column of its header.
    :raises ValueError: for a header that does not start with ``epoch, timesteps``, a row of another length than
        the header, or a cell that is not a number, naming the row and column.
    """
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as error:
        raise ValueError(f"{source}: cannot be read as CSV ({error}): expected a training log") from None
    if not rows or rows[0][:2] != ["epoch", "timesteps"]:
        header = rows[0] if rows else []
        raise ValueError(f"{source}: its header is {header!r}, expected a training log's (epoch, timesteps, ...)")
    header, body = rows[0], rows[1:]
    repeated = sorted({name for name in header if header.count(name) > 1})
    if repeated:
        raise ValueError(f"{source}: its header names {repeated} more than once: expected a training log")
    columns: dict[str, list[float]] = {name: [] for name in header}
    for line, row in enumerate(body, start=2):
        if not row:  # a blank line (the csv module reads one as no cells)
            continue
        if len(row) != len(header):
            raise ValueError(f"{source}: line {line} has {len(row)} cells, expected {len(header)} ({header})")
        for name, cell in zip(header, row, strict=True):
            try:
                columns[name].append(float(cell) if cell else math.nan)
            except ValueError:
                raise ValueError(f"{source}: line {line}, {name}: expected a number or nothing, got {cell!r}") from None
    return {name: np.array(values, dtype=np.float64) for name, values in columns.items()}


def write_training_csv(run_dir: str | Path, output: str | Path, epoch_steps: int) -> Path:
    """Write a run's :data:`TRAINING_LOG` (one row per row of its ``scores.csv``), atomically.

    :param run_dir: the run folder (with ``scores.csv`` and ``tb/``).
    :param output: the CSV file to write.
    :param epoch_steps: training steps per epoch.
    :return: ``output``.
    :raises FileNotFoundError: when the run has no ``scores.csv`` or no TensorBoard events.
    """
    output = Path(output)
    text = training_csv_text(run_dir, epoch_steps)
    output.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(output, text)
    return output
