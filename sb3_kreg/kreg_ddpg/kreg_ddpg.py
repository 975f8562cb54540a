from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.td3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, TD3Policy
from torch.nn import functional as F

from sb3_kreg.common.prior import PriorSource, check_prior_fits, load_prior
from sb3_kreg.common.regularizer import (
    KnowledgeRegularizer,
    KRegCoef,
    evaluate_kreg_coef,
    huber_loss,
    make_kreg_coef_schedule,
)

SelfKRegDDPG = TypeVar("SelfKRegDDPG", bound="KRegDDPG")

CRITIC_LOSSES = ("huber", "mse")


class KRegDDPG(DDPG):
    """
    Knowledge-regularized DDPG.

    Gottwald, Meyer, Shen and Diepold, "Learning to Walk with Prior Knowledge" (AIM 2017).
    The actor minimises ``−Q(s, π_θ(s)) + λ · Σᵢ (θᵢ − θᵢᴷ)²``, which pulls its weights θ toward the
    weights θᴷ of an existing policy (the prior); the critic minimises the Huber loss of the TD error.
    Everything else is SB3's :class:`~stable_baselines3.DDPG`, whose arguments are all accepted unchanged.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, ...)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for the Adam optimizers, constant or a schedule
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple ``(5, "step")``/``(2, "episode")``
    :param gradient_steps: How many gradient steps to do after each rollout (-1: as many as env steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: Replay buffer class to use. If ``None``, it is selected automatically.
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffer
    :param n_steps: n-step returns for the critic target (see SB3's DDPG)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param prior: the prior knowledge θᴷ: a path to an SB3 ``.zip`` saved by DDPG, TD3 or KRegDDPG
        (only its weights are read; nothing in it is unpickled), a ``.pth`` actor state dict, the name of
        a shipped prior, a loaded SB3 model, a ``TD3Policy``, its actor, or an actor state dict.
        It must have the same spaces and actor architecture. ``None`` trains without a prior
        (then ``kreg_coef`` must be 0).
    :param kreg_coef: λ, the strength of the knowledge regularizer: a float >= 0 or a schedule
        ``f(progress_remaining) -> float`` like SB3's learning-rate schedules. The paper's best value is 0.1.
    :param critic_loss: ``"huber"`` (the paper's bounded-gradient loss) or ``"mse"`` (SB3's DDPG)
    :param huber_delta: σ, the bound of the Huber loss: quadratic for ``|δ| <= σ``, linear outside
    :param init_from_prior: start the actor and target actor at θᴷ (naive fine-tuning); the paper
        starts from random weights, which is the default
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        prior: PriorSource | None = None,
        kreg_coef: KRegCoef = 0.1,
        critic_loss: str = "huber",
        huber_delta: float = 1.0,
        init_from_prior: bool = False,
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if critic_loss not in CRITIC_LOSSES:
            raise ValueError(f"critic_loss must be one of {CRITIC_LOSSES}, got {critic_loss!r}")
        if isinstance(huber_delta, bool) or not isinstance(huber_delta, (int, float)) or not huber_delta > 0:
            raise ValueError(f"huber_delta must be a float > 0, got {huber_delta!r}")
        if not isinstance(init_from_prior, bool):
            raise TypeError(f"init_from_prior must be a bool, got {init_from_prior!r}")
        if init_from_prior and prior is None:
            raise ValueError("init_from_prior=True needs a prior")
        self.kreg_coef = kreg_coef
        self.kreg_coef_schedule = make_kreg_coef_schedule(kreg_coef)
        self.critic_loss = critic_loss
        self.huber_delta = float(huber_delta)
        self.init_from_prior = init_from_prior
        # The prior as given (a path, a model, ...): used once in _setup_model, never saved.
        self._prior_source = load_prior(prior) if prior is not None else None
        # Plain provenance saved with the model: file name and hash of θᴷ (None: no prior).
        self.prior_info: dict[str, str] | None = self._prior_source.info if self._prior_source is not None else None
        self.kreg: KnowledgeRegularizer | None = None

        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        if self._prior_source is not None:
            theta_k = check_prior_fits(self._prior_source, self.actor, self.observation_space, self.action_space)
            self.kreg = KnowledgeRegularizer(theta_k, list(theta_k)).to(self.device)
            self._prior_source = None
            if self.init_from_prior:
                with th.no_grad():
                    for name, param in self.actor.named_parameters():
                        param.copy_(theta_k[name])
                self.actor_target.load_state_dict(self.actor.state_dict())
        elif self.prior_info is not None:
            # Loading a saved model: θᴷ is copied in from its state dict right after this.
            self.kreg = KnowledgeRegularizer.like(self.actor).to(self.device)
        if self.kreg is None and evaluate_kreg_coef(self.kreg_coef_schedule, 1.0) > 0:
            raise ValueError(
                f"kreg_coef={self.kreg_coef!r} needs a prior: pass prior=... or kreg_coef=0 to train without one"
            )
        self._actor_params = list(self.actor.parameters())

    def _critic_loss(self, current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
        if self.critic_loss == "mse":
            return F.mse_loss(current_q, target_q)
        return huber_loss(current_q - target_q, self.huber_delta)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        kreg_coef = evaluate_kreg_coef(self.kreg_coef_schedule, self._current_progress_remaining)

        actor_losses, kreg_losses, distances, critic_losses = [], [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            with th.no_grad():
                # DDPG has no target policy smoothing (target_noise_clip=0, so the noise is 0). The draw
                # is kept so the torch random stream, and thus training, matches stock DDPG exactly.
                noise = replay_data.actions.clone().normal_(0, self.target_policy_noise)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (self.actor_target(replay_data.next_observations) + noise).clamp(-1, 1)
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

            current_q_values = self.critic(replay_data.observations, replay_data.actions)
            critic_loss = th.stack([self._critic_loss(q, target_q_values) for q in current_q_values]).sum()
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay == 0:
                # Eq. (4): J(θ) = E[−Q(s, π_θ(s))]
                actor_loss = -self.critic.q1_forward(
                    replay_data.observations, self.actor(replay_data.observations)
                ).mean()
                actor_losses.append(actor_loss.item())
                loss = actor_loss
                if self.kreg is not None:
                    if kreg_coef > 0:
                        # Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², in the same gradient step
                        kreg_loss, distance = self.kreg(self._actor_params, kreg_coef)
                        loss = actor_loss + kreg_loss
                    else:
                        with th.no_grad():
                            kreg_loss, distance = self.kreg(self._actor_params, 0.0)
                    kreg_losses.append(kreg_loss.item())
                    distances.append(distance.item())

                self.actor.optimizer.zero_grad()
                loss.backward()
                self.actor.optimizer.step()

                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/kreg_coef", kreg_coef)
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        if kreg_losses:
            self.logger.record("train/kreg_loss", np.mean(kreg_losses))
            self.logger.record("train/prior_distance", np.mean(distances))

    def learn(
        self: SelfKRegDDPG,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "KRegDDPG",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfKRegDDPG:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_prior_source", "_actor_params"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, torch_variables = super()._get_torch_save_params()
        if self.kreg is not None:
            state_dicts = [*state_dicts, "kreg"]
        return state_dicts, torch_variables
