# Stock SB3 TD3 (algo: td3) hyperparameters, in rl-zoo3's format: one entry per env id, read as
# it is by rl-zoo3 and by sb3-kreg train/sweep.
#
# The TD3 counterpart of ddpg.yml (the same entries; TD3's own defaults for policy_delay and target
# policy smoothing). Keys consumed by the loaders are those of kreg_ddpg.yml (scoring: a ScoreCallback
# entry); every other key is a TD3 constructor argument.

# rl-zoo3's DDPG and TD3 entries for BipedalWalker-v3 (the same settings), with the paper's gamma (0.99; the zoo: 0.98).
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
  callback:
    - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 2000, n_eval_episodes: 10, score: bipedal}

sb3_kreg/BipedalWalkerHalfMass-v0:
  <<: *walker

sb3_kreg/BipedalWalkerOriginalMass-v0:
  <<: *walker

# rl-zoo3's entry as it is (gamma 0.98), to compare with the zoo's published results.
BipedalWalker-v3:
  <<: *walker
  gamma: 0.98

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
  callback:
    - sb3_kreg.callbacks.ScoreCallback:
        epoch_steps: 1000
        n_eval_episodes: 5
        score: normalized_return
        score_kwargs: {low: -1600, high: -150}

Pendulum-v1:
  <<: *pendulum
