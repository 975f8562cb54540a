"""KRegSAC: SB3's SAC with the knowledge regularizer and the paper's Huber critic loss."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import SACPolicy

from sb3_kreg.common import losses
from sb3_kreg.common.action_prior import ActionPriorSource
from sb3_kreg.common.kreg_mixin import KRegMixin
from sb3_kreg.common.regularizer import KRegCoef, evaluate_kreg_coef
from sb3_kreg.fast.ops import clear_grads, flush_denormals, soft_update_

SelfKRegSAC = TypeVar("SelfKRegSAC", bound="KRegSAC")


class KRegSAC(KRegMixin, SAC):
    """
    Knowledge-regularized Soft Actor-Critic: the regularizer of :class:`~sb3_kreg.KRegDDPG` on Haarnoja et al.'s
    SAC (https://arxiv.org/abs/1801.01290, https://arxiv.org/abs/1812.05905).

    Gottwald et al., "Learning to Walk with Prior Knowledge" (AIM 2017), regularize DDPG; here the actor
    minimises SAC's ``E[α log π_θ(a|s) − min_j Q_j(s, a)] + λ · Σᵢ (θᵢ − θᵢᴷ)²``, the sum over *all* the
    actor's parameters: its hidden layers, the mean head and the log-std head (a prior's exploration scale
    is part of its knowledge, and a log-std left free is one that λ cannot hold near a good prior; the
    entropy term still moves it). With ``kreg_space="actions"`` the penalty is
    ``λ · E_s ‖tanh(μ_θ(s)) − πᴷ(s)‖²`` on SAC's deterministic (mean) action, which fits any prior,
    deterministic ones included, and leaves the spread of the policy to SAC's entropy term. Each critic
    minimises the Huber loss of its TD error (``0.5 ·`` SAC's squared error with ``critic_loss="mse"``, as in
    SB3). Everything else is SB3's :class:`~stable_baselines3.SAC`, whose arguments are all accepted unchanged.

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
    :param n_steps: n-step returns for the critic target (see SB3's SAC)
    :param ent_coef: entropy coefficient α: a float, or ``"auto"``/``"auto_0.1"`` to learn it
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps
    :param target_entropy: target entropy when learning α (``"auto"``: −dim(A))
    :param use_sde: use generalized State Dependent Exploration instead of action noise
    :param sde_sample_freq: sample a new noise matrix every n steps with gSDE (-1: only at rollout start)
    :param use_sde_at_warmup: use gSDE instead of uniform sampling during the warm up phase
    :param stats_window_size: window size for the rollout logging, in episodes
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param prior: the prior knowledge. With ``kreg_space="weights"``: θᴷ of a SAC actor of the same
        architecture: an SB3 SAC or KRegSAC ``.zip`` (only its weights are read), a ``.pth`` actor state dict,
        a loaded SAC model, its policy, its actor or an actor state dict (a DDPG/TD3 actor is refused: its
        layers differ). With ``kreg_space="actions"``: any policy with the same spaces (see
        :func:`~sb3_kreg.common.action_prior.load_action_prior`). ``None`` trains without a prior
    :param kreg_coef: λ: a float >= 0 or a schedule ``f(progress_remaining) -> float``. ``None`` (the default):
        0.1 when a prior is given, else 0
    :param critic_loss: ``"huber"`` (the paper's bounded-gradient loss) or ``"mse"`` (SB3's SAC)
    :param huber_delta: σ, the bound of the Huber loss: quadratic for ``|δ| <= σ``, linear outside
    :param init_from_prior: start the actor at θᴷ (a prior of the same architecture, in either ``kreg_space``)
    :param step: the training step: ``"exact"`` runs SB3's SAC update op for op (with ``kreg_coef=0`` and
        ``critic_loss="mse"`` training is then bitwise identical to stock SAC); ``"fast"`` (the default)
        computes the same update up to floating-point reassociation with fused Adam, one-pass Polyak updates,
        no critic weight gradients in the actor's backward pass, and the weight-space penalty's gradient added
        without autograd
    :param kreg_space: ``"weights"`` (``λ · Σ(θ − θᴷ)²``, the paper's) or ``"actions"``
        (``λ · E_s ‖π_θ(s) − πᴷ(s)‖²`` on replay states); see ``docs/priors.md``
    :param prior_steps: for the first N environment steps the prior acts instead of SB3's uniform random
        warm-up and of the learning actor, so that the replay buffer starts with the prior's behaviour: a
        weight-space prior samples its own squashed Gaussian (SAC's exploration) unless ``prior_noise`` or
        ``action_noise`` is given, which is then added to its deterministic action; an action-space prior's
        action gets that noise. 0 (the default): SB3's warm-up. See ``docs/finetuning.md``
    :param prior_noise: the std of the Gaussian noise on the prior's actions during ``prior_steps``, in the
        normalised action space [-1, 1] (``None``: the algorithm's ``action_noise``)
    :param critic_warmup_steps: the first M gradient steps update only the critic (and its target); the actor,
        its target and the actor's optimizer state stay exactly as they were
    :param actor_learning_rate: the actor's own learning rate, a float or a schedule (``None``: ``learning_rate``)
    :param conservative_coef: α of a conservative critic penalty (CQL-style): each critic's loss gains
        ``α · E_s[½ (Q(s, π(s)) + Q(s, a_U)) − Q(s, a)]`` (``a_U`` uniform actions, ``a`` the batch's), so that the
        critic learns low values off the data's actions instead of extrapolating; 0 (the default): none
    :param normalize_q: not available for SAC (its actor loss has an entropy term beside ``−Q``): ``True`` is
        refused; use KRegDDPG or KRegTD3
    :param residual: not available for SAC (its actor is a squashed Gaussian): ``True`` is refused; use
        KRegDDPG or KRegTD3
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    algo_name: ClassVar[str] = "kreg_sac"

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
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
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        prior: ActionPriorSource | None = None,
        kreg_coef: KRegCoef | None = None,
        critic_loss: str = "huber",
        huber_delta: float = 1.0,
        init_from_prior: bool = False,
        step: str = "fast",
        kreg_space: str = "weights",
        prior_steps: int = 0,
        prior_noise: float | None = None,
        critic_warmup_steps: int = 0,
        actor_learning_rate: float | Schedule | None = None,
        conservative_coef: float = 0.0,
        normalize_q: bool = False,
        residual: bool = False,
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
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=None if policy_kwargs is None else dict(policy_kwargs),
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if (
            isinstance(target_update_interval, bool)
            or not isinstance(target_update_interval, int)
            or target_update_interval < 1
        ):
            raise ValueError(f"target_update_interval must be an int >= 1, got {target_update_interval!r}")
        self._init_kreg(prior, kreg_coef, critic_loss, huber_delta, init_from_prior, step, "float32", kreg_space)
        self._init_keep_prior(
            prior,
            kreg_space,
            init_from_prior,
            prior_steps,
            prior_noise,
            critic_warmup_steps,
            actor_learning_rate,
            residual,
            conservative_coef,
            normalize_q,
        )
        if _init_setup_model:
            self._setup_model()

    #: SAC's actor is a squashed Gaussian: no residual on the prior's action, no normalised critic term.
    supports_deterministic_options: ClassVar[bool] = False

    def _setup_model(self) -> None:
        self._settle_step()
        super()._setup_model()
        self._setup_prior()
        self._choose_adam_kernels()

    def _actor_action(self, actor: th.nn.Module, obs: Any, stochastic: bool) -> th.Tensor:
        # SAC's actor samples its squashed Gaussian unless deterministic.
        return actor(obs, deterministic=not stochastic)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        kreg_coef = evaluate_kreg_coef(self.kreg_coef_schedule, self._current_progress_remaining)

        ent_coef_losses, ent_coefs, actor_losses, critic_losses = [], [], [], []
        kreg_losses, distances = [], []
        # The fast step flushes subnormal floats on CPU (Adam's decaying moments, see flush_denormals).
        with flush_denormals(self.step == "fast" and self.device.type == "cpu"):
            for gradient_step in range(gradient_steps):
                losses = self._update(gradient_step, batch_size, kreg_coef)
                ent_coef_value, ent_coef_loss_value, critic_loss_value, actor_loss_value, kreg_loss, distance = losses
                ent_coefs.append(ent_coef_value)
                if ent_coef_loss_value is not None:
                    ent_coef_losses.append(ent_coef_loss_value)
                critic_losses.append(critic_loss_value)
                if actor_loss_value is not None:  # None in the critic warm-up
                    actor_losses.append(actor_loss_value)
                if kreg_loss is not None and distance is not None:
                    kreg_losses.append(kreg_loss)
                    distances.append(distance)
        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        self._record_kreg(kreg_coef, kreg_losses, distances)
        self._record_conservative()

    def _update(
        self, gradient_step: int, batch_size: int, kreg_coef: float
    ) -> tuple[float, float | None, float, float | None, float | None, float | None]:
        """
        One gradient update: α, the critics, the actor (with the regularizer), the targets. With ``step="exact"``
        the ops are SB3's SAC's, in its order, so that λ = 0 with the MSE loss trains bitwise as stock SAC.

        :return: α, α's loss (None if α is fixed or in the critic warm-up), the critic loss, the actor loss (None in
            the critic warm-up), the regularizer's loss and
            the distance to the prior (both None without a prior)
        """
        replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        if self.use_sde:
            # log_std may have changed since the last noise draw
            self.actor.reset_noise()

        # a ~ π_θ(·|s), reparametrised; the mean is kept for the action-space regularizer.
        mean_actions, log_std, dist_kwargs = self.actor.get_action_dist_params(replay_data.observations)
        actions_pi, log_prob = self.actor.action_dist.log_prob_from_params(mean_actions, log_std, **dist_kwargs)
        log_prob = log_prob.reshape(-1, 1)

        # α: learned on log α, detached from the actor's graph (Haarnoja et al. 2018b, Sec. 5).
        ent_coef_loss = None
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            ent_coef = th.exp(self.log_ent_coef.detach())
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
        else:
            ent_coef = self.ent_coef_tensor
        ent_coef_value = ent_coef.item()
        ent_coef_loss_value = None
        # The critic warm-up updates only the critics and their targets: α and the actor stay.
        warmup = self._in_critic_warmup(self._n_updates + gradient_step + 1)
        if ent_coef_loss is not None and self.ent_coef_optimizer is not None and not warmup:
            ent_coef_loss_value = ent_coef_loss.item()
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()

        # The soft TD target: min over the target critics, minus α log π of the next action.
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
            next_q_values = self.critic_target(replay_data.next_observations, next_actions)
            target_q_values = losses.soft_td_target(
                replay_data.rewards, replay_data.dones, discounts, next_q_values, ent_coef, next_log_prob
            )

        exact = self.step == "exact"
        current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = losses.sac_critic_loss(current_q_values, target_q_values, self.critic_loss, self.huber_delta)
        critic_loss_value = critic_loss.item()
        self._check_finite("critic loss", critic_loss_value)
        conservative = self._conservative_penalty(replay_data.observations, current_q_values)
        if conservative is not None:
            critic_loss = critic_loss + conservative
        if exact:
            self.critic.optimizer.zero_grad()
        else:
            clear_grads(list(self.critic.parameters()))
        critic_loss.backward()
        self.critic.optimizer.step()

        if warmup:
            self._update_sac_targets(gradient_step, exact)
            return ent_coef_value, None, critic_loss_value, None, None, None

        # J(θ) = E[α log π_θ(a|s) − min_j Q_j(s, a)], a ~ π_θ(·|s)
        actor_loss = losses.sac_actor_loss(ent_coef, log_prob, self.critic(replay_data.observations, actions_pi))
        actor_loss_value = actor_loss.item()
        self._check_finite("actor loss", actor_loss_value)
        # The regularizer; an action-space prior acts on the deterministic action tanh(μ_θ(s)), the one SAC acts
        # with at test time. The fast step adds the weight-space penalty's gradient after the backward pass.
        penalty = self._kreg_penalty(replay_data.observations, th.tanh(mean_actions), kreg_coef, weights=exact)
        loss = losses.regularized(actor_loss, penalty)

        if exact:
            self.actor.optimizer.zero_grad()
            loss.backward()
        else:
            actor_params = list(self.actor.parameters())
            clear_grads(actor_params)
            # Gradients for the actor's parameters only (stock SAC also computes the critics', then drops them).
            loss.backward(inputs=actor_params)
            if self.kreg is not None:
                # Eq. (5)'s penalty gradient 2λ(θ − θᴷ), added to the actor's without an autograd graph.
                penalty = losses.add_weight_penalty_grad_(self.kreg, actor_params, kreg_coef)
                self._check_finite("kreg loss", penalty.value)
        self.actor.optimizer.step()
        self._update_sac_targets(gradient_step, exact)
        kreg_loss_value, distance_value = (None, None) if penalty is None else (penalty.value, penalty.distance)
        return ent_coef_value, ent_coef_loss_value, critic_loss_value, actor_loss_value, kreg_loss_value, distance_value

    def _update_sac_targets(self, gradient_step: int, exact: bool) -> None:
        """The critics' Polyak update, every ``target_update_interval`` gradient steps."""
        if gradient_step % self.target_update_interval == 0:
            if exact:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            else:
                soft_update_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.tau)
            # Batch-norm running statistics: copied to the targets, not averaged.
            polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

    def learn(
        self: SelfKRegSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "KRegSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfKRegSAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *self._kreg_excluded_save_params()]
