"""Per-member training speed of a population against stock SB3 DDPG, measured as interleaved ratios.

Stock ``DDPG`` (one model, one env) and populations of K ``KRegDDPG`` members (each with its own env, seed,
replay buffer and random prior, λ = 0.1, Huber loss) in float32 and bf16, with the eager and the compiled
update (``Population(compiled=True)``; compiling is done before the timing), on BipedalWalker-v3 with
rl-zoo3's DDPG settings ([400, 300], batch 256, train_freq 1, gradient_steps 1) and one torch thread.
A population's step is the trainer's (:func:`~sb3_kreg.population.trainer.population_step`): every
member's rollout step (one batched forward of the members' actors, then each member's noise, env step and
storing), then one batched update; no evaluation. After each model's learning-starts phase the variants
take turns for ``--seconds`` each, in a rotating order, so a slow period of the shared machine hits all
alike; each ratio is the median over rounds of (member env steps/s) / (stock env steps/s of the same round).

Run from the repository root: ``python benchmarks/bench_population.py`` (about 10 minutes with the
defaults); see ``docs/performance.md`` for results.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from typing import Any

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from stable_baselines3 import DDPG  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.noise import NormalActionNoise  # noqa: E402

from sb3_kreg import KRegDDPG  # noqa: E402
from sb3_kreg.population import Population  # noqa: E402
from sb3_kreg.population.trainer import population_step  # noqa: E402

ENV = "BipedalWalker-v3"
#: rl-zoo3's DDPG entry for BipedalWalker-v3 (hyperparams/ddpg.yml); the buffer is set by --buffer-size.
ZOO_WALKER: dict[str, Any] = {
    "policy_kwargs": {"net_arch": [400, 300]},
    "gamma": 0.98,
    "learning_rate": 1e-3,
    "batch_size": 256,
    "train_freq": 1,
    "gradient_steps": 1,
}
ZOO_BUFFER_SIZE = 200_000


class _NoCallback(BaseCallback):
    def _on_step(self) -> bool:
        return True


def _noise() -> NormalActionNoise:
    return NormalActionNoise(np.zeros(4), 0.1 * np.ones(4))


class Stock:
    """Stock DDPG, trained in chunks of env steps through its own ``learn()``."""

    def __init__(self, learning_starts: int, buffer_size: int) -> None:
        self.model = DDPG(
            "MlpPolicy",
            ENV,
            action_noise=_noise(),
            learning_starts=learning_starts,
            buffer_size=buffer_size,
            seed=0,
            **ZOO_WALKER,
        )
        self.model.learn(learning_starts + 10)
        self.members = 1

    def run(self, seconds: float) -> tuple[int, float, float]:
        """Train for about ``seconds``; return (member env steps, wall seconds, seconds in updates)."""
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            self.model.learn(25, reset_num_timesteps=False)
            steps += 25
        return steps, time.perf_counter() - start, float("nan")


class PopulationVariant:
    """K KRegDDPG members trained by one population, step by step as the trainer does."""

    def __init__(self, k: int, precision: str, learning_starts: int, buffer_size: int, compiled: bool) -> None:
        prior = DDPG("MlpPolicy", ENV, policy_kwargs=ZOO_WALKER["policy_kwargs"], seed=10_000).actor.state_dict()
        self.models = []
        for seed in range(k):
            model = KRegDDPG(
                "MlpPolicy",
                ENV,
                prior=prior,
                kreg_coef=0.1,
                precision=precision,
                action_noise=_noise(),
                learning_starts=learning_starts,
                buffer_size=buffer_size,
                seed=seed,
                **ZOO_WALKER,
            )
            model.learn(learning_starts)  # random actions into the buffer, no updates yet
            self.models.append(model)
        self.callbacks = []
        for model in self.models:
            _, callback = model._setup_learn(10**9, _NoCallback(), reset_num_timesteps=False)
            callback.on_training_start(locals(), globals())
            self.callbacks.append(callback)
        self.population = Population(self.models, compiled=compiled)
        self.members = k
        self.run(0.0)  # the first updates (state allocation; compiling)

    def run(self, seconds: float) -> tuple[int, float, float]:
        steps, start = 0, time.perf_counter()
        population = self.population
        while True:
            population_step(population, self.callbacks)
            steps += 1
            if time.perf_counter() - start >= seconds:
                break
        elapsed = time.perf_counter() - start
        # The update's share, for the breakdown: three more updates timed on their own (not counted above).
        t0 = time.perf_counter()
        population.train(3)
        update_time = (time.perf_counter() - t0) / 3
        return steps * self.members, elapsed, update_time * steps

    def memory_mib(self, buffer_size: int) -> dict[str, float]:
        """Memory per member: its model (networks, targets, Adam), its share of the stacked copies, its buffer."""
        model = self.models[0]
        model_bytes = sum(p.numel() * p.element_size() for p in model.policy.parameters())
        for optimizer in (model.actor.optimizer, model.critic.optimizer):
            for state in optimizer.state.values():
                model_bytes += sum(t.numel() * t.element_size() for t in state.values() if th.is_tensor(t))
        population = self.population
        nets = [population.actor, population.actor_target, *population.critics, *population.critic_targets]
        tensors = [net.flat for net in nets] + [net.flat.grad for net in nets if net.flat.grad is not None]
        for optimizer in population.optimizers.values():
            for state in optimizer.state.values():
                tensors += [t for t in state.values() if th.is_tensor(t)]
        # θᴷ, and the update's buffers: bf16 copies and gradients, activations, the batch.
        tensors += [t for t in vars(population).values() if th.is_tensor(t)]
        tensors += population._critic_casts + list(population._own_casts.values())
        for workspace in (population._actor_ws, population._critic_ws):
            tensors += workspace.products + workspace.hidden + workspace.input_grads + workspace.grads
        stacked = sum(t.numel() * t.element_size() for t in tensors)
        stacked += sum(array.nbytes for array in population._staged.values())
        buffer = model.replay_buffer
        assert buffer is not None
        buffer_bytes = sum(
            getattr(buffer, name).nbytes for name in ("observations", "next_observations", "actions", "rewards")
        )
        buffer_bytes += buffer.dones.nbytes + buffer.timeouts.nbytes
        mib = 2**20
        return {
            "model": model_bytes / mib,
            "stacked": stacked / len(population) / mib,
            "buffer_at_zoo_size": buffer_bytes * ZOO_BUFFER_SIZE / buffer_size / mib,
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=int, default=[1, 2, 4, 8, 16, 32], help="population sizes K")
    parser.add_argument("--precisions", nargs="+", default=["float32", "bf16"], choices=["float32", "bf16"])
    parser.add_argument(
        "--updates",
        nargs="+",
        default=["eager", "compiled"],
        choices=["eager", "compiled"],
        help="the populations' update: eager, compiled (Population(compiled=True)) or both (default)",
    )
    parser.add_argument("--rounds", type=int, default=3, help="rounds of turns (default 3)")
    parser.add_argument("--seconds", type=float, default=6.0, help="seconds per turn (default 6)")
    parser.add_argument("--learning-starts", type=int, default=1000, help="random steps per model first")
    parser.add_argument(
        "--buffer-size", type=int, default=20_000, help="replay buffer per model (memory is scaled to 200k)"
    )
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"{platform.processor() or platform.machine()}, torch {th.__version__}, {os.cpu_count()} CPUs")
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    variants: dict[str, Any] = {"stock DDPG": Stock(args.learning_starts, args.buffer_size)}
    for update in args.updates:
        for precision in args.precisions:
            for k in args.sizes:
                name = f"{precision} K={k}" + (" compiled" if update == "compiled" else "")
                started = time.perf_counter()
                variants[name] = PopulationVariant(
                    k, precision, args.learning_starts, args.buffer_size, compiled=update == "compiled"
                )
                print(f"built {name} ({time.perf_counter() - started:.0f} s)", flush=True)
    names = list(variants)
    ratios: dict[str, list[float]] = {name: [] for name in names}
    speeds: dict[str, list[float]] = {name: [] for name in names}
    update_ms: dict[str, list[float]] = {name: [] for name in names}
    for round_index in range(args.rounds):
        order = names[round_index % len(names) :] + names[: round_index % len(names)]
        results = {}
        for name in order:
            steps, seconds, in_update = variants[name].run(args.seconds)
            results[name] = steps / seconds
            update_ms[name].append(1e3 * in_update / steps)
        for name in names:
            speeds[name].append(results[name])
            ratios[name].append(results[name] / results["stock DDPG"])
        line = " | ".join(f"{name} {results[name]:.1f}" for name in names)
        print(f"round {round_index + 1}: {line}", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print("\n| variant | env steps/s, all members (median) | ratio to stock [min–max] | ms/member-step in update |")
    print("| --- | --- | --- | --- |")
    for name in names:
        low, high = min(ratios[name]), max(ratios[name])
        ms = statistics.median(update_ms[name])
        ms_text = "—" if name == "stock DDPG" else f"{ms:.2f}"
        print(
            f"| {name} | {statistics.median(speeds[name]):.1f} | {statistics.median(ratios[name]):.2f} "
            f"[{low:.2f}–{high:.2f}] | {ms_text} |"
        )
    print(
        "\nmemory per member (MiB): model = networks + Adam; stacked = its share of the population's copies and buffers"
    )
    for name in names:
        if name != "stock DDPG":
            memory = variants[name].memory_mib(args.buffer_size)
            print(f"  {name}: " + ", ".join(f"{key} {value:.1f}" for key, value in memory.items()))


if __name__ == "__main__":
    main()
