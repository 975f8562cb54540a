"""The discounted return-to-go a policy actually gets, to set the critic's value estimates against.

A run's ``training.csv`` holds the critic's value estimate of its policy (``q_estimate``). This script plays
a saved model deterministically and computes, for every visited state, the discounted return that followed
(``G_t = r_t + γ G_(t+1)``), then writes per episode the return, the length, and the mean and maximum of
``G_t``: what an accurate critic of a walking policy would say.

    python scripts/true_values.py runs/fig2-cpu/reference/seed-4/final_model.zip \\
        --env sb3_kreg/BipedalWalkerHalfMass-v0 --episodes 10 --out results/diagnostics/true-values.csv
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

import sb3_kreg  # noqa: F401  (registers the sb3_kreg/ envs)
from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.runs.models import load_model

COLUMNS = ("model", "env", "gamma", "episode_seed", "length", "episode_return", "mean_return_to_go", "max_return_to_go")


def returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = r_t + γ G_(t+1)`` for every step of an episode (``G`` after the last step is 0)."""
    out = np.zeros(rewards.size + 1)
    for t in range(rewards.size - 1, -1, -1):
        out[t] = rewards[t] + gamma * out[t + 1]
    return out[:-1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="a saved model (.zip)")
    parser.add_argument("--algo", help="the model's algorithm (default: detected, see runs.models.detect_algo)")
    parser.add_argument("--env", required=True)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--eval-seed", type=int, default=2_000_000, help="the first episode's reset seed")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    env = gym.make(args.env)
    model = load_model(args.model, args.algo, observation_space=env.observation_space, action_space=env.action_space)
    rows = []
    for episode in range(args.episodes):
        seed = args.eval_seed + episode
        obs, _ = env.reset(seed=seed)
        rewards, done = [], False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        values = returns_to_go(np.array(rewards), args.gamma)
        rows.append(
            {
                "model": str(args.model),
                "env": args.env,
                "gamma": args.gamma,
                "episode_seed": seed,
                "length": len(rewards),
                "episode_return": f"{sum(rewards):.2f}",
                "mean_return_to_go": f"{values.mean():.2f}",
                "max_return_to_go": f"{values.max():.2f}",
            }
        )
        print(", ".join(f"{key} {rows[-1][key]}" for key in COLUMNS[3:]), flush=True)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, buffer.getvalue())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
