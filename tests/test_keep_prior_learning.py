"""A keep-the-prior remedy learning on the real task (slow: two walker runs, about 3 minutes on 2 cores).

Run with ``make slow`` (``pytest -m slow``). The remedy: KRegTD3 (twin critics) with the action-space pull from
θᴷ (``init_from_prior``, ``kreg_space="actions"``, λ = 2). The first epoch after the first actor update is where
fine-tuning throws the strong prior away (on an AMD EPYC machine, every fine-tune run of the screens fell from
0.845 to 0.01–0.05 there), so a regression of the remedy shows there first. Both runs are arms of the
``keep-prior-critic-screen`` experiment, seed 0, cut to that epoch; they repeat the screen's runs exactly on the
machine that ran it (0.918 with the remedy, 0.024 without), and the bounds are wide because another CPU's
rounding changes the walker's episodes.
"""

from __future__ import annotations

import pytest
from _tiny import all_score_rows

from sb3_kreg.cli import main

SCREEN = "keep-prior-critic-screen"


def _first_epoch_after_the_update(tmp_path, arm: str) -> tuple[float, float]:
    """The prior's score (epoch 0) and the score of the epoch that follows the first actor update (epoch 3:
    10k steps of warm-up, then 5000 steps of updates) of the screen's arm, seed 0."""
    run_dir = tmp_path / arm
    argv = ["train", "--experiment", SCREEN, "--arm", arm, "--seed", "0", "--run_dir", str(run_dir)]
    assert main([*argv, "--set", "n_timesteps=15000", "--quiet"]) == 0
    rows = {int(row["epoch"]): float(row["score_mean"]) for row in all_score_rows(run_dir)}
    return rows[0], rows[3]


@pytest.mark.slow
def test_the_action_space_pull_with_twin_critics_keeps_the_prior_where_fine_tuning_loses_it(tmp_path):
    prior, kept = _first_epoch_after_the_update(tmp_path, "td3-action-pull")
    assert prior > 0.7  # the strong prior walks on the half-mass walker
    assert kept > 0.6 * prior, kept
    prior_again, lost = _first_epoch_after_the_update(tmp_path, "fine-tune")
    assert prior_again == prior and lost < 0.3 * prior, lost  # what the remedy is for: without it, the prior goes
