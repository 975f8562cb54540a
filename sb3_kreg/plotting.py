"""The paper's figures and a Markdown report from a sweep folder (or a single run folder).

- :func:`load_results`: every arm's score curves from a sweep folder (``<arm>/seed-<k>/scores.csv``).
- :func:`plot_scores`: one panel per arm (as Fig. 2 and 3): the average score with the band between the
  average minimum and average maximum score over epochs, and the guide lines: time-to-threshold (black
  dash-dotted), asymptotic performance (red solid), minimum asymptotic performance (green dashed).
- :func:`plot_robustness`: Fig. 4, the average score over mass scales with min/max error bars per policy.
- :func:`plot_value_estimates`: the critic's value estimate per epoch of every run (from ``training.csv``).
- :func:`compare_arms_markdown`: a direct comparison of two arms (e.g. two values of λ).
- :func:`report_markdown`: a table of the transfer metrics with t intervals, Welch intervals of the differences
  to the reference, permutation p-values and their Holm adjustment within the report's family of tests.

Figures are drawn with matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_kreg.metrics import (
    ScoreCurves,
    TransferMetrics,
    WelchResult,
    as_score_curves,
    asymptotic_performance,
    fraction_count,
    holm,
    permutation_test,
    runs_needed,
    t_ci,
    transfer_metrics,
    welch_test,
)
from sb3_kreg.run_folder import read_scores
from sb3_kreg.training_log import TRAINING_LOG

__all__ = [
    "ArmResults",
    "Comparison",
    "SweepResults",
    "adjust_family",
    "compare_arms_markdown",
    "group_robustness",
    "load_results",
    "plot_robustness",
    "plot_scores",
    "plot_value_estimates",
    "report_markdown",
    "robustness_markdown",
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
    """

    name: str
    label: str
    runs: dict[str, ScoreCurves] = field(default_factory=dict)
    finished: list[str] = field(default_factory=list)
    paper: dict[str, Any] = field(default_factory=dict)
    value_estimates: dict[str, np.ndarray] = field(default_factory=dict)
    pre_learning_epochs: dict[str, int] = field(default_factory=dict)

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
    """

    root: Path
    title: str
    threshold: float
    reference: str | None
    arms: list[ArmResults]
    epoch_steps: int | None = None
    robustness_csv: Path | None = None

    @property
    def initial_skip(self) -> int:
        """The epochs the initial performance leaves out, the same for every arm so that all compare the same
        epochs: the most epochs before learning starts of any run (0 without ``config.yml`` files)."""
        return max((n for arm in self.arms for n in arm.pre_learning_epochs.values()), default=0)


def _read_value_estimates(run_dir: Path) -> np.ndarray | None:
    """The ``q_estimate`` column of a run's ``training.csv`` (NaN for empty cells), ``None`` without the file."""
    path = run_dir / TRAINING_LOG
    if not path.is_file():
        return None
    with open(path, newline="") as file:
        return np.array([float(row["q_estimate"] or "nan") for row in csv.DictReader(file)], dtype=np.float64)


def _pre_learning_epochs(run_dir: Path) -> int | None:
    """The epochs of a run before learning starts, from its ``config.yml`` (``None`` without one)."""
    path = run_dir / "config.yml"
    if not path.is_file():
        return None
    hyperparams = (yaml.safe_load(path.read_text()) or {}).get("hyperparams") or {}
    starts, epoch_steps = hyperparams.get("learning_starts"), hyperparams.get("epoch_steps")
    if not isinstance(starts, int) or not isinstance(epoch_steps, int) or epoch_steps < 1:
        return None
    # SB3 trains once more than learning_starts steps are collected: an epoch ending at or before that
    # step scores the untrained policy.
    return max(0, starts) // epoch_steps


def _read_run(run_dir: Path) -> ScoreCurves | None:
    """A run's curves, ``None`` before its first epoch; a damaged ``scores.csv`` raises
    :class:`~sb3_kreg.run_folder.ScoresError`."""
    scores = read_scores(run_dir)
    if not scores.rows:
        return None
    return as_score_curves({key: scores.column(key) for key in ("score_mean", "score_min", "score_max")})


def load_results(root: str | Path, finished_only: bool = False) -> SweepResults:
    """Read a sweep folder (with its ``sweep.yml``), a folder of ``<arm>/seed-<k>`` runs, or one run folder.

    :param root: the folder.
    :param finished_only: leave out runs that are not finished (by default they count, cut to the epochs
        every run of their arm has).
    :raises FileNotFoundError: when it holds no runs.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{str(root)!r} is not a folder")
    record: dict[str, Any] = {}
    if (root / "sweep.yml").is_file():
        record = yaml.safe_load((root / "sweep.yml").read_text()) or {}
    arms: list[ArmResults] = []
    if (root / "scores.csv").is_file():  # a single run folder
        arm = ArmResults(root.name, f"{root.parent.name}/{root.name}")
        curves = _read_run(root) if not finished_only or (root / "done").is_file() else None
        if curves is not None:
            arm.runs[root.name] = curves
            skip = _pre_learning_epochs(root)
            if skip is not None:
                arm.pre_learning_epochs[root.name] = skip
        if (root / "done").is_file():
            arm.finished.append(root.name)
        arms.append(arm)
    else:
        names = list(record.get("arms") or {}) or sorted(
            p.name for p in root.iterdir() if p.is_dir() and any(p.glob("seed-*/scores.csv"))
        )
        for name in names:
            entry = (record.get("arms") or {}).get(name) or {}
            arm = ArmResults(name, str(entry.get("label", name)), paper=dict(entry.get("paper") or {}))
            for run_dir in sorted((root / name).glob("seed-*"), key=lambda p: int(p.name.split("-")[-1])):
                if finished_only and not (run_dir / "done").is_file():
                    continue
                curves = _read_run(run_dir)
                if curves is not None:
                    arm.runs[run_dir.name] = curves
                    estimates = _read_value_estimates(run_dir)
                    if estimates is not None:
                        arm.value_estimates[run_dir.name] = estimates
                    skip = _pre_learning_epochs(run_dir)
                    if skip is not None:
                        arm.pre_learning_epochs[run_dir.name] = skip
                if (run_dir / "done").is_file():
                    arm.finished.append(run_dir.name)
            arms.append(arm)
    robustness = root / "robustness.csv"
    if not any(arm.runs for arm in arms) and not robustness.is_file():  # a robustness.csv alone is a result too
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
    return SweepResults(
        root=root,
        title=title,
        threshold=float(record.get("threshold", 0.9)),
        reference=record.get("reference"),
        arms=arms,
        epoch_steps=record.get("epoch_steps"),
        robustness_csv=robustness if robustness.is_file() else None,
    )


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _panel_grid(
    plt: Any, results: SweepResults, n_panels: int, panel_height: float, ylabel: str
) -> tuple[Any, list[Any], int]:
    """A figure of ``n_panels`` panels, three per row, with the y label on the first column and the epoch
    label on the last row; the unused cells are hidden.

    :return: ``(figure, the panels in order, columns)``.
    """
    columns = min(3, n_panels)
    rows = math.ceil(n_panels / columns)
    figure, grid = plt.subplots(
        rows, columns, figsize=(max(6.5, 4.2 * columns), panel_height * rows + 0.6), squeeze=False, sharey=True
    )
    panels = [grid[index // columns][index % columns] for index in range(rows * columns)]
    for index, ax in enumerate(panels):
        if index >= n_panels:
            ax.axis("off")
            continue
        if index % columns == 0:
            ax.set_ylabel(ylabel)
        if index // columns == rows - 1:
            ax.set_xlabel("epoch" + (f" ({results.epoch_steps} steps)" if results.epoch_steps else ""))
    return figure, panels[:n_panels], columns


def _save_figure(plt: Any, figure: Any, path: str | Path) -> Path:
    """Save a figure (its suffix picks the format), creating the folder, and close it."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=130)
    plt.close(figure)
    return out


def plot_scores(results: SweepResults, path: str | Path) -> Path:
    """Draw one panel per arm: average score, min/max band and the guide lines; save it.

    :param results: from :func:`load_results`.
    :param path: the image file (its suffix picks the format: ``.png``, ``.pdf``, ``.svg``).
    :return: the path.
    """
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    arms = [arm for arm in results.arms if arm.n_epochs]
    figure, panels, columns = _panel_grid(plt, results, len(arms), 3.2, "score")
    for index, (arm, ax) in enumerate(zip(arms, panels, strict=True)):
        metrics = arm.metrics(results.threshold)
        assert metrics is not None
        curves = metrics.curves
        epochs = np.arange(1, curves.n_epochs + 1)
        ax.fill_between(epochs, curves.min, curves.max, color="tab:blue", alpha=0.25, linewidth=0, label="min-max")
        ax.plot(epochs, curves.mean, color="tab:blue", linewidth=1.4, label="average score")
        ax.axhline(metrics.asymptotic, color="red", linestyle="-", linewidth=1.0, label="asymptotic")
        ax.axhline(metrics.min_asymptotic, color="green", linestyle="--", linewidth=1.0, label="min. asymptotic")
        if metrics.time_to_threshold is not None:
            ax.axvline(
                metrics.time_to_threshold, color="black", linestyle="-.", linewidth=1.0, label="time to threshold"
            )
        letter = chr(ord("a") + index)
        done = f"{len(arm.finished)}/{len(arm.runs)} done" if len(arm.finished) < len(arm.runs) else ""
        runs = f"{len(arm.runs)} run{'' if len(arm.runs) == 1 else 's'}"
        ax.set_title(f"({letter}) {arm.label}  [{runs}{', ' + done if done else ''}]", fontsize=10)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlim(1, max(2, curves.n_epochs))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    handles, labels = panels[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5 if columns > 1 else 3), fontsize=8)
    figure.suptitle(f"{results.title}: score per epoch (threshold {results.threshold:g})", fontsize=11)
    figure.tight_layout(rect=(0, 0.08 if columns > 1 else 0.12, 1, 0.95))
    return _save_figure(plt, figure, path)


def plot_value_estimates(results: SweepResults, path: str | Path) -> Path:
    """Draw one panel per arm with the critic's value estimate per epoch of each of its runs; save it.

    The value estimate (``q_estimate`` of ``training.csv``) is the critic's value of the current policy on
    replay states. The y axis is symmetric-logarithmic, so that a critic that overestimates by orders of
    magnitude and one near the task's returns both show.

    :param results: from :func:`load_results`, with the runs' ``training.csv``.
    :param path: the image file (its suffix picks the format).
    :return: the path.
    :raises ValueError: when no run has a ``training.csv``.
    """
    arms = [arm for arm in results.arms if arm.value_estimates]
    if not arms:
        raise ValueError(f"no run of {results.root} has a {TRAINING_LOG} (scripts/collect_results.py writes them)")
    plt = _pyplot()
    figure, panels, _ = _panel_grid(plt, results, len(arms), 3.0, "value estimate")
    for index, (arm, ax) in enumerate(zip(arms, panels, strict=True)):
        for run, estimates in arm.value_estimates.items():
            label = f"{run} ({asymptotic_performance(arm.runs[run].mean):.2f})"
            ax.plot(np.arange(1, estimates.size + 1), estimates, linewidth=1.1, label=label)
        ax.set_yscale("symlog", linthresh=10.0)
        shown = f"{len(arm.value_estimates)} of {len(arm.runs)} runs"
        ax.set_title(f"({chr(ord('a') + index)}) {arm.label}  [{shown}]", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, title="run (asymptotic score)", title_fontsize=6, loc="upper left")
    figure.suptitle(f"{results.title}: the critic's value estimate of the policy per epoch", fontsize=11)
    figure.tight_layout(rect=(0, 0, 1, 0.95))
    return _save_figure(plt, figure, path)


def read_robustness_csv(path: str | Path) -> dict[str, list[tuple[float, float, float, float]]]:
    """Robustness rows by label: ``(mass_scale, score_mean, score_min, score_max)``, sorted by mass.

    :param path: a ``robustness.csv``.
    """
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    with open(path, newline="") as file:
        for row in csv.DictReader(file):
            series.setdefault(row["label"], []).append(
                (float(row["mass_scale"]), float(row["score_mean"]), float(row["score_min"]), float(row["score_max"]))
            )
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
        groups.setdefault(_arm_of(label), []).append(label)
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


def plot_robustness(csv_path: str | Path, path: str | Path, title: str = "robustness") -> Path:
    """Fig. 4: the average score over mass scales, error bars from the minimum to the maximum score.

    :param csv_path: a ``robustness.csv``.
    :param path: the image file.
    :param title: the figure's title.
    :return: the path.
    """
    plt = _pyplot()
    series = group_robustness(read_robustness_csv(csv_path))
    figure, ax = plt.subplots(figsize=(6, 3.8))
    colors = ["tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown"]
    for index, (group, points) in enumerate(series.items()):
        masses, means, lows, highs, counts = (np.array(column) for column in zip(*points, strict=True))
        label = group if counts.max() == 1 else f"{group} (mean of {counts.max()} policies, lowest-highest)"
        ax.errorbar(
            masses,
            means,
            yerr=[means - lows, highs - means],
            color=colors[index % len(colors)],
            marker="o",
            markersize=3,
            capsize=3,
            linewidth=1.2,
            label=label,
        )
    ax.set_xlabel("mass scale")
    ax.set_ylabel("score")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=11)
    figure.tight_layout()
    return _save_figure(plt, figure, path)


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
    """Holm-adjust the permutation p-values of a family of comparisons in place (:func:`~sb3_kreg.metrics.holm`).

    :param comparisons: the family (``None`` and comparisons without a p-value are not tests and left out).
    :return: the number of tests in the family.
    """
    tests = [(c, c.p_value) for c in comparisons if c is not None and c.p_value is not None]
    for (comparison, _), adjusted in zip(tests, holm([p for _, p in tests]), strict=True):
        comparison.holm = float(adjusted)
    return len(tests)


DELTA_METRICS = ("initial", "mean_score", "asymptotic", "min_asymptotic")


def _common_metrics(
    arm: ArmResults, reference: ArmResults | None, threshold: float, initial_skip: int = 0
) -> tuple[TransferMetrics, TransferMetrics] | None:
    """An arm's and the reference's metrics, both cut to their common epochs (``None``: nothing to compare)."""
    if reference is None or arm is reference:
        return None
    n = min(arm.n_epochs, reference.n_epochs)
    ours, theirs = arm.metrics(threshold, n, initial_skip), reference.metrics(threshold, n, initial_skip)
    return None if ours is None or theirs is None else (ours, theirs)


def _comparisons(both: tuple[TransferMetrics, TransferMetrics] | None) -> dict[str, Comparison | None]:
    """An arm's comparisons by metric (:data:`DELTA_METRICS`), from :func:`_common_metrics` (``None``: none)."""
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


def _arm_of(label: str) -> str:
    """The arm of a robustness label ``"<arm> (seed-<k>)"`` (the label itself otherwise)."""
    return re.sub(r" \(seed-\d+\)$", "", label)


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
        over_masses.setdefault(_arm_of(label), []).append(float(np.mean([point[1] for point in points])))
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
    :param common: each arm's and the reference's metrics over their common epochs (:func:`_common_metrics`).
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
    the observed Δ would need (:func:`~sb3_kreg.metrics.runs_needed`)."""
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
    would need. When the sweep recorded the paper's numbers (the arms' ``paper`` in the experiment file), a
    section puts them beside ours.

    :param results: from :func:`load_results`.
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
    common = {arm.name: _common_metrics(arm, ref_arm, threshold, skip) for arm in results.arms}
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
    lines += _primary_lines(results, common, primary)
    lines += _paper_lines(results, metrics, common, deltas)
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
                f"| {arm.label} | {run}{'' if run in arm.finished else ' (partial)'} | {m.n_epochs} | "
                f"{_time(run_ttt)} | {m.per_run_initial[index]:.3f} | "
                f"{m.per_run_mean_score[index]:.3f} | "
                f"{m.per_run_asymptotic[index]:.3f} | "
                f"{m.per_run_min_asymptotic[index]:.3f} | {best + 1} ({curves.mean[best]:.3f}) |"
                + (f" {_value_cell(arm.value_estimates.get(run), m.n_epochs)} |" if with_values else "")
            )
    if results.robustness_csv is not None:
        reference_label = ref_arm.label if ref_arm is not None else "reference"
        lines += ["", *robustness_markdown(results.robustness_csv, reference_label)]
    return "\n".join(lines + _figure_lines(results, figures)) + "\n"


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

    :param results: from :func:`load_results`.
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
