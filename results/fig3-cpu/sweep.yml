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
    paper:
      figure: Fig. 3a
      threshold: 0.8
      time_to_threshold: never
      claim: slower than on half the mass; saturates at a lower asymptotic performance
  demonstrations:
    label: demonstrations
    paper:
      figure: Fig. 3b
      threshold: 0.8
      time_to_threshold: 51
      claim: higher scores than the reference and than λ = 0.1
  kreg-0.1:
    label: λ = 0.1
    paper:
      figure: Fig. 3c
      threshold: 0.8
      time_to_threshold: 340
      claim: above the reference (higher asymptotic), in particular right at the beginning;
        below demonstrations
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
