# Not in the paper: Fig. 2's main comparison with KRegTD3 instead of KRegDDPG.
# Target task: the walker with half the mass. Prior θᴷ: the shipped walker-original-mass (a KRegDDPG
# actor; TD3's actor has the same layout). Threshold 0.9, as in Fig. 2.
#
# The question: does TD3's answer to the critic's overestimation (twin critics, delayed actor updates,
# target policy smoothing) stop the runaway value estimates and the "walks, then unlearns" of Fig. 2's
# KRegDDPG runs (docs/results.md), and does the regularizer then help more? Compare with fig2's
# reference and kreg-0.1 arms, which differ from these only in the algorithm.
#
#   sb3-kreg sweep fig2-td3              # CPU preset (default): 10 runs, as fig2's two arms
name: fig2-td3
description: >
  Fig. 2's reference and λ = 0.1 arms with KRegTD3 (not in the paper), half-mass walker, prior from the
  original-mass walker.
algo: kreg_td3
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
# Every arm: the walker entry of hyperparams/kreg_td3.yml (kreg_ddpg.yml's, plus TD3's policy_delay 2 and
# target smoothing), then the preset's keys, then the arm's keys.
presets:
  paper:
    description: the paper's scale; 1M steps = 500 epochs of 2000 steps, 10 repetitions per arm
    seeds: 10
  cpu:
    description: >
      fig2's CPU preset: 5 repetitions × 120k steps = 24 epochs of 5000 steps, 10 evaluation episodes per
      epoch, [400, 300] networks; 10 runs with sweep --jobs 2, resumable. Not timed yet: a TD3 step updates
      two critics and, every second step, the actor.
    seeds: 5
    hyperparams:
      n_timesteps: 120000
      buffer_size: 120000
      callback:
        - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 5000, n_eval_episodes: 10}
arms:
  reference:
    label: reference (TD3)
    prior: null
    kreg_coef: 0.0
  kreg-0.1:
    label: λ = 0.1 (TD3)
    kreg_coef: 0.1
