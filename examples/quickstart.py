"""Quickstart: transfer a shipped walker prior to the half-mass walker, with TensorBoard and a plot.

The prior ``walker-original-mass`` (shipped in the package) walks the original BipedalWalker. We train the
light walker with the knowledge regularizer (λ = 0.1) pulling the actor toward it, score every epoch the
paper's way (10 deterministic episodes; CSV + TensorBoard) and plot the score.

    python examples/quickstart.py                 # ~150k steps: tens of minutes on a laptop CPU
    python examples/quickstart.py --tiny          # a smoke run of a few hundred steps
    tensorboard --logdir runs/quickstart
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.noise import NormalActionNoise

from sb3_kreg import KRegDDPG
from sb3_kreg.callbacks import ScoreCallback
from sb3_kreg.studies.figures import pyplot
from sb3_kreg.studies.metrics import read_score_csv

ENV = "sb3_kreg/BipedalWalkerHalfMass-v0"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150_000)
    parser.add_argument("--out", default="runs/quickstart")
    parser.add_argument("--tiny", action="store_true", help="a few hundred steps, for CI")
    args = parser.parse_args()
    th.set_num_threads(1)
    steps, epoch_steps, n_eval, learning_starts = (args.steps, 10_000, 10, 10_000)
    if args.tiny:
        steps, epoch_steps, n_eval, learning_starts = (300, 150, 1, 100)
    out = Path(args.out)
    model = KRegDDPG(
        "MlpPolicy",
        ENV,
        prior="walker-original-mass",  # a shipped prior; a path to any DDPG/TD3 .zip works too
        kreg_coef=0.1,  # λ, the paper's best value
        policy_kwargs={"net_arch": [400, 300]},  # must match the prior's actor
        gamma=0.99,
        buffer_size=200_000,
        learning_starts=learning_starts,
        action_noise=NormalActionNoise(np.zeros(4), 0.1 * np.ones(4)),
        tensorboard_log=str(out / "tb"),
        seed=0,
    )
    callback = ScoreCallback(ENV, epoch_steps=epoch_steps, n_eval_episodes=n_eval, run_dir=str(out))
    model.learn(steps, callback=callback)
    model.save(out / "model.zip")

    curves = read_score_csv(out / "scores.csv")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(1, len(curves.mean) + 1)
    ax.fill_between(x, curves.min, curves.max, alpha=0.25, label="min-max over 10 episodes")
    ax.plot(x, curves.mean, label="mean score")
    ax.set(xlabel=f"epoch ({epoch_steps} steps)", ylabel="score", ylim=(0, 1), title="λ = 0.1, half-mass walker")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "quickstart.png", dpi=100)
    print(f"scores: {out / 'scores.csv'}\nplot: {out / 'quickstart.png'}\ntensorboard --logdir {out / 'tb'}")


if __name__ == "__main__":
    main()
