# Fig. 3 of "Learning to Walk with Prior Knowledge": the reverse transfer.
# Target task: the walker with the original mass. Prior θᴷ: a policy learned on half the mass (the
# shipped prior walker-half-mass; like the paper, one of our Fig. 2 reference runs, picked over 30
# evaluation episodes: results/priors/half-mass-candidates.csv). Threshold 0.8.
#
#   sb3-kreg sweep fig3                  # CPU preset (default)
#   sb3-kreg sweep fig3 --preset paper
name: fig3
description: >
  Reverse transfer to the original-mass walker: reference, learning from demonstration, knowledge
  regularizer with λ = 0.1 and a prior from the half-mass walker (paper Fig. 3a-c).
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerOriginalMass-v0
threshold: 0.8
reference: reference
presets:
  paper:
    description: the paper's scale; 1M steps = 500 epochs of 2000 steps, 10 repetitions per arm
    seeds: 10
    hyperparams:
      buffer_size: 210000  # 200k, as the other arms, plus room for the 10k demonstrations
  cpu:
    description: >
      the CPU study of docs/results.md: 5 repetitions × 200k steps = 40 epochs of 5000 steps (the heavier
      walker learns more slowly), 10 evaluation episodes per epoch; buffer_size 210k (200k plus room for the
      10k demonstrations). 15 runs: several hours on 2 cores (sweep --jobs 2); runs resume after an interruption.
    seeds: 5
    hyperparams:
      n_timesteps: 200000
      buffer_size: 210000
      callback:
        - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 5000, n_eval_episodes: 10}
arms:
  reference:            # Fig. 3a: from scratch, same Huber critic, no prior
    label: reference
    paper:
      figure: Fig. 3a
      threshold: 0.8
      time_to_threshold: never
      claim: slower than on half the mass; saturates at a lower asymptotic performance
    prior: null
    kreg_coef: 0.0
  demonstrations:       # Fig. 3b: the replay buffer starts with 10k steps of gymnasium's heuristic walker
    label: demonstrations
    paper:
      figure: Fig. 3b
      threshold: 0.8
      time_to_threshold: 51
      claim: higher scores than the reference and than λ = 0.1
    prior: null
    kreg_coef: 0.0
    callback:
      - sb3_kreg.callbacks.DemonstrationCallback: {n_steps: 10000, demonstrator: bipedal_heuristic}
    learning_starts: 0  # the demonstrations replace the 10k random warm-up steps
  kreg-0.1:             # Fig. 3c: knowledge regularizer, no demonstrations
    label: λ = 0.1
    paper:
      figure: Fig. 3c
      threshold: 0.8
      time_to_threshold: 340
      claim: above the reference (higher asymptotic), in particular right at the beginning; below demonstrations
    kreg_coef: 0.1
