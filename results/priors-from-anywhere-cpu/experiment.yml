# Not in the paper: three ways to start the original-mass walker from gymnasium's heuristic walker (which
# walks there now and then: 0.354 [0.074, 1.000] over the 10 evaluation episodes below), each against
# learning from scratch. The heuristic's knowledge enters (1) as 10k demonstration steps in the replay
# buffer, (2) through the paper's weight-space regularizer toward walker-heuristic-clone, the heuristic
# behaviour-cloned into a [400, 300] actor (sb3-kreg clone-prior; its sidecar has the fit and the scores),
# or (3) through the action-space regularizer toward the heuristic itself, called on each replay state.
# The analysis below was fixed on 2026-12-16, before the first run of this experiment.
#
#   sb3-kreg sweep priors-from-anywhere --jobs 2        # 20 runs; resumable
#   sb3-kreg report runs/priors-from-anywhere-cpu
#
# Not with --backend population: a population trains its members without an action-space regularizer.
name: priors-from-anywhere
description: >
  The heuristic walker as prior knowledge on the original-mass walker: learning from demonstration, the
  weight-space regularizer toward its clone, the action-space regularizer toward the heuristic itself, each
  against learning from scratch; pre-registered endpoints.
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerOriginalMass-v0
threshold: 0.35  # the heuristic's own score on these evaluation episodes (0.354): "as good as the heuristic"
reference: reference
analysis:
  registered: "2026-12-16"
  primary: mean_score          # "learns faster": the mean score over all epochs of a run (area under its curve)
  secondary: [initial, asymptotic]  # tested in this order, each only if the one before it holds
  comparisons: [demonstrations, kreg-weights-clone, kreg-actions-heuristic]  # each against the reference;
                                                                           # Holm over the three
  test: permutation+welch      # two-sided permutation test of the difference of arm means (exact: 252
                               # splits of 5 + 5 runs) and a Welch 95 % t-interval beside it
  order: fixed                 # fixed-sequence testing within a comparison: primary first
  alpha: 0.05
  notes: >
    One stage of 5 runs per arm. With 5 + 5 runs the smallest two-sided permutation p is 0.008, so after
    Holm over three comparisons an arm can differ from the reference only when its runs all (or nearly all)
    lie on one side of the reference's; "not shown" at 5 runs is no evidence of no effect, and a verdict is
    worded no stronger than the Holm-adjusted p and the t-interval allow. Initial performance counts only the
    epochs after learning_starts (the demonstrations arm learns from step 0). The heuristic is a gait state
    machine: called on a replay state without its episode's history its action is that of whatever phase it
    was left in (on the heuristic's own states, shuffled, its per-state action is further from its in-episode
    action than the mean action is: RMS 1.17 against 0.56, docs/priors.md), so arm kreg-actions-heuristic
    tests the action-space regularizer toward the controller as a user would name it; kreg-actions-clone
    (the same regularizer toward the stateless clone) is exploratory, not in the family or the preset.
presets:
  cpu:
    description: >
      5 repetitions × 120k steps = 24 epochs of 5000 steps, 10 evaluation episodes per epoch, the paper's
      [400, 300] networks; buffer_size 130k for every arm (120k plus room for the 10k demonstrations).
      20 runs, about 8.5 core-hours (timed, docs/priors.md): 4–5 hours on 2 free cores with --jobs 2.
    seeds: 5
    arms: [reference, demonstrations, kreg-weights-clone, kreg-actions-heuristic]
    hyperparams:
      n_timesteps: 120000
      buffer_size: 130000
      epoch_steps: 5000
      n_eval_episodes: 10
arms:
  reference:
    label: reference
    prior: null
    kreg_coef: 0.0
  demonstrations:              # as fig3's: 10k steps of the heuristic in the replay buffer, no warm-up
    label: demonstrations
    prior: null
    kreg_coef: 0.0
    demonstrations: 10000
    demonstrator: bipedal_heuristic
    learning_starts: 0
  kreg-weights-clone:          # the paper's regularizer and λ (its best value, Fig. 2; docs/choosing_lambda.md)
    label: λ = 0.1 toward the clone (weights)
    prior: walker-heuristic-clone
    kreg_coef: 0.1
  kreg-actions-heuristic:      # λ · E‖π(s) − πᴷ(s)‖² summed over the 4 actions, on replay states
    label: λ = 1 toward the heuristic (actions)
    prior: bipedal-heuristic
    kreg_space: actions
    kreg_coef: 1.0
  kreg-actions-clone:          # exploratory: the same pull toward the stateless clone
    label: λ = 1 toward the clone (actions, exploratory)
    prior: walker-heuristic-clone
    kreg_space: actions
    kreg_coef: 1.0
