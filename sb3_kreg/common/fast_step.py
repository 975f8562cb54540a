"""The fast training step of KRegDDPG and KRegTD3 (``step="fast"``, the default).

:class:`FastStep` computes the update of :meth:`KRegBase.train <sb3_kreg.common.kreg_base.KRegBase.train>` (SB3's
TD3 step with the Huber critic loss and the knowledge regularizer) up to floating-point reassociation, with less
work: fused Adam called directly, one multi-tensor Polyak update, no critic weight gradients in the actor update,
no zero target-noise draw for DDPG, no per-step mode switch, lean replay sampling and action selection, the
weight-space penalty's gradient added without autograd, and, for SB3's plain MLP actor and critics, forward and
backward passes written out (:mod:`sb3_kreg.fast.kernels`). It draws the same batches and noise as the exact step.
"""

from __future__ import annotations

import contextlib
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.td3.policies import Actor, TD3Policy

from sb3_kreg.common import losses
from sb3_kreg.common.action_prior import ActionPrior
from sb3_kreg.common.losses import Penalty
from sb3_kreg.common.policies import MlpPolicy
from sb3_kreg.common.regularizer import KnowledgeRegularizer, evaluate_kreg_coef
from sb3_kreg.fast.adam import FusedAdamStepper
from sb3_kreg.fast.kernels import MLPNetworks
from sb3_kreg.fast.ops import (
    clear_grads,
    flush_denormals,
    is_mode_free,
    private_ops_work,
    sample_plain_replay,
    soft_update_,
)

__all__ = ["FastStep", "TD3Model"]

#: One update's losses: the critic's, then the actor's, the regularizer's and ‖θ − θᴷ‖ (None where not computed).
Losses = tuple[float, float | None, float | None, float | None]


class TD3Model(Protocol):
    """What the fast step uses of its model, a KRegDDPG or KRegTD3 (it writes only ``_n_updates``)."""

    _n_updates: int

    @property
    def policy(self) -> TD3Policy: ...
    @property
    def actor(self) -> Actor: ...
    @property
    def actor_target(self) -> Actor: ...
    @property
    def critic(self) -> ContinuousCritic: ...
    @property
    def critic_target(self) -> ContinuousCritic: ...
    @property
    def replay_buffer(self) -> ReplayBuffer | None: ...
    @property
    def _vec_normalize_env(self) -> VecNormalize | None: ...
    @property
    def observation_space(self) -> spaces.Space: ...
    @property
    def action_space(self) -> spaces.Space: ...
    @property
    def device(self) -> th.device: ...
    @property
    def gamma(self) -> float: ...
    @property
    def tau(self) -> float: ...
    @property
    def policy_delay(self) -> int: ...
    @property
    def target_policy_noise(self) -> float: ...
    @property
    def target_noise_clip(self) -> float: ...
    @property
    def actor_batch_norm_stats(self) -> list[th.Tensor]: ...
    @property
    def actor_batch_norm_stats_target(self) -> list[th.Tensor]: ...
    @property
    def critic_batch_norm_stats(self) -> list[th.Tensor]: ...
    @property
    def critic_batch_norm_stats_target(self) -> list[th.Tensor]: ...
    @property
    def _current_progress_remaining(self) -> float: ...
    @property
    def _last_obs(self) -> Any: ...
    @property
    def precision(self) -> str: ...
    @property
    def critic_loss(self) -> str: ...
    @property
    def normalize_q(self) -> bool: ...
    @property
    def conservative_coef(self) -> float: ...
    @property
    def huber_delta(self) -> float: ...
    @property
    def kreg(self) -> KnowledgeRegularizer | None: ...
    @property
    def action_prior(self) -> ActionPrior | None: ...
    @property
    def kreg_coef_schedule(self) -> Any: ...
    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None: ...
    def _check_finite(self, quantity: str, value: float) -> None: ...
    def _in_critic_warmup(self, update: int) -> bool: ...
    def _conservative_penalty(self, observations: Any, data_q_values: tuple[th.Tensor, ...]) -> th.Tensor | None: ...
    def _kreg_penalty(
        self, observations: th.Tensor, actions: th.Tensor, kreg_coef: float, weights: bool = True
    ) -> Penalty | None: ...
    def _record_train(self, kreg_coef: float, losses: list[Losses]) -> None: ...


class FastStep:
    """
    The fast step of a KRegDDPG or KRegTD3 model: its ``train()`` and its action selection while learning.

    Built by the model once its networks and optimizers exist (``step="fast"``; nothing of it runs with
    ``step="exact"``). It keeps the tensor lists and Adam steppers that the step reuses every update; none of it
    is saved (the model saves its own networks and optimizers).

    :param model: the model
    :param kernels: run SB3's plain MLPs through :class:`~sb3_kreg.fast.kernels.MLPKernel` (False: autograd,
        as for any other network; for comparisons)
    """

    def __init__(self, model: TD3Model, kernels: bool = True) -> None:
        device = model.device
        if model.precision == "bf16" and not (
            device.type == "cpu" or (device.type == "cuda" and th.cuda.is_bf16_supported())
        ):
            raise ValueError(f"precision='bf16' needs a CPU or a CUDA device with bfloat16 support, got {device}")
        self.model = model
        #: Whether this torch's private ops work here (else the step uses public ops only, a little slower).
        self.private_ops = private_ops_work(device)
        self.actor_params: list[th.Tensor] = list(model.actor.parameters())
        self.critic_params: list[th.Tensor] = list(model.critic.parameters())
        # Both Polyak updates in one multi-tensor pass (targets, then their sources, in the same order).
        self.critic_target_params: list[th.Tensor] = list(model.critic_target.parameters())
        self.target_params = [*self.critic_target_params, *model.actor_target.parameters()]
        self.source_params = [*self.critic_params, *self.actor_params]
        # The policy's output cannot depend on train/eval mode (no batch norm, dropout, ...): then the mode
        # switch SB3 does before every update (it walks all submodules) is skipped.
        self.mode_free = is_mode_free(
            model.policy, containers=(MlpPolicy, TD3Policy, Actor, ContinuousCritic, FlattenExtractor)
        )
        self.networks: MLPNetworks | None = None
        if kernels and self.private_ops:
            self.networks = MLPNetworks.of(
                model.actor, model.actor_target, model.critic, model.critic_target, model.observation_space
            )
        self.actor_stepper = FusedAdamStepper(model.actor.optimizer)
        self.critic_stepper = FusedAdamStepper(model.critic.optimizer)

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """The model's ``train()``: ``gradient_steps`` updates, then the log entries of the exact step."""
        model = self.model
        if not self.mode_free:
            model.policy.set_training_mode(True)
        model._update_learning_rate([model.actor.optimizer, model.critic.optimizer])
        kreg_coef = evaluate_kreg_coef(model.kreg_coef_schedule, model._current_progress_remaining)
        update = self._autograd_update if self.networks is None else self._kernel_update
        records = []
        # Subnormal floats (Adam's decaying moments) are flushed to zero on CPU: see flush_denormals.
        with flush_denormals(model.device.type == "cpu"):
            for _ in range(gradient_steps):
                model._n_updates += 1
                records.append(update(batch_size, kreg_coef))
        model._record_train(kreg_coef, records)

    def _sample_replay(self, batch_size: int) -> ReplayBufferSamples:
        buffer = self.model.replay_buffer
        assert buffer is not None
        vec_normalize = self.model._vec_normalize_env
        if type(buffer) is ReplayBuffer and not buffer.optimize_memory_usage and vec_normalize is None:
            return sample_plain_replay(buffer, batch_size)
        return buffer.sample(batch_size, env=vec_normalize)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bfloat16 autocast for ``precision="bf16"``, else nothing."""
        if self.model.precision == "bf16":
            return th.autocast(device_type=self.model.device.type, dtype=th.bfloat16)
        return contextlib.nullcontext()

    def _autograd_update(self, batch_size: int, kreg_coef: float) -> Losses:
        """One update through the networks' modules and autograd (any network SB3's TD3 policy can hold)."""
        model = self.model
        replay_data = self._sample_replay(batch_size)
        discounts = replay_data.discounts if replay_data.discounts is not None else model.gamma

        with th.no_grad(), self._autocast():
            next_actions = model.actor_target(replay_data.next_observations)
            if model.target_noise_clip > 0 or model.conservative_coef > 0:
                # TD3's target policy smoothing. DDPG's clip is 0, so its noise is exactly 0: the draw and the
                # clamp are skipped (a tanh actor's output is already in [-1, 1]), unless the conservative
                # penalty draws its uniform actions next, which must be the exact step's.
                noise = th.randn_like(replay_data.actions).mul_(model.target_policy_noise)
                next_actions = losses.smoothed_target_action(next_actions, noise, model.target_noise_clip)
            next_q = losses.min_q(model.critic_target(replay_data.next_observations, next_actions))
            target_q_values = losses.td_target(replay_data.rewards, replay_data.dones, discounts, next_q.float())

        with self._autocast():
            current_q_values = model.critic(replay_data.observations, replay_data.actions)
        critic_losses = [
            losses.critic_loss(q.float(), target_q_values, model.critic_loss, model.huber_delta)
            for q in current_q_values
        ]
        critic_loss = critic_losses[0] if len(critic_losses) == 1 else th.stack(critic_losses).sum()
        critic_loss_value = critic_loss.item()
        model._check_finite("critic loss", critic_loss_value)
        conservative = model._conservative_penalty(replay_data.observations, current_q_values)
        if conservative is not None:
            critic_loss = critic_loss + conservative
        clear_grads(self.critic_params)
        critic_loss.backward()
        self.critic_stepper.step()

        if model._n_updates % model.policy_delay != 0:
            return critic_loss_value, None, None, None
        if model._in_critic_warmup(model._n_updates):
            return self._finish_critic_warmup(critic_loss_value)
        # Eq. (4): J(θ) = E[−Q₁(s, π_θ(s))]. A new autocast region: the critic's bf16 weight copies cached by
        # the first one are stale after its optimizer step.
        with self._autocast():
            actions_pi = model.actor(replay_data.observations)
            actor_q = model.critic.q1_forward(replay_data.observations, actions_pi)
        actor_loss = losses.actor_loss(actor_q)
        actor_loss_value = actor_loss.item()
        model._check_finite("actor loss", actor_loss_value)
        # An action-space term in autograd; a weight-space one's gradient is added after the backward pass.
        penalty = model._kreg_penalty(replay_data.observations, actions_pi, kreg_coef, weights=False)
        clear_grads(self.actor_params)
        # Gradients for the actor's parameters only. Stock DDPG and TD3 also compute the critic's weight
        # gradients here (a third of this backward's matrix work) and discard them at the next zero_grad.
        objective = losses.actor_objective(actor_loss, actor_q, model.normalize_q)
        losses.regularized(objective, penalty).backward(inputs=self.actor_params)
        penalty = self._finish_actor_update(kreg_coef, penalty)
        soft_update_(model.critic_batch_norm_stats_target, model.critic_batch_norm_stats, 1.0)
        soft_update_(model.actor_batch_norm_stats_target, model.actor_batch_norm_stats, 1.0)
        return _losses(critic_loss_value, actor_loss_value, penalty)

    def _finish_critic_warmup(self, critic_loss_value: float) -> Losses:
        """An update of the critic warm-up: the critic's target follows it; the actor and its target stay."""
        model = self.model
        soft_update_(self.critic_target_params, self.critic_params, model.tau)
        soft_update_(model.critic_batch_norm_stats_target, model.critic_batch_norm_stats, 1.0)
        return critic_loss_value, None, None, None

    def _finish_actor_update(self, kreg_coef: float, penalty: Penalty | None) -> Penalty | None:
        """Add the weight-space regularizer's gradient to the actor's, step the actor, Polyak-update both targets.

        :param kreg_coef: λ
        :param penalty: the action-space term, already in the actor's gradient (None: none)
        :return: the regularizer's term (``penalty``, or the weight-space one; None without a prior)
        """
        model = self.model
        if model.kreg is not None:
            # Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², in the same gradient step: its gradient 2λ(θ − θᴷ) is
            # added to the actor's directly, without an autograd graph for the penalty.
            weight_penalty = losses.add_weight_penalty_grad_(model.kreg, self.actor_params, kreg_coef)
            model._check_finite("kreg loss", weight_penalty.value)
            penalty = weight_penalty if penalty is None else penalty
        self.actor_stepper.step()
        soft_update_(self.target_params, self.source_params, model.tau)
        return penalty

    def _features(self, obs: th.Tensor) -> th.Tensor:
        """What the actor's and critic's ``FlattenExtractor`` make of an observation batch."""
        model = self.model
        features = preprocess_obs(obs, model.observation_space, normalize_images=model.actor.normalize_images)
        assert isinstance(features, th.Tensor)  # a Box observation space (see MLPNetworks.of)
        return features.flatten(1)

    @th.no_grad()
    def _kernel_update(self, batch_size: int, kreg_coef: float) -> Losses:
        """:meth:`_autograd_update` for SB3's plain MLP actor and critics, with the passes written out."""
        model, networks = self.model, self.networks
        assert networks is not None
        dtype = th.bfloat16 if model.precision == "bf16" else None
        replay_data = self._sample_replay(batch_size)
        discounts = replay_data.discounts if replay_data.discounts is not None else model.gamma
        observations = self._features(replay_data.observations)
        next_observations = self._features(replay_data.next_observations)
        actions = replay_data.actions
        if dtype is not None:
            observations, next_observations, actions = (
                observations.to(dtype),
                next_observations.to(dtype),
                actions.to(dtype),
            )

        # The TD target, from the target networks.
        actor_target = networks.actor_target
        next_actions = actor_target.forward(next_observations, actor_target.weights(dtype))
        if model.target_noise_clip > 0 or model.conservative_coef > 0:
            # TD3's target policy smoothing; DDPG's clip is 0, so its noise is exactly 0 and the draw is skipped
            # (unless the conservative penalty draws next: its uniform actions must be the exact step's).
            noise = th.randn_like(next_actions).mul_(model.target_policy_noise)
            next_actions = losses.smoothed_target_action(next_actions, noise, model.target_noise_clip)
        target_input = th.cat([next_observations, next_actions], dim=1)
        next_q = losses.min_q(
            [critic.forward(target_input, critic.weights(dtype)) for critic in networks.critic_targets]
        )
        target_q = losses.td_target(replay_data.rewards, replay_data.dones, discounts, next_q.float())

        # Critic: the mean Huber (or squared) TD error and its gradient w.r.t. Q, backward by hand.
        critic_input = th.cat([observations, actions], dim=1)
        critic_weights = [critic.weights(dtype) for critic in networks.critics]
        critic_loss = None
        for critic, weights in zip(networks.critics, critic_weights, strict=True):
            inputs: list[th.Tensor] = []
            current_q = critic.forward(critic_input, weights, inputs)
            loss, grad_q = losses.critic_loss_and_grad(
                current_q.float(), target_q, model.critic_loss, model.huber_delta
            )
            grads, _ = critic.backward(grad_q.to(current_q.dtype), current_q, inputs, weights)
            _set_grads(critic.parameters, grads)
            critic_loss = loss if critic_loss is None else critic_loss + loss
        assert critic_loss is not None
        critic_loss_value = critic_loss.item()
        model._check_finite("critic loss", critic_loss_value)
        self.critic_stepper.step()

        if model._n_updates % model.policy_delay != 0:
            return critic_loss_value, None, None, None
        if model._in_critic_warmup(model._n_updates):
            return self._finish_critic_warmup(critic_loss_value)
        # Eq. (4): J(θ) = E[−Q₁(s, π_θ(s))], through the critic as just updated. Its weights are read again: in
        # float32 they are views of the updated parameters, in bf16 fresh copies of them.
        actor, q1 = networks.actor, networks.critics[0]
        actor_weights = actor.weights(dtype)
        q1_weights = q1.weights(dtype) if dtype is not None else critic_weights[0]
        actor_inputs: list[th.Tensor] = []
        pi = actor.forward(observations, actor_weights, actor_inputs)
        q1_inputs: list[th.Tensor] = []
        actor_q = q1.forward(th.cat([observations, pi], dim=1), q1_weights, q1_inputs)
        actor_loss_value = losses.actor_loss(actor_q).item()
        model._check_finite("actor loss", actor_loss_value)
        # dJ/dQ; only the action's gradient through the critic, none for the critic's weights.
        _, grad_pi = q1.backward(
            losses.actor_objective_grad(actor_q, model.normalize_q),
            actor_q,
            q1_inputs,
            q1_weights,
            param_grads=False,
            input_columns=slice(observations.shape[1], None),
        )
        assert grad_pi is not None
        penalty = None
        if model.action_prior is not None:
            # The action-space regularizer's gradient w.r.t. the action, 2λ/B · (π_θ(s) − πᴷ(s)), joins dJ/dπ.
            grad_kreg, penalty = losses.action_penalty_term_grad(
                model.action_prior, replay_data.observations, pi, kreg_coef
            )
            model._check_finite("kreg loss", penalty.value)
            if kreg_coef > 0:
                grad_pi = grad_pi + grad_kreg.to(grad_pi.dtype)
        grads, _ = actor.backward(grad_pi, pi, actor_inputs, actor_weights)
        _set_grads(actor.parameters, grads)
        penalty = self._finish_actor_update(kreg_coef, penalty)
        return _losses(critic_loss_value, actor_loss_value, penalty)

    def sample_action(self, action_noise: ActionNoise | None) -> tuple[np.ndarray, np.ndarray]:
        """
        SB3's ``_sample_action`` after ``learning_starts``, for a Box observation space: the action for the
        env and the one for the buffer (scaled to [-1, 1]), both from the actor's output.

        SB3 goes through ``predict()``: a mode switch, input checks, and unscaling the tanh output to the action
        bounds only to scale it straight back. The scaled action is the actor's output itself.

        :param action_noise: the exploration noise, added to the scaled action and clipped
        """
        model = self.model
        obs = th.as_tensor(model._last_obs, device=model.device)
        if self.networks is not None:
            actor = self.networks.actor
            with th.no_grad():
                scaled_action = actor.forward(self._features(obs), actor.weights()).cpu().numpy()
        else:
            with th.inference_mode():
                scaled_action = model.actor(obs).cpu().numpy()
        scaled_action = scaled_action.reshape((-1, *model.action_space.shape))  # type: ignore[arg-type, misc]
        if action_noise is not None:
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return model.policy.unscale_action(scaled_action), scaled_action


def _set_grads(params: list[th.Tensor], grads: list[th.Tensor]) -> None:
    """Give each parameter its gradient (as float32 master weights need: bf16 gradients are cast)."""
    for param, grad in zip(params, grads, strict=True):
        param.grad = grad if grad.dtype == param.dtype else grad.to(param.dtype)


def _losses(critic_loss: float, actor_loss: float, penalty: Penalty | None) -> Losses:
    """One update's :data:`Losses`, from the regularizer's term (None without a prior)."""
    if penalty is None:
        return critic_loss, actor_loss, None, None
    return critic_loss, actor_loss, penalty.value, penalty.distance
