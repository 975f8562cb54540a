"""A scripted controller as prior knowledge for a goal-conditioned task (Dict observations, HER).

Task: SB3's ``BitFlippingEnv`` with continuous actions: flip bits (action > 0) until they equal the goal.
Prior: a controller of one goal observation that flips every bit differing from the desired goal, as a
robotics user's scripted reach controller reads ``obs["observation"]`` and ``obs["desired_goal"]``.

KRegDDPG learns with SB3's ``HerReplayBuffer`` twice, from scratch (λ = 0) and with the action-space
regularizer pulling its actions toward the controller's on HER's relabelled batches (λ = 1), and prints the
success rate of each after training.

    python examples/goal_controller_prior.py          # about a minute per seed
    python examples/goal_controller_prior.py --tiny   # seconds, for CI
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.envs import BitFlippingEnv

from sb3_kreg import KRegDDPG
from sb3_kreg.common.action_prior import PerState
from sb3_kreg.evaluation import evaluate_score


class FlipTheBits:
    """Flip (action +1) every bit that differs from the desired goal; leave the others (action −1)."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.where(obs["observation"] != obs["desired_goal"], 1.0, -1.0).astype(np.float32)


def train(n_bits: int, steps: int, kreg_coef: float, seed: int) -> float:
    """Train KRegDDPG with HER (and the controller as πᴷ when ``kreg_coef`` > 0); return the success rate."""

    def make_env() -> BitFlippingEnv:
        return BitFlippingEnv(n_bits=n_bits, continuous=True, max_steps=n_bits)

    model = KRegDDPG(
        "MultiInputPolicy",
        make_env(),
        prior=PerState(FlipTheBits()),
        kreg_space="actions",
        kreg_coef=kreg_coef,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        learning_starts=max(100, 2 * n_bits),
        buffer_size=steps,
        batch_size=64,
        learning_rate=3e-3,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
    )
    model.learn(steps)
    result = evaluate_score(model, make_env(), n_episodes=50, seed=10_000 + seed, score_fn="success")
    return float(result.summary()["score_mean"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/goal_controller_prior")
    parser.add_argument("--tiny", action="store_true", help="tiny budgets, for CI")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per arm (default 3)")
    args = parser.parse_args()
    th.set_num_threads(1)
    n_bits, steps, seeds = (4, 200, 1) if args.tiny else (8, 2000, args.seeds)
    results = {}
    for label, coef in (("HER from scratch (λ = 0)", 0.0), ("HER + controller prior (λ = 1)", 1.0)):
        results[label] = [train(n_bits, steps, coef, seed) for seed in range(seeds)]
        print(f"{label}: success {np.mean(results[label]):.2f} over {seeds} seed(s) {results[label]}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"n_bits": n_bits, "steps": steps, "success": results}
    (out / "success.json").write_text(json.dumps(record, indent=1))
    print(f"wrote {out / 'success.json'}")


if __name__ == "__main__":
    main()
