"""The paper's figures from :func:`~sb3_kreg.studies.results.load_results`, drawn with matplotlib's Agg backend (no
display needed).

- :func:`plot_scores`: one panel per arm (as Fig. 2 and 3): the average score with the band between the
  average minimum and average maximum score over epochs, and the guide lines: time-to-threshold (black
  dash-dotted), asymptotic performance (red solid), minimum asymptotic performance (green dashed).
- :func:`plot_robustness`: Fig. 4, the average score over mass scales with min/max error bars per policy.
- :func:`plot_value_estimates`: the critic's value estimate per epoch of every run (from ``training.csv``).
- :func:`pyplot`: matplotlib's ``pyplot`` on the Agg backend, for figures of one's own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_kreg.runs.training_log import TRAINING_LOG
from sb3_kreg.studies.metrics import asymptotic_performance
from sb3_kreg.studies.results import SweepResults, group_robustness, read_robustness_csv

__all__ = ["plot_command", "plot_robustness", "plot_scores", "plot_value_estimates", "pyplot"]


def pyplot() -> Any:
    """matplotlib's ``pyplot``, on the Agg backend (files only, no display)."""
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


def _panel_title(index: int, label: str, note: str, width: int = 52) -> str:
    """A panel's title, ``(a) label  [note]``, wrapped onto lines of about ``width`` characters so that the titles
    of neighbouring panels never run into each other (the note stays on one line)."""
    import textwrap

    note = note.replace(" ", "\u00a0")  # textwrap does not break at a no-break space
    return "\n".join(textwrap.wrap(f"({chr(ord('a') + index)}) {label}  [{note}]", width=width))


def _save_figure(plt: Any, figure: Any, path: str | Path) -> Path:
    """Save a figure (its suffix picks the format), creating the folder, and close it."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=130)
    plt.close(figure)
    return out


def plot_scores(results: SweepResults, path: str | Path) -> Path:
    """Draw one panel per arm: average score, min/max band and the guide lines; save it.

    :param results: from :func:`~sb3_kreg.studies.results.load_results`.
    :param path: the image file (its suffix picks the format: ``.png``, ``.pdf``, ``.svg``).
    :return: the path.
    """
    plt = pyplot()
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
        done = f"{len(arm.finished)}/{len(arm.runs)} done" if len(arm.finished) < len(arm.runs) else ""
        runs = f"{len(arm.runs)} run{'' if len(arm.runs) == 1 else 's'}"
        ax.set_title(_panel_title(index, arm.label, runs + (", " + done if done else "")), fontsize=10)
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

    :param results: from :func:`~sb3_kreg.studies.results.load_results`, with the runs' ``training.csv``.
    :param path: the image file (its suffix picks the format).
    :return: the path.
    :raises ValueError: when no run has a ``training.csv``.
    """
    arms = [arm for arm in results.arms if arm.value_estimates]
    if not arms:
        raise ValueError(f"no run of {results.root} has a {TRAINING_LOG} (sb3-kreg collect writes them)")
    plt = pyplot()
    figure, panels, _ = _panel_grid(plt, results, len(arms), 3.0, "value estimate")
    for index, (arm, ax) in enumerate(zip(arms, panels, strict=True)):
        for run, estimates in arm.value_estimates.items():
            label = f"{run} ({asymptotic_performance(arm.runs[run].mean):.2f})"
            ax.plot(np.arange(1, estimates.size + 1), estimates, linewidth=1.1, label=label)
        ax.set_yscale("symlog", linthresh=10.0)
        shown = f"{len(arm.value_estimates)} of {len(arm.runs)} runs"
        ax.set_title(_panel_title(index, arm.label, shown), fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, title="run (asymptotic score)", title_fontsize=6, loc="upper left")
    figure.suptitle(f"{results.title}: the critic's value estimate of the policy per epoch", fontsize=11)
    figure.tight_layout(rect=(0, 0, 1, 0.95))
    return _save_figure(plt, figure, path)


def plot_retention(results: SweepResults, path: str | Path) -> Path:
    """Draw one panel per arm whose runs start from their prior: the mean over runs of the epoch-mean score
    with its 95 % t band, epoch 0 (the prior, before any update) included, the runs' mean prior score as a
    line and the first epoch that follows an actor update; save it.

    :param results: from :func:`~sb3_kreg.studies.results.load_results`.
    :param path: the image file (its suffix picks the format).
    :return: the path.
    :raises ValueError: when no run starts from its prior with an epoch-0 score.
    """
    from sb3_kreg.studies.statistics import t_ci

    arms = [arm for arm in results.arms if arm.retention]
    if not arms:
        raise ValueError(f"no run of {results.root} starts from its prior with an epoch-0 score")
    plt = pyplot()
    figure, panels, _ = _panel_grid(plt, results, len(arms), 3.0, "score")
    for index, (arm, ax) in enumerate(zip(arms, panels, strict=True)):
        names = [name for name in arm.runs if name in arm.retention]
        n = min(arm.runs[name].n_epochs for name in names)
        curves = np.array([[arm.retention[name].prior_score, *arm.runs[name].mean[:n]] for name in names])
        epochs = np.arange(0, n + 1)
        mean = curves.mean(axis=0)
        if len(names) > 1:
            bands = np.array([t_ci(curves[:, epoch]) for epoch in range(n + 1)])
            ax.fill_between(epochs, bands[:, 0], bands[:, 1], color="tab:blue", alpha=0.25, linewidth=0, label="95 % t")
        ax.plot(epochs, mean, color="tab:blue", linewidth=1.4, marker=".", label="mean over runs")
        ax.axhline(curves[:, 0].mean(), color="black", linestyle="--", linewidth=1.0, label="prior score")
        first = min(arm.retention[name].first_epoch for name in names)
        ax.axvline(first, color="red", linestyle=":", linewidth=1.0, label="first epoch after an actor update")
        ax.set_title(_panel_title(index, arm.label, f"{len(names)} run{'' if len(names) == 1 else 's'}"), fontsize=10)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    handles, labels = panels[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    figure.suptitle(f"{results.title}: score per epoch from the prior (epoch 0)", fontsize=11)
    figure.tight_layout(rect=(0, 0.06, 1, 0.95))
    return _save_figure(plt, figure, path)


def plot_mean_scores(results: SweepResults, path: str | Path) -> Path:
    """Draw every arm on one panel: the mean over its runs of the epoch-mean score with its 95 % t band, and the
    prior's score (the mean epoch-0 score of the runs that start from their prior) as a line; save it.

    :param results: from :func:`~sb3_kreg.studies.results.load_results`.
    :param path: the image file (its suffix picks the format).
    :return: the path.
    :raises ValueError: when no arm has a scored epoch.
    """
    from matplotlib.ticker import MaxNLocator

    from sb3_kreg.studies.statistics import t_ci

    arms = [arm for arm in results.arms if arm.n_epochs]
    if not arms:
        raise ValueError(f"no run of {results.root} has a scored epoch")
    plt = pyplot()
    figure, ax = plt.subplots(figsize=(7.5, 4.4))
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray"]
    for index, arm in enumerate(arms):
        names = list(arm.runs)
        n = min(arm.runs[name].n_epochs for name in names)
        curves = np.array([arm.runs[name].mean[:n] for name in names])
        epochs = np.arange(1, n + 1)
        color = colors[index % len(colors)]
        if len(names) > 1:
            bands = np.array([t_ci(curves[:, epoch]) for epoch in range(n)])
            ax.fill_between(epochs, bands[:, 0], bands[:, 1], color=color, alpha=0.18, linewidth=0)
        ax.plot(epochs, curves.mean(axis=0), color=color, linewidth=1.4, label=f"{arm.label} ({len(names)} runs)")
    priors = [retention.prior_score for arm in arms for retention in arm.retention.values()]
    if priors:
        ax.axhline(float(np.mean(priors)), color="black", linestyle="--", linewidth=1.0, label="prior score (epoch 0)")
    ax.set_xlabel("epoch" + (f" ({results.epoch_steps} steps)" if results.epoch_steps else ""))
    ax.set_ylabel("score")
    ax.set_ylim(-0.02, 1.02)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.set_title(f"{results.title}: mean score per epoch, 95 % t band over runs", fontsize=11)
    handles, labels = ax.get_legend_handles_labels()
    rows = math.ceil(len(labels) / 2)
    figure.set_size_inches(7.5, 4.0 + 0.22 * rows)
    figure.legend(handles, labels, loc="lower center", ncol=2, fontsize=8)  # below the panel: no curve hidden
    figure.tight_layout(rect=(0, (0.1 + 0.22 * rows) / (4.0 + 0.22 * rows), 1, 1))
    return _save_figure(plt, figure, path)


def plot_robustness(csv_path: str | Path, path: str | Path, title: str = "robustness") -> Path:
    """Fig. 4: the average score over mass scales, error bars from the minimum to the maximum score.

    :param csv_path: a ``robustness.csv``.
    :param path: the image file.
    :param title: the figure's title.
    :return: the path.
    """
    plt = pyplot()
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


def plot_command(
    root: str | Path,
    output: str | Path | None = None,
    fmt: str = "png",
    threshold: float | None = None,
    finished_only: bool = False,
    seeds: Sequence[int] | None = None,
) -> int:
    """``sb3-kreg plot``: draw a sweep folder's figures (scores; value estimates, retention with every arm's mean
    score on one panel, and robustness, where the sweep has them) and print their paths.

    :param root: the sweep folder (or a run folder).
    :param output: the figures' folder (default ``<root>/figures``).
    :param fmt: the image format (``png``, ``pdf``, ``svg``).
    :param threshold: the time-to-threshold threshold (default: the sweep's).
    :param finished_only: only finished runs.
    :param seeds: only the runs of these seeds (``None``: every run), e.g. one look of a staged study.
    :return: the exit status, 0.
    """
    from sb3_kreg.runs.run_folder import FIGURES
    from sb3_kreg.studies.results import load_sweep_results

    results = load_sweep_results(root, finished_only, threshold, seeds)
    folder = Path(output) if output else results.root / FIGURES
    written = [plot_scores(results, folder / f"scores.{fmt}")] if results.arms else []
    if any(arm.value_estimates for arm in results.arms):
        written.append(plot_value_estimates(results, folder / f"value_estimates.{fmt}"))
    if any(arm.retention for arm in results.arms):
        written.append(plot_retention(results, folder / f"retention.{fmt}"))
        written.append(plot_mean_scores(results, folder / f"mean_scores.{fmt}"))
    if results.robustness_csv is not None:
        written.append(
            plot_robustness(
                results.robustness_csv, folder / f"robustness.{fmt}", f"{results.title}: score by mass scale"
            )
        )
    for path in written:
        print(f"wrote {path}")
    return 0
