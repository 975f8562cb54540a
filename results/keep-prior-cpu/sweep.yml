experiment: keep-prior
experiment_file: /work/study-keep-prior-confirm/sb3_kreg/experiments/keep-prior.yml
description: 'The keep-the-prior remedy picked by the screens against KRegTD3 fine-tuning
  and KRegTD3 from scratch, on the half-mass walker from the strong original-mass
  prior, 150k steps per run, with a pre-registered analysis: retention against fine-tuning
  and the mean score against learning from scratch.'
preset: cpu
threshold: 0.9
reference: reference
arms:
  reference:
    label: KRegTD3 from scratch
  fine-tune:
    label: KRegTD3 fine-tune
  td3-bc:
    label: KRegTD3, warm-up + normalised pull (TD3+BC, λ = 0.1)
seeds:
- 0
- 1
- 2
- 3
- 4
- 5
- 6
- 7
- 8
- 9
epoch_steps: 5000
robustness: null
analysis:
  registered: '2026-12-24'
  comparisons:
  - arm: td3-bc
    against: fine-tune
    primary: retention
  - arm: td3-bc
    primary: mean_score
  test: permutation+welch
  order: fixed
  alpha: 0.05
  stages:
  - 10
  notes: 'The product rule (a decision, not a test): td3-bc becomes the package''s
    fine-tuning switch only if its retention is at least 0.9 in at least 9 of its
    10 runs and its mean score is not lower than the reference''s by more than 0.1:
    the Welch 95 % interval of the mean-score difference (td3-bc − reference) lies
    above −0.1. Otherwise the defaults stay, and the results page says why. Retention
    is the screens'' (the lowest epoch-mean score from the first epoch whose score
    follows an actor update, over the run''s epoch-0 score); the reference, which
    starts from no prior, has none. A verdict is worded no stronger than the Holm-adjusted
    p and the interval allow.

    '
