# KRegSAC (algo: kreg_sac) hyperparameters, in rl-zoo3's format: one entry per env id, read as it is by
# rl-zoo3 and by sb3-kreg train/sweep.
#
# Keys consumed by the loaders are those of kreg_ddpg.yml (scoring: a ScoreCallback entry); every other key is a KRegSAC constructor
# argument (ent_coef, target_update_interval, kreg_coef, kreg_space, prior, ... included).
#
# The walker entries take rl-zoo3's SAC entry for BipedalWalker-v3 (learning rate 7.3e-4, buffer 3e5,
# batch 256, tau 0.02, automatic entropy coefficient) with the paper's γ = 0.99, network [400, 300] and
# one gradient step per env step (zoo: 64 every 64, with gSDE). SAC explores with its own stochastic
# policy: no action noise. The shipped priors are DDPG actors, whose weights do not correspond to a SAC
# actor's, so the walker entries regularize in the action space (kreg_space: actions, see docs/priors.md).

# The paper's walker, shared by the walker entries below.
sb3_kreg/BipedalWalkerMass-v0: &walker
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[400, 300])"
  gamma: 0.99  # paper; zoo: 0.98
  buffer_size: 300000
  learning_starts: 10000
  batch_size: 256
  learning_rate: !!float 7.3e-4
  tau: 0.02
  ent_coef: auto
  train_freq: 1
  gradient_steps: 1
  critic_loss: huber
  huber_delta: 1.0
  # Fig. 2's transfer: prior from the original-mass walker, in the action space
  prior: walker-original-mass
  kreg_space: actions
  kreg_coef: 0.1
  # the paper's score, 10 deterministic episodes every 2000 steps (an epoch)
  callback:
    - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 2000, n_eval_episodes: 10, score: bipedal}

# Fig. 2's target task: half the mass, prior learned on the original mass.
sb3_kreg/BipedalWalkerHalfMass-v0:
  <<: *walker

# Fig. 3's target task: the original mass, prior learned on half the mass.
sb3_kreg/BipedalWalkerOriginalMass-v0:
  <<: *walker
  prior: walker-half-mass

# Gymnasium's own walker has the original mass.
BipedalWalker-v3:
  <<: *walker
  prior: walker-half-mass

# Small and fast, for smoke tests and examples; no shipped prior, so no regularizer unless you pass one.
sb3_kreg/PendulumMass-v0: &pendulum
  n_timesteps: 20000
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[64, 64])"
  gamma: 0.98
  buffer_size: 20000
  learning_starts: 1000
  learning_rate: !!float 1e-3
  critic_loss: huber
  kreg_coef: 0.0
  callback:
    - sb3_kreg.callbacks.ScoreCallback:
        {epoch_steps: 1000, n_eval_episodes: 5, score: normalized_return, score_kwargs: {low: -1600, high: -150}}

Pendulum-v1:
  <<: *pendulum
