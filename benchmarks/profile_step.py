"""Where the fast training step's time goes (issue 4): a cProfile of KRegDDPG's ``learn()`` and the cost of
one [400, 300] layer's forward with its operands hot in L2 or cycled through many weight sets (cold).

    python benchmarks/profile_step.py profile      # top functions by own time over 600 env steps
    python benchmarks/profile_step.py gemm         # hot vs cold forward of a 256 x 400 -> 300 layer

Run it on a quiet machine; the numbers in ``docs/performance.md``'s gap analysis come from it.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.noise import NormalActionNoise

from sb3_kreg import KRegDDPG


def profile(steps: int) -> None:
    env = gym.make("BipedalWalker-v3")
    kwargs = {"policy_kwargs": {"net_arch": [400, 300]}, "gamma": 0.98, "buffer_size": 20_000}
    prior = KRegDDPG("MlpPolicy", env, kreg_coef=0.0, **kwargs).actor.state_dict()
    noise = NormalActionNoise(np.zeros(4), 0.1 * np.ones(4))
    model = KRegDDPG("MlpPolicy", env, prior=prior, learning_starts=500, action_noise=noise, seed=0, **kwargs)
    model.learn(800)
    profiler = cProfile.Profile()
    profiler.enable()
    model.learn(steps, reset_num_timesteps=False)
    profiler.disable()
    pstats.Stats(profiler).sort_stats("tottime").print_stats(30)


def gemm(rounds: int) -> None:
    batch, n_in, n_out = 256, 400, 300
    pools = {"hot (1 set)": 1, "cold (16 sets, 14 MB)": 16}
    sets = {
        name: [(th.randn(batch, n_in), th.randn(n_out, n_in), th.randn(n_out)) for _ in range(n)]
        for name, n in pools.items()
    }
    times: dict[str, list[float]] = {name: [] for name in pools}
    for _ in range(rounds):
        for name, pool in sets.items():
            calls = 48 // len(pool)
            start = time.perf_counter()
            for _ in range(calls):
                for x, weight, bias in pool:
                    th.relu_(th.nn.functional.linear(x, weight, bias))
            times[name].append((time.perf_counter() - start) / (calls * len(pool)))
    for name, values in times.items():
        print(f"{name}: median {statistics.median(values) * 1e3:.3f} ms per forward (linear + ReLU)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=["profile", "gemm"])
    parser.add_argument("--steps", type=int, default=600, help="profile: env steps")
    parser.add_argument("--rounds", type=int, default=15, help="gemm: interleaved rounds")
    args = parser.parse_args()
    th.set_num_threads(1)
    profile(args.steps) if args.mode == "profile" else gemm(args.rounds)


if __name__ == "__main__":
    main()
