experiment: priors-from-anywhere
experiment_file: /work/main/sb3_kreg/experiments/priors-from-anywhere.yml
description: 'The heuristic walker as prior knowledge on the original-mass walker:
  learning from demonstration, the weight-space regularizer toward its clone, the
  action-space regularizer toward the heuristic itself, each against learning from
  scratch; pre-registered endpoints.'
preset: cpu
threshold: 0.35
reference: reference
arms:
  reference:
    label: reference
  demonstrations:
    label: demonstrations
  kreg-weights-clone:
    label: λ = 0.1 toward the clone (weights)
  kreg-actions-heuristic:
    label: λ = 1 toward the heuristic (actions)
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
analysis:
  registered: '2026-12-16'
  primary: mean_score
  secondary:
  - initial
  - asymptotic
  comparisons:
  - demonstrations
  - kreg-weights-clone
  - kreg-actions-heuristic
  test: permutation+welch
  order: fixed
  alpha: 0.05
  notes: 'One stage of 5 runs per arm. With 5 + 5 runs the smallest two-sided permutation
    p is 0.008, so after Holm over three comparisons an arm can differ from the reference
    only when its runs all (or nearly all) lie on one side of the reference''s; "not
    shown" at 5 runs is no evidence of no effect, and a verdict is worded no stronger
    than the Holm-adjusted p and the t-interval allow. Initial performance counts
    only the epochs after learning_starts (the demonstrations arm learns from step
    0). The heuristic is a gait state machine: called on a replay state without its
    episode''s history its action is that of whatever phase it was left in (on the
    heuristic''s own states, shuffled, its per-state action is further from its in-episode
    action than the mean action is: RMS 1.17 against 0.56, docs/priors.md), so arm
    kreg-actions-heuristic tests the action-space regularizer toward the controller
    as a user would name it; kreg-actions-clone (the same regularizer toward the stateless
    clone) is exploratory, not in the family or the preset.

    '
