"""The keep-the-prior remedy the screens picked, learning on the real task (slow: two walker runs, about 6
minutes on 2 busy cores).

Run with ``make slow`` (``pytest -m slow``). The remedy: KRegTD3 with TD3+BC's normalised action-space pull
(``normalize_q``, ``kreg_space="actions"``, λ = 0.1) from θᴷ, after 10k steps of the prior acting and 10k
gradient steps of the critic alone. The first epoch after the first actor update is where fine-tuning throws
the strong prior away (on an AMD EPYC machine, every fine-tune run of the screens fell from 0.845 to 0.02–0.05
there, and the first screen's KRegDDPG runs with the same warm-up but no pull to 0.03–0.07), so a regression of
the remedy shows there first. Both runs are arms of the ``keep-prior-critic-screen`` experiment, seed 0, cut to
that epoch; on the machine that ran the screen they repeat its runs exactly (1.000 with the remedy, 0.024
without), and the bounds are wide because another CPU's rounding changes the walker's episodes.
"""

from __future__ import annotations

import pytest
from _tiny import all_score_rows

from sb3_kreg.cli import main
from sb3_kreg.config import load_experiment
from sb3_kreg.studies.retention import first_update_epoch

SCREEN = "keep-prior-critic-screen"


def _first_epoch_after_the_update(tmp_path, arm: str) -> tuple[float, float]:
    """The prior's score (epoch 0) and the score of the first epoch that follows an actor update, of the
    screen's arm, seed 0, trained only up to that epoch."""
    spec = load_experiment(SCREEN).spec(arm, 0)
    epoch = first_update_epoch(spec.hyperparams, spec.algo)
    assert epoch is not None
    run_dir = tmp_path / arm
    argv = ["train", "--experiment", SCREEN, "--arm", arm, "--seed", "0", "--run_dir", str(run_dir), "--quiet"]
    assert main([*argv, "--set", f"n_timesteps={epoch * spec.hyperparams['epoch_steps']}"]) == 0
    rows = {int(row["epoch"]): float(row["score_mean"]) for row in all_score_rows(run_dir)}
    assert max(rows) == epoch
    return rows[0], rows[epoch]


@pytest.mark.slow
def test_td3_bc_keeps_the_prior_through_its_first_updates_where_fine_tuning_loses_it(tmp_path):
    prior, kept = _first_epoch_after_the_update(tmp_path, "td3-bc")
    assert prior > 0.7  # the strong prior walks on the half-mass walker
    assert kept > 0.6 * prior, kept
    prior_again, lost = _first_epoch_after_the_update(tmp_path, "fine-tune")
    assert prior_again == prior and lost < 0.3 * prior, lost  # what the remedy is for: without it, the prior goes
