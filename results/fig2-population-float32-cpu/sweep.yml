experiment: fig2-population-float32
experiment_file: /work/main/sb3_kreg/experiments/fig2-population-float32.yml
description: Fig. 2's reference and λ = 0.1 arms (half-mass walker, prior from the
  original-mass walker) trained as populations in float32 with the compiled update,
  to compare with the single runs of fig2's cpu preset.
preset: cpu
threshold: 0.9
reference: reference
arms:
  reference:
    label: reference (population, float32)
  kreg-0.1:
    label: λ = 0.1 (population, float32)
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
