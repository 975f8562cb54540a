experiment: fig2
experiment_file: /work/main/sb3_kreg/experiments/fig2.yml
description: λ sweep on the half-mass walker with a prior from the original-mass walker
  (paper Fig. 2a-f).
preset: cpu
threshold: 0.9
reference: reference
arms:
  reference:
    label: reference
  kreg-1:
    label: λ = 1
  kreg-0.1:
    label: λ = 0.1
  kreg-0.01:
    label: λ = 0.01
  kreg-0.001:
    label: λ = 1e-3
  kreg-0.0001:
    label: λ = 1e-4
  fine-tune:
    label: fine-tune
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness:
  arms:
  - reference
  - kreg-0.1
  env: sb3_kreg/BipedalWalkerMass-v0
  mass_scales:
  - 0.5
  - 0.6
  - 0.7
  - 0.8
  - 0.9
  - 1.0
  - 1.1
  - 1.2
  - 1.3
  - 1.4
  - 1.5
  n_eval_episodes: 10
  select: asymptotic
