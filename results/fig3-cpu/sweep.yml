experiment: fig3
experiment_file: /work/main/sb3_kreg/experiments/fig3.yml
description: 'Reverse transfer to the original-mass walker: reference, learning from
  demonstration, knowledge regularizer with λ = 0.1 and a prior from the half-mass
  walker (paper Fig. 3a-c).'
preset: cpu
threshold: 0.8
reference: reference
arms:
  reference:
    label: reference
  demonstrations:
    label: demonstrations
  kreg-0.1:
    label: λ = 0.1
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
