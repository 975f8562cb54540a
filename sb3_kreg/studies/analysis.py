"""The pre-registered analysis of a sweep: the tests that an experiment file's ``analysis`` section fixed
before the first run, carried out on the sweep's finished runs at a registered look.

- :func:`registered_analysis`: the analysis at the latest registered look the finished runs allow
  (:class:`RegisteredAnalysis`, one :class:`EndpointTest` per comparison and endpoint), or where the sweep
  stands before its first look (no test then: the design fixes when to look).
- :func:`registered_markdown`: the same as a section of ``sb3-kreg report``.

The procedure:

- **Looks.** The analysis's ``stages`` (runs per arm), else one look at the preset's number of seeds (read
  from the sweep's copy of the experiment file). A look at ``n`` uses the sweep's ``n`` smallest seeds, and
  waits until every arm of the family has finished each of them (a later seed never stands in for an
  unfinished one: how fast a run finishes can depend on how it learns). Its runs must have the same epochs.
- **Level.** Each of the ``L`` registered looks is tested at ``alpha / L`` (Bonferroni over the looks), so
  the family-wise error rate stays at ``alpha`` over every look and test, whichever look the study stops at.
- **Tests.** Each comparison (an arm against the reference, or against the arm it names) tests its endpoints
  in the registered order, primary first, each only when the ones before it hold; the two-sided permutation
  test of the difference of the arm means decides (exact over every split of the runs up to
  :data:`REGISTERED_EXACT_SPLITS` splits, else :data:`REGISTERED_SPLITS` random ones), Welch's 95 % t interval
  stands beside it; the p-values are adjusted by Holm's procedure across the comparisons with a fixed sequence
  within each (:func:`~sb3_kreg.studies.statistics.holm_fixed_sequence`). Endpoints: the transfer metrics, and
  ``retention`` (:mod:`sb3_kreg.studies.retention`) for arms whose runs start from their prior.
- **By stage** (exploratory, not adjusted). A look that pools registered stages also gives each stage's
  differences and a permutation test that splits the runs only within stages
  (:func:`~sb3_kreg.studies.statistics.stratified_permutation_test`): stages may run on different machines.
- **Beside the tests** (exploratory, not adjusted): how many of an arm's runs carry each difference
  (:class:`CarriedBy`), and the mean score over the epochs after learning starts (:class:`AfterStart`), which
  leaves out the epochs that score the untrained policy (or, for a run started from its prior, the prior).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import yaml

from sb3_kreg.config.experiment import check_analysis, comparison_plan
from sb3_kreg.runs.run_folder import EXPERIMENT_COPY, SWEEP_FILE, run_seed
from sb3_kreg.studies.metrics import TransferMetrics, transfer_metrics
from sb3_kreg.studies.results import ArmResults, SweepResults
from sb3_kreg.studies.statistics import (
    WelchResult,
    holm_fixed_sequence,
    permutation_test,
    runs_needed,
    stratified_permutation_test,
    t_ci,
    welch_test,
)

__all__ = [
    "METRIC_LABELS",
    "REGISTERED_EXACT_SPLITS",
    "REGISTERED_SPLITS",
    "AfterStart",
    "CarriedBy",
    "Comparison",
    "EndpointTest",
    "RegisteredAnalysis",
    "RunsNeeded",
    "StageComparison",
    "registered_analysis",
    "registered_markdown",
]

#: Splits of the permutation test: every split when there are at most :data:`REGISTERED_EXACT_SPLITS`, else
#: this many random ones.
REGISTERED_SPLITS = 100_000
#: The most splits the permutation test enumerates: every split of 10 + 10 runs (184,756).
REGISTERED_EXACT_SPLITS = 200_000
#: The endpoints' names in reports.
METRIC_LABELS = {
    "mean_score": "mean score",
    "asymptotic": "asymptotic",
    "min_asymptotic": "min. asymptotic",
    "initial": "initial",
    "time_to_threshold": "time to threshold",
    "retention": "retention",
}


@dataclass(frozen=True)
class Comparison:
    """One registered comparison.

    :param arm: the compared arm.
    :param against: the arm it is compared with (the reference, unless the analysis names another).
    :param endpoints: its endpoints in testing order, primary first.
    """

    arm: str
    against: str
    endpoints: tuple[str, ...]


@dataclass(frozen=True)
class EndpointTest:
    """One comparison's test on one endpoint.

    :param arm: the compared arm (its folder name).
    :param label: its display name.
    :param against: the arm it is compared with (the reference unless the comparison names another).
    :param metric: the endpoint (:data:`~sb3_kreg.config.ANALYSIS_METRICS`).
    :param n_runs: the arm's runs in the look.
    :param n_against: the runs of ``against`` in the look.
    :param mean: the arm's mean over its runs, with ``mean_ci`` its 95 % t interval.
    :param against_mean: the mean of ``against``, with ``against_ci`` its 95 % t interval.
    :param welch: Welch's interval and test of the difference (``arm − against``).
    :param p_value: the two-sided permutation p-value.
    :param adjusted: the p-value adjusted over the whole family
        (:func:`~sb3_kreg.studies.statistics.holm_fixed_sequence`).
    :param tested: whether every endpoint before it in its comparison holds (else it is not tested).
    :param holds: whether it is tested and its adjusted p-value is at most the look's level.
    """

    arm: str
    label: str
    against: str
    metric: str
    n_runs: int
    n_against: int
    mean: float
    mean_ci: tuple[float, float]
    against_mean: float
    against_ci: tuple[float, float]
    welch: WelchResult
    p_value: float
    adjusted: float
    tested: bool
    holds: bool

    @property
    def diff(self) -> float:
        """The difference of the means, arm − against."""
        return self.mean - self.against_mean


#: The paper's stated differences (an arm's ``paper`` keys) by the endpoint they are about.
PAPER_DELTAS = {"asymptotic": "asymptotic_delta", "min_asymptotic": "min_asymptotic_delta"}


@dataclass(frozen=True)
class RunsNeeded:
    """The runs per arm one difference on one endpoint would need at the spread of a look's runs.

    :param arm: the compared arm.
    :param against: the arm it is compared with.
    :param metric: the endpoint.
    :param effect: the difference (arm − against).
    :param source: where the difference comes from: ``"observed"`` (the look's Δ) or ``"paper"`` (the arm's
        ``paper`` record, e.g. ``asymptotic_delta``).
    :param runs: the runs per arm (:func:`~sb3_kreg.studies.statistics.runs_needed`, two-sided at the comparison's first
        level, ``level / len(comparisons)``, with 80 % power); ``None``: no difference or no spread.
    """

    arm: str
    against: str
    metric: str
    effect: float
    source: str
    runs: int | None


@dataclass(frozen=True)
class StageComparison:
    """One comparison's endpoint stage by stage, in a look that pools registered stages (exploratory: not part of
    the registered test; the stages' runs may come from different machines).

    :param arm: the compared arm.
    :param against: the arm it is compared with.
    :param metric: the endpoint.
    :param stages: each stage's seeds, first and last.
    :param welch: Welch's interval and test of the difference within each stage (arm − against).
    :param p_value: the two-sided permutation p-value of the pooled difference over the splits that keep each
        stage's runs per arm (:func:`~sb3_kreg.studies.statistics.stratified_permutation_test`).
    """

    arm: str
    against: str
    metric: str
    stages: tuple[tuple[int, int], ...]
    welch: tuple[WelchResult, ...]
    p_value: float


@dataclass(frozen=True)
class CarriedBy:
    """How many of an arm's runs carry its difference on one endpoint (exploratory): the difference again with the
    arm's runs that push it most in its direction left out one by one (its highest values for a positive Δ, its
    lowest for a negative one).

    :param arm: the compared arm.
    :param against: the arm it is compared with.
    :param metric: the endpoint.
    :param diff: the difference of the means, arm − against.
    :param without: the difference with the arm's 1, 2, ... such runs left out (up to all but one).
    :param carried_by: the fewest such runs whose leaving out takes the difference to 0 or past it (``None``: no
        number of them does, or there is no difference).
    """

    arm: str
    against: str
    metric: str
    diff: float
    without: tuple[float, ...]
    carried_by: int | None


@dataclass(frozen=True)
class AfterStart:
    """The mean score over the epochs after learning starts, of a compared arm and what it is compared with
    (exploratory): it leaves out the epochs before ``learning_starts``, which score the untrained policy, or the
    prior itself for a run that starts from it.

    :param arm: the compared arm.
    :param against: the arm it is compared with.
    :param skipped: the epochs left out at the start.
    :param mean: the arm's mean over its runs, with ``mean_ci`` its 95 % t interval.
    :param against_mean: the mean of ``against``, with ``against_ci`` its 95 % t interval.
    :param welch: Welch's interval and test of the difference (``arm − against``).
    """

    arm: str
    against: str
    skipped: int
    mean: float
    mean_ci: tuple[float, float]
    against_mean: float
    against_ci: tuple[float, float]
    welch: WelchResult


def carried_by(ours: np.ndarray, theirs: np.ndarray) -> tuple[float, tuple[float, ...], int | None]:
    """The difference of the means, the same with the runs of ``ours`` that push it most in its direction left
    out one by one, and the fewest whose leaving out takes it to 0 or past it (see :class:`CarriedBy`).

    >>> carried_by(np.array([0.9, 0.2, 0.1]), np.array([0.1, 0.2]))
    (0.25, (0.0, -0.05), 1)

    :param ours: the arm's values, one per run.
    :param theirs: the values it is compared with.
    :return: ``(diff, without, carried_by)``; ``diff`` is rounded to 12 decimals, so that a difference of 0 but
        for floating-point error is 0 (then nothing carries it: ``(0.0, (), None)``).
    """
    diff = round(float(ours.mean() - theirs.mean()), 12)  # 0 but for floating-point error counts as 0
    if diff == 0:
        return 0.0, (), None
    pushing = np.sort(ours)[::-1] if diff > 0 else np.sort(ours)
    without = tuple(round(float(pushing[k:].mean() - theirs.mean()), 12) for k in range(1, ours.size))
    crossed = [k for k, value in enumerate(without, start=1) if value * diff <= 0]
    return diff, without, (crossed[0] if crossed else None)


@dataclass(frozen=True)
class RegisteredAnalysis:
    """A sweep's pre-registered analysis at one look (or before the first).

    :param registered: the date it was fixed.
    :param comparisons: the comparisons, each an arm against another (:class:`Comparison`) with its endpoints.
    :param reference: the reference arm.
    :param alpha: the family-wise level over all looks and tests.
    :param stages: the registered stages, in runs per arm (empty: none registered).
    :param looks: the looks in effect, in runs per arm: ``stages``, else one at the preset's number of seeds
        (empty: neither is known, and nothing is ever tested).
    :param finished: finished runs per arm of the family (the reference included).
    :param stage: the runs per arm of the look carried out (``None``: before the first look, nothing tested).
    :param seeds: the seeds of the look carried out.
    :param n_epochs: the epochs of the runs in the look.
    :param tests: the tests, comparison by comparison, each in testing order (empty: nothing tested).
    :param needed: per comparison and endpoint, the runs per arm its observed Δ would need at the spread of
        the look's runs, then the paper's Δ where the arm's ``paper`` record states one (:class:`RunsNeeded`,
        comparison by comparison, endpoints in testing order).
    :param problem: why a reached look is not tested (its runs' epochs differ), ``None`` otherwise.
    :param notes: the analysis's registered notes.
    :param by_stage: when the look pools registered stages, each comparison's endpoints stage by stage
        (:class:`StageComparison`, exploratory); empty otherwise.
    :param carried: per comparison and endpoint (not retention), how many of the arm's runs carry its difference
        (:class:`CarriedBy`, exploratory).
    :param after_start: per comparison on a score endpoint, when the runs have epochs before learning starts, the
        mean score after them (:class:`AfterStart`, exploratory); empty otherwise.
    """

    registered: str
    comparisons: tuple[Comparison, ...]
    reference: str
    alpha: float
    stages: tuple[int, ...]
    looks: tuple[int, ...]
    finished: dict[str, int]
    stage: int | None
    seeds: tuple[int, ...]
    n_epochs: int
    tests: tuple[EndpointTest, ...]
    needed: tuple[RunsNeeded, ...]
    problem: str | None
    notes: str
    by_stage: tuple[StageComparison, ...] = ()
    carried: tuple[CarriedBy, ...] = ()
    after_start: tuple[AfterStart, ...] = ()

    @property
    def level(self) -> float:
        """The family-wise level of each look, ``alpha / len(looks)`` (Bonferroni over the looks)."""
        return self.alpha / max(1, len(self.looks))

    @property
    def family(self) -> tuple[str, ...]:
        """The arms the comparisons involve: the reference first (if it is one), then in the order named."""
        return _family(self.reference, self.comparisons)

    @property
    def next_stage(self) -> int | None:
        """The next registered look after the one carried out (``None``: none left)."""
        later = [n for n in self.looks if self.stage is None or n > self.stage]
        return min(later) if later else None


def _finished_seeds(arm: ArmResults | None) -> set[int]:
    """The seeds of an arm's finished runs that have scores."""
    return set() if arm is None else {run_seed(run) for run in arm.finished if run in arm.runs}


def _preset_seeds(results: SweepResults) -> int | None:
    """The number of seeds of the sweep's preset, from its copy of the experiment file (``None``: unknown)."""
    path = results.root / EXPERIMENT_COPY
    if results.preset is None or not path.is_file():
        return None
    try:
        presets = (yaml.safe_load(path.read_text()) or {}).get("presets") or {}
        seeds = (presets.get(results.preset) or {}).get("seeds")
    except (yaml.YAMLError, AttributeError):
        return None
    if isinstance(seeds, bool):
        return None
    if isinstance(seeds, int):
        return seeds
    return len(seeds) if isinstance(seeds, list) and seeds else None


def _family(reference: str, comparisons: tuple[Comparison, ...]) -> tuple[str, ...]:
    named = [arm for comparison in comparisons for arm in (comparison.arm, comparison.against)]
    ordered = ([reference] if reference in named else []) + named
    return tuple(dict.fromkeys(ordered))


def _per_run(metrics: TransferMetrics, metric: str, n_epochs: int) -> np.ndarray:
    """One value per run of a transfer metric (a run that never reaches the threshold counts ``n_epochs + 1``)."""
    if metric == "time_to_threshold":
        return np.array([n_epochs + 1 if t is None else t for t in metrics.per_run_time_to_threshold], float)
    return np.asarray(getattr(metrics, f"per_run_{metric}"), dtype=np.float64)


def registered_analysis(results: SweepResults) -> RegisteredAnalysis | None:
    """Carry out a sweep's pre-registered analysis at the latest registered look its finished runs allow
    (the procedure: this module's docstring).

    :param results: from :func:`~sb3_kreg.studies.results.load_results`.
    :return: the analysis, ``None`` when the sweep has no registered analysis.
    :raises ~sb3_kreg.config.ConfigError: when the recorded analysis is not a valid one.
    """
    if results.analysis is None:
        return None
    raw = dict(results.analysis) if isinstance(results.analysis, dict) else results.analysis
    names = [arm.name for arm in results.arms]
    if isinstance(raw, dict) and isinstance(raw.get("comparisons"), list):
        # an arm the sweep did not run (``--arms``) is a comparison with no runs yet, not a bad analysis
        for item in raw["comparisons"]:
            named = (
                [item]
                if isinstance(item, str)
                else [item.get("arm"), item.get("against")]
                if isinstance(item, dict)
                else []
            )
            names += [str(arm) for arm in named if arm is not None and str(arm) not in names]
    where = f"{results.root / SWEEP_FILE}: analysis"
    analysis: dict[str, Any] = check_analysis(raw, where, names, results.reference) or {}
    reference = str(results.reference)
    comparisons = tuple(
        Comparison(arm, against, endpoints)
        for arm, against, endpoints in comparison_plan(analysis, where, names, reference)
    )
    by_name = {arm.name: arm for arm in results.arms}
    family = _family(reference, comparisons)
    done = {name: _finished_seeds(by_name.get(name)) for name in family}
    stages = tuple(int(n) for n in analysis.get("stages") or ())
    preset_seeds = _preset_seeds(results)
    looks = stages or ((preset_seeds,) if preset_seeds else ())
    known = sorted(set(results.seeds) or {seed for seeds in done.values() for seed in seeds})
    reached = [n for n in looks if n <= len(known) and all(set(known[:n]) <= seeds for seeds in done.values())]
    before_look = RegisteredAnalysis(
        registered=str(analysis["registered"]),
        comparisons=comparisons,
        reference=reference,
        alpha=float(analysis["alpha"]),
        stages=stages,
        looks=looks,
        finished={name: len(seeds) for name, seeds in done.items()},
        stage=None,
        seeds=(),
        n_epochs=0,
        tests=(),
        needed=(),
        problem=None,
        notes=str(analysis.get("notes") or "").strip(),
    )
    if not reached:
        return before_look
    stage = max(reached)
    seeds = tuple(known[:stage])
    runs_of = {name: [f"seed-{seed}" for seed in seeds] for name in family}
    curves = {name: [by_name[name].runs[run] for run in runs_of[name]] for name in family}

    # The runs compared on a transfer metric must have the same epochs; retention is a ratio within each run, so
    # arms compared on it alone need only their own runs to agree.
    def epochs_of(names: Any) -> list[int]:
        return sorted({c.n_epochs for name in names for c in curves[name]})

    on_curves = sorted({name for c in comparisons if set(c.endpoints) != {"retention"} for name in (c.arm, c.against)})
    for group in [on_curves, *([name] for name in family if name not in on_curves)]:
        epochs = epochs_of(group)
        if len(epochs) > 1:
            problem = (
                f"the look's runs have {epochs[0]} to {epochs[-1]} epochs (finished runs of different budgets): "
                "nothing is tested until they are rerun or left out"
            )
            return replace(before_look, stage=stage, seeds=seeds, n_epochs=epochs[0], problem=problem)
    n_epochs = epochs_of(on_curves or family)[0]
    metrics = {
        name: transfer_metrics(runs, results.threshold, initial_skip=min(results.initial_skip, runs[0].n_epochs - 1))
        for name, runs in curves.items()
    }
    values: dict[tuple[str, str], np.ndarray] = {}
    for comparison in comparisons:
        for name in (comparison.arm, comparison.against):
            for metric in comparison.endpoints:
                if metric != "retention":
                    values[name, metric] = _per_run(metrics[name], metric, n_epochs)
                    continue
                kept = by_name[name].retention
                missing = [run for run in runs_of[name] if run not in kept]
                if missing:
                    problem = (
                        f"{name}/{missing[0]} has no retention (it does not start from its prior, has no epoch 0 "
                        "or a prior score above 0, trains other than once per step, or has no epoch after its "
                        "first actor update): nothing is tested"
                    )
                    return replace(before_look, stage=stage, seeds=seeds, n_epochs=n_epochs, problem=problem)
                values[name, metric] = np.array([kept[run].retention for run in runs_of[name]], dtype=np.float64)
    p_values = np.array(
        [
            [
                permutation_test(
                    values[c.arm, metric],
                    values[c.against, metric],
                    REGISTERED_SPLITS,
                    exact_splits=REGISTERED_EXACT_SPLITS,
                )
                for metric in c.endpoints
            ]
            for c in comparisons
        ]
    )
    adjusted = holm_fixed_sequence(p_values)
    level = before_look.level
    tests = []
    for i, comparison in enumerate(comparisons):
        held = True
        for k, metric in enumerate(comparison.endpoints):
            ours, theirs = values[comparison.arm, metric], values[comparison.against, metric]
            holds = held and adjusted[i, k] <= level
            tests.append(
                EndpointTest(
                    arm=comparison.arm,
                    label=by_name[comparison.arm].label,
                    against=comparison.against,
                    metric=metric,
                    n_runs=ours.size,
                    n_against=theirs.size,
                    mean=float(ours.mean()),
                    mean_ci=t_ci(ours),
                    against_mean=float(theirs.mean()),
                    against_ci=t_ci(theirs),
                    welch=welch_test(ours, theirs),
                    p_value=float(p_values[i, k]),
                    adjusted=float(adjusted[i, k]),
                    tested=held,
                    holds=bool(holds),
                )
            )
            held = bool(holds)
    confidence = 1.0 - level / len(comparisons)

    def runs(comparison: Comparison, metric: str, effect: float, source: str) -> RunsNeeded:
        ours, theirs = values[comparison.arm, metric], values[comparison.against, metric]
        spread = float(np.var(ours, ddof=1) + np.var(theirs, ddof=1))
        n = runs_needed(ours, theirs, effect, confidence) if effect and spread else None
        return RunsNeeded(
            arm=comparison.arm, against=comparison.against, metric=metric, effect=effect, source=source, runs=n
        )

    needed = []
    for comparison in comparisons:
        arm, against = comparison.arm, comparison.against
        for metric in comparison.endpoints:
            effect = float(values[arm, metric].mean() - values[against, metric].mean())
            needed.append(runs(comparison, metric, effect, "observed"))
        paper = by_name[arm].paper
        for metric, key in PAPER_DELTAS.items():
            # the paper's differences are to its reference
            if against == reference and metric in comparison.endpoints and key in paper:
                needed.append(runs(comparison, metric, float(paper[key]), "paper"))
    by_stage = _by_stage(comparisons, values, seeds, stages)
    carried = []
    for comparison in comparisons:
        for metric in comparison.endpoints:
            if metric in ("retention", "time_to_threshold"):
                continue
            ours, theirs = values[comparison.arm, metric], values[comparison.against, metric]
            diff, without, count = carried_by(ours, theirs)
            carried.append(CarriedBy(comparison.arm, comparison.against, metric, diff, without, count))
    skipped = min(results.initial_skip, n_epochs - 1)
    after_start = []
    if skipped > 0:
        for comparison in comparisons:
            if set(comparison.endpoints) <= {"retention"}:
                continue
            ours, theirs = (
                np.array([c.mean[skipped:n_epochs].mean() for c in curves[name]], dtype=np.float64)
                for name in (comparison.arm, comparison.against)
            )
            after_start.append(
                AfterStart(
                    arm=comparison.arm,
                    against=comparison.against,
                    skipped=skipped,
                    mean=float(ours.mean()),
                    mean_ci=t_ci(ours),
                    against_mean=float(theirs.mean()),
                    against_ci=t_ci(theirs),
                    welch=welch_test(ours, theirs),
                )
            )
    return replace(
        before_look,
        stage=stage,
        seeds=seeds,
        n_epochs=n_epochs,
        tests=tuple(tests),
        needed=tuple(needed),
        by_stage=by_stage,
        carried=tuple(carried),
        after_start=tuple(after_start),
    )


def _by_stage(
    comparisons: tuple[Comparison, ...],
    values: dict[tuple[str, str], np.ndarray],
    seeds: tuple[int, ...],
    stages: tuple[int, ...],
) -> tuple[StageComparison, ...]:
    """Each comparison's endpoints stage by stage, when the look's seeds span more than one registered stage: the
    ``j``-th smallest seed is in the first stage of more than ``j`` runs per arm (a look at n uses the n smallest
    seeds); ``values`` hold one value per seed, in ``seeds``' order, for every arm and endpoint."""
    stage_of = [next((i for i, n in enumerate(stages) if j < n), len(stages)) for j in range(len(seeds))]
    if len(set(stage_of)) < 2 or min(stage_of.count(i) for i in set(stage_of)) < 2:
        return ()  # one stage, or a stage too small for Welch's interval
    order = sorted(set(stage_of))
    of_stage = {i: [seed for seed, k in zip(seeds, stage_of, strict=True) if k == i] for i in order}
    bounds = tuple((min(of_stage[i]), max(of_stage[i])) for i in order)
    rows = []
    for comparison in comparisons:
        for metric in comparison.endpoints:
            ours, theirs = values[comparison.arm, metric], values[comparison.against, metric]
            within = np.array(stage_of)
            rows.append(
                StageComparison(
                    arm=comparison.arm,
                    against=comparison.against,
                    metric=metric,
                    stages=bounds,
                    welch=tuple(welch_test(ours[within == i], theirs[within == i]) for i in order),
                    p_value=stratified_permutation_test(
                        ours, theirs, stage_of, stage_of, REGISTERED_SPLITS, exact_splits=REGISTERED_EXACT_SPLITS
                    ),
                )
            )
    return tuple(rows)


def _p(value: float) -> str:
    """A p-value as a cell: three decimals (a level such as 0.0167 is near), one significant digit below 0.001."""
    return f"{value:.3f}" if value >= 0.001 else f"{value:.1g}"


def _verdict(test: EndpointTest, before: str, against: str) -> str:
    """A test's verdict, worded no stronger than its adjusted p-value and its Welch interval.

    :param test: the test.
    :param before: the endpoint before it in its comparison (``""``: it is the primary).
    :param against: how to name the arm it is compared with (``"the reference"``, or the arm's name).
    """
    if not test.tested:
        return f"not tested ({before} not shown)"
    if not test.holds:
        return "not shown"
    if test.metric == "time_to_threshold":
        text = f"earlier than {against}" if test.diff < 0 else f"later than {against}"
    else:
        text = f"higher than {against}" if test.diff > 0 else f"lower than {against}"
    low, high = test.welch.ci
    return text if low > 0 or high < 0 else f"{text} (permutation test; the Welch interval includes 0)"


def _design(analysis: RegisteredAnalysis, name: Any) -> str:
    """The sentence naming the endpoints and the comparisons."""

    def order(endpoints: tuple[str, ...]) -> str:
        labels = [METRIC_LABELS[m] for m in endpoints]
        then = f"; then, each only if the one before it holds: {', '.join(labels[1:])}" if len(labels) > 1 else ""
        return labels[0] + then

    shared = {c.endpoints for c in analysis.comparisons}
    if len(shared) == 1 and all(c.against == analysis.reference for c in analysis.comparisons):
        (endpoints,) = shared
        return (
            f"Primary endpoint: {order(endpoints)}. Comparisons: "
            + ", ".join(name(c.arm) for c in analysis.comparisons)
            + f", each against {name(analysis.reference)}."
        )
    return (
        "Comparisons, each with its endpoints (primary first): "
        + "; ".join(f"{name(c.arm)} against {name(c.against)}: {order(c.endpoints)}" for c in analysis.comparisons)
        + "."
    )


def _beside_the_tests(analysis: RegisteredAnalysis, name: Any, row_name: Any) -> list[str]:
    """The exploratory tables beside the registered tests: how many runs carry each difference, and the mean score
    after learning starts."""
    label_of = {test.arm: test.label for test in analysis.tests}
    lines: list[str] = []
    if analysis.carried:
        shown = min(3, max(len(row.without) for row in analysis.carried))
        header = ["comparison", "endpoint", "Δ", *(f"without {k}" for k in range(1, shown + 1)), "carried by"]
        lines += [
            "",
            "How many runs carry each difference (exploratory): Δ again with the arm's runs that push it most in its "
            "direction left out (its highest values for a positive Δ, its lowest for a negative one), and the "
            "fewest of them whose leaving out takes Δ to 0 or past it. Leaving runs out of one arm moves its mean "
            "toward the other's by construction, so a small number says that Δ is small beside the runs' spread, "
            "not that the other runs show no difference.",
            "",
            "| " + " | ".join(header) + " |",
            "| " + " | ".join("---" for _ in header) + " |",
        ]
        for row in analysis.carried:
            cells = [f"{value:+.3f}" for value in row.without[:shown]]
            cells += [""] * (shown - len(cells))
            if row.carried_by is not None:
                carried = f"{row.carried_by} of {len(row.without) + 1} runs"
            else:
                carried = "— (no difference)" if row.diff == 0 else "— (Δ stays with any number left out)"
            label = row_name(label_of.get(row.arm, name(row.arm)), row.against)
            row_cells = [label, METRIC_LABELS[row.metric], f"{row.diff:+.3f}", *cells, carried]
            lines.append("| " + " | ".join(row_cells) + " |")
    if analysis.after_start:
        skipped = analysis.after_start[0].skipped
        lines += [
            "",
            f"Mean score after learning starts (exploratory): over epochs {skipped + 1}–{analysis.n_epochs}, leaving "
            f"out the first {skipped}, the most epochs before `learning_starts` of any run, for every arm alike so "
            "that all are compared on the same epochs (before `learning_starts` a run scores its untrained policy, "
            "or the prior itself when it starts from it; an arm that learns from its first step loses learning "
            "epochs here, and one whose actor waits longer, e.g. for a critic warm-up, keeps epochs that score its "
            "prior). Means [95 % t] and Δ [95 % Welch], Welch p; not adjusted.",
            "",
            "| comparison | arm | compared with | Δ [95 % Welch] | Welch p |",
            "| --- | --- | --- | --- | --- |",
        ]
        for after in analysis.after_start:
            low, high = after.welch.ci
            lines.append(
                f"| {row_name(label_of.get(after.arm, name(after.arm)), after.against)} | "
                f"{after.mean:.3f} [{after.mean_ci[0]:.3f}, {after.mean_ci[1]:.3f}] | "
                f"{after.against_mean:.3f} [{after.against_ci[0]:.3f}, {after.against_ci[1]:.3f}] | "
                f"{after.welch.diff:+.3f} [{low:+.3f}, {high:+.3f}] | {_p(after.welch.p_value)} |"
            )
    return lines


def registered_markdown(analysis: RegisteredAnalysis, labels: dict[str, str] | None = None) -> list[str]:
    """The pre-registered analysis as Markdown lines (a report section).

    :param analysis: from :func:`registered_analysis`.
    :param labels: display names of the arms (default: their folder names).
    :return: the lines, starting with a blank line and the section heading.
    """
    labels = labels or {}

    def name(arm: str) -> str:
        return labels.get(arm, arm)

    n_tests = sum(len(c.endpoints) for c in analysis.comparisons)
    if analysis.stages:
        looks = f"at {', '.join(map(str, analysis.stages))} runs per arm"
    elif analysis.looks:
        looks = f"one, at the preset's {analysis.looks[0]} seeds"
    else:
        looks = "none known (no stages, and no preset's seeds in the sweep's experiment copy): nothing is tested"
    n_looks = max(1, len(analysis.looks))
    level = f"{analysis.level:.4g}" + (f" (α = {analysis.alpha:g} / {n_looks} looks)" if n_looks > 1 else "")
    lines = [
        "",
        "## Pre-registered analysis",
        "",
        f"Fixed on {analysis.registered}, before the first run (the experiment file's `analysis`, recorded in "
        f"`sweep.yml`). {_design(analysis, name)} Registered looks: {looks}; a look at n uses the sweep's "
        "n smallest seeds once every arm has finished them. Test: the two-sided permutation test of the "
        f"difference of the arm means (exact over every split of the runs up to {REGISTERED_EXACT_SPLITS:,} "
        f"splits, else {REGISTERED_SPLITS:,} random ones) decides; Welch's 95 % t interval and p stand beside it. "
        f"Adjusted p: Holm across the {len(analysis.comparisons)} comparisons with each comparison's endpoints in "
        "this fixed order (Bretz et al.'s graphical procedure: an endpoint that holds passes its level to the "
        f"next one, the last to the other comparisons); a test holds when its adjusted p is at most {level}, "
        f"which keeps the family-wise error rate at {analysis.alpha:g} over all {n_tests} tests"
        + (" and every look." if n_looks > 1 else "."),
        "",
    ]
    finished = ", ".join(f"{name(arm)} {n}" for arm, n in analysis.finished.items())
    if analysis.stage is None:
        first = analysis.next_stage
        lines += [
            f"No registered look yet{f': the first is at {first} finished runs per arm' if first else ''}. "
            f"Finished so far: {finished}. Nothing is tested before it: the design fixes when to look.",
        ]
    elif analysis.problem is not None:
        lines += [f"Look at {analysis.stage} runs per arm (finished: {finished}): {analysis.problem}."]
    else:
        after = analysis.next_stage
        first_seed, last_seed = analysis.seeds[0], analysis.seeds[-1]
        lines += [
            f"Look at **{analysis.stage} runs per arm** (seeds {first_seed}–{last_seed}; finished: {finished}), "
            f"{analysis.n_epochs} epochs"
            + (f"; the next registered look is at {after}." if after else "; the last registered look."),
            "",
            "| comparison | endpoint | runs (arm / reference) | arm [95 % t] | reference [95 % t] | "
            "Δ [95 % Welch] | Welch p | permutation p | adjusted p | verdict |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]

        def row_name(label: str, against: str) -> str:
            return label if against == analysis.reference else f"{label} vs {name(against)}"

        def against_name(against: str) -> str:
            return "the reference" if against == analysis.reference else name(against)

        endpoints = {(c.arm, c.against): c.endpoints for c in analysis.comparisons}
        for test in analysis.tests:
            chain = endpoints[test.arm, test.against]
            k = chain.index(test.metric)
            before = METRIC_LABELS[chain[k - 1]] if k else ""
            low, high = test.welch.ci
            lines.append(
                f"| {row_name(test.label, test.against)} | {METRIC_LABELS[test.metric]} | "
                f"{test.n_runs} / {test.n_against} | "
                f"{test.mean:.3f} [{test.mean_ci[0]:.3f}, {test.mean_ci[1]:.3f}] | "
                f"{test.against_mean:.3f} [{test.against_ci[0]:.3f}, {test.against_ci[1]:.3f}] | "
                f"{test.diff:+.3f} [{low:+.3f}, {high:+.3f}] | {_p(test.welch.p_value)} | {_p(test.p_value)} | "
                f"{_p(test.adjusted)} | {_verdict(test, before, against_name(test.against))} |"
            )

        if analysis.by_stage:
            stages = analysis.by_stage[0].stages
            lines += [
                "",
                "By stage (exploratory, beside the registered test, not adjusted): the stages' runs may come from "
                "different machines, and a shift common to a stage's runs cancels in its Δ. Each stage's "
                "difference [95 % Welch], and the two-sided permutation test of the pooled difference over the "
                "splits that keep each stage's runs per arm (exact up to "
                f"{REGISTERED_EXACT_SPLITS:,} splits, else {REGISTERED_SPLITS:,} random ones).",
                "",
                "| comparison | endpoint | "
                + " | ".join(f"Δ, seeds {first}–{last}" for first, last in stages)
                + " | within-stage permutation p |",
                "| --- | --- | " + "--- | " * len(stages) + "--- |",
            ]
            label_of = {test.arm: test.label for test in analysis.tests}
            for by_stage in analysis.by_stage:
                cells = [f"{w.diff:+.3f} [{w.ci[0]:+.3f}, {w.ci[1]:+.3f}]" for w in by_stage.welch]
                lines.append(
                    f"| {row_name(label_of.get(by_stage.arm, name(by_stage.arm)), by_stage.against)} | "
                    f"{METRIC_LABELS[by_stage.metric]} | " + " | ".join(cells) + f" | {_p(by_stage.p_value)} |"
                )

        lines += _beside_the_tests(analysis, name, row_name)
        first_level = analysis.level / len(analysis.comparisons)
        lines += [
            "",
            f"Runs per arm each Δ would need (two-sided at {first_level:.4g}, a comparison's first level, with "
            '80 % power, at the spread of these runs; an order of magnitude). "Not shown" is no evidence of no '
            "difference.",
            "",
            "| comparison | endpoint | Δ | from | runs per arm needed |",
            "| --- | --- | --- | --- | --- |",
        ]
        label = {test.arm: test.label for test in analysis.tests}
        for row in analysis.needed:
            if row.runs is not None:
                runs = str(row.runs)
            else:
                runs = "— (no difference)" if row.effect == 0 else "— (no spread)"
            lines.append(
                f"| {row_name(label.get(row.arm, name(row.arm)), row.against)} | "
                f"{METRIC_LABELS[row.metric]} | {row.effect:+.3f} | "
                f"{'observed' if row.source == 'observed' else 'the paper'} | {runs} |"
            )
    if analysis.notes:
        lines += ["", f"Registered notes: {analysis.notes}"]
    return lines
