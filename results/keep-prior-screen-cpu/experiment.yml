# Keep what the prior knows, screening: which fine-tuning remedy keeps the strong original-mass prior
# (walker-original-mass-strong, 0.91–0.97 on the half-mass walker before any update) once its actor learns?
# Registered on 2026-12-23, before the first run of this experiment (below).
#
#   sb3-kreg sweep keep-prior-screen --jobs 2      # 5 seeds per arm (resumable)
#
# The registration (fixed 2026-12-23, before the first run). Screening, not a test: 5 runs per arm, no p-values. Endpoint:
# retention = the lowest epoch-mean score from the first epoch in which the actor was updated (the epoch whose
# score follows the first actor update: learning_starts + critic_warmup_steps steps, then one more), divided by
# prior_score, the run's epoch-0 score (the prior itself, before any update, same episodes and seeds). Also
# reported: epochs below 0.8 × prior_score from that epoch on, and the mean score over those epochs.
# Selection rule for the confirmatory study: the arm with the highest median retention, ties (medians within
# 0.02) broken by the higher mean score over the epochs from the first actor update on; a second arm is taken
# when its median retention is also at least 0.5 and it uses another mechanism (buffer and critic warm-up;
# actor step size; action-space pull; residual). If no arm's median retention exceeds fine-tune's by 0.1, the
# stronger remedies (policy expansion, a trust region on the actor's action change, a conservative critic
# penalty) are screened before any confirmatory study. The action-space pull's λ = 2 is TD3+BC's α = 2.5
# rescaled: TD3+BC weighs −Q by α / E|Q| against a squared action error averaged over the action's 4 dimensions;
# our penalty sums over them, so with E|Q| ≈ 20 (a walking policy earns 15–30) λ = 20 / (2.5 · 4) = 2.
name: keep-prior-screen
description: >
  Fine-tuning the strong original-mass prior on the half-mass walker with the keep-the-prior options (prior
  steps, a critic warm-up, a small actor step, the action-space pull from θᴷ, a residual actor, TD3), every run
  going on for 40k steps after its actor's first update; the endpoint is the retention of the prior's score.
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
  warm-up:
    label: prior steps + critic warm-up
    prior_steps: 10000
    critic_warmup_steps: 10000
    n_timesteps: 60000
  small-step-1e-4:
    label: actor lr 1e-4
    actor_learning_rate: 0.0001
  small-step-1e-5:
    label: actor lr 1e-5
    actor_learning_rate: 0.00001
  warm-up-small-step:
    label: warm-up + actor lr 1e-5
    prior_steps: 10000
    critic_warmup_steps: 10000
    actor_learning_rate: 0.00001
    n_timesteps: 60000
  warm-up-wide-noise:
    label: warm-up, prior noise 0.3
    prior_steps: 10000
    prior_noise: 0.3
    critic_warmup_steps: 10000
    n_timesteps: 60000
  action-pull:
    label: action-space pull from θᴷ (λ = 2)
    kreg_space: actions
    kreg_coef: 2.0
  residual:
    label: residual (λ = 2)
    init_from_prior: false
    residual: true
    kreg_space: actions
    kreg_coef: 2.0
  td3-fine-tune:
    label: KRegTD3 fine-tune
    algo: kreg_td3
