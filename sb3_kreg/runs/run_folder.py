"""The run folder and the sweep folder on disk: every file name, whose folder it is, finished or not.

Checkpoints are in :mod:`sb3_kreg.runs.checkpoints`, scores and the best model in :mod:`sb3_kreg.runs.scores`, the
lock in :mod:`sb3_kreg.runs.run_lock`; :func:`~sb3_kreg.runs.run_state.inspect_run` reads all of a folder at once.

Run folder (``<run_dir>/``), written by :mod:`sb3_kreg.runs.runner`:

- ``.sb3-kreg-run`` (:data:`MARKER`): written first, when the folder becomes a run's (a ``train`` that starts
  it, a sweep that plans it): the mark that the folder is ours (:func:`check_run_folder`).
- ``config.yml`` (:data:`CONFIG`): the resolved :class:`~sb3_kreg.config.RunSpec`, written after validation,
  before anything else but the marker.
- ``scores.csv`` (:data:`SCORES`): one row per epoch, the paper's score (:class:`~sb3_kreg.callbacks.ScoreCallback`);
  read with :func:`~sb3_kreg.runs.scores.read_scores`.
- ``tb/<algo>_1/`` (:data:`TENSORBOARD`): TensorBoard events: SB3's ``train/*`` and ``rollout/*``, and
  ``eval/score_*``.
- ``checkpoints/epoch-<k>/`` (:data:`CHECKPOINTS`): ``model.zip``, ``replay_buffer.pkl`` and ``state.json`` after
  epoch ``k`` (:func:`~sb3_kreg.runs.checkpoints.write_checkpoint`,
  :func:`~sb3_kreg.runs.checkpoints.latest_checkpoint`); only the latest complete one is kept. The
  replay buffer is deleted once the run is done.
- ``final_model.zip`` (:data:`FINAL_MODEL`): the model after the last epoch.
- ``best_model.zip`` and ``best.json`` (:data:`BEST_MODEL`, :data:`BEST`): the policy scored best so far (highest
  ``score_mean``, ties: the higher ``score_min``), as SB3's ``EvalCallback`` keeps one; ``best.json`` says which
  epoch. It is saved the moment it is scored, as ``.best_model.pending.zip`` and ``.best.pending.json``, and
  becomes ``best_model.zip`` once that epoch's checkpoint exists (:func:`~sb3_kreg.runs.scores.promote_best`).
- ``done`` (:data:`DONE`): written last (JSON: epochs, timesteps, final score, times, the epochs after which
  the run was resumed, the machine and releases of each process that trained it); a folder with it is finished
  (:func:`is_finished`, :func:`read_done`, :func:`read_resumed_after`, :func:`read_machines`).
- ``.lock`` (:data:`LOCK`): held by the process training the run (:class:`~sb3_kreg.runs.run_lock.RunLock`); a second
  process refuses to start.
- ``train.log`` (:data:`TRAIN_LOG`): the run's console output, when a sweep runs it.
- ``training.csv`` (:data:`TRAINING_LOG`): the training scalars per epoch (:mod:`sb3_kreg.runs.training_log`).

Sweep folder (``<root>/``), written by :mod:`sb3_kreg.studies.sweep`: ``sweep.yml`` (:data:`SWEEP_FILE`),
``experiment.yml`` (:data:`EXPERIMENT_COPY`), ``<arm>/seed-<k>/`` run folders, ``robustness.csv``
(:data:`ROBUSTNESS_CSV`), ``figures/`` (:data:`FIGURES`) and ``report.md`` (:data:`REPORT`).

**Whose folder.** A folder is a run's when it holds the marker, or (a run written before the marker existed)
when its ``config.yml`` is a run config this package wrote: a mapping of a spec's keys with
``sb3_kreg_version``. Any other folder that is not empty is refused, untouched, and a fresh start deletes
only what a run writes (its score files, models, checkpoints and SB3's TensorBoard event folders).

**Checkpoints** (:mod:`sb3_kreg.runs.checkpoints`) are written atomically; every other file of the folder that is
rewritten is replaced atomically (:func:`~sb3_kreg.common.atomic.atomic_write`).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.config import ConfigError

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
    "as_epochs",
    "as_machines",
    "check_run_folder",
    "clear_results",
    "is_finished",
    "is_run_folder",
    "mark_finished",
    "read_done",
    "read_machines",
    "read_resumed_after",
    "read_sweep_record",
    "record_seconds",
    "run_seed",
    "seed_folders",
    "write_run_marker",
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


# --- finished, foreign -------------------------------------------------------------------------------


_SEED_FOLDER = re.compile(r"seed-(0|[1-9][0-9]*)")  # as a sweep names its runs: no leading zeros


def run_seed(name: str) -> int:
    """The seed of a sweep run folder's name, ``seed-<k>`` (as :func:`seed_folders` lists them).

    :param name: the folder's name.
    :raises ValueError: for a name a sweep does not give its runs.
    """
    match = _SEED_FOLDER.fullmatch(name)
    if match is None:
        raise ValueError(f"{name!r} is not a sweep run folder's name (seed-<k>)")
    return int(match[1])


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


def _written_config(run_dir: Path) -> str | None:
    """Why the folder's ``config.yml`` is not a run config this package wrote, ``None`` if it is one: a mapping
    of :meth:`~sb3_kreg.config.RunSpec.to_dict`'s keys, ``sb3_kreg_version`` included (every version wrote it).
    Its values are validated when it is read (:meth:`~sb3_kreg.config.RunSpec.from_file`)."""
    from sb3_kreg.config.safe_yaml import YamlError, load_yaml_file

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


def check_run_folder(run_dir: Path) -> bool:
    """Refuse a folder that exists and holds something other than a run of this package.

    A run folder is new, empty (but for a lock or a sweep's log), or a run's (:func:`is_run_folder`). Anything
    else (a folder of the user's own files, with a ``config.yml`` of their own or not) is refused without
    touching it: a fresh start replaces ``config.yml`` and deletes the score files, ``checkpoints/`` and the
    TensorBoard events.

    :param run_dir: the run folder.
    :return: whether it holds a run (``False``: it is missing or empty).
    :raises ConfigError: naming the folder, why it is not a run's and some of what it holds.
    """
    if not run_dir.exists():
        return False
    if not run_dir.is_dir():
        raise ConfigError(f"run folder {str(run_dir)!r} exists but is not a folder")
    if (run_dir / MARKER).exists():
        problem = _marker_problem(run_dir)
        if problem is None:
            return True
        raise ConfigError(
            f"run folder {str(run_dir)!r}: {problem}; choose a new or empty folder; nothing in it was touched"
        )
    if (run_dir / CONFIG).is_file():
        problem = _written_config(run_dir)
        if problem is None:
            return True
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
    return False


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


def read_done(run_dir: Path) -> dict[str, Any] | None:
    """A finished run's ``done`` record (:func:`mark_finished`), ``None`` when the run is not finished or the
    record is not a JSON object (a ``done`` written before the record was JSON, or garbled).

    :param run_dir: the run folder.
    """
    try:
        record = json.loads((run_dir / DONE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def record_seconds(record: dict[str, Any], key: str) -> float | None:
    """A time in seconds of a JSON record (``done``, a checkpoint's state), ``None`` unless it is a finite
    number >= 0.

    :param record: the record.
    :param key: the time's key, e.g. ``train_time_s``.
    """
    value = record.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        seconds = float(value)
    except OverflowError:  # an integer too large for a float
        return None
    return seconds if math.isfinite(seconds) and seconds >= 0 else None


def as_epochs(value: Any) -> tuple[int, ...] | None:
    """``value`` as the epochs after which a run was resumed when it is a list of increasing integers >= 1 (a
    run checkpoints only after an epoch), else ``None``.

    :param value: a value read from JSON.
    :return: the epochs, or ``None``.
    """
    if not isinstance(value, list) or not all(isinstance(e, int) and not isinstance(e, bool) for e in value):
        return None
    if any(e < 1 for e in value) or any(a >= b for a, b in itertools.pairwise(value)):
        return None
    return tuple(value)


def as_machines(value: Any) -> tuple[dict[str, str] | None, ...] | None:
    """``value`` as the machines of the processes that trained a run when it is a non-empty list of mappings of
    strings to strings, or ``null`` for a process whose machine was not recorded; else ``None``.

    :param value: a value read from JSON.
    :return: the machines (:func:`~sb3_kreg.evaluation.training_machine`), or ``None``.
    """
    if not isinstance(value, list) or not value:
        return None
    machines: list[dict[str, str] | None] = []
    for entry in value:
        if entry is None:
            machines.append(None)
        elif isinstance(entry, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in entry.items()):
            machines.append(dict(entry))
        else:
            return None
    return tuple(machines)


def read_resumed_after(run_dir: Path) -> tuple[int | None, ...] | None:
    """The epochs after which a finished run was resumed from a checkpoint, in order: empty for a run that one
    process trained from start to end; ``None`` in place of epochs its ``done`` record does not name (``(None,)``:
    resumed, after epochs not recorded); ``None`` when the record does not tell whether it was resumed.

    A record from before the epochs were recorded still tells that the run was resumed when the training time
    of all its processes exceeds the finishing process's wall time (one process never trains longer than it
    runs), or when that training time is unknown (only a resume from a checkpoint older than the record of
    training times makes it so).

    :param run_dir: the run folder (unfinished, or with an unreadable ``done``: ``None``).
    """
    record = read_done(run_dir)
    if record is None:
        return None
    if "resumed_after" in record:  # null: resumed from a checkpoint written before the epochs were recorded
        return (None,) if record["resumed_after"] is None else as_epochs(record["resumed_after"])
    if "train_time_s" in record and record["train_time_s"] is None:
        return (None,)
    wall, train = record_seconds(record, "wall_time_s"), record_seconds(record, "train_time_s")
    if wall is None or train is None:
        return None
    return (None,) if train > wall + 1.0 else ()


def read_machines(run_dir: Path) -> tuple[dict[str, str] | None, ...] | None:
    """The machine and releases of each process that trained a finished run, in order (``None`` for one not
    recorded); ``None`` when its ``done`` record has none (a run finished before they were recorded).

    :param run_dir: the run folder (unfinished, or with an unreadable ``done``: ``None``).
    """
    record = read_done(run_dir)
    return None if record is None else as_machines(record.get("machines"))


def read_sweep_record(folder: Path) -> dict[str, Any] | None:
    """A sweep folder's ``sweep.yml`` (:data:`SWEEP_FILE`), its fields checked (keys it does not know are kept):
    the one reader of sweep records (a sweep going on, a restore, a report).

    :param folder: the sweep folder.
    :return: the record, with ``threshold`` a float (0.9 when not given) and ``arms`` a mapping of arm name to its
        entry (a ``label`` that is empty dropped, one given a string); ``None`` when the folder has no ``sweep.yml``.
    :raises ConfigError: naming the file, the field and what was expected, for one that is not YAML, not a
        mapping, or has a field of the wrong type.
    """
    from sb3_kreg.config.experiment import check_paper
    from sb3_kreg.config.values import as_mapping, load_yaml, non_empty_str

    path = folder / SWEEP_FILE
    if not path.is_file():
        return None
    where = repr(str(path))
    record = as_mapping(load_yaml(path), where)
    for key in ("experiment", "preset", "reference"):
        if record.get(key) is not None:
            non_empty_str(record[key], f"{where}: {key}")
    threshold = record.get("threshold", 0.9)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 < threshold <= 1:
        raise ConfigError(f"{where}: threshold: expected a score in (0, 1], got {threshold!r}")
    record["threshold"] = float(threshold)
    epoch_steps = record.get("epoch_steps")
    if epoch_steps is not None and (
        isinstance(epoch_steps, bool) or not isinstance(epoch_steps, int) or epoch_steps < 1
    ):
        raise ConfigError(f"{where}: epoch_steps: expected an int >= 1, got {epoch_steps!r}")
    seeds = record.get("seeds")
    if seeds is not None and (
        not isinstance(seeds, list)
        or any(isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 for seed in seeds)
    ):
        raise ConfigError(f"{where}: seeds: expected a list of ints >= 0, got {seeds!r}")
    arms = as_mapping(record.get("arms"), f"{where}: arms")
    for name, entry in arms.items():
        if "/" in name or name in ("", ".", ".."):
            raise ConfigError(f"{where}: arms: {name!r} is not an arm folder's name")
        entry = as_mapping(entry, f"{where}: arms: {name}")
        entry = {key: value for key, value in entry.items() if not (key == "label" and value in (None, ""))}
        if "label" in entry:
            entry["label"] = str(entry["label"])
        if entry.get("paper") is not None:
            check_paper(entry["paper"], f"{where}: arms: {name}: paper")
        arms[name] = entry
    record["arms"] = arms
    return dict(record)
