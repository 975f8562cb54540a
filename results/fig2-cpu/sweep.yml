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
    paper:
      figure: Fig. 2a
      threshold: 0.9
      time_to_threshold: never
      claim: never exceeds 0.9
  kreg-1:
    label: λ = 1
    paper:
      figure: Fig. 2b
      asymptotic: 0.66
      claim: too strong, hinders learning; asymptotic below the reference, lower upper
        bound
  kreg-0.1:
    label: λ = 0.1
    paper:
      figure: Fig. 2c
      threshold: 0.9
      time_to_threshold: 148
      asymptotic_delta: 0.13
      min_asymptotic_delta: 0.29
      claim: the best λ; average minimum score ≈ 0.95 around epoch 370
  kreg-0.01:
    label: λ = 0.01
    paper:
      figure: Fig. 2d
      claim: better than the reference over time
  kreg-0.001:
    label: λ = 1e-3
    paper:
      figure: Fig. 2e
      asymptotic_delta: 0.01
      claim: almost indistinguishable from the reference; single epochs exceed 0.9
  kreg-0.0001:
    label: λ = 1e-4
    paper:
      figure: Fig. 2f
      asymptotic_delta: 0.01
      claim: almost indistinguishable from the reference; single epochs exceed 0.9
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
