"""Reading results: every arm's score curves from a sweep folder (or a single run folder), and Fig. 4's
``robustness.csv``.

- :func:`load_results`: a sweep folder as :class:`SweepResults` (``<arm>/seed-<k>/scores.csv``, with each
  run's value estimates from ``training.csv`` and its epochs before learning starts from ``config.yml``).
- :func:`read_robustness_csv` and :func:`group_robustness`: Fig. 4's scores by policy, and by arm.

:mod:`sb3_kreg.studies.figures` draws these results, :mod:`sb3_kreg.studies.report` writes them up.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_kreg.config import ConfigError
from sb3_kreg.config.values import as_mapping, load_yaml
from sb3_kreg.runs.run_folder import (
    CONFIG,
    ROBUSTNESS_CSV,
    SCORES,
    SWEEP_FILE,
    read_machines,
    read_resumed_after,
    read_sweep_record,
    run_seed,
    seed_folders,
)
from sb3_kreg.runs.run_state import inspect_run
from sb3_kreg.runs.scores import ScoresError, read_scores
from sb3_kreg.runs.training_log import TRAINING_LOG, read_training_log
from sb3_kreg.studies.metrics import ScoreCurves, TransferMetrics, as_score_curves, transfer_metrics
from sb3_kreg.studies.retention import Retention, first_update_epoch, run_retention, starts_from_prior

__all__ = [
    "ROBUSTNESS_CSV",
    "SWEEP_FILE",
    "ArmResults",
    "SweepResults",
    "group_robustness",
    "load_results",
    "load_sweep_results",
    "read_robustness_csv",
    "robustness_arm",
    "seeds_text",
]


@dataclass
class ArmResults:
    """The runs of one arm.

    :param name: the arm's name (its folder).
    :param label: its display name.
    :param runs: score curves by run name (``seed-<k>``), runs with at least one epoch.
    :param finished: names of the finished runs.
    :param paper: what the paper reports for the arm (the experiment file's ``paper`` mapping, recorded in
        ``sweep.yml``; empty when the paper has no such arm).
    :param value_estimates: by run, the critic's value estimate per epoch (``q_estimate`` of the run's
        ``training.csv``, NaN where an epoch logged none), for the runs that have one.
    :param pre_learning_epochs: by run, the epochs before learning starts (``learning_starts // epoch_steps``
        of the run's ``config.yml``), for the runs that have one.
    :param retention: by run, how much of its prior it kept (:mod:`sb3_kreg.studies.retention`), for the runs that start
        from a prior and recorded its score as epoch 0.
    :param resumed_after: by finished run, the epochs after which it was resumed from a checkpoint
        (:func:`~sb3_kreg.runs.run_folder.read_resumed_after`: empty for a run one process trained, ``None`` where
        its record does not tell).
    :param machines: by finished run, the machine and releases of each process that trained it
        (:func:`~sb3_kreg.runs.run_folder.read_machines`; ``None`` where its record has none).
    """

    name: str
    label: str
    runs: dict[str, ScoreCurves] = field(default_factory=dict)
    finished: list[str] = field(default_factory=list)
    paper: dict[str, Any] = field(default_factory=dict)
    value_estimates: dict[str, np.ndarray] = field(default_factory=dict)
    pre_learning_epochs: dict[str, int] = field(default_factory=dict)
    retention: dict[str, Retention] = field(default_factory=dict)
    resumed_after: dict[str, tuple[int | None, ...] | None] = field(default_factory=dict)
    machines: dict[str, tuple[dict[str, str] | None, ...] | None] = field(default_factory=dict)

    @property
    def n_epochs(self) -> int:
        """Epochs common to all runs (the shortest run)."""
        return min((curves.n_epochs for curves in self.runs.values()), default=0)

    def truncated(self, n_epochs: int | None = None) -> list[ScoreCurves]:
        """The runs cut to ``n_epochs`` (default :attr:`n_epochs`), for aggregation."""
        n = self.n_epochs if n_epochs is None else min(n_epochs, self.n_epochs)
        return [ScoreCurves(c.mean[:n], c.min[:n], c.max[:n]) for c in self.runs.values()]

    def metrics(self, threshold: float, n_epochs: int | None = None, initial_skip: int = 0) -> TransferMetrics | None:
        """The arm's transfer metrics, ``None`` without epochs.

        :param threshold: the time-to-threshold threshold.
        :param n_epochs: cut the runs to this many epochs (default: all the epochs every run has).
        :param initial_skip: epochs before learning starts, left out of the initial performance (fewer when
            the runs have no more epochs than that).
        """
        n = self.n_epochs if n_epochs is None else min(n_epochs, self.n_epochs)
        return transfer_metrics(self.truncated(n), threshold, initial_skip=min(initial_skip, n - 1)) if n else None


@dataclass
class SweepResults:
    """What a sweep folder holds.

    :param root: the folder.
    :param title: experiment name and preset.
    :param threshold: the time-to-threshold threshold.
    :param reference: the reference arm, if any.
    :param arms: the arms, in the experiment's order.
    :param epoch_steps: training steps per epoch.
    :param robustness_csv: ``robustness.csv``, if present.
    :param analysis: the experiment's pre-registered analysis, as ``sweep.yml`` records it (``None``: none;
        :mod:`sb3_kreg.studies.analysis` carries it out).
    :param seeds: the sweep's seeds, as ``sweep.yml`` records them (empty: not recorded).
    :param preset: the experiment's preset the sweep ran (``None``: not recorded).
    """

    root: Path
    title: str
    threshold: float
    reference: str | None
    arms: list[ArmResults]
    epoch_steps: int | None = None
    robustness_csv: Path | None = None
    analysis: dict[str, Any] | None = None
    seeds: tuple[int, ...] = ()
    preset: str | None = None

    @property
    def initial_skip(self) -> int:
        """The epochs the initial performance leaves out, the same for every arm so that all compare the same
        epochs: the most epochs before learning starts of any run (0 without ``config.yml`` files)."""
        return max((n for arm in self.arms for n in arm.pre_learning_epochs.values()), default=0)


def _read_value_estimates(run_dir: Path) -> np.ndarray | None:
    """The ``q_estimate`` column of a run's ``training.csv`` (NaN for empty cells, all NaN without the column),
    ``None`` without the file."""
    path = run_dir / TRAINING_LOG
    if not path.is_file():
        return None
    try:
        columns = read_training_log(path.read_text(encoding="utf-8-sig"), repr(str(path)))
    except UnicodeDecodeError:
        raise ConfigError(f"{str(path)!r}: not UTF-8 text: expected a training log") from None
    except ValueError as error:
        raise ConfigError(str(error)) from None
    if "q_estimate" in columns:
        return columns["q_estimate"]
    return np.full(len(columns["epoch"]), np.nan)


def _pre_learning_epochs(run_dir: Path) -> int | None:
    """The epochs of a run before learning starts, from its ``config.yml`` (``None`` without one)."""
    path = run_dir / CONFIG
    if not path.is_file():
        return None
    config = as_mapping(load_yaml(path), repr(str(path)))
    hyperparams = config.get("hyperparams")
    if not isinstance(hyperparams, dict):
        return None
    starts, epoch_steps = hyperparams.get("learning_starts"), hyperparams.get("epoch_steps")
    if not isinstance(starts, int) or not isinstance(epoch_steps, int) or epoch_steps < 1:
        return None
    # SB3 trains once more than learning_starts steps are collected: an epoch ending at or before that
    # step scores the untrained policy.
    return max(0, starts) // epoch_steps


def _retention(run_dir: Path, curves: ScoreCurves) -> Retention | None:
    """A run's retention of its prior, ``None`` unless it starts from a prior and recorded epoch 0."""
    path = run_dir / CONFIG
    initial = read_scores(run_dir).initial()
    if initial is None or not path.is_file():
        return None
    config = as_mapping(load_yaml(path), repr(str(path)))
    hyperparams, algo = config.get("hyperparams"), config.get("algo", "kreg_ddpg")
    if not isinstance(hyperparams, dict) or not starts_from_prior(hyperparams):
        return None
    first = first_update_epoch(hyperparams, str(algo))
    return None if first is None else run_retention(initial["score_mean"], curves.mean, first)


def _read_scores(run_dir: Path) -> ScoreCurves | None:
    """A run's score curves, ``None`` before its first epoch; a damaged ``scores.csv`` raises
    :class:`~sb3_kreg.runs.scores.ScoresError`."""
    if not (run_dir / SCORES).is_file():
        return None
    scores = read_scores(run_dir)
    if not len(scores):
        return None
    for key in ("score_mean", "score_min", "score_max"):
        values = scores.column(key)
        if not np.all(np.isfinite(values)):
            epoch = int(np.flatnonzero(~np.isfinite(values))[0]) + 1
            raise ScoresError(
                f"{run_dir / SCORES}: {key} is {values[epoch - 1]} at epoch {epoch}, expected a finite score: "
                "a run stopped on a non-finite value is not finished (leave it out with --finished)"
            )
    return as_score_curves({key: scores.column(key) for key in ("score_mean", "score_min", "score_max")})


def _add_run(arm: ArmResults, run_dir: Path, finished_only: bool) -> None:
    """Add a run folder's curves, value estimates, epochs before learning and finished state to ``arm`` (an
    unfinished run is left out with ``finished_only``; a run without an epoch adds no curves)."""
    finished = inspect_run(run_dir, strict=False).finished
    if finished_only and not finished:
        return
    curves = _read_scores(run_dir)
    if curves is not None:
        arm.runs[run_dir.name] = curves
        estimates = _read_value_estimates(run_dir)
        if estimates is not None:
            arm.value_estimates[run_dir.name] = estimates
        skip = _pre_learning_epochs(run_dir)
        if skip is not None:
            arm.pre_learning_epochs[run_dir.name] = skip
        retention = _retention(run_dir, curves)
        if retention is not None:
            arm.retention[run_dir.name] = retention
    if finished:
        arm.finished.append(run_dir.name)
        arm.resumed_after[run_dir.name] = read_resumed_after(run_dir)
        arm.machines[run_dir.name] = read_machines(run_dir)


def seeds_text(seeds: Sequence[int]) -> str:
    """Seeds as a reader names them: ``0–9`` for a run of consecutive seeds, else ``0, 2, 5``.

    >>> seeds_text([3, 1, 2]), seeds_text([0, 2, 5]), seeds_text([4])
    ('1–3', '0, 2, 5', '4')
    """
    ordered = sorted(set(seeds))
    if len(ordered) > 2 and ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"{ordered[0]}–{ordered[-1]}"
    return ", ".join(str(seed) for seed in ordered)


def _check_seeds(seeds: Sequence[int] | None) -> tuple[int, ...] | None:
    """``seeds`` as a sorted tuple without repeats (``None``: every seed); one error for anything but seeds ≥ 0."""
    if seeds is None:
        return None
    bad = [seed for seed in seeds if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0]
    if bad or not len(seeds):
        raise ConfigError(f"--seeds: expected one or more seeds (integers >= 0), got {list(seeds)!r}")
    return tuple(sorted({int(seed) for seed in seeds}))


def load_results(root: str | Path, finished_only: bool = False, seeds: Sequence[int] | None = None) -> SweepResults:
    """Read a sweep folder (with its ``sweep.yml``), a folder of ``<arm>/seed-<k>`` runs, or one run folder.

    :param root: the folder.
    :param finished_only: leave out runs that are not finished (by default they count, cut to the epochs
        every run of their arm has).
    :param seeds: read only the runs of these seeds (``None``: every run), e.g. a staged study's runs of one
        look; the title says so. A registered analysis still looks only at the seeds it registered, so a
        selection without one of them gives no look.
    :raises FileNotFoundError: when it holds no runs (of ``seeds``).
    :raises ConfigError: naming the file and what is wrong, for a damaged ``sweep.yml``, run ``config.yml``,
        ``scores.csv`` or ``training.csv``.
    """
    root = Path(root)
    selected = _check_seeds(seeds)
    if not root.is_dir():
        raise FileNotFoundError(f"{str(root)!r} is not a folder")
    record: dict[str, Any] = read_sweep_record(root) or {}
    arms: list[ArmResults] = []
    if (root / SCORES).is_file():  # a single run folder
        if selected is not None:
            raise ConfigError(f"--seeds selects the runs of a sweep folder; {str(root)!r} is one run folder")
        arm = ArmResults(root.name, f"{root.parent.name}/{root.name}")
        _add_run(arm, root, finished_only)
        arms.append(arm)
    else:
        names = list(record.get("arms") or {}) or sorted(
            p.name for p in root.iterdir() if p.is_dir() and any((run / SCORES).is_file() for run in seed_folders(p))
        )
        for name in names:
            entry = (record.get("arms") or {}).get(name) or {}
            arm = ArmResults(name, str(entry.get("label", name)), paper=dict(entry.get("paper") or {}))
            for run_dir in seed_folders(root / name):
                if selected is None or run_seed(run_dir.name) in selected:
                    _add_run(arm, run_dir, finished_only)
            arms.append(arm)
    robustness = root / ROBUSTNESS_CSV
    if robustness.is_file():
        read_robustness_csv(robustness)  # checked here, so that nothing is drawn or written from a damaged one
    if not any(arm.runs for arm in arms) and not robustness.is_file():  # a robustness.csv alone is a result too
        if selected is not None:
            raise FileNotFoundError(
                f"{str(root)!r} holds no {'finished ' if finished_only else ''}scored run of seeds "
                f"{seeds_text(selected)}"
            )
        if finished_only:
            raise FileNotFoundError(
                f"{str(root)!r} holds no finished run yet (leave out --finished to see partial runs)"
            )
        raise FileNotFoundError(
            f"{str(root)!r} holds no scored runs (no <arm>/seed-<k>/scores.csv with an epoch) and no robustness.csv"
        )
    if not any(arm.runs for arm in arms):
        arms = []
    title = str(record.get("experiment", arms[0].label if len(arms) == 1 else root.name))
    if record.get("preset"):
        title += f" ({record['preset']} preset)"
    if selected is not None:
        title += f", seeds {seeds_text(selected)}"
    return SweepResults(
        root=root,
        title=title,
        threshold=record.get("threshold", 0.9),
        reference=record.get("reference"),
        arms=arms,
        epoch_steps=record.get("epoch_steps"),
        robustness_csv=robustness if robustness.is_file() else None,
        analysis=record.get("analysis") or None,
        seeds=tuple(record.get("seeds") or ()),
        preset=str(record["preset"]) if record.get("preset") else None,
    )


def read_robustness_csv(path: str | Path) -> dict[str, list[tuple[float, float, float, float]]]:
    """Robustness rows by label: ``(mass_scale, score_mean, score_min, score_max)``, sorted by mass.

    :param path: a ``robustness.csv``.
    :raises ConfigError: naming the file and line, for one that is not a robustness CSV.
    """
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    columns = ("mass_scale", "score_mean", "score_min", "score_max")
    line = 0
    try:
        with open(path, newline="", encoding="utf-8") as file:
            reader = csv.DictReader(file)
            for row in reader:
                line = reader.line_num
                mass, mean, low, high = (float(row[key]) for key in columns)
                if not isinstance(row["label"], str) or not np.all(np.isfinite([mass, mean, low, high])):
                    raise ValueError(f"expected a label and finite numbers, got {dict(row)!r}")
                series.setdefault(row["label"], []).append((mass, mean, low, high))
    except (UnicodeDecodeError, csv.Error, KeyError, TypeError, ValueError) as error:
        where = f", line {line}" if line else ""
        raise ConfigError(
            f"{str(path)!r}{where}: not a robustness CSV (columns label, {', '.join(columns)}): {error!r}"
        ) from None
    return {label: sorted(points) for label, points in series.items()}


def group_robustness(
    series: dict[str, list[tuple[float, float, float, float]]],
) -> dict[str, list[tuple[float, float, float, float, int]]]:
    """Group robustness series of several runs of one arm (labels ``"<arm> (seed-<k>)"``) by arm.

    :param series: from :func:`read_robustness_csv`.
    :return: per group ``(mass_scale, mean, low, high, n_policies)`` by mass: for one policy its mean score
        and its episodes' minimum and maximum; for several the mean of their mean scores and the lowest and
        highest of those means.
    """
    groups: dict[str, list[str]] = {}
    for label in series:
        groups.setdefault(robustness_arm(label), []).append(label)
    grouped: dict[str, list[tuple[float, float, float, float, int]]] = {}
    for group, labels in groups.items():
        if len(labels) == 1:  # one policy: keep its own label (which run was picked)
            grouped[labels[0]] = [(*point, 1) for point in series[labels[0]]]
            continue
        masses = sorted({point[0] for label in labels for point in series[label]})
        points = []
        for mass in masses:
            means = [point[1] for label in labels for point in series[label] if point[0] == mass]
            points.append((mass, float(np.mean(means)), min(means), max(means), len(means)))
        grouped[group] = points
    return grouped


def robustness_arm(label: str) -> str:
    """The arm of a robustness label ``"<arm> (seed-<k>)"`` (the label itself otherwise).

    :param label: a label of ``robustness.csv``.
    """
    return re.sub(r" \(seed-\d+\)$", "", label)


def load_sweep_results(
    root: str | Path,
    finished_only: bool = False,
    threshold: float | None = None,
    seeds: Sequence[int] | None = None,
) -> SweepResults:
    """A sweep folder's results for ``plot`` and ``report``: :func:`load_results` with another threshold.

    :param root: the sweep folder (or a run folder).
    :param finished_only: only finished runs.
    :param threshold: the time-to-threshold threshold, in [0, 1] (default: the sweep's).
    :param seeds: only the runs of these seeds (``None``: every run).
    :raises ConfigError: for a missing folder, a threshold outside [0, 1] or bad seeds.
    """
    import dataclasses

    try:
        results = load_results(root, finished_only=finished_only, seeds=seeds)
    except FileNotFoundError as error:
        raise ConfigError(str(error)) from None
    if threshold is not None:
        if not 0.0 <= threshold <= 1.0:
            raise ConfigError(f"--threshold: expected a score in [0, 1], got {threshold}")
        results = dataclasses.replace(results, threshold=threshold)
    return results
