"""The elementwise end of a population's update, compiled into fused kernels (``Population(compiled=True)``).

After a network's gradient, the eager update makes several passes over its stacked parameters: the bf16
gradient's cast into the float32 ``.grad``, for the actor the regularizer (``θ − θᴷ``, its norm, the
gradient ``2λₖ(θₖ − θₖᴷ)`` added), fused Adam, the Polyak update of the target and, at the next update, the
bf16 copies of the network and its target. Each pass reads and writes the whole network from memory; at
K = 16 they are about a third of the update's time (docs/performance.md). :func:`network_tail` does them in
one function that ``torch.compile`` turns into a few loops, each value read and written once.

The math is PyTorch's: Adam as ``torch.optim.Adam`` (no AMSGrad, no weight decay, not maximizing), the
Polyak update as ``lerp``, the regularizer's gradient as the eager step adds it; the results equal the eager
update's up to floating-point rounding (``tests/test_population_compiled.py``). Compiling takes a few seconds
per network, update kind and population size, and needs a C++ compiler where it runs (CPU) or Triton (CUDA);
where compiling fails the population says so once, finishes that update with this function uncompiled and
goes on with the eager update.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import torch as th

from sb3_kreg.population.stacked import StackedLayout

__all__ = ["AdamSettings", "TailKernels", "network_tail"]


class AdamSettings:
    """
    A ``torch.optim.Adam``'s constant settings, checked for what a population's update implements (eager or
    compiled): plain Adam, one parameter group. Weight decay would also pull the stacked layers' constant
    units (:mod:`~sb3_kreg.population.stacked`), so it is refused, not silently applied.

    :param optimizer: the optimizer (one parameter group)
    :raises ValueError: naming a setting a population does not implement
    """

    def __init__(self, optimizer: th.optim.Optimizer) -> None:
        if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
            raise ValueError(
                f"a population trains with th.optim.Adam (one parameter group), got {type(optimizer).__name__} "
                f"with {len(optimizer.param_groups)} group(s); train this run on its own"
            )
        group = optimizer.param_groups[0]
        unsupported = {
            "amsgrad": group["amsgrad"],
            "maximize": group.get("maximize", False),
            "weight_decay": group["weight_decay"],
            "decoupled_weight_decay": group.get("decoupled_weight_decay", False),
        }
        for key, value in unsupported.items():
            if value:
                raise ValueError(
                    f"a population implements Adam without {key}; got {key}={value!r}: train this run on its own"
                )
        self.beta1, self.beta2 = (float(beta) for beta in group["betas"])
        self.eps = float(group["eps"])


def network_tail(
    param: th.Tensor,
    grad: th.Tensor,
    exp_avg: th.Tensor,
    exp_avg_sq: th.Tensor,
    scalars: th.Tensor,
    cast: th.Tensor | None,
    target: th.Tensor | None,
    target_cast: th.Tensor | None,
    prior: th.Tensor | None,
    scale: th.Tensor | None,
    beta1: float,
    beta2: float,
    eps: float,
    tau: float,
    k: int,
    layers: tuple[tuple[int, int], ...],
) -> th.Tensor | None:
    """
    One network's Adam step, in place, with what goes with it in a population's update.

    :param param: the network's flat float32 parameters (:class:`~sb3_kreg.population.stacked.StackedLayout`)
    :param grad: their gradient (float32, or the bf16 gradient of the matrix work), without the regularizer's
    :param exp_avg: Adam's first moments, updated in place
    :param exp_avg_sq: Adam's second moments, updated in place
    :param scalars: ``[step_size, sqrt(bias_correction2)]`` of this step (``lr / (1 − β₁ᵗ)``, ``√(1 − β₂ᵗ)``)
    :param cast: where the updated parameters' bf16 copy goes (None: none)
    :param target: the target network's flat parameters, Polyak-updated toward the new ones (None: not now)
    :param target_cast: where the updated target's bf16 copy goes (None: none)
    :param prior: θᴷ in the same layout; with it the regularizer's gradient ``2λₖ(θₖ − θₖᴷ)`` joins ``grad``
    :param scale: ``2λₖ`` at each value of the layout (with ``prior``; :meth:`TailKernels.penalty_scale`)
    :param beta1: Adam's β₁
    :param beta2: Adam's β₂
    :param eps: Adam's ε
    :param tau: the Polyak step τ
    :param k: the number of members
    :param layers: ``(offset, values per member)`` of each layer in the flat tensors
    :return: ``‖θₖ − θₖᴷ‖₂`` per member before the step (with ``prior``), else None
    """
    g = grad.float()
    distance = None
    if prior is not None and scale is not None:
        diff = param - prior
        g = g + diff * scale
        squares = [diff[offset : offset + k * n].view(k, n).square().sum(dim=1) for offset, n in layers]
        distance = th.stack(squares).sum(dim=0).sqrt()
    step_size, bias_correction2_sqrt = scalars[0], scalars[1]
    m = exp_avg + (g - exp_avg) * (1.0 - beta1)
    v = exp_avg_sq * beta2 + g * g * (1.0 - beta2)
    new = param - step_size * m / (v.sqrt() / bias_correction2_sqrt + eps)
    exp_avg.copy_(m)
    exp_avg_sq.copy_(v)
    param.copy_(new)
    if cast is not None:
        cast.copy_(new)
    if target is not None:
        moved = target + (new - target) * tau
        target.copy_(moved)
        if target_cast is not None:
            target_cast.copy_(moved)
    return distance


def _raise_recompile_limit(limit: int) -> None:
    """Let one process compile the tail for several population sizes and update kinds (members finish)."""
    config: Any = th._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(config, name) and getattr(config, name) < limit:
            setattr(config, name, limit)


class TailKernels:
    """
    :func:`network_tail` compiled once per process, with the eager function as the fallback.

    :param optimizer: one of the population's optimizers (its settings are checked)
    :param tau: the Polyak step
    """

    _compiled: Callable[..., th.Tensor | None] | None = None
    _failed = False

    def __init__(self, optimizer: th.optim.Optimizer, tau: float) -> None:
        self.adam = AdamSettings(optimizer)
        self.tau = float(tau)
        self._scale_key: tuple[Any, ...] | None = None
        self._scale: th.Tensor | None = None

    def penalty_scale(self, layout: StackedLayout, kreg_coefs: th.Tensor) -> th.Tensor:
        """
        ``2λₖ`` at every value of ``layout`` (0 in the padding at its end), made again only when λ changes:
        a precomputed factor keeps the compiled loop free of per-value member lookups.

        :param layout: the actor's layout
        :param kreg_coefs: λ per member, ``[K]``
        """
        key = (layout.numel, layout.k, tuple(layout.offsets), str(kreg_coefs.device), *kreg_coefs.tolist())
        if self._scale is None or self._scale_key != key:
            scale = th.zeros(layout.numel, dtype=th.float32, device=kreg_coefs.device)
            for offset, (rows, columns) in zip(layout.offsets, layout.blocks, strict=True):
                size = rows * columns
                block = scale[offset : offset + layout.k * size].view(layout.k, size)
                block.copy_((2.0 * kreg_coefs.float()).view(layout.k, 1).expand(layout.k, size))
            self._scale_key, self._scale = key, scale
        return self._scale

    @classmethod
    def failed(cls) -> bool:
        """Whether compiling failed in this process (the tail then runs uncompiled)."""
        return cls._failed

    @classmethod
    def _function(cls) -> Callable[..., th.Tensor | None]:
        if cls._failed:
            return network_tail
        if cls._compiled is None:
            _raise_recompile_limit(64)
            cls._compiled = th.compile(network_tail, dynamic=False, fullgraph=True)
        return cls._compiled

    @staticmethod
    def scalars(state: dict[str, Any], lr: float, adam: AdamSettings) -> th.Tensor:
        """Advance Adam's step count in ``state`` and return this step's :func:`network_tail` scalars."""
        state["step"] += 1
        step = float(state["step"])
        bias_correction1 = 1.0 - adam.beta1**step
        bias_correction2 = 1.0 - adam.beta2**step
        return th.tensor([lr / bias_correction1, math.sqrt(bias_correction2)], dtype=th.float32)

    def step(
        self,
        layout: StackedLayout,
        param: th.Tensor,
        grad: th.Tensor,
        state: dict[str, Any],
        lr: float,
        cast: th.Tensor | None = None,
        target: th.Tensor | None = None,
        target_cast: th.Tensor | None = None,
        prior: th.Tensor | None = None,
        kreg_coefs: th.Tensor | None = None,
    ) -> th.Tensor | None:
        """
        :func:`network_tail` for one network of a population (see there); ``state`` is the optimizer's state of
        ``param`` (``step``, ``exp_avg``, ``exp_avg_sq``), its step count advanced here.
        """
        scalars = self.scalars(state, lr, self.adam).to(param.device)
        moments = (state["exp_avg"], state["exp_avg_sq"])
        scale = self.penalty_scale(layout, kreg_coefs) if prior is not None and kreg_coefs is not None else None
        args = (param, grad, *moments, scalars, cast, target, target_cast, prior, scale)
        blocks = zip(layout.offsets, layout.blocks, strict=True)
        layers = tuple((offset, rows * columns) for offset, (rows, columns) in blocks)
        constants = (self.adam.beta1, self.adam.beta2, self.adam.eps, self.tau, layout.k, layers)
        function = self._function()
        if function is network_tail:
            return network_tail(*args, *constants)
        try:
            return function(*args, *constants)
        except Exception as error:  # no C++ compiler, no Triton, an unsupported torch: the eager update
            type(self)._failed = True
            warnings.warn(
                f"compiling the population's update failed ({type(error).__name__}: {error}); "
                "training goes on with the eager update",
                RuntimeWarning,
                stacklevel=2,
            )
            return network_tail(*args, *constants)
