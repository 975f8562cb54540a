import math

import numpy as np
import pytest
from scipy import stats

from sb3_kreg.studies.metrics import (
    ScoreCurves,
    aggregate_runs,
    as_score_curves,
    asymptotic_performance,
    initial_performance,
    minimum_asymptotic_performance,
    read_score_csv,
    time_to_threshold,
    transfer_metrics,
)
from sb3_kreg.studies.statistics import (
    bootstrap_ci,
    bootstrap_diff_ci,
    holm,
    interquartile_mean,
    permutation_test,
    runs_needed,
    t_ci,
    welch_test,
)


def test_time_to_threshold():
    assert time_to_threshold([0.1, 0.5, 0.95, 0.8, 0.99], 0.9) == 3
    assert time_to_threshold([0.9, 0.1], 0.9) == 1  # reaching the threshold exactly counts
    assert time_to_threshold([0.1, 0.89], 0.9) is None  # never


@pytest.mark.parametrize(
    ("curve", "expected"),
    [
        ([0.0, 0.0, 0.0, 1.0], 1.0),  # 4 epochs: the last one
        ([0.0] * 6 + [0.2, 0.4, 0.6, 0.8], 0.6),  # 10 epochs: ceil(2.5) = the last 3
        ([0.3], 0.3),  # at least one epoch
        ([0.0] * 300 + [1.0] * 100, 1.0),  # 400 epochs: the last 100
    ],
)
def test_asymptotic_performance(curve, expected):
    assert asymptotic_performance(curve) == pytest.approx(expected)


def test_asymptotic_fraction_without_float_noise():
    # 0.1 * 30 is 3.0000000000000004 in floating point; still the last 3 epochs.
    assert asymptotic_performance([0.0] * 27 + [3.0, 3.0, 3.0], fraction=0.1) == 3.0


def test_minimum_asymptotic_uses_the_min_curve():
    run = np.array([[0.5, 0.0, 1.0], [0.6, 0.2, 1.0], [0.7, 0.4, 1.0], [0.8, 0.6, 1.0]])
    assert minimum_asymptotic_performance(run) == pytest.approx(0.6)


def test_aggregate_runs_averages_each_curve():
    a = {"mean": [0.2, 0.4], "min": [0.0, 0.2], "max": [0.4, 0.6]}
    b = np.array([[0.4, 0.2, 0.6], [0.8, 0.6, 1.0]])
    aggregate = aggregate_runs([a, b])
    np.testing.assert_allclose(aggregate.mean, [0.3, 0.6])
    np.testing.assert_allclose(aggregate.min, [0.1, 0.4])
    np.testing.assert_allclose(aggregate.max, [0.5, 0.8])
    np.testing.assert_allclose(aggregate_runs(np.stack([b, b])).as_array(), b)


def test_edge_cases_raise_naming_the_problem():
    with pytest.raises(ValueError, match="runs is empty"):
        aggregate_runs([])
    with pytest.raises(ValueError, match="differ in their number of epochs: \\[1, 2\\]"):
        aggregate_runs([np.zeros((1, 3)), np.zeros((2, 3))])
    with pytest.raises(ValueError, match="curve is empty"):
        time_to_threshold([], 0.5)
    with pytest.raises(ValueError, match="NaN"):
        asymptotic_performance([0.1, math.nan])
    with pytest.raises(ValueError, match="shape \\(epochs, 3\\)"):
        as_score_curves(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="differ in length"):
        ScoreCurves(np.zeros(2), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="values is empty"):
        interquartile_mean([])
    with pytest.raises(TypeError, match="wrap a single run"):
        aggregate_runs(np.zeros((4, 3)))


def test_interquartile_mean():
    assert interquartile_mean([1.0, 2.0, 3.0, 4.0]) == pytest.approx(2.5)  # middle two of four
    assert interquartile_mean([-100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 100.0]) == pytest.approx(3.5)
    assert interquartile_mean([2.0, 4.0]) == 3.0  # fewer than 4: plain mean


def test_bootstrap_ci():
    assert bootstrap_ci([0.7, 0.7, 0.7]) == (pytest.approx(0.7), pytest.approx(0.7))
    values = np.random.default_rng(0).normal(0.5, 0.1, size=200)
    low, high = bootstrap_ci(values, seed=1)
    # Normal theory: mean ± 1.96 σ/√n ≈ ± 0.014.
    assert low < values.mean() < high
    assert high - low == pytest.approx(2 * 1.96 * values.std(ddof=1) / np.sqrt(200), rel=0.15)
    assert bootstrap_ci(values, seed=1) == (low, high)  # reproducible
    iqm_low, iqm_high = bootstrap_ci(values, stat=interquartile_mean, n_resamples=500)
    assert iqm_low < interquartile_mean(values) < iqm_high
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(values, confidence=1.0)


def test_transfer_metrics():
    fast = np.array([[0.5, 0.3, 0.7], [0.95, 0.9, 1.0], [0.95, 0.9, 1.0], [1.0, 0.9, 1.0]])
    slow = np.array([[0.1, 0.0, 0.2], [0.3, 0.1, 0.5], [0.5, 0.3, 0.7], [0.6, 0.4, 0.8]])
    metrics = transfer_metrics([fast, slow], threshold=0.9)
    assert metrics.n_runs == 2 and metrics.n_epochs == 4
    assert metrics.per_run_time_to_threshold == (2, None)
    assert metrics.fraction_reached == 0.5
    assert metrics.time_to_threshold is None  # the average curve peaks at 0.8
    np.testing.assert_allclose(metrics.per_run_asymptotic, [1.0, 0.6])
    np.testing.assert_allclose(metrics.per_run_min_asymptotic, [0.9, 0.4])
    assert metrics.asymptotic == pytest.approx(0.8)
    assert metrics.min_asymptotic == pytest.approx(0.65)
    # t interval of (1.0, 0.6): 0.8 ± t_(0.975, 1) × 0.2828 / √2 = 0.8 ± 12.706 × 0.2
    assert metrics.asymptotic_ci == (pytest.approx(-1.74124, abs=1e-4), pytest.approx(3.34124, abs=1e-4))
    assert metrics.asymptotic_iqm == pytest.approx(0.8)
    np.testing.assert_allclose(metrics.per_run_mean_score, [0.85, 0.375])  # the mean curve over all epochs
    assert metrics.mean_score == pytest.approx(0.6125)
    assert transfer_metrics([fast, fast], threshold=0.9).time_to_threshold == 2


def test_bootstrap_diff_ci():
    better, worse = [0.8, 0.9, 0.85, 0.95, 0.9], [0.1, 0.2, 0.15, 0.05, 0.1]
    low, high = bootstrap_diff_ci(better, worse, n_resamples=2000)
    assert 0.65 < low < 0.76 < high < 0.86  # the difference of the means is 0.76; 0 is far outside
    low, high = bootstrap_diff_ci([0.1, 0.9, 0.5], [0.2, 0.8, 0.4], n_resamples=2000)
    assert low < 0 < high  # overlapping groups: no difference at 95 %
    assert bootstrap_diff_ci(better, worse) == bootstrap_diff_ci(better, worse)  # seeded
    with pytest.raises(ValueError, match="n_resamples"):
        bootstrap_diff_ci(better, worse, n_resamples=0)
    with pytest.raises(ValueError, match="confidence must be in"):
        bootstrap_diff_ci(better, worse, confidence=1.5)


def test_read_score_csv(tmp_path):
    path = tmp_path / "scores.csv"
    path.write_text("epoch,timesteps,score_mean,score_min,score_max\n1,10,0.5,0.1,0.9\n2,20,0.6,0.2,1.0\n")
    curves = read_score_csv(path)
    np.testing.assert_allclose(curves.as_array(), [[0.5, 0.1, 0.9], [0.6, 0.2, 1.0]])


def test_runs_needed():
    # Both SDs √2: (z_0.975 + z_0.8)² × (2 + 2) / 1² + z_0.975² / 4 = 7.849 × 4 + 0.960 = 32.36.
    assert runs_needed([0.0, 2.0], [1.0, 3.0], effect=1.0) == 33
    assert runs_needed([0.0, 2.0], [1.0, 3.0], effect=-1.0) == 33  # the sign does not matter
    assert runs_needed([0.0, 2.0], [1.0, 3.0], effect=2.0) == 9  # twice the effect: 7.849 + 0.960
    assert runs_needed([0.0, 4.0], [1.0, 3.0], effect=1.0) == 80  # more spread, more runs: 7.849 × (8 + 2) + 0.960
    assert runs_needed([0.0, 2.0], [1.0, 3.0], effect=1.0, power=0.5) == 17  # 1.960² × 4 + 0.960 = 16.33
    assert runs_needed([0.0, 2.0], [1.0, 3.0], effect=1.0, confidence=0.9) == 26  # (1.645 + 0.842)² × 4 + 0.68
    assert runs_needed([0.5, 0.5], [0.1, 0.1], effect=0.1) == 2  # no spread: the least that has an SD
    with pytest.raises(ValueError, match="at least 2 runs per arm for a spread, got 1 and 2"):
        runs_needed([0.5], [0.1, 0.2], effect=0.1)
    with pytest.raises(ValueError, match="effect must be a finite difference other than 0, got 0"):
        runs_needed([0.5, 0.6], [0.1, 0.2], effect=0)
    with pytest.raises(ValueError, match=r"power must be in \(0, 1\), got 1.0"):
        runs_needed([0.5, 0.6], [0.1, 0.2], effect=0.1, power=1.0)
    with pytest.raises(ValueError, match=r"confidence must be in \(0, 1\), got 0"):
        runs_needed([0.5, 0.6], [0.1, 0.2], effect=0.1, confidence=0)


def test_initial_performance():
    assert initial_performance([0.2, 0.4, 0.9, 0.9]) == pytest.approx(0.2)  # the first quarter: 1 of 4 epochs
    assert initial_performance([0.2, 0.4, 0.9, 0.9, 1.0]) == pytest.approx(0.3)  # ceil(1.25) = 2 epochs
    assert initial_performance([0.2, 0.4, 0.9, 0.9], fraction=1.0) == pytest.approx(0.6)
    with pytest.raises(ValueError, match=r"fraction must be in \(0, 1\], got 0"):
        initial_performance([0.2, 0.4], fraction=0)
    runs = [
        ScoreCurves([0.1, 0.5, 0.5, 0.5], [0.0] * 4, [1.0] * 4),
        ScoreCurves([0.3, 0.5, 0.5, 0.5], [0.0] * 4, [1.0] * 4),
    ]
    metrics = transfer_metrics(runs, threshold=0.9)
    assert metrics.initial == pytest.approx(0.2) and list(metrics.per_run_initial) == pytest.approx([0.1, 0.3])
    assert metrics.initial_ci == (pytest.approx(0.2 - 1.270620, abs=1e-5), pytest.approx(0.2 + 1.270620, abs=1e-5))
    # The epochs before learning starts are left out: the first quarter of the epochs after them.
    assert initial_performance([0.1, 0.1, 0.3, 0.5, 0.7, 0.9], skip=2) == pytest.approx(0.3)  # 1 of 4 epochs
    assert initial_performance([0.1, 0.1, 0.3, 0.5, 0.7, 0.9], fraction=0.5, skip=2) == pytest.approx(0.4)
    assert transfer_metrics(runs, threshold=0.9, initial_skip=1).initial == pytest.approx(0.5)
    assert transfer_metrics(runs, threshold=0.9, initial_skip=1).initial_skip == 1
    with pytest.raises(ValueError, match=r"skip must be an int in \[0, 2\)"):
        initial_performance([0.2, 0.4], skip=2)


def test_permutation_test():
    # Exact: of the 20 splits of 6 runs into 3 + 3, the observed one and its mirror are the most extreme.
    assert permutation_test([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]) == pytest.approx(0.1)
    assert permutation_test([4.0, 5.0, 6.0], [1.0, 2.0, 3.0]) == pytest.approx(0.1)  # two-sided
    assert permutation_test([0.1, 0.2], [0.1, 0.2]) == 1.0  # no difference at all
    # 2 + 5 runs: 21 splits. Evenly spaced values have a mirror split as extreme (2 of 21); others do not (1).
    assert permutation_test([1.0, 2.0], [3.0, 4.0, 5.0, 6.0, 7.0]) == pytest.approx(2 / 21)
    assert permutation_test([1.0, 2.0], [8.0, 8.5, 9.0, 9.5, 10.0]) == pytest.approx(1 / 21)
    assert permutation_test([0.0, 1.0], [0.5, 0.5]) == 1.0  # equal means
    # Many runs: random splits. A clear difference is significant, a null one is not, and p is never 0.
    rng = np.random.default_rng(1)
    shifted, null = rng.normal(1.0, 1.0, 20), rng.normal(0.0, 1.0, 20)
    p_shifted = permutation_test(shifted, null, n_resamples=2000)
    assert 0 < p_shifted < 0.01 and permutation_test(shifted, null, n_resamples=2000) == p_shifted  # seeded
    assert permutation_test(rng.normal(0.0, 1.0, 20), null, n_resamples=2000) > 0.05
    # Random splits, none as extreme as the observed one: p = 1 / (n_resamples + 1), never 0.
    assert permutation_test(np.arange(10.0), np.arange(100.0, 110.0), n_resamples=500) == pytest.approx(1 / 501)
    # The tie tolerance follows the data's scale.
    assert permutation_test([1e-13, 2e-13, 3e-13], [4e-13, 5e-13, 6e-13]) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="n_resamples must be an int >= 1, got 0"):
        permutation_test([1.0], [2.0], n_resamples=0)
    with pytest.raises(ValueError, match="exact_splits must be an int >= 1 or None, got 0"):
        permutation_test([1.0], [2.0], exact_splits=0)


def test_permutation_test_enumerates_up_to_exact_splits():
    # 4 + 4 runs have 70 splits: with exact_splits at 70 every split is counted once (p a multiple of 1/70,
    # no +1 for the observed split) although only 10 random splits would be drawn beyond it.
    a, b = [0.0, 1.0, 2.0, 4.0], [3.0, 5.0, 6.0, 7.0]
    exact = permutation_test(a, b, n_resamples=10, exact_splits=70)
    assert exact == permutation_test(a, b, n_resamples=70)
    assert exact * 70 == pytest.approx(round(exact * 70))
    sampled = permutation_test(a, b, n_resamples=10, exact_splits=69)  # one fewer: 10 random splits and the observed
    assert sampled * 11 == pytest.approx(round(sampled * 11)) and sampled != exact


def test_stratified_permutation_test_keeps_splits_within_strata():
    from sb3_kreg.studies.statistics import stratified_permutation_test

    rng = np.random.default_rng(3)
    # Two stages whose runs differ by 100 (another machine); within each, the arm is 1 above the reference.
    base = rng.normal(0.0, 0.3, 5)
    ref = np.concatenate([base, base + 100.0])
    arm = np.concatenate([base + 1.0 + rng.normal(0.0, 0.3, 5), base + 101.0 + rng.normal(0.0, 0.3, 5)])
    stages = [1] * 5 + [2] * 5
    stratified = stratified_permutation_test(arm, ref, stages, stages, exact_splits=70_000)  # 252² = 63,504
    pooled = permutation_test(arm, ref, exact_splits=200_000)  # 184,756 splits of the 20 runs
    assert stratified < 0.01 < 0.5 < pooled  # the stage shift drowns the difference only in the pooled test
    assert stratified * 63_504 == pytest.approx(round(stratified * 63_504))  # exact: a count of the splits
    # One stratum: the plain test, exact and random alike.
    one = ["x"] * 10
    assert stratified_permutation_test(arm[:5], ref[5:], one[:5], one[5:]) == permutation_test(arm[:5], ref[5:])
    assert stratified_permutation_test(arm, ref, one, one, n_resamples=500) == permutation_test(
        arm, ref, n_resamples=500
    )
    # Two strata of 2 + 2 runs: 6 · 6 = 36 splits, each counted once.
    p = stratified_permutation_test([1.0, 2.0, 11.0, 12.0], [3.0, 4.0, 13.0, 14.0], "aabb", "aabb")
    assert p == pytest.approx(2 / 36)  # the observed split and its mirror; a mirror in one stratum only gives 0
    # A stratum with runs of one arm only has a single split: it cannot change the p-value.
    with_extra = stratified_permutation_test([1.0, 2.0, 50.0], [3.0, 4.0], "aac", "aa")
    assert with_extra * 6 == pytest.approx(round(with_extra * 6))
    with pytest.raises(ValueError, match="one stratum per run: 1 for 2 values and 2 for 2 reference values"):
        stratified_permutation_test([1.0, 2.0], [3.0, 4.0], "a", "ab")
    with pytest.raises(ValueError, match="exact_splits must be an int >= 1 or None, got -1"):
        stratified_permutation_test([1.0], [2.0], "a", "a", exact_splits=-1)


@pytest.mark.parametrize(
    ("q", "df", "expected"),
    [  # the two-sided values of a printed t table
        (0.975, 1, 12.7062),
        (0.975, 2, 4.3027),
        (0.975, 4, 2.7764),
        (0.975, 10, 2.2281),
        (0.995, 30, 2.7500),
        (0.95, 8, 1.8595),
    ],
)
def test_t_ci_half_width_is_the_t_table_quantile(q, df, expected):
    # df + 1 values scaled so that s / √n = 1: the half-width is the quantile itself
    values = np.arange(df + 1.0)
    values *= math.sqrt(df + 1) / values.std(ddof=1)
    low, high = t_ci(values, confidence=2 * q - 1)
    assert (high - low) / 2 == pytest.approx(expected, abs=5e-5)
    assert (low + high) / 2 == pytest.approx(values.mean())


def test_welch_test_closed_forms():
    # a = x, x + 2 and b = 0, 2: s²/n = 1 each, se = √2, df = 2² / (1 + 1) = 2, where the t distribution has
    # the CDF 1/2 + t / (2 √(2 + t²)) and the quantile u √(2 / (1 − u²)), u = 2q − 1 (0.95 · √(2 / 0.0975)).
    result = welch_test([2.0, 4.0], [0.0, 2.0])
    assert result.diff == 2.0 and result.df == pytest.approx(2.0)
    assert result.p_value == pytest.approx(1 - math.sqrt(2) / 2, abs=1e-12)  # t = √2: 1 − √2 / √4
    half = 0.95 * math.sqrt(2 / (1 - 0.95**2)) * math.sqrt(2)
    assert half == pytest.approx(4.3027 * math.sqrt(2), abs=1e-4)  # the t table's 4.3027
    assert result.ci == (pytest.approx(2.0 - half, abs=1e-12), pytest.approx(2.0 + half, abs=1e-12))
    # b without spread: df = 1 / (1 + 0) = 1, the Cauchy distribution: p = 1 − 2 atan(t) / π, t = 1
    cauchy = welch_test([0.0, 2.0], [0.0, 0.0])
    assert cauchy.df == pytest.approx(1.0) and cauchy.p_value == pytest.approx(0.5, abs=1e-12)
    assert cauchy.ci == (pytest.approx(1.0 - math.tan(0.475 * math.pi)), pytest.approx(1.0 + math.tan(0.475 * math.pi)))
    # far in the tail p keeps its relative precision: df 2, t = 10⁴: p = 1 − t / r = 2 / (r (r + t)), r = √(2 + t²)
    tail = welch_test([1e4 * math.sqrt(2), 1e4 * math.sqrt(2) + 2.0], [0.0, 2.0])
    r = math.sqrt(2 + 1e8)
    assert tail.p_value == pytest.approx(2 / (r * (r + 1e4)), rel=1e-9)


def test_welch_test_is_scipys_unequal_variance_t_test():
    rng = np.random.default_rng(3)
    for n_a, n_b in ((2, 2), (3, 7), (10, 4)):
        a, b = rng.normal(0.5, 0.2, n_a), rng.normal(0.4, 0.05, n_b)
        result, theirs = welch_test(a, b, confidence=0.9), stats.ttest_ind(a, b, equal_var=False)
        assert result.p_value == pytest.approx(theirs.pvalue, rel=1e-12)
        assert result.df == pytest.approx(theirs.df, rel=1e-12)
        interval = theirs.confidence_interval(0.9)
        assert result.ci == (pytest.approx(interval.low, rel=1e-12), pytest.approx(interval.high, rel=1e-12))


def test_t_ci_by_hand():
    # 1..5: mean 3, s = √2.5 = 1.5811, se = 0.7071, t_(0.975, 4) = 2.7764: 3 ± 1.9633
    low, high = t_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert (low, high) == (pytest.approx(1.03676, abs=1e-5), pytest.approx(4.96324, abs=1e-5))
    low90, high90 = t_ci([1.0, 2.0, 3.0, 4.0, 5.0], confidence=0.9)  # t_(0.95, 4) = 2.1318
    assert (low90, high90) == (pytest.approx(3 - 1.50740, abs=1e-4), pytest.approx(3 + 1.50740, abs=1e-4))
    assert t_ci([0.4, 0.4, 0.4]) == (pytest.approx(0.4), pytest.approx(0.4))
    # with 5 runs a percentile bootstrap interval is narrower than the t interval
    values = [0.05, 0.1, 0.2, 0.3, 0.8]
    boot_low, boot_high = bootstrap_ci(values)
    low, high = t_ci(values)
    assert high - low > 1.2 * (boot_high - boot_low)
    with pytest.raises(ValueError, match="a t interval needs at least 2 values, got 1"):
        t_ci([0.5])


def test_welch_test_by_hand():
    # a = 1..4, b = 2, 4, 6, 8: diff −2.5, s²/n = 0.41667 and 1.66667, se = 1.44338,
    # df = 2.08333² / (0.41667² / 3 + 1.66667² / 3) = 4.41176; t = −1.7321
    result = welch_test([1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0])
    assert result.diff == pytest.approx(-2.5)
    assert result.df == pytest.approx(4.411765, abs=1e-6)
    half = stats.t.ppf(0.975, result.df) * math.sqrt(25 / 12)
    assert result.ci == (pytest.approx(-2.5 - half), pytest.approx(-2.5 + half))
    assert result.ci == (pytest.approx(-6.3642, abs=1e-4), pytest.approx(1.3642, abs=1e-4))
    assert result.p_value == pytest.approx(2 * stats.t.cdf(-2.5 / math.sqrt(25 / 12), result.df))
    assert result.p_value == pytest.approx(0.1516, abs=1e-4)
    swapped = welch_test([2.0, 4.0, 6.0, 8.0], [1.0, 2.0, 3.0, 4.0])
    assert swapped.diff == 2.5 and swapped.p_value == pytest.approx(result.p_value)  # two-sided
    # equal variances and sizes: df = 2(n − 1), as Student's test
    assert welch_test([0.0, 1.0, 2.0], [1.0, 2.0, 3.0]).df == pytest.approx(4.0)
    assert welch_test([0.5, 0.5], [0.5, 0.5]).p_value == 1.0
    no_spread = welch_test([0.7, 0.7], [0.5, 0.5])
    assert no_spread.ci == (pytest.approx(0.2), pytest.approx(0.2)) and no_spread.p_value == 0.0
    with pytest.raises(ValueError, match="at least 2 runs per arm, got 1 and 2"):
        welch_test([0.5], [0.1, 0.2])


def test_holm_textbook_example():
    # Holm (1979) step-down: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 → 0.06
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm([0.2, 0.5]), [0.4, 0.5])
    np.testing.assert_allclose(holm([0.3, 0.6, 0.9]), [0.9, 1.0, 1.0])  # capped at 1
    np.testing.assert_allclose(holm([0.04]), [0.04])  # a family of one is not adjusted
    assert holm([]).size == 0
    # 24 tests whose smallest is 0.008: 0.008 × 24 = 0.192
    assert holm([0.008] + [0.5] * 23)[0] == pytest.approx(0.192)
    with pytest.raises(ValueError, match=r"p-values must be in \[0, 1\]"):
        holm([0.5, 1.5])
