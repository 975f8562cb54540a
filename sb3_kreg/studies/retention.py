"""How much of the prior a run keeps once it learns: retention, measured in every run that starts from a prior.

A run records its initial policy's score before any update as epoch 0 (:class:`~sb3_kreg.callbacks.ScoreCallback`):
when the run starts from a prior (``init_from_prior``, ``residual``), that is the prior's own score on the
target task, ``prior_score``. From the first epoch whose score follows an actor update on (the first update
epoch, :func:`first_update_epoch`):

- ``retention``: the lowest epoch-mean score, divided by ``prior_score`` (1: never lost any of it; 0.04 / 0.91:
  the collapse of naive fine-tuning);
- ``epochs_below``: how many epochs score below ``0.8 × prior_score``;
- ``mean_after``: the mean epoch-mean score over those epochs.

The paper's metrics (:mod:`sb3_kreg.studies.metrics`) count epochs from 1 and never include epoch 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "KEPT_FRACTION",
    "RETENTION_FRACTION",
    "RETENTION_HEADING",
    "Retention",
    "first_update_epoch",
    "retention_markdown",
    "run_retention",
    "starts_from_prior",
]

#: ``epochs_below`` counts the epochs scoring below this fraction of ``prior_score``.
RETENTION_FRACTION = 0.8
#: A run keeps its prior when its retention is at least this (the report counts those runs).
KEPT_FRACTION = 0.9


@dataclass(frozen=True)
class Retention:
    """One run's retention of its prior (see the module's docstring).

    :param prior_score: the epoch-0 score (the prior, before any update).
    :param first_epoch: the first epoch whose score follows an actor update.
    :param retention: the lowest epoch-mean score from ``first_epoch`` on, over ``prior_score``.
    :param epochs_below: epochs from ``first_epoch`` on below ``RETENTION_FRACTION × prior_score``.
    :param mean_after: the mean epoch-mean score from ``first_epoch`` on.
    :param n_epochs: the epochs from ``first_epoch`` on.
    """

    prior_score: float
    first_epoch: int
    retention: float
    epochs_below: int
    mean_after: float
    n_epochs: int


def first_update_epoch(hyperparams: Mapping[str, Any], algo: str = "kreg_ddpg") -> int | None:
    """The first epoch whose score follows an actor update, from a run's hyperparameters.

    SB3 trains once more than ``learning_starts`` steps are collected; the first ``critic_warmup_steps``
    gradient steps leave the actor alone, and TD3 updates it every ``policy_delay``-th step. With one gradient
    step per environment step (``train_freq: 1``, ``gradient_steps: 1``, the walker's) the first actor update is
    taken after step ``learning_starts + u`` (``u``: the first update that moves the actor), and epoch ``e`` is
    scored at step ``e · epoch_steps``, before that step's update.

    :param hyperparams: the run's hyperparameters (``config.yml``'s ``hyperparams``).
    :param algo: the run's algorithm.
    :return: the epoch, or ``None`` where the hyperparameters do not say (other train frequencies).
    """
    epoch_steps = hyperparams.get("epoch_steps")
    if not isinstance(epoch_steps, int) or epoch_steps < 1:
        return None
    if hyperparams.get("train_freq", 1) not in (1, [1, "step"]) or hyperparams.get("gradient_steps", 1) not in (1,):
        return None
    learning_starts = int(hyperparams.get("learning_starts", 100))
    warmup = int(hyperparams.get("critic_warmup_steps") or 0)
    delay = int(hyperparams.get("policy_delay", 2)) if algo == "kreg_td3" else 1
    update = max(1, warmup + 1)
    update = math.ceil(update / delay) * delay  # the first update that is an actor update
    step = learning_starts + update  # the step after which that update is taken
    return step // epoch_steps + 1


def starts_from_prior(hyperparams: Mapping[str, Any]) -> bool:
    """Whether a run's initial policy is its prior (``init_from_prior`` or ``residual`` with a prior)."""
    return hyperparams.get("prior") is not None and bool(
        hyperparams.get("init_from_prior") or hyperparams.get("residual")
    )


def run_retention(
    prior_score: float, mean_curve: np.ndarray, first_epoch: int, fraction: float = RETENTION_FRACTION
) -> Retention | None:
    """A run's retention from its epoch-0 score and its epoch-mean curve (epoch 1 first).

    :param prior_score: the epoch-0 score.
    :param mean_curve: the epoch-mean scores of epochs 1, 2, ...
    :param first_epoch: the first epoch whose score follows an actor update.
    :param fraction: ``epochs_below`` counts the epochs below ``fraction × prior_score``.
    :return: the retention, ``None`` when the run has no epoch from ``first_epoch`` on, or ``prior_score`` is
        not positive (a ratio to it says nothing).
    """
    after = np.asarray(mean_curve, dtype=np.float64)[first_epoch - 1 :]
    if after.size == 0 or not (math.isfinite(prior_score) and prior_score > 0):
        return None
    return Retention(
        prior_score=float(prior_score),
        first_epoch=first_epoch,
        retention=float(after.min() / prior_score),
        epochs_below=int(np.sum(after < fraction * prior_score)),
        mean_after=float(after.mean()),
        n_epochs=int(after.size),
    )


RETENTION_HEADING = "## Retention of the prior"


def retention_markdown(arms: Sequence[tuple[str, Mapping[str, Retention]]]) -> list[str]:
    """The report's retention section: per arm, ``prior_score``, retention and the epochs below 0.8 of it.

    :param arms: ``(label, retention by run)`` per arm, in the report's order; arms without runs that start
        from a prior are left out.
    :return: the section's lines (none when no arm has a retention).
    """
    from sb3_kreg.studies.statistics import t_ci  # here: the statistics module (and scipy) is only needed to report

    names = {label: list(by_run) for label, by_run in arms if by_run}  # in the arm's run order (by seed)
    rows = [(label, list(by_run.values())) for label, by_run in arms if by_run]
    if not rows:
        return []

    def summary(values: np.ndarray, digits: int = 3) -> str:
        mean = float(values.mean())
        if values.size < 2:
            return f"{mean:.{digits}f}"
        low, high = t_ci(values)
        return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"

    lines = [
        "",
        RETENTION_HEADING,
        "",
        "For the runs that start from their prior: prior score, the epoch-0 score (the prior itself, before any "
        "update, on the same evaluation episodes as every epoch); from the first epoch whose score follows an actor "
        "update on: retention, the lowest epoch-mean score over the prior score (median [min, max] over runs, and "
        f"the mean with its 95 % t interval); epochs below {RETENTION_FRACTION:g} × the prior score (mean over runs, "
        "of how many epochs); and the mean score over those epochs [95 % t interval]. A run keeps its prior when its "
        f"retention is at least {KEPT_FRACTION:g}.",
        "",
        "| arm | runs | prior score | from epoch | retention: median [min, max] | retention: mean [95 % t] | "
        f"runs keeping ≥ {KEPT_FRACTION:g} | epochs < {RETENTION_FRACTION:g} × prior | mean score after |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, runs in rows:
        retention = np.array([run.retention for run in runs])
        below = np.array([run.epochs_below for run in runs], dtype=np.float64)
        epochs = sorted({run.n_epochs for run in runs})
        first = sorted({run.first_epoch for run in runs})
        lines.append(
            f"| {label} | {len(runs)} | {summary(np.array([run.prior_score for run in runs]))} | "
            f"{', '.join(map(str, first))} | {np.median(retention):.3f} [{retention.min():.3f}, "
            f"{retention.max():.3f}] | {summary(retention)} | {int(np.count_nonzero(retention >= KEPT_FRACTION))} of "
            f"{len(runs)} | {below.mean():.1f} of {'/'.join(map(str, epochs))} | "
            f"{summary(np.array([run.mean_after for run in runs]))} |"
        )
    lines += ["", "Retention per run:", ""]
    for label, runs in rows:
        each = ", ".join(f"{name} {run.retention:.3f}" for name, run in zip(names[label], runs, strict=True))
        lines.append(f"- {label}: {each}")
    return lines
