experiment: keep-prior-critic-screen
experiment_file: /work/study-keep-prior-critic/sb3_kreg/experiments/keep-prior-critic-screen.yml
description: Fine-tuning the strong original-mass prior on the half-mass walker with
  remedies for the critic (TD3's twin critics with the action-space pull or the residual
  actor, TD3+BC's normalised critic term, a conservative critic penalty), every run
  going on for 40k steps after its actor's first update; the endpoint is the retention
  of the prior's score.
preset: cpu
threshold: 0.9
reference: fine-tune
arms:
  fine-tune:
    label: fine-tune
  td3-action-pull:
    label: KRegTD3, action-space pull from θᴷ (λ = 2)
  td3-residual:
    label: KRegTD3, residual (λ = 2)
  td3-bc:
    label: KRegTD3, warm-up + normalised pull (TD3+BC, λ = 0.1)
  action-pull-conservative:
    label: action-space pull (λ = 2) + conservative critic (α = 1)
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
