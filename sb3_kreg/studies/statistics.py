"""Statistics over the runs of an arm, or of two arms: intervals, tests and multiplicity adjustments.

Each function takes one value per run (repetition), e.g. a metric of :mod:`sb3_kreg.studies.metrics` per run.

- :func:`t_ci`: the Student t interval of an arm's mean; :func:`welch_test`: Welch's interval and test of the
  difference of two arms' means (both keep their coverage with few runs, where a percentile bootstrap
  interval, :func:`bootstrap_ci` or :func:`bootstrap_diff_ci`, is too narrow).
- :func:`permutation_test`: the two-sided p-value of a difference of means, exact for small arms;
  :func:`stratified_permutation_test`: the same with the runs split only within strata (e.g. stages).
- :func:`holm`: Holm's adjustment of a family of p-values; :func:`holm_fixed_sequence`: Holm across
  comparisons with a fixed testing order of endpoints within each.
- :func:`runs_needed`: how many runs per arm a difference of a given size needs, from the spread of runs.
- :func:`interquartile_mean`: a robust average over runs.

The t and normal distributions are scipy's (:data:`scipy.stats.t`, :data:`scipy.stats.norm`).

Example:

>>> low, high = t_ci([1.0, 2.0, 3.0, 4.0, 5.0])  # 3 ± t_(0.975, 4) · √2.5 / √5, t_(0.975, 4) = 2.7764
>>> round(low, 4), round(high, 4)
(1.0368, 4.9632)
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

__all__ = [
    "WelchResult",
    "bootstrap_ci",
    "bootstrap_diff_ci",
    "holm",
    "holm_fixed_sequence",
    "interquartile_mean",
    "permutation_test",
    "runs_needed",
    "stratified_permutation_test",
    "t_ci",
    "welch_test",
]


def _values(values: Sequence[float] | np.ndarray) -> np.ndarray:
    """One finite value per run, as a 1-D float array."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"values must be one-dimensional (one value per run), got shape {array.shape}")
    if array.size == 0:
        raise ValueError("values is empty: it needs at least one value")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"values contains NaN or inf: {array!r}")
    return array


def _t_quantile(confidence: float, df: float) -> float:
    """The t quantile of a central ``confidence`` interval with ``df`` degrees of freedom."""
    return float(stats.t.ppf(0.5 + confidence / 2.0, df))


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


def t_ci(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """Student t confidence interval of the mean of repetitions, ``mean ± t_(n-1) · s / √n`` (``t_(n-1)``: the
    quantile of :data:`scipy.stats.t` with ``n − 1`` degrees of freedom).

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
    half = _t_quantile(confidence, data.size - 1) * float(np.std(data, ddof=1)) / math.sqrt(data.size)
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
    p-value ``2 · P(T_df ≥ |diff| / se)``, as ``scipy.stats.ttest_ind(values, reference, equal_var=False)``
    gives them. Without any spread the interval is the difference itself and p is 1 for no difference, 0
    otherwise.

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
    half = _t_quantile(confidence, df) * se
    p_value = 2.0 * float(stats.t.sf(abs(diff) / se, df))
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
    z_test = float(stats.norm.ppf(1.0 - (1.0 - confidence) / 2.0))
    z = z_test + float(stats.norm.ppf(power))
    variance = float(np.var(a, ddof=1) + np.var(b, ddof=1))
    return max(2, math.ceil(z * z * variance / (effect * effect) + z_test * z_test / 4.0))


def permutation_test(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    n_resamples: int = 20_000,
    seed: int | None = 0,
    exact_splits: int | None = None,
) -> float:
    """Two-sided permutation p-value of ``mean(values) − mean(reference)``: the share of ways to split the
    pooled runs into two groups of the same sizes whose difference is at least as large in magnitude.

    Every split is enumerated when there are at most ``exact_splits`` of them (5 + 5 runs: 252; 10 + 10:
    184,756), else ``n_resamples`` random ones are drawn (the p-value then counts the observed split, so it is
    never 0).

    >>> permutation_test([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])  # 2 of the 20 splits are as extreme
    0.1

    :param values: one value per run of the arm (at least 1).
    :param reference: one value per run of the reference arm (at least 1).
    :param n_resamples: the random splits drawn when there are more than ``exact_splits``.
    :param seed: seed of the random splits.
    :param exact_splits: the most splits enumerated (default: ``n_resamples``).
    :return: the p-value, in (0, 1].
    """
    a, b = _values(values), _values(reference)
    return stratified_permutation_test(a, b, [0] * a.size, [0] * b.size, n_resamples, seed, exact_splits)


def _split_p_value(pooled: np.ndarray, k: int, in_a: np.ndarray, extra: int) -> float:
    """The share of splits (rows of ``in_a``: which pooled runs go to the first group of ``k``) whose difference
    of means is at least the observed one's (the first ``k`` runs against the rest) in magnitude; ``extra``
    counts the observed split once more (1 for random splits, so that p is never 0)."""
    n = pooled.size
    observed = abs(pooled[:k].mean() - pooled[k:].mean())
    tolerance = 1e-9 * float(np.abs(pooled).max())  # a split that ties the observed one up to rounding counts
    sum_a = (in_a * pooled).sum(axis=1)
    diffs = np.abs(sum_a / k - (pooled.sum() - sum_a) / (n - k))
    return float((np.count_nonzero(diffs >= observed - tolerance) + extra) / (in_a.shape[0] + extra))


def stratified_permutation_test(
    values: Sequence[float] | np.ndarray,
    reference: Sequence[float] | np.ndarray,
    strata: Sequence[Any],
    reference_strata: Sequence[Any],
    n_resamples: int = 20_000,
    seed: int | None = 0,
    exact_splits: int | None = None,
) -> float:
    """Two-sided permutation p-value of ``mean(values) − mean(reference)`` when the runs come in strata (e.g.
    stages of a study run on different machines): only the splits that keep each stratum's number of runs in
    each group count, so that a shift common to one stratum's runs stays out of the null distribution.

    Every such split is enumerated when there are at most ``exact_splits`` of them (the product over the strata
    of their splits), else ``n_resamples`` random ones are drawn (the observed split then counts once more).
    With a single stratum it is :func:`permutation_test`.

    >>> stratified_permutation_test([1.0, 11.0], [0.0, 10.0], ["a", "b"], ["a", "b"])  # 2 of the 4 splits
    0.5

    :param values: one value per run of the arm (at least 1).
    :param reference: one value per run of the reference arm (at least 1).
    :param strata: the stratum of each of ``values`` (any hashable labels).
    :param reference_strata: the stratum of each of ``reference``.
    :param n_resamples: the random splits drawn when there are more than ``exact_splits``.
    :param seed: seed of the random splits.
    :param exact_splits: the most splits enumerated (default: ``n_resamples``).
    :return: the p-value, in (0, 1].
    """
    a, b = _values(values), _values(reference)
    labels = list(strata) + list(reference_strata)
    if len(strata) != a.size or len(reference_strata) != b.size:
        raise ValueError(
            f"strata must give one stratum per run: {len(strata)} for {a.size} values and {len(reference_strata)} "
            f"for {b.size} reference values"
        )
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    if exact_splits is None:
        exact_splits = n_resamples
    elif isinstance(exact_splits, bool) or not isinstance(exact_splits, (int, np.integer)) or exact_splits < 1:
        raise ValueError(f"exact_splits must be an int >= 1 or None, got {exact_splits!r}")
    pooled = np.concatenate([a, b])
    n, k = pooled.size, a.size
    groups = [
        (np.array([i for i, label in enumerate(labels) if label == stratum]), sum(1 for x in strata if x == stratum))
        for stratum in dict.fromkeys(labels)
    ]
    n_splits = math.prod(math.comb(idx.size, k_s) for idx, k_s in groups)
    if n_splits <= exact_splits:
        # each stratum's choices of its runs for the first group (pooled positions), then every combination of them
        choices = []
        for idx, k_s in groups:
            combos = list(itertools.combinations(range(idx.size), k_s))
            choices.append(idx[np.array(combos, dtype=np.int64).reshape(len(combos), k_s)])
        grid = np.meshgrid(*(np.arange(len(c)) for c in choices), indexing="ij")
        in_a = np.zeros((n_splits, n), dtype=bool)
        for chosen, pick in zip(choices, grid, strict=True):
            np.put_along_axis(in_a, chosen[pick.ravel()], True, axis=1)
        return _split_p_value(pooled, k, in_a, extra=0)
    rng = np.random.default_rng(seed)
    in_a = np.zeros((int(n_resamples), n), dtype=bool)
    for idx, k_s in groups:
        picks = idx[np.argsort(rng.random((int(n_resamples), idx.size)), axis=1)[:, :k_s]]
        np.put_along_axis(in_a, picks, True, axis=1)
    return _split_p_value(pooled, k, in_a, extra=1)
