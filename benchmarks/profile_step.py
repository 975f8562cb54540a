"""Where the fast training step's time goes: a cProfile of KRegDDPG's ``learn()`` and the cost of
one [400, 300] layer's forward with its operands hot in L2 or cycled through many weight sets (cold).

    python benchmarks/profile_step.py profile      # top functions by own time over 600 env steps
    python benchmarks/profile_step.py gemm         # hot vs cold forward of a 256 x 400 -> 300 layer
    python benchmarks/profile_step.py trace        # torch.profiler of 300 updates, by op and input shape
    python benchmarks/profile_step.py faults       # minor page faults per update (getrusage)
    python benchmarks/profile_step.py layouts      # the three products of a [400, 300] layer, operand layouts
    python benchmarks/profile_step.py mkl-pack     # F.linear vs MKL packed weights (packed once / every use)
    python benchmarks/profile_step.py buffers      # the update vs one that allocates nothing (interleaved)
    python benchmarks/profile_step.py adam         # SB3's single-tensor Adam vs the fused kernel, a walker critic

Run it on a quiet machine; the numbers in ``docs/performance.md``'s gap analysis come from it.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.noise import NormalActionNoise

from sb3_kreg import KRegDDPG
from sb3_kreg.fast.ops import flush_denormals


def profile(steps: int) -> None:
    model = _model()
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


def _model() -> KRegDDPG:
    """A default KRegDDPG on BipedalWalker-v3 ([400, 300], random prior), past its learning start."""
    env = gym.make("BipedalWalker-v3")
    kwargs = {"policy_kwargs": {"net_arch": [400, 300]}, "gamma": 0.98, "buffer_size": 20_000}
    prior = KRegDDPG("MlpPolicy", env, kreg_coef=0.0, **kwargs).actor.state_dict()
    noise = NormalActionNoise(np.zeros(4), 0.1 * np.ones(4))
    model = KRegDDPG("MlpPolicy", env, prior=prior, learning_starts=500, action_noise=noise, seed=0, **kwargs)
    model.learn(1000)
    return model


def _updates(model: KRegDDPG, n: int) -> None:
    for _ in range(n):
        model._n_updates += 1
        model._fast_step._kernel_update(256, 0.1)  # type: ignore[union-attr]


def trace(updates: int) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    model = _model()
    with flush_denormals(True):
        _updates(model, 50)
        with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            _updates(model, updates)
    table = prof.key_averages(group_by_input_shape=True).table(
        sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=24, max_shapes_column_width=60
    )
    print(table)


def faults(updates: int) -> None:
    import resource

    model = _model()
    with flush_denormals(True):
        _updates(model, 20)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        _updates(model, updates)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    print(f"minor page faults per update: {(after - before) / updates:.2f}")


def _interleave(cases: dict[str, Callable[[], object]], rounds: int, calls: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, case in cases.items():
            case()
            start = time.perf_counter()
            for _ in range(calls):
                case()
            times[name].append((time.perf_counter() - start) / calls)
    return times


def layouts(rounds: int) -> None:
    batch, n_in, n_out = 256, 400, 300
    x, weight, bias, grad = th.randn(batch, n_in), th.randn(n_out, n_in), th.randn(n_out), th.randn(batch, n_out)
    weight_t = weight.t().contiguous()
    cases: dict[str, Callable[[], object]] = {
        "forward x @ W^T (F.linear)": lambda: th.nn.functional.linear(x, weight, bias),
        "forward x @ W^T, W stored transposed": lambda: th.addmm(bias, x, weight_t),
        "weight gradient g^T @ x": lambda: grad.t().mm(x),
        "weight gradient, transposed result x^T @ g": lambda: x.t().mm(grad),
        "input gradient g @ W": lambda: grad.mm(weight),
        "input gradient, W stored transposed": lambda: grad.mm(weight_t.t()),
    }
    for name, values in _interleave(cases, rounds, 40).items():
        print(f"{name}: median {statistics.median(values) * 1e3:.3f} ms")


def mkl_pack(rounds: int) -> None:
    batch, n_in, n_out = 256, 400, 300
    x, weight, bias = th.randn(batch, n_in), th.randn(n_out, n_in), th.randn(n_out)
    packed = th.ops.mkl._mkl_reorder_linear_weight(weight, batch)
    cases: dict[str, Callable[[], object]] = {
        "F.linear": lambda: th.nn.functional.linear(x, weight, bias),
        "MKL packed weight": lambda: th.ops.mkl._mkl_linear(x, packed, weight, bias, batch),
        "MKL, packed before each use": lambda: th.ops.mkl._mkl_linear(
            x, th.ops.mkl._mkl_reorder_linear_weight(weight, batch), weight, bias, batch
        ),
    }
    for name, values in _interleave(cases, rounds, 30).items():
        print(f"{name}: median {statistics.median(values) * 1e3:.3f} ms per [400, 300] forward")


def buffers(rounds: int) -> None:
    """The update as it is against one whose regularizer difference, weight gradients and activations go into
    buffers kept between updates (patched in for the measurement only)."""
    from sb3_kreg.common import regularizer
    from sb3_kreg.fast.kernels import MLPKernel

    model = _model()
    kreg = model.kreg
    assert kreg is not None
    stock = (regularizer.KnowledgeRegularizer.add_penalty_grad_, MLPKernel.forward, MLPKernel.backward)
    diffs = [th.empty_like(prior) for prior in kreg.prior_tensors]
    outputs: dict[tuple[int, int, int], th.Tensor] = {}
    grads: dict[tuple[int, int], tuple[th.Tensor, th.Tensor]] = {}

    def penalty(self: Any, params: list[th.Tensor], coef: float) -> th.Tensor:
        for diff, param, prior in zip(diffs, params, self.prior_tensors, strict=True):
            th.sub(param, prior, out=diff)
        distance = th.linalg.vector_norm(th.stack(th._foreach_norm(diffs)))
        if coef != 0:
            th._foreach_add_([param.grad for param in params], diffs, alpha=2.0 * coef)
        return distance

    def forward(self: Any, x: th.Tensor, weights: Any, inputs: Any = None) -> th.Tensor:
        for index, (weight, bias) in enumerate(weights):
            if inputs is not None:
                inputs.append(x)
            key = (id(self), index, x.shape[0])
            if key not in outputs:
                outputs[key] = th.empty(x.shape[0], weight.shape[0])
            x = th.addmm(bias, x, weight.t(), out=outputs[key])
            if index < len(weights) - 1:
                x = self._activation_(x)
        return th.tanh_(x) if self.squash else x

    def backward(self: Any, grad: th.Tensor, output: th.Tensor, inputs: Any, weights: Any, param_grads: bool = True,
                 input_columns: Any = None) -> Any:  # fmt: skip
        if self.squash:
            grad = th.ops.aten.tanh_backward(grad, output)
        result: list[th.Tensor] = []
        for index in range(len(weights) - 1, -1, -1):
            weight, bias = weights[index]
            if param_grads:
                key = (id(self), index)
                if key not in grads:
                    grads[key] = (th.empty_like(weight), th.empty_like(bias))
                result.append(th.sum(grad, 0, out=grads[key][1]))
                result.append(th.mm(grad.t(), inputs[index], out=grads[key][0]))
            if index == 0:
                return result[::-1], None if input_columns is None else grad.mm(weight[:, input_columns])
            grad = grad.mm(weight)
            th.ops.aten.threshold_backward.grad_input(grad, inputs[index], 0, grad_input=grad)
        raise AssertionError("unreachable")

    variants = {"current": stock, "no allocation": (penalty, forward, backward)}
    times: dict[str, list[float]] = {name: [] for name in variants}
    with flush_denormals(True):
        for round_index in range(rounds):
            order = list(variants.items())[:: 1 if round_index % 2 == 0 else -1]
            for name, (pen, fwd, bwd) in order:
                regularizer.KnowledgeRegularizer.add_penalty_grad_ = pen  # type: ignore[method-assign]
                MLPKernel.forward, MLPKernel.backward = fwd, bwd  # type: ignore[method-assign]
                _updates(model, 3)
                start = time.perf_counter()
                _updates(model, 25)
                times[name].append((time.perf_counter() - start) / 25)
    regularizer.KnowledgeRegularizer.add_penalty_grad_, MLPKernel.forward, MLPKernel.backward = stock  # type: ignore[method-assign]
    ratios = [a / b for a, b in zip(times["current"], times["no allocation"], strict=True)]
    for name, values in times.items():
        print(f"{name}: median {statistics.median(values) * 1e3:.3f} ms per update")
    print(f"speed-up of no allocation: median {statistics.median(ratios):.3f} [{min(ratios):.3f}-{max(ratios):.3f}]")


def adam(rounds: int) -> None:
    """One Adam step over the parameters of the walker's [400, 300] critic (24 + 4 inputs): the kernel stock
    SB3 runs on CPU (``foreach=None``, the single-tensor path) against the fused one, interleaved."""
    shapes = [(400, 28), (400,), (300, 400), (300,), (1, 300), (1,)]
    optimizers = {}
    for name, kwargs in (("single-tensor (stock)", {"foreach": False}), ("fused", {"fused": True})):
        params = [th.nn.Parameter(th.randn(shape)) for shape in shapes]
        for param in params:
            param.grad = th.randn_like(param)
        optimizers[name] = th.optim.Adam(params, lr=1e-3, **kwargs)
    cases: dict[str, Callable[[], object]] = {name: optimizer.step for name, optimizer in optimizers.items()}
    times = _interleave(cases, rounds, 40)
    for name, values in times.items():
        print(f"{name}: median {statistics.median(values) * 1e3:.3f} ms per critic step")
    ratios = [slow / fast for slow, fast in zip(times["single-tensor (stock)"], times["fused"], strict=True)]
    print(f"fused speed-up: median {statistics.median(ratios):.2f} [{min(ratios):.2f}-{max(ratios):.2f}]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "mode", choices=["profile", "gemm", "trace", "faults", "layouts", "mkl-pack", "buffers", "adam"]
    )
    parser.add_argument("--steps", type=int, default=600, help="profile: env steps")
    parser.add_argument(
        "--rounds", type=int, default=15, help="gemm, layouts, mkl-pack, buffers, adam: interleaved rounds"
    )
    parser.add_argument("--updates", type=int, default=300, help="trace, faults: training updates")
    args = parser.parse_args()
    th.set_num_threads(1)
    modes: dict[str, Callable[[], None]] = {
        "profile": lambda: profile(args.steps),
        "gemm": lambda: gemm(args.rounds),
        "trace": lambda: trace(args.updates),
        "faults": lambda: faults(args.updates),
        "layouts": lambda: layouts(args.rounds),
        "mkl-pack": lambda: mkl_pack(args.rounds),
        "buffers": lambda: buffers(args.rounds),
        "adam": lambda: adam(args.rounds),
    }
    modes[args.mode]()


if __name__ == "__main__":
    main()
