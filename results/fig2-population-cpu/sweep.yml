experiment: fig2-population
experiment_file: /work/main/sb3_kreg/experiments/fig2-population.yml
description: Fig. 2's reference and λ = 0.1 arms (half-mass walker, prior from the
  original-mass walker) trained as populations in bf16, to compare with the single
  float32 runs of fig2's cpu preset.
preset: cpu
threshold: 0.9
reference: reference
arms:
  reference:
    label: reference (population, bf16)
  kreg-0.1:
    label: λ = 0.1 (population, bf16)
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
