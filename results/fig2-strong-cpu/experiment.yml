# A decisive Fig. 2: the λ = 0.1 transfer to the half-mass walker with a strong original-mass prior
# (walker-original-mass-strong, ≥ 0.8 on its own task), against learning from scratch and naive fine-tuning.
# The analysis below was fixed on 2026-12-16, before the first run of this experiment.
#
#   sb3-kreg sweep fig2-strong --jobs 2          # stage 1: 10 seeds per arm (resumable)
#   sb3-kreg sweep fig2-strong --seeds 10 11 …   # later stages: more seeds, same folder
name: fig2-strong
description: >
  Fig. 2's transfer (half-mass walker, λ = 0.1) with a strong original-mass prior, pre-registered endpoints
  and staged seeds, to decide whether the knowledge regularizer learns faster than from scratch.
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
hyperparams:
  prior: walker-original-mass-strong
analysis:
  registered: "2026-12-16"
  primary: mean_score          # "faster": the mean score over all epochs of a run (area under its curve)
  secondary: [asymptotic, min_asymptotic]   # tested in this order, each only if the one before it holds
  comparisons: [kreg-0.1, fine-tune]        # each against the reference; Holm over the two comparisons
  test: permutation+welch      # two-sided permutation test of the difference of arm means (exact, or
                               # Monte-Carlo with 100 000 splits) and a Welch 95 % t-interval beside it
  order: fixed                 # fixed-sequence testing within a comparison: primary first
  alpha: 0.05
  stages: [10, 20, 50]         # report at 10 runs per arm, continue to 20, then up to 50 if the interim
                               # spread says the asymptote needs it (the third look's rule: notes)
  notes: >
    Initial performance counts only the epochs after learning_starts. kreg-0.01 is exploratory (not in the
    family). A verdict is worded no stronger than the Holm-adjusted p and the t-interval allow.
    The third look (added 2026-12-17, before the first look): at the 20-run look, the report's runs per arm
    that the paper's asymptotic Δ for λ = 0.1 (+0.13) would need at the look's spread decides it; 20 or
    fewer: no third look; otherwise that number rounded up to a multiple of 10, at least 30 and at most 50,
    which replaces 50 in stages (still three looks, each at alpha / 3).
presets:
  cpu:
    description: >
      300k steps per run (60 epochs of 5000 steps, 10 evaluation episodes each), the paper's [400, 300]
      networks; 10 seeds per arm in the first stage.
    seeds: 10
    arms: [reference, kreg-0.1, fine-tune]
    hyperparams:
      n_timesteps: 300000
      buffer_size: 300000
      epoch_steps: 5000
      n_eval_episodes: 10
arms:
  reference:
    label: reference
    paper: {figure: Fig. 2a, threshold: 0.9, time_to_threshold: never, claim: never exceeds 0.9}
    prior: null
    kreg_coef: 0.0
  kreg-0.1:
    label: λ = 0.1
    paper:
      figure: Fig. 2c
      threshold: 0.9
      time_to_threshold: 148
      asymptotic_delta: 0.13
      min_asymptotic_delta: 0.29
      claim: the best λ; average minimum score ≈ 0.95 around epoch 370
    kreg_coef: 0.1
  fine-tune:
    label: fine-tune
    init_from_prior: true
    kreg_coef: 0.0
  kreg-0.01:
    label: λ = 0.01 (exploratory)
    kreg_coef: 0.01
