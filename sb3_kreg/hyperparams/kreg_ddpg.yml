# KRegDDPG (algo: kreg_ddpg) hyperparameters, in rl-zoo3's format: one entry per env id. The file is read as
# it is by rl-zoo3 (sb3-kreg zoo train) and by sb3-kreg train/sweep.
#
# Keys consumed by the loaders: n_timesteps, policy, n_envs, normalize (false only), env_kwargs,
# noise_type/noise_std and callback. Every other key is a KRegDDPG constructor argument (kreg_coef, prior,
# critic_loss, ... included). Write floats with a dot or !!float: YAML reads 1e-3 as a string.
#
# The paper's score is a callback, sb3_kreg.callbacks.ScoreCallback: epoch_steps, n_eval_episodes,
# eval_seed, score, score_kwargs, eval_env_kwargs (it scores on the training env's id and env_kwargs);
# demonstrations are sb3_kreg.callbacks.DemonstrationCallback: n_steps, demonstrator. sb3-kreg train reads
# these entries as the flat keys of the same names (n_steps: demonstrations), which experiment files and
# --set may also use, e.g. --set epoch_steps=5000.
#
# The walker entries start from rl-zoo3's DDPG entry for BipedalWalker-v3 (n_timesteps 1e6, buffer 200k,
# learning_starts 10k, normal noise 0.1, lr 1e-3, net_arch [400, 300], train_freq 1, gradient_steps 1).
# Where the paper differs:
#   - gamma 0.99 ("We use γ = 0.99 for all experiments"); the zoo uses 0.98.
#   - critic_loss huber: the paper bounds the critic's gradient (section III.A); SB3's DDPG uses MSE.
# The paper gives neither the network size, the budget nor the steps per epoch; we keep the zoo's
# network and 1M steps and score every 2000 steps, i.e. 500 epochs (the paper's figures discuss epochs
# up to ~450). The paper scores every epoch over 10 episodes.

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
