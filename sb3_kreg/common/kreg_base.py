"""The knowledge regularizer and the Huber critic loss for SB3's TD3 family: what KRegDDPG and KRegTD3 share."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.td3.policies import Actor, CnnPolicy, MultiInputPolicy, TD3Policy
from torch.nn import functional as F

from sb3_kreg.common.fast import (
    FusedAdamStepper,
    MLPKernel,
    flush_denormals,
    is_mode_free,
    sample_plain_replay,
    set_adam_kernel_,
    soft_update_,
)
from sb3_kreg.common.kreg_mixin import (
    ACTION_PRIOR_ENTRY,
    CRITIC_LOSSES,
    DEFAULT_KREG_COEF,
    KREG_SPACES,
    PRECISIONS,
    THETA_K_ENTRY,
    KRegMixin,
    read_kreg_entries,
)
from sb3_kreg.common.policies import MlpPolicy
from sb3_kreg.common.regularizer import action_penalty_grad, evaluate_kreg_coef, huber_loss

__all__ = [
    "ACTION_PRIOR_ENTRY",
    "CRITIC_LOSSES",
    "DEFAULT_KREG_COEF",
    "KREG_SPACES",
    "PRECISIONS",
    "THETA_K_ENTRY",
    "KRegBase",
    "read_kreg_entries",
]

SelfKRegBase = TypeVar("SelfKRegBase", bound="KRegBase")


class KRegBase(KRegMixin, TD3):
    """
    The knowledge-regularized update for SB3's TD3 family, shared by :class:`~sb3_kreg.KRegDDPG` and
    :class:`~sb3_kreg.KRegTD3` (which differ only in TD3's twin critics, delayed actor updates and target
    policy smoothing, as SB3's DDPG and TD3 do).

    The actor minimises ``−Q₁(s, π_θ(s)) + λ · Σᵢ (θᵢ − θᵢᴷ)²`` (Gottwald et al., "Learning to Walk with Prior
    Knowledge", AIM 2017), which pulls its weights θ toward the weights θᴷ of an existing policy (the prior);
    each critic minimises the Huber loss of its TD error. Not for direct use: a subclass's ``__init__`` calls
    its SB3 parent's, then :meth:`_init_kreg`, then ``_setup_model``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }

    def _setup_model(self) -> None:
        if self.policy_class is TD3Policy:
            # A zip saved by stock DDPG/TD3, or by this class (which saves its MlpPolicy under SB3's name so
            # that stock SB3 can open it): SB3's MlpPolicy is TD3Policy, ours is the same with a cheaper mode switch.
            self.policy_class = MlpPolicy
        super()._setup_model()
        self._setup_prior()
        self._actor_params: list[th.Tensor] = list(self.actor.parameters())
        self._setup_fast_step()

    def _copy_actor_to_target(self) -> None:
        self.actor_target.load_state_dict(self.actor.state_dict())

    def _after_set_parameters(self) -> None:
        # Loading an optimizer's state also restores its saved kernel choice (e.g. from a model saved with
        # exact=True): choose again for this model's mode.
        self._set_optimizer_kernels()

    def _stock_policy_class(self) -> type[TD3Policy] | None:
        # This package's MlpPolicy is saved as SB3's (they share their weights), so no import of ours is pickled.
        return TD3Policy if self.policy_class is MlpPolicy else None

    def _setup_fast_step(self) -> None:
        """Prepare the fast step (``exact=False``): fused optimizers, cached tensor lists, what can be skipped."""
        if self.precision == "bf16" and not (
            self.device.type == "cpu" or (self.device.type == "cuda" and th.cuda.is_bf16_supported())
        ):
            raise ValueError(f"precision='bf16' needs a CPU or a CUDA device with bfloat16 support, got {self.device}")
        self._critic_params: list[th.Tensor] = list(self.critic.parameters())
        self._actor_target_params: list[th.Tensor] = list(self.actor_target.parameters())
        self._critic_target_params: list[th.Tensor] = list(self.critic_target.parameters())
        # Both Polyak updates in one multi-tensor pass (targets, then their sources, in the same order).
        self._target_params = self._critic_target_params + self._actor_target_params
        self._source_params = self._critic_params + self._actor_params
        # The policy's output cannot depend on train/eval mode (no batch norm, dropout, ...): the fast step
        # then skips the mode switch SB3 does before every update and every action (each walks all submodules).
        self._mode_free = not self.exact and is_mode_free(
            self.policy, containers=(TD3Policy, MlpPolicy, Actor, ContinuousCritic, FlattenExtractor)
        )
        self._kernels = None if self.exact else _Kernels.of(self)
        self._set_optimizer_kernels()

    def _set_optimizer_kernels(self) -> None:
        """Fused Adam for the fast step, PyTorch's default for ``exact=True`` (unless optimizer_kwargs chose)."""
        optimizer_kwargs = self.policy.optimizer_kwargs
        if "fused" not in optimizer_kwargs and "foreach" not in optimizer_kwargs:
            for optimizer in (self.actor.optimizer, self.critic.optimizer):
                set_adam_kernel_(optimizer, fused=not self.exact)
        self._actor_stepper = FusedAdamStepper(self.actor.optimizer)
        self._critic_stepper = FusedAdamStepper(self.critic.optimizer)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bfloat16 autocast for ``precision="bf16"``, else nothing."""
        if self.precision == "bf16":
            return th.autocast(device_type=self.device.type, dtype=th.bfloat16)
        return contextlib.nullcontext()

    def _critic_loss(self, current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
        if self.critic_loss == "mse":
            return F.mse_loss(current_q, target_q)
        return huber_loss(current_q - target_q, self.huber_delta)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        if not self._mode_free:
            self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        kreg_coef = evaluate_kreg_coef(self.kreg_coef_schedule, self._current_progress_remaining)
        if self.exact:
            update = self._exact_update
        else:
            update = self._fast_update if self._kernels is None else self._kernel_update

        actor_losses, kreg_losses, distances, critic_losses = [], [], [], []
        # The fast step flushes subnormal floats on CPU (Adam's decaying moments, see flush_denormals).
        with flush_denormals(not self.exact and self.device.type == "cpu"):
            for _ in range(gradient_steps):
                self._n_updates += 1
                critic_loss, actor_loss, kreg_loss, distance = update(batch_size, kreg_coef)
                critic_losses.append(critic_loss)
                if actor_loss is not None:
                    actor_losses.append(actor_loss)
                if kreg_loss is not None and distance is not None:
                    kreg_losses.append(kreg_loss)
                    distances.append(distance)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", _mean(critic_losses))
        if actor_losses:
            self.logger.record("train/actor_loss", _mean(actor_losses))
        self._record_kreg(kreg_coef, kreg_losses, distances)

    def _exact_update(
        self, batch_size: int, kreg_coef: float
    ) -> tuple[float, float | None, float | None, float | None]:
        """One gradient update, op for op as SB3's ``TD3.train`` does it (``exact=True``; SB3's DDPG is its TD3)."""
        replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

        with th.no_grad():
            # TD3's target policy smoothing. DDPG has none (target_noise_clip=0, so the noise is 0), but the
            # draw is kept so the torch random stream, and thus training, matches stock DDPG exactly.
            noise = replay_data.actions.clone().normal_(0, self.target_policy_noise)
            noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
            next_actions = (self.actor_target(replay_data.next_observations) + noise).clamp(-1, 1)
            next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
            next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

        current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = th.stack([self._critic_loss(q, target_q_values) for q in current_q_values]).sum()
        critic_loss_value = critic_loss.item()
        self._check_finite("critic loss", critic_loss_value)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()

        if self._n_updates % self.policy_delay != 0:
            return critic_loss_value, None, None, None
        # Eq. (4): J(θ) = E[−Q(s, π_θ(s))]
        actions_pi = self.actor(replay_data.observations)
        actor_loss = -self.critic.q1_forward(replay_data.observations, actions_pi).mean()
        actor_loss_value = actor_loss.item()
        self._check_finite("actor loss", actor_loss_value)
        loss = actor_loss
        kreg_loss_value = distance_value = None
        if self.action_prior is not None:
            # The action-space regularizer: λ · E_s ‖π_θ(s) − πᴷ(s)‖² on the same replay states.
            penalty, kreg_loss_value, distance_value = self._action_penalty(
                replay_data.observations, actions_pi, kreg_coef
            )
            if penalty is not None:
                loss = actor_loss + penalty
        if self.kreg is not None:
            if kreg_coef > 0:
                # Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², in the same gradient step
                kreg_loss, distance = self.kreg(self._actor_params, kreg_coef)
                loss = actor_loss + kreg_loss
            else:
                with th.no_grad():
                    kreg_loss, distance = self.kreg(self._actor_params, 0.0)
            kreg_loss_value, distance_value = kreg_loss.item(), distance.item()
            self._check_finite("kreg loss", kreg_loss_value)

        self.actor.optimizer.zero_grad()
        loss.backward()
        self.actor.optimizer.step()

        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
        polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)
        return critic_loss_value, actor_loss_value, kreg_loss_value, distance_value

    def _sample_replay(self, batch_size: int) -> ReplayBufferSamples:
        buffer = self.replay_buffer
        if type(buffer) is ReplayBuffer and not buffer.optimize_memory_usage and self._vec_normalize_env is None:
            return sample_plain_replay(buffer, batch_size)
        return buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]

    def _fast_update(self, batch_size: int, kreg_coef: float) -> tuple[float, float | None, float | None, float | None]:
        """
        One gradient update of the fast step: the same update as :meth:`_exact_update` up to
        floating-point reassociation (``tests/test_fast_step.py`` checks it), with less work.
        """
        replay_data = self._sample_replay(batch_size)
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

        with th.no_grad(), self._autocast():
            next_actions = self.actor_target(replay_data.next_observations)
            if self.target_noise_clip > 0:
                # TD3's target policy smoothing. DDPG's clip is 0, so its noise is exactly 0: the fast step
                # skips that draw and the clamp (a tanh actor's output is already in [-1, 1]).
                noise = th.randn_like(replay_data.actions).mul_(self.target_policy_noise)
                noise = noise.clamp_(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (next_actions + noise).clamp(-1, 1)
            next_q = self.critic_target(replay_data.next_observations, next_actions)
            next_q_values = next_q[0] if len(next_q) == 1 else th.min(th.cat(next_q, dim=1), dim=1, keepdim=True)[0]
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values.float()

        with self._autocast():
            current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_losses = [self._critic_loss(q.float(), target_q_values) for q in current_q_values]
        critic_loss = critic_losses[0] if len(critic_losses) == 1 else th.stack(critic_losses).sum()
        critic_loss_value = critic_loss.item()
        self._check_finite("critic loss", critic_loss_value)
        _clear_grads(self._critic_params)
        critic_loss.backward()
        self._critic_stepper.step()

        if self._n_updates % self.policy_delay != 0:
            return critic_loss_value, None, None, None
        # Eq. (4): J(θ) = E[−Q(s, π_θ(s))]. A new autocast region: the critic's bf16 weight copies cached
        # by the first one are stale after its optimizer step.
        with self._autocast():
            actions_pi = self.actor(replay_data.observations)
            actor_q = self.critic.q1_forward(replay_data.observations, actions_pi)
        actor_loss = -actor_q.float().mean()
        actor_loss_value = actor_loss.item()
        self._check_finite("actor loss", actor_loss_value)
        penalty, action_kreg_loss, action_distance = self._action_penalty(
            replay_data.observations, actions_pi, kreg_coef
        )
        if penalty is not None:
            actor_loss = actor_loss + penalty
        _clear_grads(self._actor_params)
        # Gradients for the actor's parameters only. Stock DDPG and TD3 also compute the critic's weight
        # gradients here (a third of this backward's matrix work) and discard them at the next zero_grad.
        actor_loss.backward(inputs=self._actor_params)
        kreg_loss_value, distance_value = self._finish_actor_update(kreg_coef)
        if self.action_prior is not None:
            kreg_loss_value, distance_value = action_kreg_loss, action_distance
        soft_update_(self.critic_batch_norm_stats_target, self.critic_batch_norm_stats, 1.0)
        soft_update_(self.actor_batch_norm_stats_target, self.actor_batch_norm_stats, 1.0)
        return critic_loss_value, actor_loss_value, kreg_loss_value, distance_value

    def _finish_actor_update(self, kreg_coef: float) -> tuple[float | None, float | None]:
        """Add the regularizer's gradient to the actor's, step the actor, Polyak-update both targets.

        :param kreg_coef: λ
        :return: the regularizer's loss and ‖θ − θᴷ‖₂ (``None`` without a prior)
        """
        kreg_loss_value = distance_value = None
        if self.kreg is not None:
            # Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², in the same gradient step: its gradient 2λ(θ − θᴷ) is
            # added to the actor's directly, without an autograd graph for the penalty.
            distance_value = self.kreg.add_penalty_grad_(self._actor_params, kreg_coef).item()
            kreg_loss_value = kreg_coef * distance_value**2
            self._check_finite("kreg loss", kreg_loss_value)
        self._actor_stepper.step()
        soft_update_(self._target_params, self._source_params, self.tau)
        return kreg_loss_value, distance_value

    def _features(self, obs: th.Tensor) -> th.Tensor:
        """What the actor's and critic's ``FlattenExtractor`` make of an observation batch."""
        features = preprocess_obs(obs, self.observation_space, normalize_images=self.actor.normalize_images)
        assert isinstance(features, th.Tensor)  # a Box observation space (see _Kernels.of)
        return features.flatten(1)

    @th.no_grad()
    def _kernel_update(
        self, batch_size: int, kreg_coef: float
    ) -> tuple[float, float | None, float | None, float | None]:
        """
        :meth:`_fast_update` for SB3's plain MLP actor and critics, with the passes written out (:class:`MLPKernel`).

        The autograd graph and the ``nn.Module`` calls add a fixed cost to every update, whatever the layer
        sizes (a [16, 16] update: 3.1 ms with them, 1.35 ms without, on one CPU thread); this step runs the
        same matrix kernels without them.
        """
        kernels = self._kernels
        assert kernels is not None
        dtype = th.bfloat16 if self.precision == "bf16" else None
        replay_data = self._sample_replay(batch_size)
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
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
        next_actions = kernels.actor_target.forward(next_observations, kernels.actor_target.weights(dtype))
        if self.target_noise_clip > 0:
            # TD3's target policy smoothing; DDPG's clip is 0, so its noise is exactly 0 and the draw is skipped.
            noise = th.randn_like(next_actions).mul_(self.target_policy_noise)
            next_actions = (next_actions + noise.clamp_(-self.target_noise_clip, self.target_noise_clip)).clamp(-1, 1)
        target_input = th.cat([next_observations, next_actions], dim=1)
        next_qs = [critic.forward(target_input, critic.weights(dtype)) for critic in kernels.critic_targets]
        next_q = next_qs[0] if len(next_qs) == 1 else th.min(th.cat(next_qs, dim=1), dim=1, keepdim=True)[0]
        target_q = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q.float()

        # Critic: the mean Huber (or squared) TD error; its gradient w.r.t. Q is clamp(δ, ±σ)/B (or 2δ/B).
        critic_input = th.cat([observations, actions], dim=1)
        critic_weights = [critic.weights(dtype) for critic in kernels.critics]
        critic_loss = None
        for critic, weights in zip(kernels.critics, critic_weights, strict=True):
            inputs: list[th.Tensor] = []
            current_q = critic.forward(critic_input, weights, inputs)
            td_error = current_q.float() - target_q
            if self.critic_loss == "mse":
                loss = td_error.square().mean()
                grad_q = td_error.mul_(2.0 / batch_size)
            else:
                loss = F.huber_loss(current_q.float(), target_q, delta=self.huber_delta)
                grad_q = td_error.clamp_(-self.huber_delta, self.huber_delta).mul_(1.0 / batch_size)
            grads, _ = critic.backward(grad_q.to(current_q.dtype), current_q, inputs, weights)
            _set_grads(critic.parameters, grads)
            critic_loss = loss if critic_loss is None else critic_loss + loss
        assert critic_loss is not None
        critic_loss_value = critic_loss.item()
        self._check_finite("critic loss", critic_loss_value)
        self._critic_stepper.step()

        if self._n_updates % self.policy_delay != 0:
            return critic_loss_value, None, None, None
        # Eq. (4): J(θ) = E[−Q(s, π_θ(s))], through the critic as just updated. Its weights are read again:
        # in float32 they are views of the updated parameters, in bf16 fresh copies of them.
        actor, q1 = kernels.actor, kernels.critics[0]
        actor_weights = actor.weights(dtype)
        q1_weights = q1.weights(dtype) if dtype is not None else critic_weights[0]
        actor_inputs: list[th.Tensor] = []
        pi = actor.forward(observations, actor_weights, actor_inputs)
        q1_inputs: list[th.Tensor] = []
        actor_q = q1.forward(th.cat([observations, pi], dim=1), q1_weights, q1_inputs)
        actor_loss_value = -actor_q.float().mean().item()
        self._check_finite("actor loss", actor_loss_value)
        # dJ/dQ = −1/B; only the action's gradient through the critic, none for the critic's weights.
        grad_q = th.full_like(actor_q, -1.0 / batch_size)
        _, grad_pi = q1.backward(
            grad_q, actor_q, q1_inputs, q1_weights, param_grads=False, input_columns=slice(observations.shape[1], None)
        )
        assert grad_pi is not None
        action_kreg_loss = action_distance = None
        if self.action_prior is not None:
            # The action-space regularizer's gradient w.r.t. the action, 2λ/B · (π_θ(s) − πᴷ(s)), joins dJ/dπ.
            grad_kreg, distance = action_penalty_grad(pi, self.action_prior(replay_data.observations), kreg_coef)
            action_distance = distance.item()
            action_kreg_loss = kreg_coef * action_distance**2
            self._check_finite("kreg loss", action_kreg_loss)
            if kreg_coef > 0:
                grad_pi = grad_pi + grad_kreg.to(grad_pi.dtype)
        grads, _ = actor.backward(grad_pi, pi, actor_inputs, actor_weights)
        _set_grads(actor.parameters, grads)
        kreg_loss_value, distance_value = self._finish_actor_update(kreg_coef)
        if self.action_prior is not None:
            kreg_loss_value, distance_value = action_kreg_loss, action_distance
        return critic_loss_value, actor_loss_value, kreg_loss_value, distance_value

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.exact or self.num_timesteps < learning_starts or not isinstance(self.observation_space, spaces.Box):
            return super()._sample_action(learning_starts, action_noise, n_envs)
        # SB3 goes through predict(): a mode switch, input checks, and unscaling the tanh output to the
        # action bounds only to scale it straight back. The scaled action is the actor's output itself.
        obs = th.as_tensor(self._last_obs, device=self.device)
        if self._kernels is not None:
            actor = self._kernels.actor
            with th.no_grad():
                scaled_action = actor.forward(self._features(obs), actor.weights()).cpu().numpy()
        else:
            with th.inference_mode():
                scaled_action = self.actor(obs).cpu().numpy()
        scaled_action = scaled_action.reshape((-1, *self.action_space.shape))  # type: ignore[arg-type, misc]
        if action_noise is not None:
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled_action), scaled_action

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            *self._kreg_excluded_save_params(),
            "_actor_params",
            "_critic_params",
            "_actor_target_params",
            "_critic_target_params",
            "_target_params",
            "_source_params",
            "_mode_free",
            "_kernels",
            "_actor_stepper",
            "_critic_stepper",
        ]


def _mean(values: list[float]) -> float:
    """Mean of a few floats (``np.mean`` costs more than the rest of the logging of a step)."""
    return sum(values) / len(values)


def _clear_grads(params: list[th.Tensor]) -> None:
    """``optimizer.zero_grad(set_to_none=True)`` without the optimizer's per-call profiling hooks."""
    for param in params:
        param.grad = None


def _set_grads(params: list[th.Tensor], grads: list[th.Tensor]) -> None:
    """Give each parameter its gradient (as float32 master weights need: bf16 gradients are cast)."""
    for param, grad in zip(params, grads, strict=True):
        param.grad = grad if grad.dtype == param.dtype else grad.to(param.dtype)


@dataclass(frozen=True)
class _Kernels:
    """:class:`MLPKernel` views of the actor, the critics and their targets, when all are plain MLPs."""

    actor: MLPKernel
    actor_target: MLPKernel
    critics: list[MLPKernel]
    critic_targets: list[MLPKernel]

    @classmethod
    def of(cls, model: KRegBase) -> _Kernels | None:
        """The kernels for SB3's default actor and critic layout (Box observations, FlattenExtractor), or None."""
        nets = (model.actor, model.actor_target, model.critic, model.critic_target)
        if not isinstance(model.observation_space, spaces.Box) or any(
            type(net.features_extractor) is not FlattenExtractor for net in nets
        ):
            return None
        if type(model.actor) is not Actor or type(model.critic) is not ContinuousCritic:
            return None
        actor, actor_target = MLPKernel.of(model.actor.mu), MLPKernel.of(model.actor_target.mu)
        critics = [MLPKernel.of(q_net) for q_net in model.critic.q_networks]
        critic_targets = [MLPKernel.of(q_net) for q_net in model.critic_target.q_networks]
        if actor is None or actor_target is None or not actor.squash:
            return None
        if any(kernel is None or kernel.squash for kernel in critics + critic_targets):
            return None
        return cls(actor, actor_target, critics, critic_targets)  # type: ignore[arg-type]
