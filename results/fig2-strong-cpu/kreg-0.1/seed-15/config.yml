# sb3-kreg run config, as resolved. Resume or redo with: sb3-kreg train --run_dir <this folder>
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
seed: 15
hyperparams:
  buffer_size: 300000
  critic_loss: huber
  demonstrations: 0
  env_kwargs: {}
  epoch_steps: 5000
  eval_seed: 1000000
  gamma: 0.99
  gradient_steps: 1
  huber_delta: 1.0
  kreg_coef: 0.1
  learning_rate: 0.001
  learning_starts: 10000
  n_eval_episodes: 10
  n_timesteps: 300000
  noise_std: 0.1
  noise_type: normal
  policy: MlpPolicy
  policy_kwargs:
    net_arch: [400, 300]
  prior: walker-original-mass-strong
  score: bipedal
  score_kwargs: {}
  train_freq: 1
prior_sha256: 41f94b3ccc5049bb4b32f6122f1740b28c09de8787db94500d565160d29962b3
origin: {hyperparams_file: /work/study-fig2-strong-2/sb3_kreg/hyperparams/kreg_ddpg.yml,
  experiment: fig2-strong, experiment_file: /work/study-fig2-strong-2/sb3_kreg/experiments/fig2-strong.yml,
  preset: cpu, arm: kreg-0.1}
sb3_kreg_version: 0.1.0
