# Keep what the prior knows, confirmatory: does KRegTD3 with a critic warm-up and TD3+BC's normalised action-space pull keep the strong original-mass prior over a whole
# run, and does it learn the half-mass walker as well as starting from scratch?
# Registered on 2026-12-24, after both screens (keep-prior-screen, keep-prior-critic-screen) and before the
# first run of this experiment (below).
#
#   sb3-kreg sweep keep-prior --jobs 2 --time-limit 2h50m     # 10 seeds per arm (resumable; rerun to go on)
#
# The pick. The screens' rule (keep-prior-critic-screen.yml), applied over the arms of both screens: the highest
# median retention is td3-bc's (KRegTD3, prior steps + critic warm-up 10k each, normalize_q, λ = 0.1): 0.978
# [0.955, 1.000] over 5 runs, against 0.951 for td3-action-pull (not within 0.02, so no tie), 0.914 for
# td3-residual and 0.017 for fine-tune (it exceeds fine-tune's by more than 0.1, so it goes on). No second arm:
# td3-action-pull and td3-residual have median retention above 0.5 but use no mechanism td3-bc does not (the
# rule's groups: an action-space pull or residual; the critic: twin critics), read strictly.
# The first screen's arms have 3 finished runs each (seeds 0–2; the rest of its runs were lost with a machine and
# have not been rerun), but none can be picked: retention is the lowest epoch of a run, so an arm's median over 5
# runs is at most the largest of its 3 finished runs' retentions, which is 0.28 or less for every arm of that
# screen (and an unfinished run's retention can only fall).
# The controls use the pick's algorithm, KRegTD3, so that each difference is the remedy's and not DDPG's: fine-tune
# (init_from_prior, λ = 0: the first screen's KRegTD3 fine-tune arm) and the reference (no prior, λ = 0, learning
# from scratch). fig2-strong's reference and fine-tune runs are not reused: they are KRegDDPG's, and the strong
# prior scores 0.913 on the machine they ran on but 0.845 on the machines of the screens (the docs' machine note).
# Runs: 150k steps (30 epochs of 5000 steps, 10 evaluation episodes each) for every arm, so that the mean scores
# (over all 30 epochs, the paper's definition) are comparable; 10 seeds per arm, one stage.
name: keep-prior
description: >
  The keep-the-prior remedy picked by the screens against KRegTD3 fine-tuning and KRegTD3 from scratch, on the
  half-mass walker from the strong original-mass prior, 150k steps per run, with a pre-registered analysis:
  retention against fine-tuning and the mean score against learning from scratch.
algo: kreg_td3
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
hyperparams:
  prior: walker-original-mass-strong
  learning_starts: 10000
  epoch_steps: 5000
  n_eval_episodes: 10
  buffer_size: 300000
  n_timesteps: 150000
analysis:
  registered: "2026-12-24"
  comparisons:
    - {arm: td3-bc, against: fine-tune, primary: retention}   # keeps more of the prior than fine-tuning
    - {arm: td3-bc, primary: mean_score}                      # against the reference: learns as well
  test: permutation+welch      # two-sided permutation test of the difference of arm means (exact: C(20,10)
                               # = 184 756 splits) and a Welch 95 % t-interval beside it
  order: fixed
  alpha: 0.05                  # Holm over the family of the two comparisons
  stages: [10]
  notes: >
    The product rule (a decision, not a test): td3-bc becomes the package's fine-tuning switch only if its
    retention is at least 0.9 in at least 9 of its 10 runs and its mean score is not lower than the
    reference's by more than 0.1: the Welch 95 % interval of the mean-score difference (td3-bc − reference) lies
    above −0.1. Otherwise the defaults stay, and the results page says why. Retention is the screens' (the
    lowest epoch-mean score from the first epoch whose score follows an actor update, over the run's epoch-0
    score); the reference, which starts from no prior, has none. A verdict is worded no stronger than the
    Holm-adjusted p and the interval allow.
presets:
  cpu:
    description: >
      150k steps per run (30 epochs of 5000 steps, 10 evaluation episodes each), the paper's [400, 300]
      networks; 10 seeds per arm.
    seeds: 10
arms:
  reference:
    label: KRegTD3 from scratch
    prior: null
    kreg_coef: 0.0
  fine-tune:
    label: KRegTD3 fine-tune
    init_from_prior: true
    kreg_coef: 0.0
  td3-bc:
    label: KRegTD3, warm-up + normalised pull (TD3+BC, λ = 0.1)
    init_from_prior: true
    kreg_space: actions
    kreg_coef: 0.1
    normalize_q: true
    prior_steps: 10000
    critic_warmup_steps: 10000
