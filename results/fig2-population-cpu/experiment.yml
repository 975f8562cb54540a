# Not in the paper: Fig. 2's reference and λ = 0.1 arms trained by the population backend, in bf16.
# The question: does a population of runs trained together (one batched update for all members, bf16
# matrix work with float32 weights, Adam and losses) learn as the single float32 runs of fig2's CPU preset
# do? Same env, prior, hyperparameters and seeds as fig2's cpu preset; compare with results/fig2-cpu.
#
#   sb3-kreg sweep fig2-population --backend population --population-size 5 --jobs 2
#
# Analysis, fixed on 2026-12-16 before any of these runs had finished. Per arm, population (bf16) minus the
# committed single float32 runs (results/fig2-cpu, same seeds 0-4): the difference of the arm means of
# (1) the mean score over the 24 epochs (primary) and (2) the asymptotic score (mean of the last 25% of
# epochs), each with a Welch t-interval and a bootstrap interval, and a two-sided permutation test; the
# 4 tests (2 arms x 2 endpoints) Holm-corrected. Equivalence margin: +-0.10 on the 0..1 score. "Equivalent"
# only where the 90% Welch interval of the difference lies inside +-0.10 (TOST at 5%); "different" where
# the Holm-adjusted p < 0.05; otherwise "not shown either way" (5 runs per arm cannot show equivalence to
# 0.10 unless the runs vary little).
name: fig2-population
description: >
  Fig. 2's reference and λ = 0.1 arms (half-mass walker, prior from the original-mass walker) trained as
  populations in bf16, to compare with the single float32 runs of fig2's cpu preset.
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
presets:
  cpu:
    description: >
      fig2's CPU preset (5 repetitions × 120k steps = 24 epochs of 5000 steps, 10 evaluation episodes per
      epoch, [400, 300] networks) with precision bf16; two populations of 5 with --jobs 2.
    seeds: 5
    hyperparams:
      n_timesteps: 120000
      buffer_size: 120000
      precision: bf16
      callback:
        - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 5000, n_eval_episodes: 10}
arms:
  reference:
    label: reference (population, bf16)
    prior: null
    kreg_coef: 0.0
  kreg-0.1:
    label: λ = 0.1 (population, bf16)
    kreg_coef: 0.1
