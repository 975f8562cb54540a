"""Measure how fast the reference arm learns on this machine (score vs steps), to size the CPU budget.

Reference arm = KRegDDPG without a prior (kreg_coef=0, the paper's Huber critic), zoo hyperparameters for
BipedalWalker-v3 DDPG. Writes ``<out>/scores.csv`` as it goes (one row per epoch, see ScoreCallback).

    python scripts/learning_probe.py --net 400 300 --steps 200000 --out results/probe/half-mass-400x300-seed0
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from stable_baselines3.common.noise import NormalActionNoise

from sb3_kreg import KRegDDPG
from sb3_kreg.callbacks import ScoreCallback


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="sb3_kreg/BipedalWalkerHalfMass-v0")
    parser.add_argument("--net", type=int, nargs="+", default=[400, 300])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--epoch-steps", type=int, default=10_000)
    parser.add_argument("--n-eval", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    model = KRegDDPG(
        "MlpPolicy",
        args.env,
        kreg_coef=0.0,
        learning_rate=1e-3,
        buffer_size=200_000,
        learning_starts=10_000,
        batch_size=256,
        gamma=0.98,
        action_noise=NormalActionNoise(np.zeros(4), 0.1 * np.ones(4)),
        policy_kwargs={"net_arch": list(args.net)},
        seed=args.seed,
    )
    callback = ScoreCallback(args.env, epoch_steps=args.epoch_steps, n_eval_episodes=args.n_eval, run_dir=args.out)
    start = time.time()
    model.learn(args.steps, callback=callback)
    print(f"done: {args.steps} steps in {time.time() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
