"""Transfer-learning metrics on score curves (the paper's section IV.B, after Taylor and Stone), in numpy.

A *score curve* is one value per epoch. A *run* (one repetition of an experiment) has three curves, the
mean, minimum and maximum score over the evaluation episodes of each epoch (:class:`ScoreCurves`).

- :func:`time_to_threshold`: the first epoch whose score reaches a threshold, ``None`` if none does.
- :func:`asymptotic_performance`: the mean score of the last quarter of the epochs; on the min curve it is
  the *minimum asymptotic performance* (:func:`minimum_asymptotic_performance`).
- :func:`initial_performance`: the mean score of the first quarter of the epochs after learning starts (its
  difference between two arms is Taylor and Stone's *jumpstart*, averaged over the early epochs).
- :func:`aggregate_runs`: the paper's aggregation, the epoch-wise average of each curve over repetitions.
- :func:`t_ci` and :func:`welch_test`: Student t intervals of an arm's mean and Welch's interval and test of
  the difference of two arms (they keep their coverage with few runs, where a percentile bootstrap interval,
  :func:`bootstrap_ci`, is too narrow); :func:`holm`: Holm's adjustment of a family of p-values, and
  :func:`holm_fixed_sequence`: Holm across comparisons with a fixed testing order of endpoints within each.
- :func:`interquartile_mean`: a robust average over repetitions.
- :func:`transfer_metrics`: all of the above for a set of runs (:class:`TransferMetrics`).
- :func:`runs_needed`: how many runs per arm a difference of a given size needs, from the spread of runs.
- :func:`permutation_test`: the two-sided p-value of a difference of means between two arms' runs, exact
  for small arms (valid with few runs, where a percentile bootstrap interval is too narrow).
- :func:`read_score_csv`: a run's curves from the ``scores.csv`` of :class:`~sb3_kreg.callbacks.ScoreCallback`.

Epochs are numbered from 1, as in ``scores.csv``: epoch ``k`` is the score after ``k`` training epochs.

Example:

>>> from sb3_kreg.metrics import asymptotic_performance, time_to_threshold
>>> time_to_threshold([0.2, 0.5, 0.9, 0.7], threshold=0.9)
3
>>> print(time_to_threshold([0.2, 0.5], threshold=0.9))
None
>>> asymptotic_performance([0.0, 0.0, 0.0, 1.0])
1.0
"""

from __future__ import annotations

import errno
import itertools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Any, TypeAlias

import numpy as np

__all__ = [
    "RunLike",
    "ScoreCurves",
    "TransferMetrics",
    "WelchResult",
    "aggregate_runs",
    "as_score_curves",
    "asymptotic_performance",
    "bootstrap_ci",
    "bootstrap_diff_ci",
    "fraction_count",
    "holm",
    "holm_fixed_sequence",
    "initial_performance",
    "interquartile_mean",
    "minimum_asymptotic_performance",
    "permutation_test",
    "read_score_csv",
    "runs_needed",
    "student_t_cdf",
    "student_t_ppf",
    "t_ci",
    "time_to_threshold",
    "transfer_metrics",
    "welch_test",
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
    (through :func:`sb3_kreg.scores.read_scores`, which checks it).

    :param path: the CSV file, or the run folder.
    :raises FileNotFoundError: if there is no such file.
    :raises ValueError: if it has no epochs, or is not a scores CSV (:class:`~sb3_kreg.scores.ScoresError`).
    """
    from sb3_kreg.scores import read_scores  # here: importing this module needs numpy only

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


def _values(values: Sequence[float] | np.ndarray) -> np.ndarray:
    return _curve(values, "values")


def interquartile_mean(values: Sequence[float] | np.ndarray) -> float:
    """Mean of the middle 50 % of the values (IQM): ``floor(n / 4)`` values dropped at each end, as
    ``scipy.stats.trim_mean(values, 0.25)``; with fewer than 4 values it is the plain mean.

    :param values: one value per repetition.
    """
    ordered = np.sort(_values(values))
    cut = int(0.25 * ordered.size)
    return float(np.mean(ordered[cut : ordered.size - cut]))


def _check_bootstrap(n_resamples: int, confidence: float) -> None:
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")


def _percentile_interval(stats: np.ndarray, confidence: float) -> tuple[float, float]:
    """The central ``confidence`` interval of bootstrap statistics."""
    alpha = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(stats, [alpha, 100.0 - alpha])
    return float(low), float(high)


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    stat: Callable[[np.ndarray], float] = np.mean,
    n_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int | None = 0,
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of ``stat`` over repetitions.

    :param values: one value per repetition.
    :param stat: statistic of a 1-D array, e.g. ``np.mean`` or :func:`interquartile_mean`.
    :param n_resamples: bootstrap resamples.
    :param confidence: coverage of the interval, in (0, 1).
    :param seed: seed of the resampling, for reproducible intervals.
    :return: ``(low, high)``; a single value gives ``(value, value)``.
    """
    data = _values(values)
    _check_bootstrap(n_resamples, confidence)
    rng = np.random.default_rng(seed)
    samples = data[rng.integers(0, data.size, size=(int(n_resamples), data.size))]
    if stat is np.mean:
        stats = samples.mean(axis=1)
    else:
        stats = np.array([stat(sample) for sample in samples], dtype=np.float64)
    return _percentile_interval(stats, confidence)


def bootstrap_diff_ci(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    n_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int | None = 0,
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of ``mean(values) − mean(reference)``, two independent groups
    of repetitions resampled separately (an interval that excludes 0 is a difference at that confidence).

    :param values: one value per repetition of the arm.
    :param reference: one value per repetition of the reference arm.
    :param n_resamples: bootstrap resamples.
    :param confidence: coverage of the interval, in (0, 1).
    :param seed: seed of the resampling, for reproducible intervals.
    :return: ``(low, high)``.
    """
    a, b = _values(values), _values(reference)
    _check_bootstrap(n_resamples, confidence)
    rng = np.random.default_rng(seed)
    means_a = a[rng.integers(0, a.size, size=(int(n_resamples), a.size))].mean(axis=1)
    means_b = b[rng.integers(0, b.size, size=(int(n_resamples), b.size))].mean(axis=1)
    diffs = means_a - means_b
    return _percentile_interval(diffs, confidence)


def runs_needed(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    effect: float,
    confidence: float = 0.95,
    power: float = 0.8,
) -> int:
    """Runs per arm for a two-sided test at ``1 - confidence`` to find a difference ``effect`` between two
    arms' means with probability ``power``, given the spread of their runs so far.

    The normal approximation with Guenther's small-sample correction,
    ``n = (z_(1-α/2) + z_power)² (s_a² + s_b²) / effect² + z_(1-α/2)² / 4``, with the sample SDs ``s``
    (for 80 % power at 5 %: ``7.85 (s_a² + s_b²) / effect² + 0.96``). With few runs an SD is itself uncertain,
    so the answer is an order of magnitude.

    :param values: one value per run of the arm (at least 2).
    :param reference: one value per run of the reference arm (at least 2).
    :param effect: the difference to detect (its sign does not matter; not 0).
    :param confidence: 1 − the test's significance level, in (0, 1).
    :param power: the probability of detecting the difference, in (0, 1).
    :return: the runs per arm (at least 2).
    """
    a, b = _values(values), _values(reference)
    if min(a.size, b.size) < 2:
        raise ValueError(f"runs_needed needs at least 2 runs per arm for a spread, got {a.size} and {b.size}")
    if not math.isfinite(effect) or effect == 0:
        raise ValueError(f"effect must be a finite difference other than 0, got {effect!r}")
    for name, value in (("confidence", confidence), ("power", power)):
        if not 0.0 < value < 1.0:
            raise ValueError(f"{name} must be in (0, 1), got {value!r}")
    normal = NormalDist()
    z_test = normal.inv_cdf(1.0 - (1.0 - confidence) / 2.0)
    z = z_test + normal.inv_cdf(power)
    variance = float(np.var(a, ddof=1) + np.var(b, ddof=1))
    return max(2, math.ceil(z * z * variance / (effect * effect) + z_test * z_test / 4.0))


def permutation_test(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    n_resamples: int = 20_000,
    seed: int | None = 0,
) -> float:
    """Two-sided permutation p-value of ``mean(values) − mean(reference)``: the share of ways to split the
    pooled runs into two groups of the same sizes whose difference is at least as large in magnitude.

    Every split is enumerated when there are at most ``n_resamples`` of them (5 + 5 runs: 252), else
    ``n_resamples`` random ones are drawn (the p-value then counts the observed split, so it is never 0).

    >>> permutation_test([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])  # 2 of the 20 splits are as extreme
    0.1

    :param values: one value per run of the arm (at least 1).
    :param reference: one value per run of the reference arm (at least 1).
    :param n_resamples: the most splits enumerated, and the random ones drawn beyond that.
    :param seed: seed of the random splits.
    :return: the p-value, in (0, 1].
    """
    a, b = _values(values), _values(reference)
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    pooled = np.concatenate([a, b])
    observed = abs(a.mean() - b.mean())
    tolerance = 1e-9 * float(np.abs(pooled).max())  # a split that ties the observed one up to rounding counts
    n, k = pooled.size, a.size
    if math.comb(n, k) <= n_resamples:
        splits = np.array(list(itertools.combinations(range(n), k)), dtype=np.int64)
        extra = 0
    else:
        rng = np.random.default_rng(seed)
        splits = np.argsort(rng.random((int(n_resamples), n)), axis=1)[:, :k]
        extra = 1
    in_a = np.zeros((splits.shape[0], n), dtype=bool)
    np.put_along_axis(in_a, splits, True, axis=1)
    sum_a = (in_a * pooled).sum(axis=1)
    diffs = np.abs(sum_a / k - (pooled.sum() - sum_a) / (n - k))
    return float((np.count_nonzero(diffs >= observed - tolerance) + extra) / (splits.shape[0] + extra))


def _regularized_beta(x: float, a: float, b: float) -> float:
    """The regularized incomplete beta function ``I_x(a, b)``, by its continued fraction (modified Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):  # the fraction converges fast below this point: use the symmetry
        return 1.0 - _regularized_beta(1.0 - x, b, a)
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    fraction = d
    for m in range(1, 500):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            fraction *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * fraction / a


def student_t_cdf(t: float, df: float) -> float:
    """The cumulative distribution function of Student's t distribution.

    >>> round(student_t_cdf(1.0, 1.0), 12)  # df 1 is the Cauchy distribution: 1/2 + atan(t)/π
    0.75

    :param t: the value.
    :param df: degrees of freedom (> 0, not necessarily an integer, as Welch's).
    """
    if not df > 0 or not math.isfinite(df):
        raise ValueError(f"df must be a finite number > 0, got {df!r}")
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * _regularized_beta(df / (df + t * t), df / 2.0, 0.5)
    return 1.0 - tail if t > 0 else tail


def student_t_ppf(q: float, df: float) -> float:
    """The quantile function of Student's t distribution (the inverse of :func:`student_t_cdf`).

    >>> round(student_t_ppf(0.975, 4), 4)  # the t table's two-sided 5 % value for 4 degrees of freedom
    2.7764

    :param q: the probability, in (0, 1).
    :param df: degrees of freedom (> 0).
    """
    if not 0.0 < q < 1.0:
        raise ValueError(f"q must be in (0, 1), got {q!r}")
    if q < 0.5:
        return -student_t_ppf(1.0 - q, df)
    low, high = 0.0, 1.0
    while student_t_cdf(high, df) < q:  # bracket the quantile
        low, high = high, 2.0 * high
    for _ in range(200):  # bisection to machine precision
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        if student_t_cdf(middle, df) < q:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def t_ci(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """Student t confidence interval of the mean of repetitions, ``mean ± t_(n-1) · s / √n``.

    Unlike a percentile bootstrap interval, it keeps its coverage with few repetitions (when their values
    are roughly normal), because the t quantile accounts for the uncertain spread.

    :param values: one value per repetition (at least 2).
    :param confidence: coverage of the interval, in (0, 1).
    :return: ``(low, high)``.
    """
    data = _values(values)
    if data.size < 2:
        raise ValueError(f"a t interval needs at least 2 values, got {data.size}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    half = student_t_ppf(0.5 + confidence / 2.0, data.size - 1) * float(np.std(data, ddof=1)) / math.sqrt(data.size)
    mean = float(np.mean(data))
    return mean - half, mean + half


@dataclass(frozen=True)
class WelchResult:
    """Welch's t test and interval of a difference of two arms' means (see :func:`welch_test`).

    :param diff: ``mean(values) − mean(reference)``.
    :param ci: its confidence interval.
    :param p_value: the two-sided p-value of "no difference".
    :param df: the Welch–Satterthwaite degrees of freedom (``inf`` when neither arm has a spread).
    """

    diff: float
    ci: tuple[float, float]
    p_value: float
    df: float


def welch_test(
    values: Sequence[float] | np.ndarray, reference: Sequence[float] | np.ndarray, confidence: float = 0.95
) -> WelchResult:
    """Welch's two-sample t test and t interval of ``mean(values) − mean(reference)`` (unequal variances).

    With standard error ``se = √(s_a²/n_a + s_b²/n_b)`` and the Welch–Satterthwaite degrees of freedom
    ``df = se⁴ / ((s_a²/n_a)²/(n_a−1) + (s_b²/n_b)²/(n_b−1))``, the interval is ``diff ± t_df · se`` and the
    p-value ``2 · P(T_df ≥ |diff| / se)``. Without any spread the interval is the difference itself and p is
    1 for no difference, 0 otherwise.

    :param values: one value per run of the arm (at least 2).
    :param reference: one value per run of the reference arm (at least 2).
    :param confidence: coverage of the interval, in (0, 1).
    """
    a, b = _values(values), _values(reference)
    if min(a.size, b.size) < 2:
        raise ValueError(f"Welch's test needs at least 2 runs per arm, got {a.size} and {b.size}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    diff = float(a.mean() - b.mean())
    var_a, var_b = float(np.var(a, ddof=1)) / a.size, float(np.var(b, ddof=1)) / b.size
    se = math.sqrt(var_a + var_b)
    if se <= 1e-12 * max(1.0, abs(diff)):
        return WelchResult(diff, (diff, diff), 1.0 if diff == 0 else 0.0, math.inf)
    df = (var_a + var_b) ** 2 / (var_a**2 / (a.size - 1) + var_b**2 / (b.size - 1))
    half = student_t_ppf(0.5 + confidence / 2.0, df) * se
    p_value = min(1.0, 2.0 * (1.0 - student_t_cdf(abs(diff) / se, df)))
    return WelchResult(diff, (diff - half, diff + half), p_value, df)


def _p_values(p_values: Any, ndim: int, expected: str) -> np.ndarray:
    """p-values as a float array of ``ndim`` dimensions, each in [0, 1]."""
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != ndim:
        raise ValueError(f"p_values must be {expected}, got shape {p.shape}")
    if p.size and (not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1):
        raise ValueError(f"p-values must be in [0, 1], got {p!r}")
    return p


def holm(p_values: Sequence[float] | np.ndarray) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (it controls the family-wise error rate).

    The ``k``-th smallest of ``m`` p-values is multiplied by ``m − k + 1``; each adjusted value is then at
    least the one before it in that order, and at most 1. A test is significant at level ``α`` for the
    family when its adjusted p-value is at most ``α``.

    >>> holm([0.01, 0.04, 0.03, 0.005]).round(3).tolist()
    [0.03, 0.06, 0.06, 0.02]

    :param p_values: the family's p-values, in any order.
    :return: the adjusted p-values, in the same order.
    """
    p = _p_values(p_values, 1, "one-dimensional")
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, np.maximum.accumulate(p[order] * (p.size - np.arange(p.size))))
    adjusted = np.empty_like(p)
    adjusted[order] = scaled
    return adjusted


def holm_fixed_sequence(p_values: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Adjusted p-values of several comparisons, each testing its endpoints in a fixed order: Holm across the
    comparisons, a fixed sequence within each (it controls the family-wise error rate over all the tests).

    Row ``j`` holds comparison ``j``'s p-values in testing order (primary first). The procedure is the
    graphical one of Bretz et al. (2009): each comparison starts with ``α / m`` on its first endpoint; an
    endpoint that holds passes its level to the comparison's next endpoint, and the last endpoint of a
    comparison passes it on, in equal shares, to the comparisons still testing. With one endpoint per
    comparison it is Holm's adjustment; with one comparison, the fixed sequence (``max`` of the p-values up to
    each endpoint). A test holds at level ``α`` when its adjusted p-value is at most ``α``; an endpoint is
    never adjusted below the ones before it in its comparison.

    >>> holm_fixed_sequence([[0.01, 0.03], [0.02, 0.5]]).round(3).tolist()
    [[0.02, 0.06], [0.04, 0.5]]

    (Holm on the first column alone would give 0.02 and 0.02: the first comparison's level goes to its own
    second endpoint before it can go to the other comparison.)

    :param p_values: an ``m × r`` array: ``m`` comparisons, ``r`` endpoints each in testing order.
    :return: the adjusted p-values, of the same shape.
    """
    p = _p_values(p_values, 2, "an m × r array (comparisons × endpoints)")
    m, r = p.shape
    nodes = [(j, k) for j in range(m) for k in range(r)]
    weight = {node: (1.0 / m if node[1] == 0 else 0.0) for node in nodes}
    edges: dict[tuple[tuple[int, int], tuple[int, int]], float] = {}
    for j, k in nodes:
        if k + 1 < r:
            edges[(j, k), (j, k + 1)] = 1.0
        elif m > 1:
            for i in range(m):
                if i != j:
                    edges[(j, k), (i, 0)] = 1.0 / (m - 1)
    adjusted = np.ones_like(p)
    remaining, floor = list(nodes), 0.0
    while remaining:
        candidates = [node for node in remaining if weight[node] > 0]
        if not candidates:
            break  # the rest keep 1: no level ever reaches them
        node = min(candidates, key=lambda n: p[n] / weight[n])
        floor = max(floor, min(1.0, p[node] / weight[node]))
        adjusted[node] = floor
        remaining.remove(node)
        # Bretz et al.'s update: the rejected node's level and edges go to the nodes it pointed to.
        for other in remaining:
            weight[other] += weight[node] * edges.get((node, other), 0.0)
        updated = {}
        for a in remaining:
            for b in remaining:
                if a == b:
                    continue
                through = edges.get((a, node), 0.0) * edges.get((node, b), 0.0)
                loop = edges.get((a, node), 0.0) * edges.get((node, a), 0.0)
                value = (edges.get((a, b), 0.0) + through) / (1.0 - loop) if loop < 1.0 else 0.0
                if value:
                    updated[a, b] = value
        edges = updated
        weight.pop(node)
    return adjusted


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
