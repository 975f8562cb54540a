# Keep what the prior knows, second screen: remedies for the critic. In the first screen (keep-prior-screen) the
# action-space pull from θᴷ and the residual actor walked at 0.8–1.0 of the prior's score for 4–5 epochs after
# their first actor update (seeds 0–2), then fell to 0.03–0.09; in most of those runs the fall came as the critic's
# value estimate climbed past the 15–30 a walking policy earns (its epoch means at the fall: 31, 140, 93 with the
# pull; 32, 64, 45 with the residual), and it kept climbing after. The small actor step only slowed the loss. So
# this screen tries what holds the critic or keeps the pull's weight against it: TD3's twin critics, TD3+BC's
# normalised critic term, and a conservative critic penalty off the data's actions (exploratory reasoning from 6
# runs; the screen itself decides nothing about the mechanism).
# Registered on 2026-12-24, before the first run of this experiment (below).
#
#   sb3-kreg sweep keep-prior-critic-screen --jobs 2      # 5 seeds per arm (resumable)
#
# The registration (fixed 2026-12-24, before the first run). Screening, not a test: 5 runs per arm, no p-values.
# Protocol, endpoint and selection rule are the first screen's (keep-prior-screen.yml), so that the arms of both
# screens are read together: retention = the lowest epoch-mean score from the first epoch whose score follows an
# actor update, divided by prior_score (the run's epoch-0 score). Also reported: epochs below 0.8 × prior_score
# from that epoch on, and the mean score over those epochs.
# fine-tune is rerun here, at this commit, as this screen's baseline; if its 5 runs record the same scores.csv as
# the first screen's fine-tune runs of the same seeds, the code the two screens ran is the same for fine-tuning.
# Selection rule for the confirmatory study, over the arms of both screens: the arm with the highest median
# retention, ties (medians within 0.02) broken by the higher mean score over the epochs from the first actor
# update on; a second arm is taken when its median retention is also at least 0.5 and it uses another mechanism
# (buffer and critic warm-up; actor step size; action-space pull or residual; the critic: twin critics,
# normalised critic term, conservative penalty). The pick goes to the confirmatory study only if its median
# retention exceeds fine-tune's by 0.1; otherwise no remedy is confirmed, and the results page says so.
# Settings: λ = 2 for the action-space pull and the residual (the first screen's, TD3+BC's α = 2.5 for
# E|Q| ≈ 20); with normalize_q the critic term is about 1, so TD3+BC's α = 2.5 itself gives λ = 1 / (2.5 · 4) = 0.1
# (TD3+BC averages the squared action error over the 4 action dimensions, our penalty sums them), after the
# first screen's warm-up (prior steps and critic warm-up, 10k each) so that the first actor steps divide by the
# values of a trained critic, not by a fresh critic's near-zero ones. conservative_coef α = 1: the penalty's
# gradient on a value is then as large as that of a TD error at the Huber bound (σ = 1).
name: keep-prior-critic-screen
description: >
  Fine-tuning the strong original-mass prior on the half-mass walker with remedies for the critic (TD3's twin
  critics with the action-space pull or the residual actor, TD3+BC's normalised critic term, a conservative
  critic penalty), every run going on for 40k steps after its actor's first update; the endpoint is the
  retention of the prior's score.
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: fine-tune
hyperparams:
  prior: walker-original-mass-strong
  init_from_prior: true
  kreg_coef: 0.0
  learning_starts: 10000
  epoch_steps: 5000
  n_eval_episodes: 10
  buffer_size: 300000
  # 10k steps of SB3's warm-up, then 40k steps after the first actor update
  n_timesteps: 50000
presets:
  cpu:
    description: >
      Epochs of 5000 steps with 10 evaluation episodes, the paper's [400, 300] networks; 40k steps after each
      run's first actor update; 5 seeds per arm.
    seeds: 5
arms:
  fine-tune:
    label: fine-tune
  td3-action-pull:
    label: KRegTD3, action-space pull from θᴷ (λ = 2)
    algo: kreg_td3
    kreg_space: actions
    kreg_coef: 2.0
  td3-residual:
    label: KRegTD3, residual (λ = 2)
    algo: kreg_td3
    init_from_prior: false
    residual: true
    kreg_space: actions
    kreg_coef: 2.0
  td3-bc:
    label: KRegTD3, warm-up + normalised pull (TD3+BC, λ = 0.1)
    algo: kreg_td3
    kreg_space: actions
    kreg_coef: 0.1
    normalize_q: true
    prior_steps: 10000
    critic_warmup_steps: 10000
    n_timesteps: 60000
  action-pull-conservative:
    label: action-space pull (λ = 2) + conservative critic (α = 1)
    kreg_space: actions
    kreg_coef: 2.0
    conservative_coef: 1.0
