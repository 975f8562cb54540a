"""Training speed of KRegDDPG against stock SB3 DDPG, measured as interleaved A/B ratios.

Three measurements, each in a few minutes on a 2-core CPU:

``throughput`` (default)
    Stock ``DDPG``, ``KRegDDPG`` with its defaults (λ = 0.1, a random prior of the same architecture),
    the same with λ = 0, with ``precision="bf16"``, with ``step="exact"``, and with the fast step's autograd
    path instead of its hand-written MLP kernels, stock ``TD3`` and ``KRegTD3`` with its defaults
    (``--only`` picks variants by substring), all on BipedalWalker-v3 with
    rl-zoo3's DDPG hyperparameters ([400, 300], batch 256, train_freq 1, gradient_steps 1) at one torch
    thread. After each model's learning-starts phase the variants take turns in chunks of env steps
    (A B C … A B C …), so a slow period of the shared machine hits all of them alike; it prints the median
    steps/s of each and the median of the per-round ratios.
``scaling``
    Two concurrent single-thread runs (two processes, as a sweep runs them) against one, alternating
    (1, 2, 1, 2 …): the total steps/s of two divided by that of one.
``bf16-learning``
    Evaluation returns on Pendulum-v1 with and without ``precision="bf16"``, same seeds, written to a CSV.

Run from the repository root, e.g. ``python benchmarks/bench_train_step.py throughput``; see
``docs/performance.md`` for the results and how to read them.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# One thread per process, set before torch loads its thread pools (the comparison is at equal threads).
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from stable_baselines3 import DDPG, TD3  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.noise import NormalActionNoise  # noqa: E402
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm  # noqa: E402

from sb3_kreg import KRegDDPG, KRegTD3  # noqa: E402
from sb3_kreg.common.fast_step import FastStep  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"

#: rl-zoo3's DDPG entry for BipedalWalker-v3 (hyperparams/ddpg.yml), as SB3 constructor arguments.
ZOO_WALKER: dict[str, Any] = {
    "policy_kwargs": {"net_arch": [400, 300]},
    "gamma": 0.98,
    "buffer_size": 200_000,
    "learning_starts": 10_000,
    "learning_rate": 1e-3,
    "batch_size": 256,
    "train_freq": 1,
    "gradient_steps": 1,
}


def _walker_noise() -> NormalActionNoise:
    return NormalActionNoise(np.zeros(4), 0.1 * np.ones(4))


def random_prior(env_id: str, net_arch: list[int], seed: int) -> dict[str, th.Tensor]:
    """θᴷ for the benchmark: the actor weights of an untrained DDPG of the same architecture."""
    return DDPG("MlpPolicy", env_id, policy_kwargs={"net_arch": net_arch}, seed=seed).policy.actor.state_dict()


def without_kernels(model: KRegDDPG) -> KRegDDPG:
    """The model with the fast step's autograd path instead of its hand-written MLP kernels."""
    model._fast_step = FastStep(model, kernels=False)
    return model


def make_variants(env_id: str, learning_starts: int, seed: int) -> dict[str, Callable[[], OffPolicyAlgorithm]]:
    """The models of the throughput benchmark, by name (built lazily, each with its own env)."""
    kwargs = {**ZOO_WALKER, "learning_starts": learning_starts, "seed": seed}
    prior = random_prior(env_id, ZOO_WALKER["policy_kwargs"]["net_arch"], seed + 1)
    return {
        "stock DDPG": lambda: DDPG("MlpPolicy", env_id, action_noise=_walker_noise(), **kwargs),
        "KRegDDPG default (λ=0.1)": lambda: KRegDDPG(
            "MlpPolicy", env_id, prior=prior, action_noise=_walker_noise(), **kwargs
        ),
        "KRegDDPG λ=0": lambda: KRegDDPG(
            "MlpPolicy", env_id, prior=prior, kreg_coef=0.0, action_noise=_walker_noise(), **kwargs
        ),
        "KRegDDPG bf16 (λ=0.1)": lambda: KRegDDPG(
            "MlpPolicy", env_id, prior=prior, precision="bf16", action_noise=_walker_noise(), **kwargs
        ),
        'KRegDDPG step="exact" (λ=0.1)': lambda: KRegDDPG(
            "MlpPolicy", env_id, prior=prior, step="exact", action_noise=_walker_noise(), **kwargs
        ),
        "KRegDDPG autograd fast step (λ=0.1)": lambda: without_kernels(
            KRegDDPG("MlpPolicy", env_id, prior=prior, action_noise=_walker_noise(), **kwargs)
        ),
        "stock TD3": lambda: TD3("MlpPolicy", env_id, action_noise=_walker_noise(), **kwargs),
        "KRegTD3 default (λ=0.1)": lambda: KRegTD3(
            "MlpPolicy", env_id, prior=prior, action_noise=_walker_noise(), **kwargs
        ),
    }


class TrainTimer:
    """Wall time spent inside ``model.train()`` (the gradient updates), to split it from the rollout's."""

    def __init__(self, model: OffPolicyAlgorithm) -> None:
        self.seconds = 0.0
        self._train = model.train
        model.train = self  # type: ignore[method-assign]

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        start = time.perf_counter()
        self._train(*args, **kwargs)
        self.seconds += time.perf_counter() - start


def _chunk(model: OffPolicyAlgorithm, steps: int) -> tuple[float, float, float]:
    """
    Train ``steps`` more env steps.

    :return: steps per wall second, steps per CPU second of this process, and the wall milliseconds per
        step spent in ``train()`` (the rest is the rollout: action, env step, buffer, SB3's loop)
    """
    timer = model.train if isinstance(model.train, TrainTimer) else TrainTimer(model)
    in_train = timer.seconds
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return steps / wall, steps / max(cpu, 1e-9), (timer.seconds - in_train) / steps * 1e3


def throughput(args: argparse.Namespace) -> None:
    th.set_num_threads(args.threads)
    factories = make_variants(args.env, args.learning_starts, args.seed)
    if args.only:
        factories = {name: factory for name, factory in factories.items() if any(o in name for o in args.only)}
    models: dict[str, OffPolicyAlgorithm] = {}
    for name, factory in factories.items():
        model = factory()
        # The learning-starts phase (random actions, no updates), then a short warm-up of the training step.
        model.learn(args.learning_starts + args.warmup)
        models[name] = model
    wall: dict[str, list[float]] = {name: [] for name in models}
    cpu: dict[str, list[float]] = {name: [] for name in models}
    train_ms: dict[str, list[float]] = {name: [] for name in models}
    for round_index in range(args.rounds):
        # Rotate the order each round so no variant always runs right after the same one.
        names = list(models)
        names = names[round_index % len(names) :] + names[: round_index % len(names)]
        for name in names:
            w, c, t = _chunk(models[name], args.chunk)
            wall[name].append(w)
            cpu[name].append(c)
            train_ms[name].append(t)
        print(f"round {round_index + 1}/{args.rounds}: " + ", ".join(f"{n}: {wall[n][-1]:.1f}" for n in models))
    base = next(iter(models))
    print()
    print(_machine(args.threads))
    print(
        f"{args.rounds} rounds x {args.chunk} env steps per variant after learning_starts={args.learning_starts}, "
        f"env {args.env}"
    )
    print()
    print(
        f"| variant | median steps/s | ratio to {base} (wall) [quartiles] | ratio (CPU time) "
        f"| ms/step in train() | ms/step rollout | train() ratio |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name in models:
        ratios = [a / b for a, b in zip(wall[name], wall[base], strict=True)]
        q1, _, q3 = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else (ratios[0], 0, ratios[0])
        ratio_cpu = statistics.median(a / b for a, b in zip(cpu[name], cpu[base], strict=True))
        step_ms = [1e3 / w for w in wall[name]]
        rollout_ms = statistics.median(s - t for s, t in zip(step_ms, train_ms[name], strict=True))
        train_ratio = statistics.median(b / a for a, b in zip(train_ms[name], train_ms[base], strict=True))
        print(
            f"| {name} | {statistics.median(wall[name]):.1f} | {statistics.median(ratios):.2f} [{q1:.2f}–{q3:.2f}] "
            f"| {ratio_cpu:.2f} | {statistics.median(train_ms[name]):.2f} | {rollout_ms:.2f} | {train_ratio:.2f} |"
        )
    pairs = [
        ("KRegDDPG default (λ=0.1)", "KRegDDPG λ=0", "regularizer cost (λ=0.1 vs λ=0)"),
        ("KRegDDPG bf16 (λ=0.1)", "KRegDDPG default (λ=0.1)", "bf16 vs float32"),
        ("KRegDDPG default (λ=0.1)", "KRegDDPG autograd fast step (λ=0.1)", "MLP kernels vs the autograd fast step"),
        ("KRegTD3 default (λ=0.1)", "stock TD3", "KRegTD3 vs stock TD3"),
        ("KRegTD3 default (λ=0.1)", "KRegDDPG default (λ=0.1)", "KRegTD3 vs KRegDDPG"),
    ]
    for a_name, b_name, label in pairs:
        if a_name in wall and b_name in wall:
            ratio = statistics.median(a / b for a, b in zip(wall[a_name], wall[b_name], strict=True))
            train_ratio = statistics.median(a / b for a, b in zip(train_ms[a_name], train_ms[b_name], strict=True))
            print(
                f"\n{label}: env steps/s ratio {ratio:.3f} ({(1 / ratio - 1) * 100:+.1f} % time per env step); "
                f"train() time ratio {train_ratio:.3f} ({(train_ratio - 1) * 100:+.1f} % time per update)",
                end="",
            )
    print()


def _scaling_worker(args: argparse.Namespace, ready: Any, go: Any, out: Any) -> None:
    th.set_num_threads(1)
    model = make_variants(args.env, args.learning_starts, args.seed)["KRegDDPG default (λ=0.1)"]()
    model.learn(args.learning_starts + args.warmup)
    while True:
        ready.put(True)
        steps = go.get()
        if steps is None:
            return
        out.put(_chunk(model, steps)[0] if steps else 0.0)


def _loop_worker(kind: str, seconds: float, out: Any) -> None:
    th.set_num_threads(1)
    x, w = th.randn(256, 400), th.randn(300, 400)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if kind == "gemm":
            x.mm(w.t())
        else:
            for _ in range(1000):
                pass
        count += 1
    out.put(count / (time.perf_counter() - start))


def machine_scaling(ctx: Any, kind: str, seconds: float = 4.0) -> float:
    """
    What the machine allows right now: the total rate of a bare loop in two processes over one.

    ``kind="gemm"``: the [256, 400] x [400, 300] matrix product of the training step; ``"python"``: an empty
    Python loop. Neither shares anything between processes, so a ratio well below 2 means the second
    CPU is not free (other work, or two vCPUs on one physical core).
    """
    rates = []
    for n in (1, 2):
        out = ctx.Queue()
        procs = [ctx.Process(target=_loop_worker, args=(kind, seconds, out)) for _ in range(n)]
        for proc in procs:
            proc.start()
        rates.append(sum(out.get() for _ in procs))
        for proc in procs:
            proc.join()
    return rates[1] / rates[0]


def scaling(args: argparse.Namespace) -> None:
    ctx = mp.get_context("spawn")
    ceiling_before = [machine_scaling(ctx, kind) for kind in ("gemm", "python")]
    go = [ctx.Queue() for _ in range(2)]
    ready, out = ctx.Queue(), ctx.Queue()
    workers = [ctx.Process(target=_scaling_worker, args=(args, ready, go[i], out)) for i in range(2)]
    for worker in workers:
        worker.start()
    one: list[float] = []
    two: list[float] = []
    try:
        for round_index in range(args.rounds):
            for n in (1, 2):
                for _ in range(2):
                    ready.get()
                for i in range(2):
                    # With n=1, worker 1 trains 0 steps (it idles) while worker 0 runs alone.
                    go[i].put(args.chunk if i < n else 0)
                # An idle worker reports 0 steps/s; the total is what the machine delivered.
                total = sum(out.get() for _ in range(2))
                (one if n == 1 else two).append(total)
            print(f"round {round_index + 1}/{args.rounds}: one run {one[-1]:.1f} steps/s, two runs {two[-1]:.1f} total")
    finally:
        for i in range(2):
            ready.get()
            go[i].put(None)
        for worker in workers:
            worker.join()
    ratio = statistics.median(b / a for a, b in zip(one, two, strict=True))
    ceiling_after = [machine_scaling(ctx, kind) for kind in ("gemm", "python")]
    print()
    print(_machine(1))
    print(
        "the machine's own scaling right now (bare loops, total rate of two processes / one): "
        f"GEMM loop {ceiling_before[0]:.2f} before, {ceiling_after[0]:.2f} after; "
        f"Python loop {ceiling_before[1]:.2f} before, {ceiling_after[1]:.2f} after"
    )
    print(f"KRegDDPG default on {args.env}, {args.rounds} rounds x {args.chunk} env steps per run")
    print()
    print("| runs side by side | median total steps/s | scaling (two / one, paired) |")
    print("| --- | --- | --- |")
    print(f"| 1 | {statistics.median(one):.1f} | 1.00 |")
    print(f"| 2 | {statistics.median(two):.1f} | {ratio:.2f} |")


def bf16_learning(args: argparse.Namespace) -> None:
    th.set_num_threads(args.threads)
    rows: list[dict[str, Any]] = []
    for precision in ("float32", "bf16"):
        for seed in range(args.seeds):
            model = KRegDDPG(
                "MlpPolicy",
                "Pendulum-v1",
                kreg_coef=0.0,
                precision=precision,
                policy_kwargs={"net_arch": [64, 64]},
                learning_starts=1000,
                gamma=0.98,
                action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)),
                seed=seed,
            )
            eval_env = gym.make("Pendulum-v1")
            for step in range(0, args.steps + 1, args.eval_every):
                if step:
                    model.learn(args.eval_every, reset_num_timesteps=False)
                eval_env.reset(seed=10_000 + seed)  # the same evaluation episodes for both precisions
                mean, std = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
                rows.append({"precision": precision, "seed": seed, "step": step, "mean_return": mean, "std": std})
                print(f"{precision:8s} seed {seed} step {step:6d}: {mean:8.1f} ± {std:.1f}")
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / "bf16_pendulum.csv"
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"\nwrote {path}\n")
    steps = sorted({row["step"] for row in rows})
    print("| step | " + " | ".join(f"{p} mean return (seeds)" for p in ("float32", "bf16")) + " |")
    print("| --- | --- | --- |")
    for step in steps:
        cells = []
        for precision in ("float32", "bf16"):
            returns = [r["mean_return"] for r in rows if r["precision"] == precision and r["step"] == step]
            cells.append(f"{np.mean(returns):.0f} ({', '.join(f'{r:.0f}' for r in returns)})")
        print(f"| {step} | " + " | ".join(cells) + " |")


def _machine(threads: int) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"machine: {cpu}, {os.cpu_count()} CPUs; torch {th.__version__}, {threads} thread(s); "
        f"load average before the table {os.getloadavg()[0]:.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", nargs="?", default="throughput", choices=["throughput", "scaling", "bf16-learning"])
    parser.add_argument("--env", default="BipedalWalker-v3")
    parser.add_argument("--rounds", type=int, default=6, help="rounds of interleaved chunks")
    parser.add_argument("--chunk", type=int, default=500, help="env steps per variant per round")
    parser.add_argument("--learning-starts", type=int, default=ZOO_WALKER["learning_starts"])
    parser.add_argument("--warmup", type=int, default=200, help="training steps before timing starts")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="*", help="throughput: run only the variants whose names contain these")
    parser.add_argument("--seeds", type=int, default=3, help="bf16-learning: seeds per precision")
    parser.add_argument("--steps", type=int, default=5000, help="bf16-learning: env steps per run")
    parser.add_argument("--eval-every", type=int, default=1000, help="bf16-learning: env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=10, help="bf16-learning: episodes per evaluation")
    args = parser.parse_args()
    {"throughput": throughput, "scaling": scaling, "bf16-learning": bf16_learning}[args.mode](args)


if __name__ == "__main__":
    main()
