"""Transfer-learning metrics on score curves (the paper's section IV.B, after Taylor and Stone), in numpy.

A *score curve* is one value per epoch. A *run* (one repetition of an experiment) has three curves, the
mean, minimum and maximum score over the evaluation episodes of each epoch (:class:`ScoreCurves`).

- :func:`time_to_threshold`: the first epoch whose score reaches a threshold, ``None`` if none does.
- :func:`asymptotic_performance`: the mean score of the last quarter of the epochs; on the min curve it is
  the *minimum asymptotic performance* (:func:`minimum_asymptotic_performance`).
- :func:`initial_performance`: the mean score of the first quarter of the epochs after learning starts (its
  difference between two arms is Taylor and Stone's *jumpstart*, averaged over the early epochs).
- :func:`aggregate_runs`: the paper's aggregation, the epoch-wise average of each curve over repetitions.
- :func:`transfer_metrics`: all of the above for a set of runs (:class:`TransferMetrics`), with t intervals
  and interquartile means over the runs (from :mod:`sb3_kreg.studies.statistics`, which also has the tests and
  intervals of a difference between two arms).
- :func:`read_score_csv`: a run's curves from the ``scores.csv`` of :class:`~sb3_kreg.callbacks.ScoreCallback`.

Epochs are numbered from 1, as in ``scores.csv``: epoch ``k`` is the score after ``k`` training epochs.

Example:

>>> from sb3_kreg.studies.metrics import asymptotic_performance, time_to_threshold
>>> time_to_threshold([0.2, 0.5, 0.9, 0.7], threshold=0.9)
3
>>> print(time_to_threshold([0.2, 0.5], threshold=0.9))
None
>>> asymptotic_performance([0.0, 0.0, 0.0, 1.0])
1.0
"""

from __future__ import annotations

import errno
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np

from sb3_kreg.studies.statistics import interquartile_mean, t_ci

__all__ = [
    "RunLike",
    "ScoreCurves",
    "TransferMetrics",
    "aggregate_runs",
    "as_score_curves",
    "asymptotic_performance",
    "fraction_count",
    "initial_performance",
    "minimum_asymptotic_performance",
    "read_score_csv",
    "time_to_threshold",
    "transfer_metrics",
]


def _curve(values: Any, name: str = "curve") -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional (one value per epoch), got shape {array.shape}")
    if array.size == 0:
        raise ValueError(f"{name} is empty: it needs at least one epoch")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf: {array!r}")
    return array


@dataclass(frozen=True)
class ScoreCurves:
    """The three score curves of a run (or of an aggregate), one value per epoch each.

    :param mean: mean score over the evaluation episodes of each epoch.
    :param min: minimum score.
    :param max: maximum score.
    """

    mean: np.ndarray
    min: np.ndarray
    max: np.ndarray

    def __post_init__(self) -> None:
        lengths = set()
        for name in ("mean", "min", "max"):
            curve = _curve(getattr(self, name), name)
            object.__setattr__(self, name, curve)
            lengths.add(curve.size)
        if len(lengths) != 1:
            raise ValueError(
                f"mean, min and max curves differ in length: {self.mean.size}, {self.min.size}, {self.max.size}"
            )

    @property
    def n_epochs(self) -> int:
        """Number of epochs."""
        return int(self.mean.size)

    def as_array(self) -> np.ndarray:
        """:return: array of shape ``(epochs, 3)``, columns mean, min, max."""
        return np.stack([self.mean, self.min, self.max], axis=1)


#: A run as the functions here accept it: :class:`ScoreCurves`, an array of shape ``(epochs, 3)``
#: (columns mean, min, max), or a mapping with keys ``mean``/``min``/``max`` or
#: ``score_mean``/``score_min``/``score_max``.
RunLike: TypeAlias = ScoreCurves | np.ndarray | Sequence[Sequence[float]] | Mapping[str, Any]


def as_score_curves(run: RunLike) -> ScoreCurves:
    """Convert a run to :class:`ScoreCurves`.

    :param run: see :data:`RunLike`.
    """
    if isinstance(run, ScoreCurves):
        return run
    if isinstance(run, Mapping):
        for keys in (("mean", "min", "max"), ("score_mean", "score_min", "score_max")):
            if all(key in run for key in keys):
                return ScoreCurves(*(run[key] for key in keys))
        raise ValueError(f"a run mapping needs keys mean/min/max or score_mean/score_min/score_max, got {list(run)}")
    array = np.asarray(run, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"a run array must have shape (epochs, 3) with columns mean, min, max, got {array.shape}")
    return ScoreCurves(array[:, 0], array[:, 1], array[:, 2])


def read_score_csv(path: str | Path) -> ScoreCurves:
    """Read a run's curves from a ``scores.csv`` written by :class:`~sb3_kreg.callbacks.ScoreCallback`
    (through :func:`sb3_kreg.runs.scores.read_scores`, which checks it).

    :param path: the CSV file, or the run folder.
    :raises FileNotFoundError: if there is no such file.
    :raises ValueError: if it has no epochs, or is not a scores CSV (:class:`~sb3_kreg.runs.scores.ScoresError`).
    """
    from sb3_kreg.runs.scores import read_scores  # here: importing this module does not import the run folder module

    scores = read_scores(path)
    if not scores.path.is_file():
        raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(scores.path))
    if not len(scores):
        raise ValueError(f"{scores.path} has no epochs")
    return as_score_curves({key: scores.column(key) for key in ("score_mean", "score_min", "score_max")})


def time_to_threshold(curve: Sequence[float] | np.ndarray, threshold: float) -> int | None:
    """The first epoch whose score is at least ``threshold``.

    :param curve: one score per epoch (epoch 1 first).
    :param threshold: the score to reach.
    :return: that epoch's number (1-based, i.e. the number of epochs it took), or ``None`` when no epoch
        reaches the threshold ("never": a result, not an error).
    """
    values = _curve(curve)
    if not math.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold!r}")
    reached = np.flatnonzero(values >= threshold)
    return int(reached[0]) + 1 if reached.size else None


def asymptotic_performance(curve: Sequence[float] | np.ndarray, fraction: float = 0.25) -> float:
    """The mean score of the last ``fraction`` of the epochs (the paper: the last quarter).

    The number of epochs averaged is ``ceil(fraction * epochs)``, at least one: 10 epochs average the last 3.

    :param curve: one score per epoch.
    :param fraction: share of the epochs, in (0, 1].
    """
    values = _curve(curve)
    return float(np.mean(values[-fraction_count(values.size, fraction) :]))


def fraction_count(n_epochs: int, fraction: float = 0.25) -> int:
    """How many epochs ``fraction`` of ``n_epochs`` averages: ``ceil(fraction * n_epochs)``, at least one.

    :param n_epochs: the epochs of a curve.
    :param fraction: share of the epochs, in (0, 1].
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    # round() first so that e.g. 0.1 * 30 = 3.0000000000000004 averages 3 epochs, not 4.
    return max(1, math.ceil(round(fraction * n_epochs, 9)))


def initial_performance(curve: Sequence[float] | np.ndarray, fraction: float = 0.25, skip: int = 0) -> float:
    """The mean score of the first ``fraction`` of the epochs after the first ``skip``: how well an arm starts.

    ``skip`` leaves out the epochs before learning starts (``learning_starts`` steps: their policy is the
    untrained one, the same in every arm that starts from the same weights). The number of epochs averaged
    is ``ceil(fraction * (epochs − skip))``, at least one, as in :func:`asymptotic_performance`.

    >>> initial_performance([0.1, 0.1, 0.4, 0.6, 0.8, 0.9], fraction=0.5, skip=2)  # epochs 3 and 4
    0.5

    :param curve: one score per epoch.
    :param fraction: share of the epochs after ``skip``, in (0, 1].
    :param skip: the epochs left out at the start (fewer than the curve has).
    """
    values = _curve(curve)
    if isinstance(skip, bool) or not isinstance(skip, (int, np.integer)) or not 0 <= skip < values.size:
        raise ValueError(f"skip must be an int in [0, {values.size}) for a curve of {values.size} epochs, got {skip!r}")
    return asymptotic_performance(values[skip:][::-1], fraction)


def minimum_asymptotic_performance(run: RunLike, fraction: float = 0.25) -> float:
    """The asymptotic performance of a run's minimum curve.

    :param run: see :data:`RunLike`.
    :param fraction: share of the epochs averaged.
    """
    return asymptotic_performance(as_score_curves(run).min, fraction)


def aggregate_runs(runs: Sequence[RunLike]) -> ScoreCurves:
    """Average the mean, min and max curves over repetitions, epoch by epoch, as the paper does.

    :param runs: the repetitions, all with the same number of epochs.
    :return: the averaged curves.
    """
    curves = _runs(runs)
    return ScoreCurves(*(np.mean([getattr(c, name) for c in curves], axis=0) for name in ("mean", "min", "max")))


def _runs(runs: Sequence[RunLike]) -> list[ScoreCurves]:
    if isinstance(runs, (ScoreCurves, Mapping)) or (isinstance(runs, np.ndarray) and runs.ndim != 3):
        raise TypeError(
            "runs must be a sequence of runs (or an array of shape (runs, epochs, 3)); wrap a single run in a list"
        )
    curves = [as_score_curves(run) for run in runs]
    if not curves:
        raise ValueError("runs is empty: at least one run is needed")
    lengths = sorted({c.n_epochs for c in curves})
    if len(lengths) != 1:
        raise ValueError(f"runs differ in their number of epochs: {lengths}; truncate them to a common length")
    return curves


@dataclass(frozen=True)
class TransferMetrics:
    """Transfer metrics of a set of repetitions (see :func:`transfer_metrics`).

    :param threshold: the time-to-threshold threshold.
    :param n_runs: number of repetitions.
    :param n_epochs: epochs per repetition.
    :param curves: the aggregated (averaged) curves, as in the paper's figures.
    :param time_to_threshold: first epoch of the aggregated mean curve at or above the threshold (``None``: never).
    :param asymptotic: asymptotic performance of the aggregated mean curve (= mean of the per-run values).
    :param min_asymptotic: asymptotic performance of the aggregated min curve.
    :param per_run_time_to_threshold: time-to-threshold of each run's mean curve (``None``: never).
    :param per_run_asymptotic: asymptotic performance of each run.
    :param per_run_min_asymptotic: minimum asymptotic performance of each run.
    :param asymptotic_ci: t interval (:func:`t_ci`) of the mean of ``per_run_asymptotic`` (a single run: the
        value itself).
    :param min_asymptotic_ci: t interval of the mean of ``per_run_min_asymptotic``.
    :param asymptotic_iqm: interquartile mean of ``per_run_asymptotic``.
    :param min_asymptotic_iqm: interquartile mean of ``per_run_min_asymptotic``.
    :param fraction_reached: share of runs whose mean curve reaches the threshold.
    :param mean_score: mean of the aggregated mean curve over all epochs (the area under the curve per epoch:
        how early and how much the arm learned within the budget).
    :param per_run_mean_score: the same for each run.
    :param mean_score_ci: t interval of the mean of ``per_run_mean_score``.
    :param initial: initial performance (:func:`initial_performance`) of the aggregated mean curve.
    :param per_run_initial: the same for each run.
    :param initial_ci: t interval of the mean of ``per_run_initial``.
    :param initial_skip: the epochs before learning starts that the initial performance leaves out.
    """

    threshold: float
    n_runs: int
    n_epochs: int
    curves: ScoreCurves
    time_to_threshold: int | None
    asymptotic: float
    min_asymptotic: float
    per_run_time_to_threshold: tuple[int | None, ...]
    per_run_asymptotic: np.ndarray
    per_run_min_asymptotic: np.ndarray
    asymptotic_ci: tuple[float, float]
    min_asymptotic_ci: tuple[float, float]
    asymptotic_iqm: float
    min_asymptotic_iqm: float
    fraction_reached: float
    mean_score: float
    per_run_mean_score: np.ndarray
    mean_score_ci: tuple[float, float]
    initial: float
    per_run_initial: np.ndarray
    initial_ci: tuple[float, float]
    initial_skip: int = 0


def _mean_ci(values: np.ndarray, confidence: float) -> tuple[float, float]:
    """:func:`t_ci`, or the mean itself for a single value."""
    if values.size < 2:
        mean = float(np.mean(values))
        return mean, mean
    return t_ci(values, confidence)


def transfer_metrics(
    runs: Sequence[RunLike],
    threshold: float,
    fraction: float = 0.25,
    confidence: float = 0.95,
    initial_skip: int = 0,
) -> TransferMetrics:
    """Time-to-threshold, initial, mean, asymptotic and minimum asymptotic performance, per run and
    aggregated.

    :param runs: the repetitions (see :data:`RunLike`), all with the same number of epochs.
    :param threshold: score threshold (the paper: 0.9 for the half-mass walker, 0.8 for the original mass).
    :param fraction: share of the last epochs for the asymptotic performance (and of the first ones after
        ``initial_skip`` for the initial performance).
    :param confidence: coverage of the t intervals over runs.
    :param initial_skip: epochs before learning starts, left out of the initial performance.
    """
    curves = _runs(runs)
    aggregate = aggregate_runs(curves)
    asymptotic = np.array([asymptotic_performance(c.mean, fraction) for c in curves])
    min_asymptotic = np.array([asymptotic_performance(c.min, fraction) for c in curves])
    per_run_ttt = tuple(time_to_threshold(c.mean, threshold) for c in curves)
    per_run_mean = np.array([float(np.mean(c.mean)) for c in curves])
    initial = np.array([initial_performance(c.mean, fraction, initial_skip) for c in curves])
    return TransferMetrics(
        threshold=float(threshold),
        n_runs=len(curves),
        n_epochs=aggregate.n_epochs,
        curves=aggregate,
        time_to_threshold=time_to_threshold(aggregate.mean, threshold),
        asymptotic=asymptotic_performance(aggregate.mean, fraction),
        min_asymptotic=asymptotic_performance(aggregate.min, fraction),
        per_run_time_to_threshold=per_run_ttt,
        per_run_asymptotic=asymptotic,
        per_run_min_asymptotic=min_asymptotic,
        asymptotic_ci=_mean_ci(asymptotic, confidence),
        min_asymptotic_ci=_mean_ci(min_asymptotic, confidence),
        asymptotic_iqm=interquartile_mean(asymptotic),
        min_asymptotic_iqm=interquartile_mean(min_asymptotic),
        fraction_reached=sum(t is not None for t in per_run_ttt) / len(curves),
        mean_score=float(np.mean(aggregate.mean)),
        per_run_mean_score=per_run_mean,
        mean_score_ci=_mean_ci(per_run_mean, confidence),
        initial=initial_performance(aggregate.mean, fraction, initial_skip),
        per_run_initial=initial,
        initial_ci=_mean_ci(initial, confidence),
        initial_skip=int(initial_skip),
    )
