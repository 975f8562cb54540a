"""The pre-registered analysis of a sweep: the tests that an experiment file's ``analysis`` section fixed
before the first run, carried out on the sweep's finished runs at a registered look.

- :func:`registered_analysis`: the analysis at the latest registered look the finished runs allow
  (:class:`RegisteredAnalysis`, one :class:`EndpointTest` per comparison and endpoint), or where the sweep
  stands before its first look (no test then: the design fixes when to look).
- :func:`registered_markdown`: the same as a section of ``sb3-kreg report``.

The procedure: each comparison (an arm against the reference) tests its endpoints in the registered order,
primary first, each only when the ones before it hold; the two-sided permutation test of the difference of
the arm means decides (exact over every split of the runs up to :data:`REGISTERED_SPLITS` splits, else that
many random ones), Welch's 95 % t interval stands beside it; the p-values are adjusted by Holm's procedure
across the comparisons with a fixed sequence within each (:func:`~sb3_kreg.metrics.holm_fixed_sequence`),
which keeps the family-wise error rate at ``alpha`` over all the tests. A look at ``n`` runs per arm uses
each arm's first ``n`` finished runs by seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sb3_kreg.config.experiment import check_analysis
from sb3_kreg.metrics import (
    ScoreCurves,
    TransferMetrics,
    WelchResult,
    holm_fixed_sequence,
    permutation_test,
    runs_needed,
    t_ci,
    transfer_metrics,
    welch_test,
)
from sb3_kreg.results import ArmResults, SweepResults

__all__ = [
    "METRIC_LABELS",
    "REGISTERED_SPLITS",
    "EndpointTest",
    "RegisteredAnalysis",
    "registered_analysis",
    "registered_markdown",
]

#: Splits of the permutation test: every split when there are at most this many, else this many random ones.
REGISTERED_SPLITS = 100_000
#: The endpoints' names in reports.
METRIC_LABELS = {
    "mean_score": "mean score",
    "asymptotic": "asymptotic",
    "min_asymptotic": "min. asymptotic",
    "initial": "initial",
    "time_to_threshold": "time to threshold",
}


@dataclass(frozen=True)
class EndpointTest:
    """One comparison's test on one endpoint.

    :param arm: the compared arm (its folder name).
    :param label: its display name.
    :param metric: the endpoint (:data:`~sb3_kreg.config.ANALYSIS_METRICS`).
    :param n_runs: the arm's runs in the look.
    :param n_reference: the reference's runs in the look.
    :param mean: the arm's mean over its runs, with ``mean_ci`` its 95 % t interval.
    :param reference_mean: the reference's, with ``reference_ci``.
    :param welch: Welch's interval and test of the difference (``arm − reference``).
    :param p_value: the two-sided permutation p-value.
    :param adjusted: the p-value adjusted over the whole family (:func:`~sb3_kreg.metrics.holm_fixed_sequence`).
    :param tested: whether every endpoint before it in its comparison holds (else it is not tested).
    :param holds: whether it is tested and its adjusted p-value is at most the analysis's ``alpha``.
    """

    arm: str
    label: str
    metric: str
    n_runs: int
    n_reference: int
    mean: float
    mean_ci: tuple[float, float]
    reference_mean: float
    reference_ci: tuple[float, float]
    welch: WelchResult
    p_value: float
    adjusted: float
    tested: bool
    holds: bool

    @property
    def diff(self) -> float:
        """The difference of the means, arm − reference."""
        return self.mean - self.reference_mean


@dataclass(frozen=True)
class RegisteredAnalysis:
    """A sweep's pre-registered analysis at one look (or before the first).

    :param registered: the date it was fixed.
    :param primary: the primary endpoint; ``secondary``: the others, in testing order.
    :param comparisons: the compared arms, each against ``reference``.
    :param reference: the reference arm.
    :param alpha: the family-wise level.
    :param stages: the registered looks, in runs per arm (empty: none registered).
    :param looks: the looks in effect: ``stages``, else one at the sweep's number of seeds (empty: the sweep
        records no seeds, and the one look is at the finished runs every arm of the family has).
    :param finished: finished runs per arm of the family (the reference included).
    :param stage: the runs per arm of the look carried out (``None``: before the first look, nothing tested).
    :param n_epochs: the epochs of the runs in the look.
    :param tests: the tests, comparison by comparison, each in testing order (empty before the first look).
    :param needed: per comparison, the runs per arm its observed primary Δ would need at the spread of the
        look's runs (two-sided 5 %, 80 % power; ``None``: no difference or no spread).
    :param notes: the analysis's registered notes.
    """

    registered: str
    primary: str
    secondary: tuple[str, ...]
    comparisons: tuple[str, ...]
    reference: str
    alpha: float
    stages: tuple[int, ...]
    looks: tuple[int, ...]
    finished: dict[str, int]
    stage: int | None
    n_epochs: int
    tests: tuple[EndpointTest, ...]
    needed: dict[str, int | None]
    notes: str

    @property
    def endpoints(self) -> tuple[str, ...]:
        """The endpoints in testing order, primary first."""
        return (self.primary, *self.secondary)

    @property
    def next_stage(self) -> int | None:
        """The next registered look after the one carried out (``None``: none left)."""
        later = [n for n in self.looks if self.stage is None or n > self.stage]
        return min(later) if later else None


def _seed(run: str) -> int:
    """The seed of a run folder's name (``seed-<k>``)."""
    return int(run.rsplit("-", 1)[-1])


def _look_runs(arm: ArmResults | None, n: int | None = None) -> list[str]:
    """An arm's first ``n`` finished runs with scores, by seed (default: all of them)."""
    if arm is None:
        return []
    return sorted((run for run in arm.finished if run in arm.runs), key=_seed)[:n]


def _per_run(metrics: TransferMetrics, metric: str, n_epochs: int) -> np.ndarray:
    """One value per run of an endpoint (a run that never reaches the threshold counts ``n_epochs + 1``)."""
    if metric == "time_to_threshold":
        return np.array([n_epochs + 1 if t is None else t for t in metrics.per_run_time_to_threshold], float)
    return np.asarray(getattr(metrics, f"per_run_{metric}"), dtype=np.float64)


def registered_analysis(results: SweepResults) -> RegisteredAnalysis | None:
    """Carry out a sweep's pre-registered analysis at the latest registered look its finished runs allow.

    The looks are the analysis's ``stages`` (runs per arm); without stages, the one look is at the sweep's
    number of seeds (or, when ``sweep.yml`` records none, at the finished runs every arm of the family has).
    A look at ``n`` needs ``n`` finished runs in every arm of the family and uses each arm's first ``n`` by
    seed, all cut to the epochs they have in common.

    :param results: from :func:`~sb3_kreg.results.load_results`.
    :return: the analysis, ``None`` when the sweep has no registered analysis.
    :raises ~sb3_kreg.config.ConfigError: when the recorded analysis is not a valid one for this sweep.
    """
    if results.analysis is None:
        return None
    where = f"{results.root / 'sweep.yml'}: analysis"
    analysis: dict[str, Any] = (
        check_analysis(
            dict(results.analysis) if isinstance(results.analysis, dict) else results.analysis,
            where,
            [arm.name for arm in results.arms],
            results.reference,
        )
        or {}
    )
    reference = str(results.reference)
    comparisons = tuple(str(arm) for arm in analysis["comparisons"])
    endpoints = (str(analysis["primary"]), *(str(m) for m in analysis["secondary"]))
    alpha = float(analysis["alpha"])
    by_name = {arm.name: arm for arm in results.arms}
    family = (reference, *comparisons)
    finished = {name: len(_look_runs(by_name.get(name))) for name in family}
    stages = tuple(int(n) for n in analysis.get("stages") or ())
    looks = stages or ((len(results.seeds),) if results.seeds else ())
    reached = [n for n in looks or (min(finished.values()),) if 2 <= n <= min(finished.values())]
    before_look = RegisteredAnalysis(
        registered=str(analysis["registered"]),
        primary=endpoints[0],
        secondary=endpoints[1:],
        comparisons=comparisons,
        reference=reference,
        alpha=alpha,
        stages=stages,
        looks=looks,
        finished=finished,
        stage=None,
        n_epochs=0,
        tests=(),
        needed={},
        notes=str(analysis.get("notes") or "").strip(),
    )
    if not reached:
        return before_look
    stage = max(reached)
    curves = {name: [by_name[name].runs[run] for run in _look_runs(by_name[name], stage)] for name in family}
    n_epochs = min(c.n_epochs for runs in curves.values() for c in runs)
    skip = min(results.initial_skip, n_epochs - 1)
    metrics = {
        name: transfer_metrics(
            [ScoreCurves(c.mean[:n_epochs], c.min[:n_epochs], c.max[:n_epochs]) for c in runs],
            results.threshold,
            initial_skip=skip,
        )
        for name, runs in curves.items()
    }
    values = {(name, metric): _per_run(metrics[name], metric, n_epochs) for name in family for metric in endpoints}
    p_values = np.array(
        [
            [
                permutation_test(values[arm, metric], values[reference, metric], REGISTERED_SPLITS)
                for metric in endpoints
            ]
            for arm in comparisons
        ]
    )
    adjusted = holm_fixed_sequence(p_values)
    tests = []
    for i, arm in enumerate(comparisons):
        held = True
        for k, metric in enumerate(endpoints):
            ours, theirs = values[arm, metric], values[reference, metric]
            holds = held and adjusted[i, k] <= alpha
            tests.append(
                EndpointTest(
                    arm=arm,
                    label=by_name[arm].label,
                    metric=metric,
                    n_runs=ours.size,
                    n_reference=theirs.size,
                    mean=float(ours.mean()),
                    mean_ci=t_ci(ours),
                    reference_mean=float(theirs.mean()),
                    reference_ci=t_ci(theirs),
                    welch=welch_test(ours, theirs),
                    p_value=float(p_values[i, k]),
                    adjusted=float(adjusted[i, k]),
                    tested=held,
                    holds=bool(holds),
                )
            )
            held = bool(holds)
    needed: dict[str, int | None] = {}
    for arm in comparisons:
        ours, theirs = values[arm, endpoints[0]], values[reference, endpoints[0]]
        effect = float(ours.mean() - theirs.mean())
        spread = float(np.var(ours, ddof=1) + np.var(theirs, ddof=1))
        needed[arm] = runs_needed(ours, theirs, effect) if effect and spread else None
    return replace(before_look, stage=stage, n_epochs=n_epochs, tests=tuple(tests), needed=needed)


def _p(value: float) -> str:
    """A p-value as a cell: two decimals, one significant digit below 0.01."""
    return f"{value:.2f}" if value >= 0.01 else f"{value:.1g}"


def _verdict(test: EndpointTest, before: str) -> str:
    """A test's verdict, worded no stronger than its adjusted p-value."""
    if not test.tested:
        return f"not tested ({before} not shown)"
    if not test.holds:
        return "not shown"
    if test.metric == "time_to_threshold":
        return "earlier than the reference" if test.diff < 0 else "later than the reference"
    return "higher than the reference" if test.diff > 0 else "lower than the reference"


def registered_markdown(analysis: RegisteredAnalysis, labels: dict[str, str] | None = None) -> list[str]:
    """The pre-registered analysis as Markdown lines (a report section).

    :param analysis: from :func:`registered_analysis`.
    :param labels: display names of the arms (default: their folder names).
    :return: the lines, starting with a blank line and the section heading.
    """
    labels = labels or {}

    def name(arm: str) -> str:
        return labels.get(arm, arm)

    endpoints = [METRIC_LABELS[m] for m in analysis.endpoints]
    order = endpoints[0] + (
        f"; then, each only if the one before it holds: {', '.join(endpoints[1:])}" if len(endpoints) > 1 else ""
    )
    n_tests = len(analysis.comparisons) * len(endpoints)
    if analysis.stages:
        looks = ", ".join(map(str, analysis.stages))
    elif analysis.looks:
        looks = f"one, at the sweep's {analysis.looks[0]} seeds"
    else:
        looks = "none (one look, at the finished runs)"
    lines = [
        "",
        "## Pre-registered analysis",
        "",
        f"Fixed on {analysis.registered}, before the first run (the experiment file's `analysis`, recorded in "
        f"`sweep.yml`). Primary endpoint: {order}. Comparisons: "
        + ", ".join(name(arm) for arm in analysis.comparisons)
        + f", each against {name(analysis.reference)}. Test: the two-sided permutation test of the difference "
        f"of the arm means (exact over every split of the runs up to {REGISTERED_SPLITS:,} splits, else "
        f"{REGISTERED_SPLITS:,} random ones) decides; Welch's 95 % t interval and p stand beside it. Adjusted p: "
        f"Holm across the {len(analysis.comparisons)} comparisons with each comparison's endpoints in this fixed "
        "order (Bretz et al.'s graphical procedure: an endpoint that holds passes its level to the next one, the "
        f"last to the other comparisons), which keeps the family-wise error rate at {analysis.alpha:g} over all "
        f"{n_tests} tests. Registered looks (runs per arm): {looks}.",
        "",
    ]
    finished = ", ".join(f"{name(arm)} {n}" for arm, n in analysis.finished.items())
    if analysis.stage is None:
        first = analysis.next_stage
        lines += [
            f"No registered look yet{f': the first is at {first} finished runs per arm' if first else ''}. "
            f"Finished so far: {finished}. Nothing is tested before it: the design fixes when to look.",
        ]
    else:
        after = analysis.next_stage
        lines += [
            f"Look at **{analysis.stage} runs per arm** (finished: {finished}): each arm's first "
            f"{analysis.stage} finished runs by seed, {analysis.n_epochs} epochs"
            + (f"; the next registered look is at {after}." if after else "; the last registered look."),
            "",
            "| comparison | endpoint | runs (arm / reference) | arm [95 % t] | reference [95 % t] | "
            "Δ [95 % Welch] | Welch p | permutation p | adjusted p | verdict |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for test in analysis.tests:
            k = analysis.endpoints.index(test.metric)
            before = endpoints[k - 1] if k else ""
            low, high = test.welch.ci
            lines.append(
                f"| {test.label} | {METRIC_LABELS[test.metric]} | {test.n_runs} / {test.n_reference} | "
                f"{test.mean:.3f} [{test.mean_ci[0]:.3f}, {test.mean_ci[1]:.3f}] | "
                f"{test.reference_mean:.3f} [{test.reference_ci[0]:.3f}, {test.reference_ci[1]:.3f}] | "
                f"{test.diff:+.3f} [{low:+.3f}, {high:+.3f}] | {_p(test.welch.p_value)} | {_p(test.p_value)} | "
                f"{_p(test.adjusted)} | {_verdict(test, before)} |"
            )
        needed = ", ".join(f"{name(arm)} {'—' if n is None else n}" for arm, n in analysis.needed.items())
        lines += [
            "",
            f"Runs per arm the observed {endpoints[0]} Δ would need (two-sided 5 %, 80 % power, at the spread of "
            f'these runs; an order of magnitude): {needed}. "Not shown" is no evidence of no difference.',
        ]
    if analysis.notes:
        lines += ["", f"Registered notes: {analysis.notes}"]
    return lines
