"""Adam for the fast step: PyTorch's fused kernel, chosen in place and called without ``Optimizer.step``'s overhead.

- :func:`set_adam_kernel_`: make a ``th.optim.Adam`` use its fused kernel (one pass over parameter, gradient
  and moments instead of about a dozen single-tensor ops per parameter), or PyTorch's default again;
- :class:`FusedAdamStepper`: the fused kernel called directly, without ``Optimizer.step``'s per-call Python work.
"""

from __future__ import annotations

import functools

import torch as th

__all__ = ["FusedAdamStepper", "fused_adam_works", "set_adam_kernel_"]


@functools.cache
def _fused_adam_works(device_type: str) -> bool:
    try:
        param = th.tensor([0.5, -1.0, 2.0], device=device_type, requires_grad=True)
        param.grad = th.tensor([0.1, -0.2, 0.3], device=device_type)
        reference = param.detach().clone().requires_grad_()
        reference.grad = param.grad.clone()
        th.optim.Adam([param], lr=0.1, fused=True).step()
        th.optim.Adam([reference], lr=0.1, foreach=False).step()
        return bool(th.allclose(param.detach().cpu(), reference.detach().cpu(), rtol=1e-5, atol=1e-6))
    except Exception:  # no fused kernel for this device (CPU before torch 2.4, ...)
        return False


@functools.cache
def _direct_call_works(device_type: str) -> bool:
    """``torch._fused_adam_`` called as :class:`FusedAdamStepper` calls it, against ``th.optim.Adam``'s step."""
    try:
        device = th.device(device_type)
        param = th.tensor([0.5, -1.0, 2.0], device=device)
        grad = th.tensor([0.1, -0.2, 0.3], device=device)
        exp_avg, exp_avg_sq, steps = th.zeros_like(param), th.zeros_like(param), [th.zeros((), device=device)]
        reference = param.clone().requires_grad_()
        reference.grad = grad.clone()
        th._foreach_add_(steps, 1)
        th._fused_adam_(
            [param], [grad], [exp_avg], [exp_avg_sq], [], steps, amsgrad=False, lr=0.1, beta1=0.9, beta2=0.999,
            weight_decay=0.0, eps=1e-8, maximize=False,
        )  # fmt: skip
        th.optim.Adam([reference], lr=0.1, foreach=False).step()
        return bool(th.allclose(param.cpu(), reference.detach().cpu(), rtol=1e-5, atol=1e-6))
    except Exception:  # a missing op, another signature, no kernel for this device
        return False


def fused_adam_works(device: th.device | str) -> bool:
    """
    Whether ``th.optim.Adam(..., fused=True)`` steps parameters on ``device`` as the default Adam does (tried
    once per device type).

    :param device: the parameters' device
    """
    return _fused_adam_works(th.device(device).type)


def set_adam_kernel_(optimizer: th.optim.Optimizer, fused: bool) -> bool:
    """
    Make a ``th.optim.Adam`` step with its fused kernel (``fused=True``) or with PyTorch's default choice.

    Stock SB3 builds ``th.optim.Adam`` with ``foreach=None``, which on CPU runs the single-tensor path: about a
    dozen elementwise ops per parameter tensor, each a separate pass over memory. The fused kernel does the
    whole update in one pass and computes the same update up to floating-point reassociation.

    Adam reads the choice from its parameter groups at every step, so it can be switched in place, also
    after ``load_state_dict`` (which restores the saved groups' choice). Only the ``step`` counters move:
    the fused kernel keeps them on the parameters' device, the default path on the CPU.

    :param optimizer: the optimizer; anything but a plain ``th.optim.Adam`` is left alone
    :param fused: True for the fused kernel (where this torch has one for the parameters' device, see
        :func:`fused_adam_works`); False for ``foreach=None, fused=None`` (stock SB3's choice)
    :return: whether the optimizer now uses the fused kernel
    """
    if type(optimizer) is not th.optim.Adam or optimizer.defaults.get("differentiable"):
        return False
    params = [p for group in optimizer.param_groups for p in group["params"]]
    fused = fused and all(
        p.is_floating_point() and p.device.type in ("cpu", "cuda") and fused_adam_works(p.device) for p in params
    )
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


class FusedAdamStepper:
    """
    ``optimizer.step()`` for a fused ``th.optim.Adam``, without the optimizer's per-call Python work.

    ``Optimizer.step`` re-collects every parameter's state, checks it, groups the tensors by device and runs
    profiling hooks on each call, which costs more than the fused kernel itself for a small network. This
    stepper does the first step through ``optimizer.step()`` (which creates the state), then keeps the lists of
    state tensors and calls the same fused kernel (``torch._fused_adam_``) directly. The state stays the
    optimizer's own, so saving and loading are unchanged; when the state is replaced (``load_state_dict``, a
    new state entry) the lists are collected again.

    Anything the direct call does not cover (several parameter groups, AMSGrad, AdamW-style decay, a tensor
    learning rate, a missing gradient, a non-fused optimizer, a torch whose ``_fused_adam_`` is missing or
    differs, probed once per device) goes through ``optimizer.step()``.

    :param optimizer: the optimizer
    """

    def __init__(self, optimizer: th.optim.Optimizer) -> None:
        self.optimizer = optimizer
        self._state: object = None
        self._groups: object = None
        self._first_state: object = None
        self._params: list[th.Tensor] = []
        self._exp_avgs: list[th.Tensor] = []
        self._exp_avg_sqs: list[th.Tensor] = []
        self._steps: list[th.Tensor] = []

    def step(self) -> None:
        optimizer = self.optimizer
        if (
            self._state is not optimizer.state
            or self._groups is not optimizer.param_groups
            or (self._params and optimizer.state.get(self._params[0]) is not self._first_state)
        ):
            optimizer.step()
            self._collect()
            return
        grads = [param.grad for param in self._params]
        if not self._params or any(grad is None for grad in grads):
            optimizer.step()
            return
        group = optimizer.param_groups[0]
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
        if not _direct_call_works(first.device.type):
            return
        self._params = params
        self._first_state = states[0]
        self._exp_avgs = [state["exp_avg"] for state in states]  # type: ignore[index]
        self._exp_avg_sqs = [state["exp_avg_sq"] for state in states]  # type: ignore[index]
        self._steps = [state["step"] for state in states]  # type: ignore[index]
