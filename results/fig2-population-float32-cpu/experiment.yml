# Not in the paper: Fig. 2's reference and λ = 0.1 arms trained by the population backend in float32 (the
# population's default precision), with the compiled update. The question: does a population of runs
# trained together (one batched update for all members) learn as the single runs of fig2's CPU preset do?
# fig2-population asks the same in bf16; this one separates the population from the precision. Same env,
# prior, hyperparameters and seeds as fig2's cpu preset; compare with results/fig2-cpu.
#
#   sb3-kreg sweep fig2-population-float32 --backend population --population-size 5 --jobs 2 --compile
#
# Analysis, fixed on 2026-12-16 before the first of these runs started, as fig2-population's: per arm,
# population minus the committed single runs (results/fig2-cpu, same seeds 0-4): the difference of the arm
# means of (1) the mean score over the 24 epochs (primary) and (2) the asymptotic score (mean of the last
# 25% of epochs), each with Welch 95% and 90% t-intervals and a bootstrap interval, and a two-sided exact
# permutation test; the 4 tests (2 arms x 2 endpoints) Holm-corrected. Equivalence margin: +-0.10 on the
# 0..1 score: "equivalent" only where the 90% Welch interval lies inside +-0.10 (TOST at 5%); "different"
# where the Holm-adjusted p < 0.05; otherwise "not shown either way".
#
#   python scripts/compare_sweeps.py results/fig2-population-float32-cpu results/fig2-cpu \
#       --arms reference kreg-0.1 --margin 0.10 --output results/fig2-population-float32-cpu/compare-fig2-cpu.md
name: fig2-population-float32
description: >
  Fig. 2's reference and λ = 0.1 arms (half-mass walker, prior from the original-mass walker) trained as
  populations in float32 with the compiled update, to compare with the single runs of fig2's cpu preset.
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
presets:
  cpu:
    description: >
      fig2's CPU preset (5 repetitions × 120k steps = 24 epochs of 5000 steps, 10 evaluation episodes per
      epoch, [400, 300] networks), float32; two populations of 5 with --jobs 2.
    seeds: 5
    hyperparams:
      n_timesteps: 120000
      buffer_size: 120000
      callback:
        - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 5000, n_eval_episodes: 10}
arms:
  reference:
    label: reference (population, float32)
    prior: null
    kreg_coef: 0.0
  kreg-0.1:
    label: λ = 0.1 (population, float32)
    kreg_coef: 0.1
