"""The run folder and the sweep folder on disk: every file name, checkpoints, scores, finished or started, the lock.

Run folder (``<run_dir>/``), written by :mod:`sb3_kreg.runner`:

- ``.sb3-kreg-run`` (:data:`MARKER`): written first, when the folder becomes a run's (a ``train`` that starts
  it, a sweep that plans it): the mark that the folder is ours (:func:`check_run_folder`).
- ``config.yml`` (:data:`CONFIG`): the resolved :class:`~sb3_kreg.config.RunSpec`, written after validation,
  before anything else but the marker.
- ``scores.csv`` (:data:`SCORES`): one row per epoch, the paper's score (:class:`~sb3_kreg.callbacks.ScoreCallback`);
  read with :func:`read_scores`.
- ``tb/<algo>_1/`` (:data:`TENSORBOARD`): TensorBoard events: SB3's ``train/*`` and ``rollout/*``, and
  ``eval/score_*``.
- ``checkpoints/epoch-<k>/`` (:data:`CHECKPOINTS`): ``model.zip``, ``replay_buffer.pkl`` and ``state.json`` after
  epoch ``k`` (:func:`write_checkpoint`, :func:`latest_checkpoint`); only the latest complete one is kept. The
  replay buffer is deleted once the run is done.
- ``final_model.zip`` (:data:`FINAL_MODEL`): the model after the last epoch.
- ``best_model.zip`` and ``best.json`` (:data:`BEST_MODEL`, :data:`BEST`): the policy scored best so far (highest
  ``score_mean``, ties: the higher ``score_min``), as SB3's ``EvalCallback`` keeps one; ``best.json`` says which
  epoch. It is saved the moment it is scored, as ``.best_model.pending.zip`` and ``.best.pending.json``, and
  becomes ``best_model.zip`` once that epoch's checkpoint exists (:func:`promote_best`).
- ``done`` (:data:`DONE`): written last (JSON: epochs, timesteps, final score, wall time); a folder with it is
  finished (:func:`is_finished`).
- ``.lock`` (:data:`LOCK`): held by the process training the run (:class:`RunLock`); a second process refuses
  to start.
- ``train.log`` (:data:`TRAIN_LOG`): the run's console output, when a sweep runs it.
- ``training.csv`` (:data:`TRAINING_LOG`): the training scalars per epoch (:mod:`sb3_kreg.training_log`).

Sweep folder (``<root>/``), written by :mod:`sb3_kreg.sweep`: ``sweep.yml`` (:data:`SWEEP_FILE`),
``experiment.yml`` (:data:`EXPERIMENT_COPY`), ``<arm>/seed-<k>/`` run folders, ``robustness.csv``
(:data:`ROBUSTNESS_CSV`), ``figures/`` (:data:`FIGURES`) and ``report.md`` (:data:`REPORT`).

**Whose folder.** A folder is a run's when it holds the marker, or (a run written before the marker existed)
when its ``config.yml`` is a run config this package wrote: a mapping of a spec's keys with
``sb3_kreg_version``. Any other folder that is not empty is refused, untouched, and a fresh start deletes
only what a run writes (its score files, models, checkpoints and SB3's TensorBoard event folders).

**Checkpoints.** The model and replay buffer are written into ``checkpoints/.epoch-<k>.tmp-<pid>/`` (each file
fsynced), which is then renamed to ``checkpoints/epoch-<k>/`` (:func:`~sb3_kreg.common.atomic.atomic_write_folder`);
only then is the previous checkpoint deleted. A kill at any moment leaves the previous checkpoint or the new
one, complete. Every other file of the folder that is rewritten is replaced atomically
(:func:`~sb3_kreg.common.atomic.atomic_write`).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from filelock import FileLock, Timeout

from sb3_kreg.common.atomic import (
    atomic_write,
    atomic_write_folder,
    atomic_write_text,
    fsync_dir,
    remove_folder,
    write_synced,
)
from sb3_kreg.config import ConfigError

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = [
    "BEST",
    "BEST_MODEL",
    "BEST_PENDING",
    "BEST_PENDING_MODEL",
    "CHECKPOINTS",
    "CONFIG",
    "DONE",
    "EXPERIMENT_COPY",
    "FIGURES",
    "FINAL_MODEL",
    "LOCK",
    "MARKER",
    "REPORT",
    "ROBUSTNESS_CSV",
    "RUN_FOLDER_NAMES",
    "SCORES",
    "SWEEP_FILE",
    "TENSORBOARD",
    "TRAINING_LOG",
    "TRAIN_LOG",
    "Checkpoint",
    "DamagedCheckpointError",
    "RunBusyError",
    "RunLock",
    "Scores",
    "ScoresError",
    "best_rank",
    "buffer_transitions",
    "check_run_folder",
    "clean_checkpoints",
    "clear_results",
    "drop_replay_buffers",
    "is_finished",
    "is_run_folder",
    "latest_checkpoint",
    "mark_finished",
    "promote_best",
    "read_scores",
    "run_started",
    "seed_folders",
    "truncate_scores",
    "write_best_candidate",
    "write_checkpoint",
    "write_run_marker",
    "write_scores",
]

# --- file names ---------------------------------------------------------------------------------------

#: Written first into every run folder this package creates (JSON: its format and the package's version).
MARKER = ".sb3-kreg-run"
#: The marker's format.
MARKER_FORMAT = 1
CONFIG = "config.yml"
SCORES = "scores.csv"
DONE = "done"
FINAL_MODEL = "final_model.zip"
BEST_MODEL = "best_model.zip"
BEST = "best.json"
#: The best model of an epoch waits here until that epoch's checkpoint exists (see :func:`promote_best`).
BEST_PENDING_MODEL = ".best_model.pending.zip"
BEST_PENDING = ".best.pending.json"
CHECKPOINTS = "checkpoints"
TENSORBOARD = "tb"
LOCK = ".lock"
TRAIN_LOG = "train.log"
TRAINING_LOG = "training.csv"
# the files of a checkpoint folder
_CHECKPOINT_MODEL = "model.zip"
_REPLAY_BUFFER = "replay_buffer.pkl"
_CHECKPOINT_STATE = "state.json"

SWEEP_FILE = "sweep.yml"
EXPERIMENT_COPY = "experiment.yml"
ROBUSTNESS_CSV = "robustness.csv"
FIGURES = "figures"
REPORT = "report.md"

#: What a run folder may hold before its ``config.yml`` exists (the lock, a sweep's log of a run it starts).
_OWN_BEFORE_CONFIG = frozenset({LOCK, TRAIN_LOG, MARKER})

#: The names a run folder's own files and folders take (a callback may not write over them).
RUN_FOLDER_NAMES = frozenset(
    {
        MARKER,
        CONFIG,
        SCORES,
        DONE,
        FINAL_MODEL,
        BEST_MODEL,
        BEST,
        BEST_PENDING_MODEL,
        BEST_PENDING,
        CHECKPOINTS,
        TENSORBOARD,
        LOCK,
        TRAIN_LOG,
        TRAINING_LOG,
    }
)
#: The keys of a run's ``config.yml`` (:meth:`~sb3_kreg.config.RunSpec.to_dict`), and those it always has.
_SPEC_KEYS = frozenset(
    {"algo", "env", "seed", "hyperparams", "prior_sha256", "origin", "sb3_kreg_version", "gym_packages"}
)
_SPEC_REQUIRED = ("algo", "env", "seed", "hyperparams", "sb3_kreg_version")


class RunBusyError(RuntimeError):
    """Another process holds the run folder's lock."""


class DamagedCheckpointError(ConfigError):
    """A checkpoint of a run folder is damaged (a file missing, truncated or garbled); nothing was changed."""


class ScoresError(ConfigError):
    """A ``scores.csv`` that is not one (cut short, garbled, or another file); nothing was changed."""


# --- finished, started, foreign -----------------------------------------------------------------------


_SEED_FOLDER = re.compile(r"seed-(0|[1-9][0-9]*)")  # as a sweep names its runs: no leading zeros


def seed_folders(arm_dir: Path) -> list[Path]:
    """A sweep arm folder's ``seed-<k>`` run folders, by seed (other entries, e.g. ``seed-old`` or ``seed-03``,
    are not runs).

    :param arm_dir: ``<sweep>/<arm>`` (none: no runs).
    """
    if not arm_dir.is_dir():
        return []
    runs = [(int(match[1]), p) for p in arm_dir.iterdir() if p.is_dir() and (match := _SEED_FOLDER.fullmatch(p.name))]
    return [p for _, p in sorted(runs)]


def is_finished(run_dir: Path) -> bool:
    """Whether a run folder holds a finished run (its ``done`` marker).

    :param run_dir: the run folder.
    """
    return (run_dir / DONE).is_file()


def run_started(run_dir: Path) -> bool:
    """Whether a run folder has training to lose: it is finished, has a checkpoint or has scores.

    A folder with only the ``config.yml`` a sweep planned (or a first epoch cut short, which restarts from
    scratch) has not started.

    :param run_dir: the run folder.
    """
    if is_finished(run_dir) or (run_dir / SCORES).is_file():
        return True
    try:
        return latest_checkpoint(run_dir) is not None
    except DamagedCheckpointError:
        return True  # a damaged checkpoint is still training to lose


def _written_config(run_dir: Path) -> str | None:
    """Why the folder's ``config.yml`` is not a run config this package wrote, ``None`` if it is one: a mapping
    of :meth:`~sb3_kreg.config.RunSpec.to_dict`'s keys, ``sb3_kreg_version`` included (every version wrote it).
    Its values are validated when it is read (:meth:`~sb3_kreg.config.RunSpec.from_file`)."""
    from sb3_kreg.safe_yaml import YamlError, load_yaml_file

    try:
        data = load_yaml_file(run_dir / CONFIG)
    except YamlError as error:
        return f"it cannot be read ({error})"
    if not isinstance(data, dict):
        return f"it holds a {type(data).__name__}, not a run's mapping"
    missing = [key for key in _SPEC_REQUIRED if key not in data]
    if missing:
        return f"it has no {', '.join(missing)}"
    unknown = sorted(str(key) for key in data if key not in _SPEC_KEYS)
    if unknown:
        return f"it has keys a run config does not have ({', '.join(unknown)})"
    return None


def _marker_problem(run_dir: Path) -> str | None:
    """Why the folder's marker is not ours, ``None`` if it is."""
    path = run_dir / MARKER
    if not path.is_file():
        return f"{MARKER} is not a file"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        return f"{MARKER} cannot be read ({type(error).__name__}: {error})"
    if not isinstance(data, dict) or not isinstance(data.get("format"), int):
        return f"{MARKER} is not this package's marker (expected a JSON object with a 'format')"
    return None


def is_run_folder(run_dir: Path) -> bool:
    """Whether a folder holds a run of this package: its marker, or a ``config.yml`` this package wrote (a
    run from before the marker). A missing or empty folder holds none.

    :param run_dir: the folder.
    """
    if (run_dir / MARKER).exists():
        return _marker_problem(run_dir) is None
    return (run_dir / CONFIG).is_file() and _written_config(run_dir) is None


def check_run_folder(run_dir: Path) -> None:
    """Refuse a folder that exists and holds something other than a run of this package.

    A run folder is new, empty (but for a lock or a sweep's log), or a run's (:func:`is_run_folder`). Anything
    else (a folder of the user's own files, with a ``config.yml`` of their own or not) is refused without
    touching it: a fresh start replaces ``config.yml`` and deletes the score files, ``checkpoints/`` and the
    TensorBoard events.

    :param run_dir: the run folder.
    :raises ConfigError: naming the folder, why it is not a run's and some of what it holds.
    """
    if not run_dir.exists():
        return
    if not run_dir.is_dir():
        raise ConfigError(f"run folder {str(run_dir)!r} exists but is not a folder")
    if (run_dir / MARKER).exists():
        problem = _marker_problem(run_dir)
        if problem is None:
            return
        raise ConfigError(
            f"run folder {str(run_dir)!r}: {problem}; choose a new or empty folder; nothing in it was touched"
        )
    if (run_dir / CONFIG).is_file():
        problem = _written_config(run_dir)
        if problem is None:
            return
        raise ConfigError(
            f"run folder {str(run_dir)!r} holds a {CONFIG} that is not an sb3-kreg run's ({problem}; and no "
            f"{MARKER}): choose a new or empty folder; nothing in it was touched"
        )
    foreign = sorted(path.name for path in run_dir.iterdir() if path.name not in _OWN_BEFORE_CONFIG)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ConfigError(
            f"run folder {str(run_dir)!r} is not empty and holds no sb3-kreg run (no {CONFIG}; it holds {shown}): "
            "choose a new or empty folder; nothing in it was touched"
        )


def write_run_marker(run_dir: Path) -> None:
    """Mark a folder as a run's (atomically; an existing marker is kept): before its first ``config.yml``.

    :param run_dir: the run folder (exists).
    """
    if (run_dir / MARKER).is_file():
        return
    from sb3_kreg import __version__

    record = {"format": MARKER_FORMAT, "sb3_kreg_version": __version__}
    atomic_write_text(run_dir / MARKER, json.dumps(record) + "\n")


_EVENT_FOLDER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*_[0-9]+")  # SB3's <tb_log_name>_<k>


def clear_results(run_dir: Path) -> None:
    """Delete what a fresh start replaces: the scores, final and best models and the TensorBoard events.

    In ``tb/`` only SB3's event folders (``<algo>_<k>/`` holding nothing but ``events.out.tfevents.*`` files)
    go: anything else there was not written by a run, and stays.

    :param run_dir: the run folder.
    """
    for stale in (SCORES, FINAL_MODEL, BEST_MODEL, BEST, BEST_PENDING_MODEL, BEST_PENDING):
        (run_dir / stale).unlink(missing_ok=True)
    tensorboard = run_dir / TENSORBOARD
    if not tensorboard.is_dir():
        return
    for folder in tensorboard.iterdir():
        if (
            folder.is_dir()
            and not folder.is_symlink()
            and _EVENT_FOLDER.fullmatch(folder.name)
            and all(
                entry.is_file() and not entry.is_symlink() and entry.name.startswith("events.out.tfevents.")
                for entry in folder.iterdir()
            )
        ):
            shutil.rmtree(folder, ignore_errors=True)
    with contextlib.suppress(OSError):
        tensorboard.rmdir()  # only if nothing else is left in it


def mark_finished(run_dir: Path, record: dict[str, Any]) -> None:
    """Write the ``done`` marker (atomically): from now on the run is finished and never changes.

    :param run_dir: the run folder.
    :param record: its content (epochs, timesteps, final score, times).
    """
    atomic_write_text(run_dir / DONE, json.dumps(record, indent=1) + "\n")


# --- scores -------------------------------------------------------------------------------------------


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


# --- checkpoints --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Checkpoint:
    """A complete checkpoint.

    :param path: its folder, ``checkpoints/epoch-<k>``.
    :param epoch: the last epoch scored before it.
    :param num_timesteps: the model's step count.
    :param replay_buffer_size: transitions in its replay buffer.
    :param train_time_s: seconds spent training up to it, summed over the processes that trained the run
        (resumes included; the lost work after a kill's last checkpoint is not counted). ``None`` for a
        checkpoint from before this was recorded.
    """

    path: Path
    epoch: int
    num_timesteps: int
    replay_buffer_size: int
    train_time_s: float | None = None

    @property
    def model(self) -> Path:
        """The model zip."""
        return self.path / _CHECKPOINT_MODEL

    @property
    def replay_buffer(self) -> Path:
        """The pickled replay buffer."""
        return self.path / _REPLAY_BUFFER


def _checkpoint_name(epoch: int) -> str:
    return f"epoch-{epoch:06d}"


def _read_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint in ``path``, checked for what a resume needs; raises ``ValueError`` saying what is wrong."""
    import zipfile

    state_file = path / _CHECKPOINT_STATE
    if not state_file.is_file():
        raise ValueError(f"it has no {_CHECKPOINT_STATE}")
    try:
        state = json.loads(state_file.read_text())
        if not isinstance(state, dict):
            raise TypeError(f"a JSON {type(state).__name__}, not an object")
        train_time = state.get("train_time_s")
        checkpoint = Checkpoint(
            path,
            int(state["epoch"]),
            int(state["num_timesteps"]),
            int(state["replay_buffer_size"]),
            None if train_time is None else float(train_time),
        )
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"its {_CHECKPOINT_STATE} is unreadable ({type(error).__name__}: {error})") from None
    if not checkpoint.model.is_file() or checkpoint.model.stat().st_size == 0:
        raise ValueError(f"its {_CHECKPOINT_MODEL} is missing or empty")
    try:
        with zipfile.ZipFile(checkpoint.model) as archive:
            missing = {"data", "policy.pth"} - set(archive.namelist())
            damaged = archive.testzip()
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as error:
        raise ValueError(f"its {_CHECKPOINT_MODEL} is not a readable zip ({error})") from None
    if missing or damaged is not None:
        what = f"lacks {sorted(missing)}" if missing else f"has a damaged entry {damaged!r}"
        raise ValueError(f"its {_CHECKPOINT_MODEL} {what}")
    return checkpoint


def latest_checkpoint(run_dir: Path) -> Checkpoint | None:
    """The newest checkpoint of a run folder, ``None`` if there is none.

    Temporary folders of a checkpoint being written or removed (``.epoch-*``) are ignored, and a checkpoint
    removed while it is read (a training process replaced it) is looked for again. A damaged newest checkpoint
    is never taken for "no checkpoint" (which would start the run afresh and delete its training).

    :param run_dir: the run folder.
    :raises DamagedCheckpointError: if the newest checkpoint is damaged, naming it, what is wrong, and
        whether an earlier intact one is there to resume from.
    """
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return None
    problem = ""
    for _ in range(10):
        paths = sorted(path for path in folder.glob("epoch-*") if path.is_dir())
        if not paths:
            return None
        try:
            return _read_checkpoint(paths[-1])
        except ValueError as error:
            problem = str(error)
        if paths[-1].is_dir():
            break
        # Removed while we read it (a newer checkpoint replaced it, as training goes on): look again.
    earlier = None
    for path in reversed(paths[:-1]):
        with contextlib.suppress(ValueError):
            earlier = _read_checkpoint(path)
            break
    hint = (
        f"the earlier checkpoint {earlier.path} (epoch {earlier.epoch}) is intact: move the damaged one out of "
        f"{folder} to resume from it"
        if earlier is not None
        else "no intact checkpoint is left: restore the folder from a backup, or delete the run folder to start again"
    )
    raise DamagedCheckpointError(f"checkpoint {paths[-1]} is damaged: {problem}; nothing was changed; {hint}")


def buffer_transitions(buffer: Any) -> int:
    """Transitions in a replay buffer (SB3's ``size()`` counts rows, one transition per env each); 0 for none.

    :param buffer: a replay buffer, or ``None``.
    """
    return 0 if buffer is None else int(buffer.size()) * int(getattr(buffer, "n_envs", 1))


def write_checkpoint(model: BaseAlgorithm, run_dir: Path, epoch: int, train_time_s: float | None = None) -> Checkpoint:
    """Write a checkpoint atomically (see the module docstring) and delete the older ones.

    :param model: the model, whose replay buffer is saved too.
    :param run_dir: the run folder.
    :param epoch: the last epoch scored.
    :param train_time_s: seconds of training so far, all processes together (``None``: unknown).
    :return: the new checkpoint.
    """
    folder = run_dir / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / _checkpoint_name(epoch)
    buffer = getattr(model, "replay_buffer", None)
    size = buffer_transitions(buffer)
    state: dict[str, Any] = {
        "epoch": epoch,
        "num_timesteps": int(model.num_timesteps),
        "replay_buffer_size": size,
        "saved_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if train_time_s is not None:
        state["train_time_s"] = round(train_time_s, 1)

    def fill(tmp: Path) -> None:
        write_synced(tmp / _CHECKPOINT_MODEL, model.save)
        if buffer is not None:
            write_synced(tmp / _REPLAY_BUFFER, model.save_replay_buffer)  # type: ignore[attr-defined]
        write_synced(tmp / _CHECKPOINT_STATE, lambda file: file.write(json.dumps(state, indent=1).encode()))

    atomic_write_folder(final, fill)
    # Only now that the new checkpoint is complete do the older ones go.
    for old in folder.glob("epoch-*"):
        if old.name < final.name:
            remove_folder(old)
    return Checkpoint(final, epoch, int(model.num_timesteps), size, train_time_s)


def clean_checkpoints(run_dir: Path, keep: Checkpoint | None) -> None:
    """Remove temporary checkpoint folders, and every checkpoint other than ``keep`` (entries of ``checkpoints/``
    whose names are not a checkpoint's stay).

    :param run_dir: the run folder.
    :param keep: the checkpoint to keep (``None``: remove them all).
    """
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        if not path.name.startswith(("epoch-", ".epoch-")):
            continue  # not a checkpoint: a run never wrote it
        if keep is None or path != keep.path:
            if path.is_dir() and path.name.startswith("."):
                shutil.rmtree(path, ignore_errors=True)  # a temporary or half-removed folder: nobody reads it
            elif path.is_dir():
                remove_folder(path)
            else:
                path.unlink(missing_ok=True)


def drop_replay_buffers(run_dir: Path) -> None:
    """Delete the checkpoints' replay buffers of a finished run (its checkpoint's model stays).

    :param run_dir: the run folder.
    """
    for buffer in (run_dir / CHECKPOINTS).glob(f"epoch-*/{_REPLAY_BUFFER}"):
        buffer.unlink(missing_ok=True)


# --- the lock -----------------------------------------------------------------------------------------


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
                f"run {str(self.path.parent)!r} is being trained by another process (pid {self._holder()})"
            ) from None
        # Best effort: where the lock bars writing to its file (Windows), the pid stays unknown.
        with contextlib.suppress(OSError), open(self.path, "r+") as file:
            file.truncate()
            file.write(str(os.getpid()))

    def _holder(self) -> str:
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
