"""The Markdown report of a sweep's results (:func:`~sb3_kreg.studies.results.load_results`).

- :func:`report_markdown`: a table of the transfer metrics with t intervals, Welch intervals of the differences
  to the reference, permutation p-values and their Holm adjustment within the report's family of tests; the
  primary endpoint (or the experiment's pre-registered analysis, :mod:`sb3_kreg.studies.analysis`), the paper's
  numbers beside ours, per-run rows and the robustness table.
- :func:`compare_arms_markdown`: a direct comparison of two arms (e.g. two values of λ).
- :func:`robustness_markdown`: Fig. 4 as a table, with the differences of arms of several policies.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sb3_kreg.studies.analysis import registered_analysis, registered_markdown
from sb3_kreg.studies.metrics import TransferMetrics, fraction_count
from sb3_kreg.studies.results import ArmResults, SweepResults, group_robustness, read_robustness_csv, robustness_arm
from sb3_kreg.studies.retention import retention_markdown
from sb3_kreg.studies.statistics import WelchResult, holm, permutation_test, runs_needed, t_ci, welch_test

__all__ = [
    "DELTA_METRICS",
    "Comparison",
    "adjust_family",
    "common_metrics",
    "compare_arms_markdown",
    "report_command",
    "report_markdown",
    "robustness_markdown",
]


def _ci(value: float, ci: tuple[float, float], n_runs: int) -> str:
    """A value with its CI; a single run has no interval."""
    return f"{value:.3f}" if n_runs < 2 else f"{value:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


@dataclass
class Comparison:
    """An arm's difference to the reference on one metric.

    :param diff: difference of the means over runs.
    :param welch: Welch's interval and test (``None`` with a single run in either arm).
    :param p_value: two-sided permutation p-value (``None`` with a single run in either arm).
    :param holm: the permutation p-value Holm-adjusted within the report's family of tests (``None``: not
        adjusted).
    """

    diff: float
    welch: WelchResult | None = None
    p_value: float | None = None
    holm: float | None = None


def _compare(values: np.ndarray, reference: np.ndarray) -> Comparison:
    """An arm's :class:`Comparison` to the reference from the per-run values of both."""
    diff = float(np.mean(values) - np.mean(reference))
    if min(values.size, reference.size) < 2:
        return Comparison(diff)
    return Comparison(diff, welch_test(values, reference), permutation_test(values, reference))


def _p(value: float) -> str:
    """A p-value as a cell: two decimals, one significant digit below 0.01."""
    return f"{value:.2f}" if value >= 0.01 else f"{value:.1g}"


def _format(comparison: Comparison | None) -> str:
    """A Δ cell: the difference, its 95 % Welch t interval, the permutation p and its Holm adjustment."""
    if comparison is None:
        return ""
    text = f"{comparison.diff:+.3f}"
    if comparison.welch is None or comparison.p_value is None:
        return text
    low, high = comparison.welch.ci
    text += f" [{low:+.3f}, {high:+.3f}] p {_p(comparison.p_value)}"
    return text if comparison.holm is None else f"{text}, Holm {_p(comparison.holm)}"


def _delta(values: np.ndarray, reference: np.ndarray) -> str:
    """Difference of the means to the reference arm with its 95 % Welch t interval and permutation p-value
    (none with a single run)."""
    return _format(_compare(values, reference))


def adjust_family(comparisons: Sequence[Comparison | None]) -> int:
    """Holm-adjust a family's permutation p-values in place (:func:`~sb3_kreg.studies.statistics.holm`).

    :param comparisons: the family (``None`` and comparisons without a p-value are not tests and left out).
    :return: the number of tests in the family.
    """
    tests = [(c, c.p_value) for c in comparisons if c is not None and c.p_value is not None]
    for (comparison, _), adjusted in zip(tests, holm([p for _, p in tests]), strict=True):
        comparison.holm = float(adjusted)
    return len(tests)


DELTA_METRICS = ("initial", "mean_score", "asymptotic", "min_asymptotic")


def common_metrics(
    arm: ArmResults, reference: ArmResults | None, threshold: float, initial_skip: int = 0
) -> tuple[TransferMetrics, TransferMetrics] | None:
    """An arm's and the reference's metrics, both cut to their common epochs (``None``: nothing to compare).

    :param arm: the arm.
    :param reference: the reference arm (``None``: none).
    :param threshold: the time-to-threshold threshold.
    :param initial_skip: epochs before learning starts, left out of the initial performance.
    """
    if reference is None or arm is reference:
        return None
    n = min(arm.n_epochs, reference.n_epochs)
    ours, theirs = arm.metrics(threshold, n, initial_skip), reference.metrics(threshold, n, initial_skip)
    return None if ours is None or theirs is None else (ours, theirs)


def _comparisons(both: tuple[TransferMetrics, TransferMetrics] | None) -> dict[str, Comparison | None]:
    """An arm's comparisons by metric (:data:`DELTA_METRICS`), from :func:`common_metrics` (``None``: none)."""
    if both is None:
        return dict.fromkeys(DELTA_METRICS)
    ours, theirs = both
    return {
        name: _compare(getattr(ours, f"per_run_{name}"), getattr(theirs, f"per_run_{name}")) for name in DELTA_METRICS
    }


def _time(value: int | None) -> str:
    """A time to threshold as a cell."""
    return "never" if value is None else str(value)


ROBUSTNESS_HEADING = "## Robustness (score by mass scale: mean [min, max])"


def robustness_markdown(csv_path: str | Path, reference: str = "reference") -> list[str]:
    """Fig. 4 as Markdown lines: the score by mass scale per policy or arm (:func:`group_robustness`) and, for
    arms of several policies, each policy's mean score over all mass scales averaged per arm, with 95 % t
    intervals over the policies and the difference to the reference arm (Welch interval, permutation p).

    :param csv_path: a ``robustness.csv``.
    :param reference: the label of the arm the differences are taken to (default ``"reference"``; when no arm
        of several policies has it, the first such arm).
    :return: the lines, starting with the section heading.
    """
    raw = read_robustness_csv(csv_path)
    series = group_robustness(raw)
    labels = list(series)
    masses = sorted({point[0] for points in series.values() for point in points})
    headers = [
        label if max(p[4] for p in series[label]) == 1 else f"{label} ({max(p[4] for p in series[label])})"
        for label in labels
    ]
    lines = [
        ROBUSTNESS_HEADING,
        "",
        "A column of one policy: its mean score [min, max] over the episodes; of several policies (their "
        "number in brackets): the mean of their mean scores [lowest, highest].",
        "",
        "| mass scale | " + " | ".join(headers) + " |",
        "| --- |" + " --- |" * len(labels),
    ]
    for mass in masses:
        cells = []
        for label in labels:
            point = next((p for p in series[label] if p[0] == mass), None)
            cells.append("" if point is None else f"{point[1]:.2f} [{point[2]:.2f}, {point[3]:.2f}]")
        lines.append(f"| {mass:g} | " + " | ".join(cells) + " |")
    over_masses: dict[str, list[float]] = {}
    for label, points in raw.items():
        over_masses.setdefault(robustness_arm(label), []).append(float(np.mean([point[1] for point in points])))
    arms = {arm: np.array(values) for arm, values in over_masses.items() if len(values) > 1}
    if not arms:
        return lines
    base = reference if reference in arms else next(iter(arms))
    lines += [
        "",
        f"Mean score over all {len(masses)} mass scales, per policy, averaged per arm [95 % t interval over "
        f"its policies]; Δ: to the {base} arm [95 % Welch t interval of the difference] and the p-value of an "
        "exact permutation test.",
        "",
        "| arm | policies | mean over mass scales | Δ |",
        "| --- | --- | --- | --- |",
    ]
    for arm, values in arms.items():
        low, high = t_ci(values)
        delta = "" if arm == base else _delta(values, arms[base])
        lines.append(f"| {arm} | {values.size} | {values.mean():.3f} [{low:.3f}, {high:.3f}] | {delta} |")
    return lines


PAPER_HEADING = "## Beside the paper"


def _value_cell(estimates: np.ndarray | None, n_epochs: int) -> str:
    """A run's value estimate over the last quarter of its first ``n_epochs`` epochs, and its largest epoch.

    :param estimates: the run's value estimate per epoch (``None``: it has no ``training.csv``).
    :param n_epochs: the epochs the report uses.
    :return: the cell; ``—`` without a ``training.csv`` or with fewer rows than epochs (collected earlier).
    """
    if estimates is None or estimates.size < n_epochs:
        return "—"
    cut = estimates[:n_epochs]
    last = cut[-fraction_count(cut.size) :]
    if not np.isfinite(last).any():
        return ""
    return f"{np.nanmean(last):.0f} ({np.nanmax(cut):.0f})"


def _paper_lines(
    results: SweepResults,
    metrics: dict[str, TransferMetrics | None],
    common: dict[str, tuple[TransferMetrics, TransferMetrics] | None],
    deltas: dict[str, dict[str, str]],
) -> list[str]:
    """The report's section of the paper's numbers beside ours (none when no arm has the paper's numbers).

    :param results: the sweep's results.
    :param metrics: each arm's metrics.
    :param common: each arm's and the reference's metrics over their common epochs (:func:`common_metrics`).
    :param deltas: each arm's Δ cells by metric, as in the main table.
    """
    if not any(arm.paper for arm in results.arms):
        return []

    def paper_number(arm: ArmResults, key: str, sign: bool = False) -> str:
        value = arm.paper.get(key)
        return "—" if value is None else f"{value:+.2f}" if sign else f"{value:.2f}"

    have_reference = any(arm.name == results.reference and metrics[arm.name] for arm in results.arms)
    epochs = f" of {results.epoch_steps} steps" if results.epoch_steps else ""
    lines = [
        "",
        PAPER_HEADING,
        "",
        "Each cell: the paper / ours. The paper's numbers are those its text states (—: not stated; its plots "
        "are not read off). Time to threshold counts each one's own epochs: the paper does not state the "
        f"length of its epochs, ours are the epochs{epochs} above; where the thresholds differ, each says its "
        "own. Δ: to the reference arm.",
        "",
        "| arm | paper | time to threshold | asymptotic | Δ asymptotic | Δ min. asymptotic | the paper says |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for arm in results.arms:
        m = metrics[arm.name]
        paper_ttt, ours_ttt = arm.paper.get("time_to_threshold", "—"), "no runs"
        if m is not None:
            ours_ttt = _time(m.time_to_threshold)
        paper_threshold = arm.paper.get("threshold", results.threshold)
        if "time_to_threshold" in arm.paper and paper_threshold != results.threshold:
            paper_ttt, ours_ttt = f"{paper_ttt} (at {paper_threshold:g})", f"{ours_ttt} (at {results.threshold:g})"
        ours_asym = "no runs" if m is None else _ci(m.asymptotic, m.asymptotic_ci, m.n_runs)
        if arm.name == results.reference:
            d_asym = d_min = None
        elif m is None or not have_reference:
            d_asym = d_min = "no runs" if m is None else "no reference runs"
        else:
            d_asym, d_min = deltas[arm.name]["asymptotic"], deltas[arm.name]["min_asymptotic"]
        cells = [
            arm.label,
            str(arm.paper.get("figure", "—" if arm.paper else "not in the paper")),
            f"{paper_ttt} / {ours_ttt}",
            f"{paper_number(arm, 'asymptotic')} / {ours_asym}",
            "" if d_asym is None else f"{paper_number(arm, 'asymptotic_delta', True)} / {d_asym}",
            "" if d_min is None else f"{paper_number(arm, 'min_asymptotic_delta', True)} / {d_min}",
            str(arm.paper.get("claim", "")).replace("|", "\\|"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines + _runs_needed_lines(results, common)


def _runs_needed_lines(
    results: SweepResults, common: dict[str, tuple[TransferMetrics, TransferMetrics] | None]
) -> list[str]:
    """For each difference the paper states, the runs per arm it would need here (:func:`runs_needed`)."""
    rows = []
    for arm in results.arms:
        both = common[arm.name]
        if both is None or min(both[0].n_runs, both[1].n_runs) < 2:
            continue
        ours, theirs = both
        for key, metric, values, reference in (
            ("asymptotic_delta", "asymptotic", ours.per_run_asymptotic, theirs.per_run_asymptotic),
            ("min_asymptotic_delta", "min. asymptotic", ours.per_run_min_asymptotic, theirs.per_run_min_asymptotic),
        ):
            effect = arm.paper.get(key)
            if not effect:
                continue
            spread = (float(np.std(values, ddof=1)), float(np.std(reference, ddof=1)))
            runs = runs_needed(values, reference, effect) if any(spread) else "— (no spread yet)"
            rows.append(f"| {arm.label} | {metric} | {effect:+.2f} | {spread[0]:.3f} / {spread[1]:.3f} | {runs} |")
    if not rows:
        return []
    return [
        "",
        "Runs per arm that the paper's differences would need at this budget: for a two-sided test at 5 % to "
        "find the paper's Δ with 80 % power, given the spread (SD) of our runs (normal approximation with "
        "Guenther's small-sample correction; an SD from a few runs is itself uncertain, so read it as an order "
        "of magnitude).",
        "",
        "| arm | metric | the paper's Δ | SD of our runs (arm / reference) | runs per arm |",
        "| --- | --- | --- | --- | --- |",
        *rows,
    ]


def _initial_epochs(n_epochs: int, skip: int) -> str:
    """The epochs the initial performance averages, as text (``"3–8"``)."""
    skip = min(skip, n_epochs - 1)
    first, last = skip + 1, skip + fraction_count(n_epochs - skip)
    return str(first) if first == last else f"{first}–{last}"


PRIMARY_HEADING = "## Primary endpoint: asymptotic performance"


def _primary_lines(
    results: SweepResults,
    common: dict[str, tuple[TransferMetrics, TransferMetrics] | None],
    primary: dict[str, Comparison],
) -> list[str]:
    """The report's section of the primary endpoint: each arm's asymptotic Δ to the reference with Welch's
    interval and test, the permutation p Holm-adjusted within the primary family, and the runs per arm that
    the observed Δ would need (:func:`~sb3_kreg.studies.statistics.runs_needed`)."""
    rows = []
    for arm in results.arms:
        comparison, both = primary.get(arm.name), common[arm.name]
        if comparison is None or both is None or comparison.welch is None or comparison.p_value is None:
            continue
        ours, theirs = both
        welch = comparison.welch
        spread = float(np.std(ours.per_run_asymptotic, ddof=1) + np.std(theirs.per_run_asymptotic, ddof=1))
        if comparison.diff == 0 or spread == 0:
            needed = "—"
        else:
            needed = str(runs_needed(ours.per_run_asymptotic, theirs.per_run_asymptotic, comparison.diff))
        holm_text = "" if comparison.holm is None else _p(comparison.holm)
        rows.append(
            f"| {arm.label} | {ours.n_runs} / {theirs.n_runs} | {comparison.diff:+.3f} | "
            f"[{welch.ci[0]:+.3f}, {welch.ci[1]:+.3f}] | {_p(welch.p_value)} | {_p(comparison.p_value)} | "
            f"{holm_text} | {needed} |"
        )
    if not rows:
        return []
    return [
        "",
        PRIMARY_HEADING,
        "",
        "The paper's claims concern the asymptotic performance (the score after the reference has learned), so "
        "the asymptotic Δ to the reference is the one primary endpoint of each arm's claim, fixed by the paper "
        "and not picked from these numbers; the other columns above are secondary. Family: the "
        f"{len(rows)} primary test{'' if len(rows) == 1 else 's'} below, one per arm; Holm adjusts the "
        "permutation p within it. Welch: the difference's 95 % t interval and two-sided p (unequal variances). "
        "Runs per arm: what the observed Δ would need for a two-sided test at 5 % with 80 % power, from the "
        "spread of the runs so far (the observed Δ of few runs is itself uncertain, so read it as an order of "
        "magnitude).",
        "",
        "| arm | runs (arm / reference) | Δ asymptotic | Welch 95 % interval | Welch p | permutation p | "
        "Holm (primary family) | runs per arm needed |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *rows,
    ]


def report_markdown(results: SweepResults, figures: Sequence[Path] = ()) -> str:
    """A Markdown report: one row of transfer metrics per arm, the primary endpoint, and the robustness
    table if there is one.

    Metrics are over the runs of each arm cut to their common number of epochs: time-to-threshold of the
    averaged mean curve (and how many runs reach the threshold), the initial performance (first quarter of
    the epochs after learning starts, :attr:`SweepResults.initial_skip`), the mean score over all epochs
    (how early and how much an arm learned within the budget), asymptotic and minimum asymptotic performance
    (last quarter of the epochs), each with a 95 % t interval over runs and its difference Δ to the
    reference arm with Welch's 95 % t interval, the permutation p-value and its Holm adjustment within the
    table's family of tests. The primary endpoint (asymptotic Δ) has its own family and the runs per arm it
    would need; a sweep with a pre-registered analysis gets that analysis instead (:mod:`sb3_kreg.studies.analysis`).
    When the sweep recorded the paper's numbers (the arms' ``paper`` in the experiment file), a section puts
    them beside ours.

    :param results: from :func:`~sb3_kreg.studies.results.load_results`.
    :param figures: figure files to link (relative to the report's folder when possible).
    :return: the Markdown text.
    """
    if not results.arms:  # a folder of robustness.csv alone (e.g. Fig. 4 over every run of two arms)
        lines = [f"# {results.title}", ""]
        if results.robustness_csv is not None:
            lines += robustness_markdown(results.robustness_csv)
        return "\n".join(lines + _figure_lines(results, figures)) + "\n"
    threshold, skip = results.threshold, results.initial_skip
    metrics = {arm.name: arm.metrics(threshold, initial_skip=skip) for arm in results.arms}
    ref_arm = next((arm for arm in results.arms if arm.name == results.reference and arm.n_epochs), None)
    common = {arm.name: common_metrics(arm, ref_arm, threshold, skip) for arm in results.arms}
    comparisons = {name: _comparisons(both) for name, both in common.items()}
    primary = {
        name: _compare(both[0].per_run_asymptotic, both[1].per_run_asymptotic)
        for name, both in common.items()
        if both is not None
    }
    n_tests = adjust_family([c for by_metric in comparisons.values() for c in by_metric.values()])
    adjust_family(list(primary.values()))
    deltas = {name: {metric: _format(c) for metric, c in by_metric.items()} for name, by_metric in comparisons.items()}
    n_epochs = min((m.n_epochs for m in metrics.values() if m is not None), default=0)
    initial_text = (
        f"the first quarter of the epochs after learning starts: epochs {_initial_epochs(n_epochs, skip)} of "
        f"{n_epochs}; the first {skip} score the untrained policy, as many steps as the runs' `learning_starts`"
        if skip
        else "the first quarter of the epochs"
    )
    family = (
        f"Holm: p adjusted within this table's family of {n_tests} Δ tests (the arms' differences to the "
        "reference on the 4 metrics). "
        if n_tests > 1
        else ""
    )
    lines = [
        f"# {results.title}",
        "",
        f"Threshold {threshold:g}. Time to threshold: first epoch at which the runs' average score reaches "
        f"it. Initial: mean score of {initial_text} (its Δ: how much an arm is ahead at the start, Taylor "
        "and Stone's jumpstart). Mean score: over all epochs. Asymptotic: mean score of the last quarter of the "
        "epochs; min. asymptotic: the same for the per-epoch minimum over the evaluation episodes. [95 % t "
        "interval over runs.] Δ: difference to the reference arm"
        + (f" ({results.reference})" if results.reference else " (none set)")
        + ", both arms cut to the epochs they have in common, [95 % Welch t interval of the difference] and "
        "p, the two-sided p-value of a permutation test (exact, over every split of the runs, up to 20 000 "
        f"splits, e.g. 8 + 8 runs). {family}A t interval assumes roughly normal run values; with 5 runs a "
        "percentile bootstrap interval would be too narrow, so none is shown. p is valid at any number of "
        "runs, but it cannot be small with few (2 runs against 5: at least 0.048, 3 against 5: 0.018, 5 against "
        "5: 0.008). A single run has neither.",
        "",
        "| arm | runs (done) | epochs | time to threshold | runs reaching it | initial | Δ | mean score | Δ | "
        "asymptotic | Δ | min. asymptotic | Δ |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for arm in results.arms:
        m = metrics[arm.name]
        if m is None:
            lines.append(f"| {arm.label} | 0 | 0 | | | | | | | | | | |")
            continue
        reached = sum(t is not None for t in m.per_run_time_to_threshold)
        cells = [
            f"{_ci(getattr(m, name), getattr(m, f'{name}_ci'), m.n_runs)} | {deltas[arm.name][name]}"
            for name in DELTA_METRICS
        ]
        lines.append(
            f"| {arm.label} | {m.n_runs} ({len(arm.finished)}) | {m.n_epochs} | {_time(m.time_to_threshold)} | "
            f"{reached}/{m.n_runs} | " + " | ".join(cells) + " |"
        )
    unfinished = [arm.label for arm in results.arms if len(arm.finished) < len(arm.runs)]
    if unfinished:
        lines += ["", f"Not finished yet (partial curves): {', '.join(unfinished)}."]
    registered = registered_analysis(results)
    if registered is None:
        lines += _primary_lines(results, common, primary)
    else:  # the experiment fixed its own primary endpoint, tests and looks before the first run
        lines += registered_markdown(registered, {arm.name: arm.label for arm in results.arms})
    lines += _paper_lines(results, metrics, common, deltas)
    lines += retention_markdown([(arm.label, arm.retention) for arm in results.arms])
    with_values = any(arm.value_estimates for arm in results.arms)
    lines += [
        "",
        "## Per run",
        "",
        *(
            [
                "Value estimate: the critic's value of the policy on replay states (−actor loss, "
                "`training.csv`), averaged over the last quarter of the epochs, and its largest epoch mean "
                "(—: the run has no `training.csv` covering these epochs).",
                "",
            ]
            if with_values
            else []
        ),
        "| arm | run | epochs | time to threshold | initial | mean score | asymptotic | min. asymptotic "
        "| best epoch (mean score) |" + (" value estimate (max) |" if with_values else ""),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if with_values else ""),
    ]
    for arm in results.arms:
        m = metrics[arm.name]
        if m is None:
            continue
        for index, (run, curves) in enumerate(arm.runs.items()):
            best = int(np.argmax(curves.mean))
            run_ttt = m.per_run_time_to_threshold[index]
            lines.append(
                f"| {arm.label} | {run}{_run_mark(arm, run)} | {m.n_epochs} | "
                f"{_time(run_ttt)} | {m.per_run_initial[index]:.3f} | "
                f"{m.per_run_mean_score[index]:.3f} | "
                f"{m.per_run_asymptotic[index]:.3f} | "
                f"{m.per_run_min_asymptotic[index]:.3f} | {best + 1} ({curves.mean[best]:.3f}) |"
                + (f" {_value_cell(arm.value_estimates.get(run), m.n_epochs)} |" if with_values else "")
            )
    lines += _resumed_lines(results)
    lines += _machine_lines(results)
    if results.robustness_csv is not None:
        reference_label = ref_arm.label if ref_arm is not None else "reference"
        lines += ["", *robustness_markdown(results.robustness_csv, reference_label)]
    return "\n".join(lines + _figure_lines(results, figures)) + "\n"


def _run_mark(arm: ArmResults, run: str) -> str:
    """What the per-run table says after a run's name: partial, or resumed (after which epochs)."""
    if run not in arm.finished:
        return " (partial)"
    resumed_after = arm.resumed_after.get(run)
    if not resumed_after:
        return ""
    epochs = [str(epoch) for epoch in resumed_after if epoch is not None]
    return f" (resumed after epoch{'s' if len(epochs) > 1 else ''} {', '.join(epochs)})" if epochs else " (resumed)"


def _resumed_lines(results: SweepResults) -> list[str]:
    """The sentence under the per-run table on the finished runs resumed from a checkpoint (none: nothing)."""
    records = [epochs for arm in results.arms if arm.runs for epochs in arm.resumed_after.values()]
    resumed, unknown = sum(bool(epochs) for epochs in records), sum(epochs is None for epochs in records)
    if not resumed:
        return []
    return [
        "",
        f"Resumed from a checkpoint: {resumed} of {len(records)} finished runs (marked)"
        + (f"; not known for {unknown}, whose records do not tell" if unknown else "")
        + ". A resumed run is valid, but another draw than the same run uninterrupted (the episode in progress and "
        "the random draws after the checkpoint differ).",
    ]


# how the report names the fields of a machine record (sb3_kreg.evaluation.training_machine), in this order
_MACHINE_FIELDS = {
    "cpu": "CPU",
    "cpu_flags": "CPU flags",
    "arch": "arch",
    "python": "Python",
    "torch": "torch",
    "numpy": "NumPy",
    "gymnasium": "Gymnasium",
    "box2d": "Box2D",
    "stable_baselines3": "SB3",
    "sb3_kreg": "sb3-kreg",
}


def _machine_lines(results: SweepResults) -> list[str]:
    """The sentence under the per-run table on the machines and releases the finished runs trained with (no run
    that recorded them: nothing). Runs of one study made with several are not draws of the same kind."""
    records = [machines for arm in results.arms if arm.runs for machines in arm.machines.values()]
    if not any(machines for machines in records):
        return []
    counts: dict[tuple[tuple[str, str], ...], int] = {}
    unrecorded = 0
    for machines in records:
        if machines is None or None in machines:
            unrecorded += 1
        for machine in {tuple(sorted(m.items())) for m in machines or () if m is not None}:
            counts[machine] = counts.get(machine, 0) + 1
    keys = [key for key in _MACHINE_FIELDS if any(key in dict(m) for m in counts)]
    keys += sorted({key for m in counts for key, _ in m} - set(keys))
    if len(counts) > 1:  # name only what differs
        keys = [key for key in keys if len({dict(m).get(key) for m in counts}) > 1]

    def described(machine: tuple[tuple[str, str], ...]) -> str:
        fields = dict(machine)
        return ", ".join(
            f"{_shown(_MACHINE_FIELDS.get(key, key))} {_shown(fields.get(key, 'not recorded'))}" for key in keys
        )

    if len(counts) == 1:
        text = f"Trained on one machine and set of releases ({described(next(iter(counts)))})"
    else:
        sets = "; ".join(f"{described(m)}: {n} run{'s' if n > 1 else ''}" for m, n in counts.items())
        text = (
            f"Trained on {len(counts)} machines or sets of releases ({sets}). Runs made with different ones are "
            "not draws of the same kind (a walker's episodes are chaotic, and kernels round differently)"
        )
    if unrecorded:
        text += f"; not recorded for {unrecorded} of {len(records)} finished runs (or some of their processes)"
    return ["", text + "."]


def _shown(text: str, limit: int = 80) -> str:
    """A recorded string as one short line of the report: whitespace (newlines too) collapsed, cut at ``limit``."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _figure_lines(results: SweepResults, figures: Sequence[Path]) -> list[str]:
    """The report's figure section (links relative to the results folder when possible)."""
    if not figures:
        return []
    lines = ["", "## Figures", ""]
    for figure in figures:
        try:
            link = figure.relative_to(results.root)
        except ValueError:
            link = figure
        lines.append(f"![{figure.stem}]({link.as_posix()})")
    return lines


def compare_arms_markdown(results: SweepResults, arm: str, other: str) -> str:
    """A direct comparison of two arms (neither need be the reference) as Markdown: on each metric the
    difference of their means over runs, Welch's 95 % t interval and p, the permutation p, and both p
    Holm-adjusted within this comparison's family of 4 tests.

    Both arms are cut to the epochs they have in common; the initial performance leaves out the epochs
    before learning starts (:attr:`SweepResults.initial_skip`).

    :param results: from :func:`~sb3_kreg.studies.results.load_results`.
    :param arm: the arm whose mean comes first in the difference (its folder name).
    :param other: the arm it is compared with.
    :return: the Markdown text.
    :raises ValueError: when an arm is missing or has fewer than 2 runs.
    """
    by_name = {a.name: a for a in results.arms}
    for name in (arm, other):
        if name not in by_name or len(by_name[name].runs) < 2:
            raise ValueError(f"{name!r} is not an arm of {results.root} with at least 2 runs")
    first, second = by_name[arm], by_name[other]
    n = min(first.n_epochs, second.n_epochs)
    skip = min(results.initial_skip, n - 1)
    ours, theirs = first.metrics(results.threshold, n, skip), second.metrics(results.threshold, n, skip)
    assert ours is not None and theirs is not None
    labels = {
        "initial": f"initial (epochs {_initial_epochs(n, skip)})",
        "mean_score": "mean score",
        "asymptotic": "asymptotic",
        "min_asymptotic": "min. asymptotic",
    }
    tests = {
        name: (
            welch_test(getattr(ours, f"per_run_{name}"), getattr(theirs, f"per_run_{name}")),
            permutation_test(getattr(ours, f"per_run_{name}"), getattr(theirs, f"per_run_{name}")),
        )
        for name in DELTA_METRICS
    }
    welch_holm = holm([welch.p_value for welch, _ in tests.values()])
    permutation_holm = holm([p for _, p in tests.values()])
    lines = [
        f"# {results.title}: {first.label} against {second.label}",
        "",
        f"{ours.n_runs} runs against {theirs.n_runs}, {n} epochs. Δ: {first.label} − {second.label}, the "
        "difference of the means over runs, with Welch's 95 % t interval and two-sided p, and the two-sided p of "
        "an exact permutation test; Holm: each p adjusted within this comparison's family of 4 tests.",
        "",
        "| metric | Δ | Welch 95 % interval | Welch p (Holm) | permutation p (Holm) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for index, name in enumerate(DELTA_METRICS):
        welch, p_value = tests[name]
        lines.append(
            f"| {labels[name]} | {welch.diff:+.3f} | [{welch.ci[0]:+.3f}, {welch.ci[1]:+.3f}] | "
            f"{_p(welch.p_value)} ({_p(float(welch_holm[index]))}) | "
            f"{_p(p_value)} ({_p(float(permutation_holm[index]))}) |"
        )
    return "\n".join(lines) + "\n"


def report_command(
    root: str | Path,
    output: str | Path | None = None,
    threshold: float | None = None,
    finished_only: bool = False,
    seeds: Sequence[int] | None = None,
) -> int:
    """``sb3-kreg report``: write a sweep folder's Markdown report (:func:`report_markdown`, with the figures
    in ``<root>/figures``) and print it.

    :param root: the sweep folder.
    :param output: the Markdown file (default ``<root>/report.md``).
    :param threshold: the time-to-threshold threshold (default: the sweep's).
    :param finished_only: only finished runs.
    :param seeds: only the runs of these seeds (``None``: every run), e.g. one look of a staged study.
    :return: the exit status, 0.
    """
    from sb3_kreg.common.atomic import atomic_write_text
    from sb3_kreg.runs.run_folder import FIGURES, REPORT
    from sb3_kreg.studies.results import load_sweep_results

    results = load_sweep_results(root, finished_only, threshold, seeds)
    figures = sorted((results.root / FIGURES).glob("*.png")) if (results.root / FIGURES).is_dir() else []
    text = report_markdown(results, figures)
    path = Path(output) if output else results.root / REPORT
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)
    print(text, end="")
    print(f"\nwrote {path}")
    return 0
