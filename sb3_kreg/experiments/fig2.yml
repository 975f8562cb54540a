# Fig. 2 of "Learning to Walk with Prior Knowledge": the λ sweep.
# Target task: the walker with half the mass. Prior θᴷ: a policy learned on the original mass
# (the shipped prior walker-original-mass). Threshold 0.9, as in the paper.
#
#   sb3-kreg sweep fig2                  # CPU preset (default), then: sb3-kreg plot / report <root>
#   sb3-kreg sweep fig2 --preset paper   # the paper's budget (10 repetitions)
name: fig2
description: >
  λ sweep on the half-mass walker with a prior from the original-mass walker (paper Fig. 2a-f).
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
# Fig. 4 from this sweep's runs: the best finished run of each arm (by asymptotic score, as the paper
# hand-picks one policy per arm), its final model scored on walkers from half to 1.5× the original mass.
robustness:
  arms: [reference, kreg-0.1]
  env: sb3_kreg/BipedalWalkerMass-v0
  mass_scales: [0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5]
  n_eval_episodes: 10
  select: asymptotic
# An arm's `paper`: what the paper's text states for it; `sb3-kreg report` prints it beside ours.
# Every arm: the walker entry of hyperparams/kreg_ddpg.yml (prior walker-original-mass, λ 0.1, γ 0.99,
# Huber critic, 10 evaluation episodes per epoch), then the preset's keys, then the arm's keys.
presets:
  paper:
    description: the paper's scale; 1M steps = 500 epochs of 2000 steps, 10 repetitions per arm
    seeds: 10
    arms: [reference, kreg-1, kreg-0.1, kreg-0.01, kreg-0.001, kreg-0.0001]
  cpu:
    description: >
      the CPU study of docs/results.md: 5 repetitions × 120k steps = 24 epochs of 5000 steps, 10 evaluation
      episodes per epoch, all 7 arms (fine-tune included), the paper's [400, 300] networks. The reference
      starts to walk on the half-mass walker after ~60k steps here (results/probe; [64, 64] networks had not
      started by 90k), so 120k is about the least budget at which an effect can show. One run takes about
      19-27 minutes on one core with a second run beside it (as measured for the CPU study); 35 runs: about
      6-8 hours with sweep --jobs 2, resumable after an interruption.
    seeds: 5
    arms: [reference, kreg-1, kreg-0.1, kreg-0.01, kreg-0.001, kreg-0.0001, fine-tune]
    hyperparams:
      n_timesteps: 120000
      buffer_size: 120000
      callback:
        - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 5000, n_eval_episodes: 10}
arms:
  reference:            # Fig. 2a: from scratch, same Huber critic, no prior
    label: reference
    paper: {figure: Fig. 2a, threshold: 0.9, time_to_threshold: never, claim: never exceeds 0.9}
    prior: null
    kreg_coef: 0.0
  kreg-1:               # Fig. 2b
    label: λ = 1
    paper:
      figure: Fig. 2b
      asymptotic: 0.66
      claim: too strong, hinders learning; asymptotic below the reference, lower upper bound
    kreg_coef: 1.0
  kreg-0.1:             # Fig. 2c, the paper's best value
    label: λ = 0.1
    paper:
      figure: Fig. 2c
      threshold: 0.9
      time_to_threshold: 148
      asymptotic_delta: 0.13
      min_asymptotic_delta: 0.29
      claim: the best λ; average minimum score ≈ 0.95 around epoch 370
    kreg_coef: 0.1
  kreg-0.01:            # Fig. 2d
    label: λ = 0.01
    paper: {figure: Fig. 2d, claim: better than the reference over time}
    kreg_coef: 0.01
  kreg-0.001:           # Fig. 2e
    label: λ = 1e-3
    paper:
      figure: Fig. 2e
      asymptotic_delta: 0.01
      claim: almost indistinguishable from the reference; single epochs exceed 0.9
    kreg_coef: 0.001
  kreg-0.0001:          # Fig. 2f
    label: λ = 1e-4
    paper:
      figure: Fig. 2f
      asymptotic_delta: 0.01
      claim: almost indistinguishable from the reference; single epochs exceed 0.9
    kreg_coef: 0.0001
  fine-tune:            # not in the paper: start at θᴷ, no regularizer (sweep fig2 --arms fine-tune)
    label: fine-tune
    init_from_prior: true
    kreg_coef: 0.0
