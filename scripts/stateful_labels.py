"""How far a stateful controller's actions on replay states are from its actions in its own episodes.

The action-space regularizer calls its prior on replay batches: states in random order, without their
episodes' history. The walker heuristic is a gait state machine, so its action on such a state is that of
whatever phase the previous call left it in. This script collects states the heuristic visits (with the
exploration noise of ``clone-prior``), labels each with the heuristic's in-episode action, and compares:

- the heuristic called through ``PerState`` on the states shuffled, in batches of 256 (as the regularizer);
- the heuristic reset before every state (always its first phase);
- the mean in-episode action (a constant), for scale.

    python scripts/stateful_labels.py            # RMS distances in the normalised action space
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import sb3_kreg  # noqa: F401  (registers the sb3_kreg/ env ids)
from sb3_kreg.common.action_prior import PerState
from sb3_kreg.priors.clone import collect_states
from sb3_kreg.priors.demonstrations import BipedalHeuristic


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(axis=1).mean()))


def main(argv: list[str] | None = None) -> int:
    """Print the three RMS distances."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--states", type=int, default=20_000)
    parser.add_argument("--env", default="sb3_kreg/BipedalWalkerOriginalMass-v0")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env = gym.make(args.env)
    rng = np.random.default_rng(args.seed)
    obs, labels = collect_states(env, BipedalHeuristic(), args.states, 0.1, rng, seed=args.seed)
    env.close()
    order = rng.permutation(len(obs))
    obs, labels = obs[order], labels[order]
    per_state = PerState(BipedalHeuristic())
    shuffled = np.concatenate([per_state(obs[i : i + 256]) for i in range(0, len(obs), 256)])
    fresh = BipedalHeuristic()
    reset_each = []
    for state in obs:
        fresh.reset()
        reset_each.append(fresh(state))
    print(f"{len(obs)} states of {args.env}, RMS distance to the in-episode action:")
    print(f"  PerState on the shuffled states: {_rms(shuffled, labels):.3f}")
    print(f"  reset before every state:        {_rms(np.stack(reset_each), labels):.3f}")
    print(f"  the mean action (a constant):    {_rms(labels.mean(axis=0, keepdims=True), labels):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
