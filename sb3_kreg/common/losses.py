"""The losses of the TD3 family (KRegDDPG, KRegTD3) and of KRegSAC, written once for every training path.

The exact step (:meth:`KRegBase.train <sb3_kreg.common.kreg_base.KRegBase.train>`, SAC's ``_update``), the fast
step (:class:`~sb3_kreg.common.fast_step.FastStep`) and the population trainer
(:class:`~sb3_kreg.population.Population`) all compute their targets and losses here; they differ only in how
they store tensors and which kernels run the networks' passes. Every function takes a single run's tensors
(``[B, 1]`` values, ``[B, action_dim]`` actions) or a population's, stacked along a leading member axis
(``[K, B, 1]``, ``[K, B, action_dim]``), and returns one result per member. The caller draws the random numbers
(the target noise), so that each path keeps its own random stream.

The regularizer's formulas live in :mod:`sb3_kreg.common.regularizer`; the actor's loss here adds them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch as th
from torch.nn import functional as F

from sb3_kreg.common.action_prior import ActionPrior
from sb3_kreg.common.regularizer import KnowledgeRegularizer, action_penalty, action_penalty_grad

__all__ = [
    "CRITIC_LOSS_KINDS",
    "Q_SCALE_FLOOR",
    "Penalty",
    "action_penalty_term_grad",
    "actor_loss",
    "actor_loss_grad",
    "actor_objective",
    "actor_objective_grad",
    "add_weight_penalty_grad_",
    "critic_loss",
    "critic_loss_and_grad",
    "critic_loss_grad_",
    "kreg_penalty",
    "min_q",
    "penalty_value",
    "q_scale",
    "regularized",
    "sac_actor_loss",
    "sac_critic_loss",
    "smoothed_target_action",
    "soft_td_target",
    "td_target",
]

#: The critic losses: the paper's Huber loss of the TD error, or SB3's squared error.
CRITIC_LOSS_KINDS = ("huber", "mse")


def _member_dims(tensor: th.Tensor) -> tuple[int, ...] | None:
    """The axes a per-member mean reduces: all but the leading member axis of a ``[K, B, n]`` tensor (None: all)."""
    return tuple(range(1, tensor.dim())) if tensor.dim() > 2 else None


def _check_kind(kind: str) -> None:
    if kind not in CRITIC_LOSS_KINDS:
        raise ValueError(f"critic_loss must be one of {CRITIC_LOSS_KINDS}, got {kind!r}")


# --- the TD3 family ---------------------------------------------------------------------------------------


def smoothed_target_action(next_actions: th.Tensor, noise: th.Tensor, noise_clip: float) -> th.Tensor:
    """
    TD3's target policy smoothing: ``clamp(π'(s') + clamp(ε, −c, c), −1, 1)``.

    :param next_actions: the target actor's actions ``π'(s')``, in [-1, 1]
    :param noise: the drawn noise ε, same shape (clamped in place)
    :param noise_clip: c >= 0 (DDPG's 0 makes any noise 0)
    :return: the smoothed target actions (a new tensor)
    """
    return (next_actions + noise.clamp_(-noise_clip, noise_clip)).clamp_(-1.0, 1.0)


def min_q(q_values: Sequence[th.Tensor]) -> th.Tensor:
    """
    The smallest of the critics' values, per sample (TD3's clipped double Q; one critic: its own values).

    :param q_values: each critic's values, ``[..., B, 1]``
    :return: their elementwise minimum, ``[..., B, 1]``
    """
    if len(q_values) == 1:
        return q_values[0]
    return th.min(th.cat(list(q_values), dim=-1), dim=-1, keepdim=True)[0]


def td_target(rewards: th.Tensor, dones: th.Tensor, discounts: th.Tensor | float, next_q: th.Tensor) -> th.Tensor:
    """
    The TD target ``r + (1 − d) · γ · Q'(s', a')``.

    :param rewards: ``[..., B, 1]``
    :param dones: 1 where the episode ended (not by a timeout), ``[..., B, 1]``
    :param discounts: γ, or n-step discounts ``[..., B, 1]``
    :param next_q: the target value of the next state, ``[..., B, 1]``
    """
    return rewards + (1 - dones) * discounts * next_q


def critic_loss(current_q: th.Tensor, target_q: th.Tensor, kind: str, huber_delta: float) -> th.Tensor:
    """
    One critic's loss: the mean Huber loss of the TD error with bound σ (the paper's bounded gradient, the formula
    of :func:`~sb3_kreg.common.regularizer.huber_loss`) or its mean square (SB3's), per member.

    :param current_q: the critic's values ``Q(s, a)``, ``[B, 1]`` or ``[K, B, 1]``, differentiable
    :param target_q: the TD targets, same shape
    :param kind: ``"huber"`` or ``"mse"``
    :param huber_delta: σ > 0
    :return: the loss: a scalar, or ``[K]``
    """
    _check_kind(kind)
    dims = _member_dims(current_q)
    if dims is None:
        if kind == "mse":
            return F.mse_loss(current_q, target_q)
        return F.huber_loss(current_q, target_q, delta=huber_delta)
    if kind == "mse":
        return F.mse_loss(current_q, target_q, reduction="none").mean(dim=dims)
    return F.huber_loss(current_q, target_q, reduction="none", delta=huber_delta).mean(dim=dims)


def critic_loss_grad_(td_error: th.Tensor, kind: str, huber_delta: float) -> th.Tensor:
    """
    The gradient of :func:`critic_loss` w.r.t. ``Q``: ``clamp(δ, −σ, σ)/B`` (Huber) or ``2δ/B`` (mse), per member.

    :param td_error: ``δ = Q − y``, ``[B, 1]`` or ``[K, B, 1]`` (overwritten with the gradient)
    :param kind: ``"huber"`` or ``"mse"``
    :param huber_delta: σ > 0
    :return: ``td_error``, now ``dLoss/dQ``
    """
    _check_kind(kind)
    batch_size = td_error.shape[-2] * td_error.shape[-1]
    if kind == "mse":
        return td_error.mul_(2.0 / batch_size)
    return td_error.clamp_(-huber_delta, huber_delta).mul_(1.0 / batch_size)


def critic_loss_and_grad(
    current_q: th.Tensor, target_q: th.Tensor, kind: str, huber_delta: float
) -> tuple[th.Tensor, th.Tensor]:
    """
    :func:`critic_loss` and its gradient :func:`critic_loss_grad_`, for the written-out backward passes.

    :param current_q: ``[B, 1]`` or ``[K, B, 1]`` float32
    :param target_q: same shape
    :param kind: ``"huber"`` or ``"mse"``
    :param huber_delta: σ > 0
    :return: the loss (a scalar, or ``[K]``) and ``dLoss/dQ`` (the shape of ``current_q``)
    """
    loss = critic_loss(current_q, target_q, kind, huber_delta)
    return loss, critic_loss_grad_(current_q - target_q, kind, huber_delta)


def actor_loss(q1: th.Tensor) -> th.Tensor:
    """
    Eq. (4) of the paper, ``J(θ) = E[−Q₁(s, π_θ(s))]``, per member (in float32).

    :param q1: the first critic's values of the actor's actions, ``[B, 1]`` or ``[K, B, 1]``
    :return: a scalar, or ``[K]``
    """
    q1 = q1.float()
    dims = _member_dims(q1)
    return -q1.mean() if dims is None else -q1.mean(dim=dims)


def actor_loss_grad(q1: th.Tensor) -> th.Tensor:
    """
    The gradient of :func:`actor_loss` w.r.t. ``Q₁``: ``−1/B`` everywhere.

    :param q1: ``[B, 1]`` or ``[K, B, 1]``
    :return: same shape and dtype
    """
    return th.full_like(q1, -1.0 / (q1.shape[-2] * q1.shape[-1]))


#: The smallest :func:`q_scale`: a critic of zeros (a fresh one) does not divide by zero.
Q_SCALE_FLOOR = 1e-6


def q_scale(q1: th.Tensor) -> th.Tensor:
    """
    TD3+BC's normaliser of the actor's critic term (Fujimoto & Gu 2021): the batch's mean ``|Q₁|``, not
    differentiated, per member (at least :data:`Q_SCALE_FLOOR`).

    :param q1: the first critic's values of the actor's actions, ``[B, 1]`` or ``[K, B, 1]``
    :return: a scalar, or ``[K]`` (float32)
    """
    magnitude = q1.detach().float().abs()
    dims = _member_dims(magnitude)
    scale = magnitude.mean() if dims is None else magnitude.mean(dim=dims)
    return scale.clamp_min(Q_SCALE_FLOOR)


def actor_objective(loss: th.Tensor, q1: th.Tensor, normalize_q: bool) -> th.Tensor:
    """
    What the actor's step minimises before the regularizer's term: ``J(θ)``, or with ``normalize_q``
    ``J(θ) / E|Q₁|`` (TD3+BC's form), so that λ weighs the pull against a critic term of about 1 however large
    the values grow.

    :param loss: :func:`actor_loss` of ``q1``
    :param q1: the first critic's values of the actor's actions
    :param normalize_q: divide by :func:`q_scale`
    """
    return loss / q_scale(q1) if normalize_q else loss


def actor_objective_grad(q1: th.Tensor, normalize_q: bool) -> th.Tensor:
    """
    The gradient of :func:`actor_objective` w.r.t. ``Q₁``: ``−1/B``, or ``−1/(B · E|Q₁|)`` with ``normalize_q``.

    :param q1: ``[B, 1]`` or ``[K, B, 1]``
    :param normalize_q: divide by :func:`q_scale`
    :return: the shape and dtype of ``q1``
    """
    if not normalize_q:
        return actor_loss_grad(q1)
    scale = q_scale(q1)
    if scale.dim() > 0:  # one scale per member
        scale = scale.reshape(-1, *([1] * (q1.dim() - 1)))
    # In float32, rounded once to Q₁'s dtype (bf16 would round −1/B and the scale before dividing).
    grad = th.full(q1.shape, -1.0 / (q1.shape[-2] * q1.shape[-1]), dtype=th.float32, device=q1.device)
    return grad.div_(scale).to(q1.dtype)


# --- the regularizer's term of the actor's loss -----------------------------------------------------------


class Penalty(NamedTuple):
    """
    The regularizer's term of an actor's loss.

    :param term: what the actor's loss adds (differentiable; None when λ = 0: only logged)
    :param value: its value ``λ · distance²``
    :param distance: ``‖θ − θᴷ‖₂`` (weight space) or ``sqrt(E_s ‖π_θ(s) − πᴷ(s)‖²)`` (action space)
    """

    term: th.Tensor | None
    value: float
    distance: float


def penalty_value(kreg_coef: float, distance: float) -> float:
    """The regularizer's loss ``λ · distance²`` from its distance (where its gradient was added without autograd)."""
    return kreg_coef * distance**2


def kreg_penalty(
    kreg: KnowledgeRegularizer | None,
    action_prior: ActionPrior | None,
    params: list[th.Tensor],
    observations: th.Tensor,
    actions: th.Tensor,
    kreg_coef: float,
) -> Penalty | None:
    """
    The regularizer's term of the actor's loss, in autograd: Eq. (5)'s ``λ Σ(θ − θᴷ)²`` (a weight-space prior)
    or ``λ · E_s ‖π_θ(s) − πᴷ(s)‖²`` (an action-space prior).

    :param kreg: θᴷ of the actor (weight space), or None
    :param action_prior: πᴷ (action space), or None
    :param params: the actor's parameters (weight space)
    :param observations: the replay batch's observations (action space)
    :param actions: the actor's (deterministic) actions for them, differentiable (action space)
    :param kreg_coef: λ >= 0
    :return: the term, or None without a prior
    """
    if action_prior is not None:
        prior_actions = action_prior(observations)
        if kreg_coef > 0:
            term, distance = action_penalty(actions.float(), prior_actions, kreg_coef)
        else:
            with th.no_grad():
                term, distance = action_penalty(actions.float(), prior_actions, 0.0)
    elif kreg is not None:
        if kreg_coef > 0:
            term, distance = kreg(params, kreg_coef)
        else:
            with th.no_grad():
                term, distance = kreg(params, 0.0)
    else:
        return None
    return Penalty(term if kreg_coef > 0 else None, term.item(), distance.item())


def regularized(loss: th.Tensor, penalty: Penalty | None) -> th.Tensor:
    """
    The actor's loss with the regularizer's term, Eq. (5): ``J^K(θ) = J(θ) + penalty``.

    :param loss: ``J(θ)``: :func:`actor_loss`, or :func:`sac_actor_loss`
    :param penalty: :func:`kreg_penalty`'s term (None, or a None term: ``J(θ)`` itself)
    """
    return loss if penalty is None or penalty.term is None else loss + penalty.term


def add_weight_penalty_grad_(kreg: KnowledgeRegularizer, params: list[th.Tensor], kreg_coef: float) -> Penalty:
    """
    Eq. (5)'s weight-space term for the fast steps: its gradient ``2λ(θ − θᴷ)`` added to the actor's, in place
    after the loss's backward pass, without an autograd graph.

    :param kreg: θᴷ of the actor
    :param params: the actor's parameters, with their gradients of ``J(θ)``
    :param kreg_coef: λ >= 0
    :return: the term's value and distance (no ``term``: its gradient is in ``params``)
    """
    distance = kreg.add_penalty_grad_(params, kreg_coef).item()
    return Penalty(None, penalty_value(kreg_coef, distance), distance)


def action_penalty_term_grad(
    action_prior: ActionPrior, observations: th.Tensor, actions: th.Tensor, kreg_coef: float
) -> tuple[th.Tensor, Penalty]:
    """
    The action-space term for the written-out backward passes: its gradient w.r.t. the actions,
    ``2λ/B · (π_θ(s) − πᴷ(s))``, to add to ``dJ/dπ``.

    :param action_prior: πᴷ
    :param observations: the replay batch's observations
    :param actions: ``π_θ(s)`` for them
    :param kreg_coef: λ >= 0
    :return: the gradient (float32) and the term's value and distance
    """
    grad, distance = action_penalty_grad(actions, action_prior(observations), kreg_coef)
    distance_value = distance.item()
    return grad, Penalty(None, penalty_value(kreg_coef, distance_value), distance_value)


# --- SAC --------------------------------------------------------------------------------------------------


def soft_td_target(
    rewards: th.Tensor,
    dones: th.Tensor,
    discounts: th.Tensor | float,
    next_q_values: Sequence[th.Tensor],
    ent_coef: th.Tensor,
    next_log_prob: th.Tensor,
) -> th.Tensor:
    """
    SAC's entropy-regularized TD target ``r + (1 − d) · γ · (min_j Q'_j(s', a') − α log π(a'|s'))``, ``a' ~ π(·|s')``.

    :param rewards: ``[B, 1]``
    :param dones: ``[B, 1]``
    :param discounts: γ, or n-step discounts ``[B, 1]``
    :param next_q_values: each target critic's values of ``(s', a')``, ``[B, 1]``
    :param ent_coef: α
    :param next_log_prob: ``log π(a'|s')``, ``[B]`` or ``[B, 1]``
    """
    next_q = min_q(next_q_values)
    next_q = next_q - ent_coef * next_log_prob.reshape(next_q.shape)
    return td_target(rewards, dones, discounts, next_q)


def sac_critic_loss(
    current_q_values: Sequence[th.Tensor], target_q: th.Tensor, kind: str, huber_delta: float
) -> th.Tensor:
    """
    SAC's critic loss: ``½ Σ_j MSE`` (SB3's), or ``Σ_j Huber`` (whose quadratic part is the same ``½δ²``).

    :param current_q_values: each critic's values ``Q_j(s, a)``, differentiable
    :param target_q: :func:`soft_td_target`
    :param kind: ``"huber"`` or ``"mse"``
    :param huber_delta: σ > 0
    """
    loss = sum(critic_loss(current_q, target_q, kind, huber_delta) for current_q in current_q_values)
    assert isinstance(loss, th.Tensor)
    return 0.5 * loss if kind == "mse" else loss


def sac_actor_loss(ent_coef: th.Tensor, log_prob: th.Tensor, q_values_pi: Sequence[th.Tensor]) -> th.Tensor:
    """
    SAC's actor loss ``E[α log π_θ(a|s) − min_j Q_j(s, a)]``, ``a ~ π_θ(·|s)`` reparametrised.

    :param ent_coef: α
    :param log_prob: ``log π_θ(a|s)``, ``[B, 1]``
    :param q_values_pi: each critic's values of ``(s, a)``, ``[B, 1]``
    """
    return (ent_coef * log_prob - min_q(q_values_pi)).mean()
