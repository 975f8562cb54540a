experiment: fig2-strong
experiment_file: /work/study-fig2-strong-2/sb3_kreg/experiments/fig2-strong.yml
description: Fig. 2's transfer (half-mass walker, λ = 0.1) with a strong original-mass
  prior, pre-registered endpoints and staged seeds, to decide whether the knowledge
  regularizer learns faster than from scratch.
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
  kreg-0.1:
    label: λ = 0.1
    paper:
      figure: Fig. 2c
      threshold: 0.9
      time_to_threshold: 148
      asymptotic_delta: 0.13
      min_asymptotic_delta: 0.29
      claim: the best λ; average minimum score ≈ 0.95 around epoch 370
  fine-tune:
    label: fine-tune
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
- 10
- 11
- 12
- 13
- 14
- 15
- 16
- 17
- 18
- 19
epoch_steps: 5000
robustness: null
analysis:
  registered: '2026-12-16'
  primary: mean_score
  secondary:
  - asymptotic
  - min_asymptotic
  comparisons:
  - kreg-0.1
  - fine-tune
  test: permutation+welch
  order: fixed
  alpha: 0.05
  stages:
  - 10
  - 20
  - 50
  notes: 'Initial performance counts only the epochs after learning_starts. kreg-0.01
    is exploratory (not in the family). A verdict is worded no stronger than the Holm-adjusted
    p and the t-interval allow. The third look (added 2026-12-17, before the first
    look): at the 20-run look, the report''s runs per arm that the paper''s asymptotic
    Δ for λ = 0.1 (+0.13) would need at the look''s spread decides it; 20 or fewer:
    no third look; otherwise that number rounded up to a multiple of 10, at least
    30 and at most 50, which replaces 50 in stages (still three looks, each at alpha
    / 3).

    '
