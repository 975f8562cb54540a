"""The small operations of the fast step, and the probe of the private torch ops they use.

Each computes what its stock Stable-Baselines3 counterpart computes, up to floating-point reassociation:

- :func:`soft_update_`: the Polyak update of many tensors in one multi-tensor pass;
- :func:`is_mode_free`: whether train/eval mode can change a network's output at all, so that switching
  it every step can be skipped;
- :func:`sample_plain_replay`: a lean ``ReplayBuffer.sample`` that draws the same indices from the same
  NumPy random stream as SB3's;
- :func:`flush_denormals`: treat subnormal floats as zero on CPU for the duration of a training step.

Some of the fast step's kernels are private torch functions (``torch._foreach_*``,
``torch.ops.aten.*_backward``; Adam's ``torch._fused_adam_`` is probed in :mod:`sb3_kreg.fast.adam`), stable for
years but not promised. :func:`private_ops_work` runs each once on a few numbers and compares it with public
ops; where one is missing or computes something else, the fast step uses public ops only (the same update,
somewhat slower).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator, Sequence

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn

__all__ = [
    "MODE_FREE_MODULES",
    "clear_grads",
    "copy_all_",
    "flush_denormals",
    "is_mode_free",
    "private_ops_work",
    "sample_plain_replay",
    "soft_update_",
]

#: Modules whose forward does not read ``self.training``: putting them in train or eval mode is a no-op.
#: Containers are listed too; anything else (batch norm, dropout, a user's module) counts as mode-dependent.
MODE_FREE_MODULES: tuple[type[nn.Module], ...] = (
    nn.Linear,
    nn.Sequential,
    nn.ModuleList,
    nn.ModuleDict,
    nn.Flatten,
    nn.Identity,
    nn.LayerNorm,
    nn.ReLU,
    nn.ReLU6,
    nn.LeakyReLU,
    nn.ELU,
    nn.SELU,
    nn.CELU,
    nn.GELU,
    nn.SiLU,
    nn.Mish,
    nn.Tanh,
    nn.Sigmoid,
    nn.Softplus,
    nn.Hardtanh,
    nn.Hardswish,
    nn.Hardsigmoid,
)


def _run_private_ops(device: th.device) -> bool:
    """Each private op of the fast step once, against public ops: True if all agree."""

    def close(a: th.Tensor, b: th.Tensor) -> bool:
        return bool(th.allclose(a.cpu(), b.cpu(), rtol=1e-5, atol=1e-6))

    x = th.tensor([0.5, -1.0, 2.0], device=device)
    y = th.tensor([1.5, 0.25, -3.0], device=device)
    g = th.tensor([0.1, -0.2, 0.3], device=device)
    checks: list[bool] = []
    a = [x.clone()]
    th._foreach_lerp_(a, [y], 0.25)
    checks.append(close(a[0], x + 0.25 * (y - x)))
    th._foreach_copy_(a, [y])
    checks.append(close(a[0], y))
    th._foreach_add_(a, [g], alpha=2.0)
    checks.append(close(a[0], y + 2.0 * g))
    checks.append(close(th._foreach_sub([x], [y])[0], x - y))
    checks.append(close(th._foreach_norm([x])[0], x.norm()))
    t = th.tanh(x)
    checks.append(close(th.ops.aten.tanh_backward(g, t), g * (1 - t * t)))
    out = g.clone()
    th.ops.aten.tanh_backward.grad_input(out, t, grad_input=out)
    checks.append(close(out, g * (1 - t * t)))
    out = g.clone()
    th.ops.aten.threshold_backward.grad_input(out, x, 0, grad_input=out)
    checks.append(close(out, g * (x > 0)))
    return all(checks)


@functools.cache
def _probe(device_type: str) -> bool:
    try:
        return _run_private_ops(th.device(device_type))
    except Exception:  # a missing op, another signature, no kernel for this device: all mean "no"
        return False


def private_ops_work(device: th.device | str) -> bool:
    """
    Whether the private multi-tensor and backward ops of the fast step exist on ``device`` and compute what they
    should (Adam's: :func:`~sb3_kreg.fast.adam.fused_adam_works`).

    Probed once per device type (on a few numbers, against public ops); any error counts as "no".

    :param device: where the fast step runs
    """
    return _probe(th.device(device).type)


def is_mode_free(module: nn.Module, containers: tuple[type[nn.Module], ...] = ()) -> bool:
    """
    Whether ``module.train(mode)`` cannot change what ``module`` computes.

    :param module: the network
    :param containers: further module types known not to read ``self.training`` themselves (e.g. SB3's
        ``Actor`` and ``ContinuousCritic``, whose own forward only calls their children)
    :return: True if every submodule is of a type in :data:`MODE_FREE_MODULES` or ``containers``
    """
    allowed = MODE_FREE_MODULES + containers
    return all(type(sub) in allowed for sub in module.modules())


def _denormals_flushed() -> bool:
    """Whether this thread's FPU flushes subnormal floats to zero (PyTorch has no getter for it)."""
    return float(np.float32(1e-39) * np.float32(1.0)) == 0.0


@contextlib.contextmanager
def flush_denormals(enabled: bool = True) -> Iterator[None]:
    """
    Flush subnormal floats to zero on this CPU thread inside the block (``torch.set_flush_denormal``).

    Adam's first moment of a weight whose gradient is exactly zero (a dead ReLU unit) decays by β₁ = 0.9
    per step, through the subnormal range (below 1.2e-38) for about 150 steps before it reaches zero. After
    a few thousand BipedalWalker updates about a quarter of all first-moment entries are subnormal, and
    arithmetic on subnormals runs in microcode on x86, tens of times slower. Flushing changes only values
    below 1.2e-38, whose effect on a parameter (``lr · m / (√v + ε)`` ≈ 1e-33) is far below float32
    resolution.

    The previous mode is restored on exit, so user code is unaffected. Only the calling thread's mode
    changes (with several torch threads, their workers keep theirs). Does nothing if ``enabled`` is False
    or the CPU does not support it.
    """
    if not enabled or _denormals_flushed() or not th.set_flush_denormal(True):
        yield
        return
    try:
        yield
    finally:
        th.set_flush_denormal(False)


@th.no_grad()
def soft_update_(targets: Sequence[th.Tensor], sources: Sequence[th.Tensor], tau: float) -> None:
    """
    The Polyak update ``target ← (1 − τ)·target + τ·source`` of every tensor pair, in place.

    ``lerp(target, source, τ) = target + τ·(source − target)``: one multi-tensor pass instead of SB3's ``mul_``
    then ``add`` per tensor; equal to ``polyak_update`` up to rounding. ``tau=1`` copies exactly (used for
    batch-norm statistics). Per tensor where the multi-tensor ops do not work (:func:`private_ops_work`).

    :param targets: the tensors to update
    :param sources: the tensors to move them toward, in the same order
    :param tau: the step, in [0, 1]
    """
    if not targets:
        return
    if not _probe(targets[0].device.type):
        for target, source in zip(targets, sources, strict=True):
            target.copy_(source) if tau == 1.0 else target.lerp_(source, tau)
    elif tau == 1.0:
        th._foreach_copy_(list(targets), list(sources))
    else:
        th._foreach_lerp_(list(targets), list(sources), tau)


def copy_all_(targets: Sequence[th.Tensor], sources: Sequence[th.Tensor]) -> None:
    """``target.copy_(source)`` for every pair: one multi-tensor call where the private ops work, else one by one."""
    soft_update_(targets, sources, 1.0)


def clear_grads(params: Sequence[th.Tensor]) -> None:
    """``optimizer.zero_grad(set_to_none=True)`` without the optimizer's per-call profiling hooks."""
    for param in params:
        param.grad = None


def sample_plain_replay(buffer: ReplayBuffer, batch_size: int) -> ReplayBufferSamples:
    """
    ``buffer.sample(batch_size)`` for a plain :class:`ReplayBuffer` without ``VecNormalize``.

    Draws the same batch and env indices from NumPy's global random stream as SB3 does, so a run sees the
    same batches; it skips the normalisation hooks (identities here), gathers rows with ``np.take`` on one
    flat index instead of two-array fancy indexing, and wraps the gathered arrays with ``th.from_numpy``
    instead of copying them a second time.

    :param buffer: a ``ReplayBuffer`` (exactly that class) with ``optimize_memory_usage=False``
    :param batch_size: the number of transitions
    :return: the batch, on the buffer's device
    """
    upper_bound = buffer.buffer_size if buffer.full else buffer.pos
    batch_inds = np.random.randint(0, upper_bound, size=batch_size)
    env_inds = np.random.randint(0, high=buffer.n_envs, size=(batch_size,))
    rows = batch_inds * buffer.n_envs + env_inds if buffer.n_envs > 1 else batch_inds
    n_rows = buffer.buffer_size * buffer.n_envs

    def gather(array: np.ndarray) -> np.ndarray:
        return array.reshape(n_rows, *array.shape[2:]).take(rows, axis=0)

    # Only dones that are not due to timeouts, as in SB3 (timeouts are zeros unless handle_timeout_termination).
    dones = gather(buffer.dones) * (1 - gather(buffer.timeouts))
    tensors = [
        th.from_numpy(gather(buffer.observations)),
        th.from_numpy(gather(buffer.actions)),
        th.from_numpy(gather(buffer.next_observations)),
        th.from_numpy(dones.reshape(-1, 1)),
        th.from_numpy(gather(buffer.rewards).reshape(-1, 1)),
    ]
    if buffer.device.type != "cpu":
        tensors = [tensor.to(buffer.device, non_blocking=True) for tensor in tensors]
    return ReplayBufferSamples(*tensors)
