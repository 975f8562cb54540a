# KRegTD3 (algo: kreg_td3) hyperparameters, in rl-zoo3's format: one entry per env id, read as
# it is by rl-zoo3 and by sb3-kreg train/sweep.
#
# Keys consumed by the loaders are those of kreg_ddpg.yml (scoring: a ScoreCallback entry); every other key
# is a KRegTD3 constructor argument (policy_delay, target_policy_noise, target_noise_clip, kreg_coef, prior, ...).
#
# The entries are kreg_ddpg.yml's, so that kreg_td3 and kreg_ddpg differ only in what TD3 adds: twin
# critics, policy_delay 2, target policy smoothing (noise 0.2 clipped at 0.5), SB3's TD3 defaults.
# rl-zoo3's TD3 entry for BipedalWalker-v3 has the same network, buffer, warm-up, noise and learning rate
# as its DDPG entry. The paper uses DDPG only; TD3 is our addition, against the critic's overestimation.

# The paper's walker, shared by the walker entries below.
sb3_kreg/BipedalWalkerMass-v0: &walker
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[400, 300])"
  gamma: 0.99  # paper; zoo: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: normal
  noise_std: 0.1
  learning_rate: !!float 1e-3
  train_freq: 1
  gradient_steps: 1
  critic_loss: huber
  huber_delta: 1.0
  # Fig. 2's transfer: prior from the original-mass walker, λ = 0.1 (the paper's best value)
  prior: walker-original-mass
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
  noise_type: normal
  noise_std: 0.1
  learning_rate: !!float 1e-3
  critic_loss: huber
  kreg_coef: 0.0
  callback:
    - sb3_kreg.callbacks.ScoreCallback:
        epoch_steps: 1000
        n_eval_episodes: 5
        score: normalized_return
        score_kwargs: {low: -1600, high: -150}

Pendulum-v1:
  <<: *pendulum
