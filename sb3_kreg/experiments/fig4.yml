# Fig. 4 of "Learning to Walk with Prior Knowledge": preserving knowledge.
# Two policies trained on the half-mass walker, one from scratch and one with the knowledge regularizer
# (λ = 0.1, prior from the original mass), are scored on walkers of stepwise increased mass.
# The paper hand-picks one good policy per arm; the sweep picks the run with the highest asymptotic
# performance (select), scores its final model at each mass scale (10 episodes), and writes
# robustness.csv; `sb3-kreg plot <root>` draws it.
#
#   sb3-kreg sweep fig4                  # CPU preset (default)
#   sb3-kreg sweep fig4 --preset paper
name: fig4
description: >
  Robustness across walker masses of a policy learned from scratch and one learned with the knowledge
  regularizer, both on the half-mass walker (paper Fig. 4).
algo: kreg_ddpg
env: sb3_kreg/BipedalWalkerHalfMass-v0
threshold: 0.9
reference: reference
robustness:
  arms: [reference, kreg-0.1]
  env: sb3_kreg/BipedalWalkerMass-v0
  mass_scales: [0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5]
  n_eval_episodes: 10
  select: asymptotic
presets:
  paper:
    description: the paper's scale, the Fig. 2 runs of both arms (1M steps, 10 repetitions)
    seeds: 10
  cpu:
    description: >
      Fig. 2's CPU budget for its two arms (5 repetitions × 120k steps, 5000-step epochs, 10 evaluation
      episodes); the robustness curve scores the selected run of each arm with 10 episodes per mass. These
      runs are the same as Fig. 2's reference and λ = 0.1 runs (same config, same seeds), so the CPU study
      takes Fig. 4 from the Fig. 2 sweep, whose robustness section is this one (make fig4).
    seeds: 5
    hyperparams:
      n_timesteps: 120000
      buffer_size: 120000
      callback:
        - sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 5000, n_eval_episodes: 10}
arms:
  reference:
    label: reference
    prior: null
    kreg_coef: 0.0
  kreg-0.1:
    label: λ = 0.1
    kreg_coef: 0.1
