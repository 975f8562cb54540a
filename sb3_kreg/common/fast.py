"""Reusable pieces of a fast off-policy training step.

Each one computes what its stock Stable-Baselines3 counterpart computes, up to floating-point
reassociation, with fewer passes over memory or fewer Python-level operations:

- :func:`set_adam_kernel_`: Adam's fused kernel (one pass over parameter, gradient and moments instead of
  about a dozen single-tensor ops per parameter);
- :func:`soft_update_`: the Polyak update as one ``torch._foreach_lerp_`` instead of SB3's per-tensor
  ``mul_`` and ``add`` loop;
- :func:`is_mode_free`: whether train/eval mode can change a network's output at all, so that
  switching it every step can be skipped;
- :func:`sample_plain_replay`: a lean ``ReplayBuffer.sample`` that draws the same indices from the same
  NumPy random stream as SB3's and skips its per-call checks and extra copies;
- :class:`FusedAdamStepper`: the fused Adam kernel called directly, without ``Optimizer.step``'s
  per-call Python work;
- :class:`MLPKernel`: forward and backward of SB3's plain MLPs written out, without ``nn.Module`` calls
  or an autograd graph;
- :func:`flush_denormals`: treat subnormal floats as zero on CPU for the duration of a training step.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn
from torch.nn import functional as F

__all__ = [
    "MODE_FREE_MODULES",
    "FusedAdamStepper",
    "MLPKernel",
    "flush_denormals",
    "is_mode_free",
    "sample_plain_replay",
    "set_adam_kernel_",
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


def set_adam_kernel_(optimizer: th.optim.Optimizer, fused: bool) -> bool:
    """
    Make a ``th.optim.Adam`` step with its fused kernel (``fused=True``) or with PyTorch's default choice.

    Stock SB3 builds ``th.optim.Adam`` with ``foreach=None``, which on CPU runs the single-tensor path:
    about a dozen elementwise ops per parameter tensor, each a separate pass over memory. The fused
    kernel does the whole update in one pass (≈ 2.4× faster for a [400, 300] network on one CPU thread)
    and computes the same update up to floating-point reassociation.

    Adam reads the choice from its parameter groups at every step, so it can be switched in place, also
    after ``load_state_dict`` (which restores the saved groups' choice). Only the ``step`` counters move:
    the fused kernel keeps them on the parameters' device, the default path on the CPU.

    :param optimizer: the optimizer; anything but a plain ``th.optim.Adam`` is left alone
    :param fused: True for the fused kernel; False for ``foreach=None, fused=None`` (stock SB3's choice).
        The fused kernel is only used for floating-point parameters on CPU or CUDA.
    :return: whether the optimizer now uses the fused kernel
    """
    if type(optimizer) is not th.optim.Adam or optimizer.defaults.get("differentiable"):
        return False
    params = [p for group in optimizer.param_groups for p in group["params"]]
    fused = fused and all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    flags = {"fused": True, "foreach": False} if fused else {"fused": None, "foreach": None}
    optimizer.defaults.update(flags)
    for group in optimizer.param_groups:
        group.update(flags)
        for param in group["params"]:
            state = optimizer.state.get(param)
            if state and th.is_tensor(state.get("step")):
                device = param.device if fused or group["capturable"] else th.device("cpu")
                state["step"] = state["step"].to(device=device, dtype=th.float32)
    # Fused Adam can un-scale float16 gradients itself (GradScaler checks this flag); the default path cannot.
    optimizer._step_supports_amp_scaling = fused
    return fused


def _denormals_flushed() -> bool:
    """Whether this thread's FPU flushes subnormal floats to zero (PyTorch has no getter for it)."""
    return float(np.float32(1e-39) * np.float32(1.0)) == 0.0


@contextlib.contextmanager
def flush_denormals(enabled: bool = True) -> Iterator[None]:
    """
    Flush subnormal floats to zero on this CPU thread inside the block (``torch.set_flush_denormal``).

    Adam's first moment of a weight whose gradient is exactly zero (a dead ReLU unit) decays by β₁ = 0.9
    per step, through the subnormal range (below 1.2e-38) for about 150 steps before it reaches zero.
    After a few thousand BipedalWalker updates about a quarter of all first-moment entries are subnormal,
    and arithmetic on subnormals runs in microcode on x86, tens of times slower: measured, a [400, 300]
    DDPG update takes ≈ 12 % longer. Flushing changes only values below 1.2e-38, whose effect on a
    parameter (``lr · m / (√v + ε)`` ≈ 1e-33) is far below float32 resolution.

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

    ``lerp(target, source, τ) = target + τ·(source − target)``: one fused multi-tensor pass instead of
    SB3's ``mul_`` then ``add`` per tensor (≈ 2× faster for a [400, 300] network); equal to
    ``polyak_update`` up to rounding. ``tau=1`` copies exactly (used for batch-norm statistics).

    :param targets: the tensors to update
    :param sources: the tensors to move them toward, in the same order
    :param tau: the step, in [0, 1]
    """
    if not targets:
        return
    if tau == 1.0:
        th._foreach_copy_(list(targets), list(sources))
    else:
        th._foreach_lerp_(list(targets), list(sources), tau)


def sample_plain_replay(buffer: ReplayBuffer, batch_size: int) -> ReplayBufferSamples:
    """
    ``buffer.sample(batch_size)`` for a plain :class:`ReplayBuffer` without ``VecNormalize``.

    Draws the same batch and env indices from NumPy's global random stream as SB3 does, so a run
    sees the same batches; it skips the normalisation hooks (identities here), gathers rows with
    ``np.take`` on one flat index instead of two-array fancy indexing (≈ 35 % faster), and wraps the
    gathered arrays with ``th.from_numpy`` instead of copying them a second time.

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


class FusedAdamStepper:
    """
    ``optimizer.step()`` for a fused ``th.optim.Adam``, without the optimizer's per-call Python work.

    ``Optimizer.step`` re-collects every parameter's state, checks it, groups the tensors by device and
    runs profiling hooks on each call: ≈ 0.1 ms per call on one CPU thread, more than the fused kernel
    itself takes for a small network. This stepper does the first step through ``optimizer.step()`` (which
    creates the state), then keeps the lists of state tensors and calls the same fused kernel directly.
    The state stays the optimizer's own, so saving and loading are unchanged; after ``load_state_dict``
    (a new state dict) or a kernel change the lists are collected again.

    Anything the direct call does not cover (several parameter groups, AMSGrad, AdamW-style decay, a
    tensor learning rate, a missing gradient, a non-fused optimizer) goes through ``optimizer.step()``.

    :param optimizer: the optimizer
    """

    def __init__(self, optimizer: th.optim.Optimizer) -> None:
        self.optimizer = optimizer
        self._state: object = None
        self._groups: object = None
        self._params: list[th.Tensor] = []
        self._exp_avgs: list[th.Tensor] = []
        self._exp_avg_sqs: list[th.Tensor] = []
        self._steps: list[th.Tensor] = []

    def step(self) -> None:
        optimizer = self.optimizer
        if self._state is not optimizer.state or self._groups is not optimizer.param_groups:
            optimizer.step()
            self._collect()
            return
        group = optimizer.param_groups[0]
        grads = [param.grad for param in self._params]
        if not self._params or any(grad is None for grad in grads):
            optimizer.step()
            return
        beta1, beta2 = group["betas"]
        th._foreach_add_(self._steps, 1)
        th._fused_adam_(
            self._params,
            grads,  # type: ignore[arg-type]
            self._exp_avgs,
            self._exp_avg_sqs,
            [],
            self._steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=group["maximize"],
        )

    def _collect(self) -> None:
        """Keep the state tensors if the direct call covers this optimizer, else an empty list (always step())."""
        optimizer = self.optimizer
        self._state, self._groups = optimizer.state, optimizer.param_groups
        self._params = []
        groups = optimizer.param_groups
        if type(optimizer) is not th.optim.Adam or len(groups) != 1:
            return
        group = groups[0]
        if (
            not group.get("fused")
            or group["amsgrad"]
            or group.get("decoupled_weight_decay", False)
            or not isinstance(group["lr"], float)
            or isinstance(group["betas"][0], th.Tensor)
            or isinstance(group["betas"][1], th.Tensor)
        ):
            return
        params = list(group["params"])
        states = [optimizer.state.get(param) for param in params]
        if not params or any(not state or "exp_avg" not in state for state in states):
            return
        first = params[0]
        if any(param.dtype != first.dtype or param.device != first.device for param in params):
            return
        self._params = params
        self._exp_avgs = [state["exp_avg"] for state in states]  # type: ignore[index]
        self._exp_avg_sqs = [state["exp_avg_sq"] for state in states]  # type: ignore[index]
        self._steps = [state["step"] for state in states]  # type: ignore[index]


#: The hidden activations :class:`MLPKernel` can run (both have a backward computed from their output).
_ACTIVATIONS: dict[type[nn.Module], str] = {nn.ReLU: "relu", nn.Tanh: "tanh"}


class MLPKernel:
    """
    Forward and backward passes of a plain MLP, computed from its weights.

    SB3 builds its DDPG/TD3 actors and critics with ``create_mlp``: ``Linear`` layers with one hidden
    activation (ReLU by default) between them and, for the actor, a final ``Tanh``. For these networks
    the fast training step skips ``nn.Module`` calls and the autograd graph (whose bookkeeping costs more
    than the matrix work of the small layers) and writes the backward pass out: per layer one matrix
    product for the weight gradient, one for the input gradient, a batch sum for the bias. The forward
    uses the same kernels as the modules (``F.linear``); the gradients are the ones autograd computes, up
    to floating-point reassociation.

    Build it with :meth:`of`, which returns None for any other network (the step then uses autograd).
    Both passes run without autograd (they read the parameters directly, work in place, and record no
    graph); the outputs and gradients they return do not require grad.

    :param layers: the network's ``Linear`` layers, in order (each with a bias)
    :param activation: ``"relu"`` or ``"tanh"``, between the layers
    :param squash: whether a ``Tanh`` follows the last layer
    """

    def __init__(self, layers: list[nn.Linear], activation: str, squash: bool) -> None:
        self.layers = layers
        self.activation = activation
        self.squash = squash
        self._activation_ = th.relu_ if activation == "relu" else th.tanh_
        # The Parameter objects themselves: they stay the same through load_state_dict and .to(device).
        self._pairs: list[tuple[th.Tensor, th.Tensor]] = [(layer.weight, layer.bias) for layer in layers]
        self.parameters: list[th.Tensor] = [tensor for pair in self._pairs for tensor in pair]

    @classmethod
    def of(cls, network: nn.Module) -> MLPKernel | None:
        """The kernel for ``nn.Sequential(Linear, act, Linear, …, Linear[, Tanh])``, or None."""
        if type(network) is not nn.Sequential:
            return None
        modules = list(network)
        squash = bool(modules) and type(modules[-1]) is nn.Tanh
        if squash:
            modules = modules[:-1]
        layers = modules[::2]
        activations = {type(module) for module in modules[1::2]}
        if (
            not layers
            or len(modules) % 2 != 1
            or any(type(layer) is not nn.Linear or layer.bias is None for layer in layers)
            or len(activations) > 1
            or not activations <= set(_ACTIVATIONS)
        ):
            return None
        activation = _ACTIVATIONS[activations.pop()] if activations else "relu"
        return cls(layers, activation, squash)  # type: ignore[arg-type]

    def weights(self, dtype: th.dtype | None = None) -> list[tuple[th.Tensor, th.Tensor]]:
        """``(weight, bias)`` of each layer (the parameters themselves), or copies cast to ``dtype`` (bf16 mode)."""
        if dtype is None or dtype == self._pairs[0][0].dtype:
            return self._pairs
        return [(weight.to(dtype), bias.to(dtype)) for weight, bias in self._pairs]

    def forward(
        self, x: th.Tensor, weights: list[tuple[th.Tensor, th.Tensor]], inputs: list[th.Tensor] | None = None
    ) -> th.Tensor:
        """
        The network's output.

        :param x: the input batch
        :param weights: from :meth:`weights`
        :param inputs: if given, each layer's input is appended to it, for :meth:`backward`
        """
        if th.is_grad_enabled():  # a caller outside no_grad (the training step is inside: no decorator cost)
            with th.no_grad():
                return self.forward(x, weights, inputs)
        last = len(weights) - 1
        for index, (weight, bias) in enumerate(weights):
            if inputs is not None:
                inputs.append(x)
            x = F.linear(x, weight, bias)
            if index < last:
                x = self._activation_(x)  # in place: the backward needs the activation's output only
        return th.tanh_(x) if self.squash else x

    def backward(
        self,
        grad: th.Tensor,
        output: th.Tensor,
        inputs: list[th.Tensor],
        weights: list[tuple[th.Tensor, th.Tensor]],
        param_grads: bool = True,
        input_columns: slice | None = None,
    ) -> tuple[list[th.Tensor], th.Tensor | None]:
        """
        Gradients of a loss from the gradient ``grad`` of that loss w.r.t. the network's output.

        :param grad: dLoss/dOutput
        :param output: the output :meth:`forward` returned
        :param inputs: the layer inputs :meth:`forward` recorded
        :param weights: the weights the forward used
        :param param_grads: compute the parameters' gradients (False: only the input's, as for the
            critic in the actor update, whose weight gradients stock DDPG computes and discards)
        :param input_columns: compute the input's gradient for these columns (e.g. the action part of a
            critic's input); None: no input gradient
        :return: ``(parameter gradients in weight, bias order of each layer (empty if not param_grads),
            input gradient or None)``
        """
        if th.is_grad_enabled():
            with th.no_grad():
                return self.backward(grad, output, inputs, weights, param_grads, input_columns)
        if self.squash:
            grad = th.ops.aten.tanh_backward(grad, output)
        grads: list[th.Tensor] = []
        for index in range(len(weights) - 1, -1, -1):
            weight = weights[index][0]
            if param_grads:
                grads.append(grad.sum(0))
                grads.append(grad.t().mm(inputs[index]))
            if index == 0:
                if input_columns is None:
                    return grads[::-1], None
                return grads[::-1], grad.mm(weight[:, input_columns])
            grad = grad.mm(weight)
            # In place on the fresh product: one pass over memory, no new tensor.
            if self.activation == "relu":
                th.ops.aten.threshold_backward.grad_input(grad, inputs[index], 0, grad_input=grad)
            else:
                th.ops.aten.tanh_backward.grad_input(grad, inputs[index], grad_input=grad)
        raise AssertionError("unreachable")  # pragma: no cover
