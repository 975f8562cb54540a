experiment: fig2-td3
experiment_file: /work/main/sb3_kreg/experiments/fig2-td3.yml
description: Fig. 2's reference and λ = 0.1 arms with KRegTD3 (not in the paper),
  half-mass walker, prior from the original-mass walker.
preset: cpu
threshold: 0.9
reference: reference
arms:
  reference:
    label: reference (TD3)
  kreg-0.1:
    label: λ = 0.1 (TD3)
seeds:
- 1
epoch_steps: 5000
robustness: null
