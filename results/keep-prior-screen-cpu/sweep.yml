experiment: keep-prior-screen
experiment_file: /work/study-keep-prior/sb3_kreg/experiments/keep-prior-screen.yml
description: Fine-tuning the strong original-mass prior on the half-mass walker with
  the keep-the-prior options (prior steps, a critic warm-up, a small actor step, the
  action-space pull from θᴷ, a residual actor, TD3), every run going on for 40k steps
  after its actor's first update; the endpoint is the retention of the prior's score.
preset: cpu
threshold: 0.9
reference: fine-tune
arms:
  fine-tune:
    label: fine-tune
  warm-up:
    label: prior steps + critic warm-up
  small-step-1e-4:
    label: actor lr 1e-4
  small-step-1e-5:
    label: actor lr 1e-5
  warm-up-small-step:
    label: warm-up + actor lr 1e-5
  warm-up-wide-noise:
    label: warm-up, prior noise 0.3
  action-pull:
    label: action-space pull from θᴷ (λ = 2)
  residual:
    label: residual (λ = 2)
  td3-fine-tune:
    label: KRegTD3 fine-tune
seeds:
- 0
- 1
- 2
- 3
- 4
epoch_steps: 5000
robustness: null
