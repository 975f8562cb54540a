# sb3-kreg run config, as resolved. Resume or redo with: sb3-kreg train --run_dir <this folder>
algo: kreg_td3
env: sb3_kreg/BipedalWalkerHalfMass-v0
seed: 7
hyperparams:
  buffer_size: 300000
  critic_loss: huber
  critic_warmup_steps: 10000
  demonstrations: 0
  env_kwargs: {}
  epoch_steps: 5000
  eval_seed: 1000000
  gamma: 0.99
  gradient_steps: 1
  huber_delta: 1.0
  init_from_prior: true
  kreg_coef: 0.1
  kreg_space: actions
  learning_rate: 0.001
  learning_starts: 10000
  n_eval_episodes: 10
  n_timesteps: 150000
  noise_std: 0.1
  noise_type: normal
  normalize_q: true
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [400, 300]
  prior: walker-original-mass-strong
  prior_steps: 10000
  score: bipedal
  score_kwargs: {}
  train_freq: 1
prior_sha256: 41f94b3ccc5049bb4b32f6122f1740b28c09de8787db94500d565160d29962b3
origin: {hyperparams_file: /work/study-keep-prior-confirm/sb3_kreg/hyperparams/kreg_td3.yml,
  experiment: keep-prior, experiment_file: /work/study-keep-prior-confirm/sb3_kreg/experiments/keep-prior.yml,
  preset: cpu, arm: td3-bc}
sb3_kreg_version: 0.1.0
