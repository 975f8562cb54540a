"""The knowledge regularizer of Gottwald et al., "Learning to Walk with Prior Knowledge" (Eq. 5).

``J^K(θ) = J(θ) + λ · Σᵢ (θᵢ − θᵢᴷ)²``

One module, reused unchanged by every algorithm of this package: it holds the frozen prior
weights θᴷ of a network and computes the penalty for that network's current parameters.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping

import numpy as np
import torch as th
from torch import nn

from sb3_kreg.fast.ops import private_ops_work

#: ``kreg_coef`` as the user gives it: a constant λ or a schedule ``f(progress_remaining) -> λ``
#: (``progress_remaining`` goes from 1 to 0 over ``learn()``, as in SB3's learning-rate schedules).
KRegCoef = float | Callable[[float], float]


def check_kreg_coef_value(value: object, where: str = "kreg_coef") -> float:
    """
    Validate one value of λ.

    :param value: the value to check
    :param where: how to name the value in the error message
    :return: the value as a float
    :raises TypeError: if the value is not a real number
    :raises ValueError: if the value is negative, NaN or infinite
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{where} must be a float >= 0 or a schedule callable, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{where} must be a finite float >= 0, got {value!r}")
    return value


def make_kreg_coef_schedule(kreg_coef: KRegCoef) -> Callable[[float], float]:
    """
    Turn ``kreg_coef`` into a schedule, checking it.

    A constant becomes a constant function; a callable is checked at ``progress_remaining=1``
    (and again at every use, see :func:`evaluate_kreg_coef`).

    :param kreg_coef: λ or a schedule
    :return: a function of ``progress_remaining``
    """
    if callable(kreg_coef):
        evaluate_kreg_coef(kreg_coef, 1.0)
        return kreg_coef
    value = check_kreg_coef_value(kreg_coef)
    return ConstantCoef(value)


def evaluate_kreg_coef(schedule: Callable[[float], float], progress_remaining: float) -> float:
    """
    Evaluate a λ schedule and check what it returns.

    :param schedule: the schedule
    :param progress_remaining: from 1 (start of ``learn()``) to 0 (its end)
    :return: λ at this point of training
    """
    return check_kreg_coef_value(
        schedule(progress_remaining), where=f"kreg_coef schedule at progress_remaining={progress_remaining:.4g}"
    )


#: Where :func:`kreg_coef_positive_somewhere` evaluates a schedule: ``progress_remaining`` from 1 to 0.
KREG_COEF_CHECK_POINTS = (1.0, 0.75, 0.5, 0.25, 0.0)


def kreg_coef_positive_somewhere(schedule: Callable[[float], float]) -> bool:
    """
    Whether a λ schedule is > 0 at some point of training, from its values (each checked) at
    :data:`KREG_COEF_CHECK_POINTS`, the ends of training included.

    Exact for the schedules this package builds or reads: a constant (:class:`ConstantCoef`, SB3's
    ``ConstantSchedule``), ``"lin_<value>"`` (:class:`sb3_kreg.config.LinearSchedule`: from the value to 0) and
    SB3's ``LinearSchedule`` (what ``sb3_kreg.zoo`` makes of rl-zoo3's ``lin_`` strings), also inside SB3's
    ``FloatSchedule``. Each is linear from ``progress_remaining`` 1 to a breakpoint and constant after it, so
    its largest value over training is at 1 or at 0, and both are evaluated. Any other callable is seen at
    these points only: one that is positive only between them counts as zero here.

    :param schedule: the schedule
    :return: whether λ > 0 at one of the points
    """
    return any(evaluate_kreg_coef(schedule, progress) > 0 for progress in KREG_COEF_CHECK_POINTS)


class ConstantCoef:
    """A constant λ that pickles without cloudpickle-ing a lambda."""

    def __init__(self, value: float) -> None:
        self.value = value

    def __call__(self, _progress_remaining: float) -> float:
        return self.value

    def __repr__(self) -> str:
        return f"ConstantCoef({self.value!r})"


def huber_loss(delta: th.Tensor, bound: float) -> th.Tensor:
    """
    The bounded-gradient critic loss of the paper (Sec. III.A), averaged over the batch.

    ``f(δ) = ½δ²`` for ``|δ| ≤ σ`` and ``σ(|δ| − ½σ)`` outside, i.e. the standard Huber loss.
    The paper prints constants ``±σ`` outside the interval, which is discontinuous at ``±σ``
    and has zero gradient there; its text ("extended linearly", gradient "upper bounded")
    describes the continuous Huber loss used here, whose gradient magnitude is at most σ.

    :param delta: TD errors
    :param bound: σ > 0
    :return: the mean loss
    """
    abs_delta = delta.abs()
    quadratic = 0.5 * delta.square()
    linear = bound * (abs_delta - 0.5 * bound)
    return th.where(abs_delta <= bound, quadratic, linear).mean()


def tensor_hash(tensors: Mapping[str, th.Tensor]) -> str:
    """
    A SHA-256 of named tensors (names, shapes, dtypes and values), to identify a prior.

    :param tensors: the tensors, hashed in key order
    :return: hex digest
    """
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


class KnowledgeRegularizer(nn.Module):
    """
    Frozen prior weights θᴷ for one network and the penalty ``λ · Σᵢ (θᵢ − θᵢᴷ)²``.

    θᴷ lives in buffers (saved in the module's ``state_dict``, moved by ``.to(device)``, never
    trained). The penalty is summed over all parameters of the network it was built for, in the
    order of ``named_parameters()``.

    :param prior: θᴷ by parameter name; must hold every name in ``param_names``
    :param param_names: the names of the regularized parameters, in the network's order
    """

    def __init__(self, prior: Mapping[str, th.Tensor], param_names: list[str]) -> None:
        super().__init__()
        missing = [name for name in param_names if name not in prior]
        if missing:
            raise ValueError(f"The prior has no weights for parameter {missing[0]!r}")
        self.param_names = list(param_names)
        for index, name in enumerate(self.param_names):
            self.register_buffer(f"theta_k_{index}", prior[name].detach().clone())

    @classmethod
    def like(cls, network: nn.Module) -> KnowledgeRegularizer:
        """
        A regularizer whose θᴷ is a copy of ``network``'s current parameters.

        Used when a saved model is loaded: the real θᴷ is copied in afterwards from its state dict.

        :param network: the network to regularize
        """
        params = dict(network.named_parameters())
        return cls(params, list(params))

    @property
    def prior_tensors(self) -> list[th.Tensor]:
        """θᴷ, one tensor per regularized parameter."""
        # Straight from the buffer dict (read every training step; nn.Module.__getattr__ is slower).
        buffers = self._buffers
        return [buffers[f"theta_k_{index}"] for index in range(len(self.param_names))]  # type: ignore[misc]

    def prior_state_dict(self) -> dict[str, th.Tensor]:
        """θᴷ by parameter name."""
        return dict(zip(self.param_names, self.prior_tensors, strict=True))

    def squared_distance(self, params: list[th.Tensor]) -> th.Tensor:
        """
        ``Σᵢ (θᵢ − θᵢᴷ)²``, differentiable in ``params``.

        :param params: the network's current parameters, in ``param_names`` order
        """
        if len(params) != len(self.param_names):
            raise ValueError(f"Expected {len(self.param_names)} parameters, got {len(params)}")
        diffs = [param - theta_k for param, theta_k in zip(params, self.prior_tensors, strict=True)]
        return th.stack([diff.square().sum() for diff in diffs]).sum()

    @th.no_grad()
    def add_penalty_grad_(self, params: list[th.Tensor], coef: float | th.Tensor) -> th.Tensor:
        """
        Add the penalty's gradient ``2λ · (θ − θᴷ)`` to each parameter's ``.grad``, in place.

        The same gradient as ``forward(params, coef)[0].backward()`` (up to rounding), in three
        multi-tensor ops instead of an autograd graph of about twenty nodes: the fast training step
        calls it right after the actor's backward pass. With ``coef == 0`` only the
        distance is computed (for logging). Per tensor where the multi-tensor ops do not work
        (:func:`~sb3_kreg.fast.ops.private_ops_work`).

        A population of networks stacked along a leading member axis (θ and θᴷ of shape ``[K, ...]``) passes
        one λ per member as a tensor of shape ``[K]``: each member then gets its own ``2λₖ · (θₖ − θₖᴷ)`` and
        its own distance.

        :param params: the network's current parameters, in ``param_names`` order
        :param coef: λ, or one λ per member (a tensor of shape ``[K]``)
        :return: ``‖θ − θᴷ‖₂`` (so the penalty is ``λ · distance²``), of shape ``[K]`` for a tensor ``coef``
        """
        if len(params) != len(self.param_names):
            raise ValueError(f"Expected {len(self.param_names)} parameters, got {len(params)}")
        foreach = private_ops_work(params[0].device)
        if foreach:
            diffs = list(th._foreach_sub(params, self.prior_tensors))
        else:
            diffs = [param - theta_k for param, theta_k in zip(params, self.prior_tensors, strict=True)]
        if isinstance(coef, th.Tensor):
            grads = []
            for param in params:
                if param.grad is None:  # a parameter the loss did not reach: its gradient is the penalty's alone
                    param.grad = th.zeros_like(param)
                grads.append(param.grad)
            return add_stacked_penalty_grad_(grads, diffs, coef)
        norms = list(th._foreach_norm(diffs)) if foreach else [th.linalg.vector_norm(diff) for diff in diffs]
        distance = th.linalg.vector_norm(th.stack(norms))
        if coef != 0:
            grads = []
            for param in params:
                if param.grad is None:  # a parameter the loss did not reach: its gradient is the penalty's alone
                    param.grad = th.zeros_like(param)
                grads.append(param.grad)
            if foreach:
                th._foreach_add_(grads, diffs, alpha=2.0 * coef)
            else:
                for grad, diff in zip(grads, diffs, strict=True):
                    grad.add_(diff, alpha=2.0 * coef)
        return distance

    def forward(self, params: list[th.Tensor], coef: float) -> tuple[th.Tensor, th.Tensor]:
        """
        The penalty and the distance.

        :param params: the network's current parameters, in ``param_names`` order
        :param coef: λ
        :return: ``(λ · Σ(θ − θᴷ)², ‖θ − θᴷ‖₂)``; the distance is detached
        """
        squared = self.squared_distance(params)
        return coef * squared, squared.detach().sqrt()

    def hash(self) -> str:
        """SHA-256 of θᴷ, stored with saved models to identify the prior."""
        return tensor_hash(self.prior_state_dict())


@th.no_grad()
def add_stacked_penalty_grad_(grads: list[th.Tensor], diffs: list[th.Tensor], coefs: th.Tensor) -> th.Tensor:
    """
    The penalty's gradient for K networks stacked along a leading member axis: ``2λₖ · (θₖ − θₖᴷ)`` added to each
    member's slice of each gradient, in place.

    :param grads: the gradients, ``[K, ...]`` each (contiguous)
    :param diffs: ``θ − θᴷ``, one per gradient, same shapes
    :param coefs: one λ per member, ``[K]``
    :return: ``‖θₖ − θₖᴷ‖₂`` per member, ``[K]``
    """
    k = coefs.shape[0]
    flat_diffs = [diff.reshape(k, -1) for diff in diffs]
    distance = th.linalg.vector_norm(th.stack([th.linalg.vector_norm(diff, dim=1) for diff in flat_diffs]), dim=0)
    scale = (2.0 * coefs).view(k, 1)
    for grad, diff in zip(grads, flat_diffs, strict=True):
        grad.view(k, -1).addcmul_(diff, scale)
    return distance


def action_penalty(actions: th.Tensor, prior_actions: th.Tensor, coef: float) -> tuple[th.Tensor, th.Tensor]:
    """
    The action-space regularizer ``λ · E_s ‖π_θ(s) − πᴷ(s)‖²`` over a batch of states.

    Actions are in the policy's normalised space ([-1, 1] per dimension); the squared distance is summed
    over action dimensions and averaged over the batch.

    :param actions: ``π_θ(s)`` for the batch, shape ``(B, action_dim)``, differentiable
    :param prior_actions: ``πᴷ(s)`` for the same states, shape ``(B, action_dim)``, constant
    :param coef: λ
    :return: ``(λ · E‖π_θ − πᴷ‖², sqrt(E‖π_θ − πᴷ‖²))``; the distance is detached, so the penalty is
        ``λ · distance²`` as in the weight space
    """
    squared = (actions - prior_actions).square().flatten(1).sum(dim=1).mean()
    return coef * squared, squared.detach().sqrt()


@th.no_grad()
def action_penalty_grad(actions: th.Tensor, prior_actions: th.Tensor, coef: float) -> tuple[th.Tensor, th.Tensor]:
    """
    The gradient of :func:`action_penalty` with respect to the actions, ``2λ/B · (π_θ(s) − πᴷ(s))``, for
    the fast step's hand-written backward pass.

    :param actions: ``π_θ(s)``, shape ``(B, action_dim)``
    :param prior_actions: ``πᴷ(s)``, same shape
    :param coef: λ
    :return: ``(gradient, distance)`` with the distance of :func:`action_penalty`
    """
    diff = actions.float() - prior_actions.float()
    distance = diff.square().sum(dim=1).mean().sqrt()
    return diff.mul_(2.0 * coef / actions.shape[0]), distance
