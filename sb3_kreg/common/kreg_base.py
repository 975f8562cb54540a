"""The knowledge regularizer and the Huber critic loss for SB3's TD3 family: what KRegDDPG and KRegTD3 share."""

from __future__ import annotations

from typing import ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.td3.policies import CnnPolicy, MultiInputPolicy, TD3Policy

from sb3_kreg.common import losses
from sb3_kreg.common.fast_step import FastStep, Losses
from sb3_kreg.common.kreg_mixin import (
    ACTION_PRIOR_ENTRY,
    CRITIC_LOSSES,
    DEFAULT_KREG_COEF,
    KREG_SPACES,
    PRECISIONS,
    STEPS,
    THETA_K_ENTRY,
    KRegMixin,
    read_kreg_entries,
)
from sb3_kreg.common.policies import MlpPolicy
from sb3_kreg.common.regularizer import evaluate_kreg_coef
from sb3_kreg.fast.adam import FusedAdamStepper
from sb3_kreg.fast.kernels import MLPNetworks

__all__ = [
    "ACTION_PRIOR_ENTRY",
    "CRITIC_LOSSES",
    "DEFAULT_KREG_COEF",
    "KREG_SPACES",
    "PRECISIONS",
    "STEPS",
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
    each critic minimises the Huber loss of its TD error. :meth:`train` is that update as SB3's TD3 writes it
    (``step="exact"``); with ``step="fast"`` (the default) :class:`~sb3_kreg.common.fast_step.FastStep` computes the
    same update with less work. Not for direct use: a subclass's ``__init__`` calls its SB3 parent's, then
    :meth:`_init_kreg`, then ``_setup_model``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    #: The fast step (``step="fast"``), or None (``"exact"``). Not saved: it holds only views of what is.
    _fast_step: FastStep | None = None

    def _setup_model(self) -> None:
        if self.policy_class is TD3Policy:
            # A zip saved by stock DDPG/TD3, or by this class (which saves its MlpPolicy under SB3's name so
            # that stock SB3 can open it): SB3's MlpPolicy is TD3Policy, ours is the same with a cheaper mode switch.
            self.policy_class = MlpPolicy
        self._settle_step()
        super()._setup_model()
        self._setup_prior()
        self._choose_adam_kernels()
        # A residual actor's output passes through its forward hook, which the written-out kernels would skip.
        # (So would the conservative penalty's extra critic passes.)
        kernels = not self.residual and self.conservative_coef == 0.0
        self._fast_step = FastStep(self, kernels=kernels) if self.step == "fast" else None

    def _copy_actor_to_target(self) -> None:
        self.actor_target.load_state_dict(self.actor.state_dict())

    def _stock_policy_class(self) -> type[TD3Policy] | None:
        # This package's MlpPolicy is saved as SB3's (they share their weights), so no import of ours is pickled.
        return TD3Policy if self.policy_class is MlpPolicy else None

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        ``gradient_steps`` updates of the critics and (every ``policy_delay``-th) the actor: SB3's TD3 update
        with the Huber critic loss and the knowledge regularizer. With ``step="exact"`` it runs as written here,
        op for op as SB3's ``TD3.train``; with ``step="fast"`` :class:`~sb3_kreg.common.fast_step.FastStep` computes the
        same update with less work.

        :param gradient_steps: the number of updates
        :param batch_size: transitions per update
        """
        if self._fast_step is not None:
            self._fast_step.train(gradient_steps, batch_size)
            return
        # Train mode (for batch norm, dropout) and the learning rate of this point of training.
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        # λ of this point of training (a constant, or a schedule of the progress).
        kreg_coef = evaluate_kreg_coef(self.kreg_coef_schedule, self._current_progress_remaining)

        records: list[Losses] = []
        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # n-step returns discount by gamma ** n (fewer steps where the episode ended).
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            with th.no_grad():
                # TD3's target policy smoothing: clipped noise on the target action. DDPG's clip is 0, so its
                # noise is 0, but it is drawn all the same to keep the torch random stream of stock DDPG.
                noise = replay_data.actions.clone().normal_(0, self.target_policy_noise)
                next_actions = losses.smoothed_target_action(
                    self.actor_target(replay_data.next_observations), noise, self.target_noise_clip
                )
                # The TD target, from the lowest of the target critics.
                next_q_values = losses.min_q(self.critic_target(replay_data.next_observations, next_actions))
                target_q_values = losses.td_target(replay_data.rewards, replay_data.dones, discounts, next_q_values)

            # ---- The critic loss: the paper's Huber loss of each critic's TD error (critic_loss="mse": SB3's) ----
            current_q_values = self.critic(replay_data.observations, replay_data.actions)
            critic_loss = sum(
                losses.critic_loss(current_q, target_q_values, self.critic_loss, self.huber_delta)
                for current_q in current_q_values
            )
            assert isinstance(critic_loss, th.Tensor)
            critic_loss_value = critic_loss.item()
            self._check_finite("critic loss", critic_loss_value)
            conservative = self._conservative_penalty(replay_data.observations, current_q_values)
            if conservative is not None:
                critic_loss = critic_loss + conservative
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay != 0:  # TD3's delayed actor update (DDPG: every update)
                records.append((critic_loss_value, None, None, None))
                continue
            if self._in_critic_warmup(self._n_updates):
                # The critic warm-up: the critic's target follows it; the actor, its target and its optimizer stay.
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                records.append((critic_loss_value, None, None, None))
                continue
            # Eq. (4): J(θ) = E[−Q₁(s, π_θ(s))]
            actions_pi = self.actor(replay_data.observations)
            actor_q = self.critic.q1_forward(replay_data.observations, actions_pi)
            actor_loss = losses.actor_loss(actor_q)
            actor_loss_value = actor_loss.item()
            self._check_finite("actor loss", actor_loss_value)
            # ---- The knowledge regularizer, Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², in the same gradient step ----
            penalty = self._kreg_penalty(replay_data.observations, actions_pi, kreg_coef)
            self.actor.optimizer.zero_grad()
            objective = losses.actor_objective(actor_loss, actor_q, self.normalize_q)
            losses.regularized(objective, penalty).backward()
            self.actor.optimizer.step()

            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            # Batch-norm running statistics are copied to the targets, not averaged.
            polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
            polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)
            if penalty is None:
                records.append((critic_loss_value, actor_loss_value, None, None))
            else:
                records.append((critic_loss_value, actor_loss_value, penalty.value, penalty.distance))

        self._record_train(kreg_coef, records)

    def _record_train(self, kreg_coef: float, losses: list[Losses]) -> None:
        """Log the means of the updates' losses (both steps log the same keys)."""
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", _mean([loss[0] for loss in losses]))
        actor_losses = [loss[1] for loss in losses if loss[1] is not None]
        if actor_losses:
            self.logger.record("train/actor_loss", _mean(actor_losses))
        kreg = [(loss[2], loss[3]) for loss in losses if loss[2] is not None and loss[3] is not None]
        self._record_kreg(kreg_coef, [k for k, _ in kreg], [d for _, d in kreg])
        self._record_conservative()

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        if (
            self._fast_step is None
            or self.num_timesteps < max(learning_starts, self.prior_steps)
            or not isinstance(self.observation_space, spaces.Box)
        ):
            return super()._sample_action(learning_starts, action_noise, n_envs)
        return self._fast_step.sample_action(action_noise)

    # What the population trainer (sb3_kreg.population) reads and resets of the fast step.

    @property
    def _kernels(self) -> MLPNetworks | None:
        return None if self._fast_step is None else self._fast_step.networks

    @property
    def _actor_stepper(self) -> FusedAdamStepper | None:
        return None if self._fast_step is None else self._fast_step.actor_stepper

    @_actor_stepper.setter
    def _actor_stepper(self, stepper: FusedAdamStepper) -> None:
        if self._fast_step is not None:
            self._fast_step.actor_stepper = stepper

    @property
    def _critic_stepper(self) -> FusedAdamStepper | None:
        return None if self._fast_step is None else self._fast_step.critic_stepper

    @_critic_stepper.setter
    def _critic_stepper(self, stepper: FusedAdamStepper) -> None:
        if self._fast_step is not None:
            self._fast_step.critic_stepper = stepper

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *self._kreg_excluded_save_params(), "_fast_step"]


def _mean(values: list[float]) -> float:
    """Mean of a few floats (``np.mean`` costs more than the rest of the logging of a step)."""
    return sum(values) / len(values)
