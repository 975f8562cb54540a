"""KRegTD3: SB3's TD3 with the knowledge regularizer and the paper's Huber critic loss."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.td3.policies import TD3Policy

from sb3_kreg.common.action_prior import ActionPriorSource
from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.common.regularizer import KRegCoef

SelfKRegTD3 = TypeVar("SelfKRegTD3", bound="KRegTD3")


class KRegTD3(KRegBase):
    """
    Knowledge-regularized TD3: the regularizer of :class:`~sb3_kreg.KRegDDPG` on Fujimoto et al.'s TD3.

    The paper regularizes DDPG; TD3 adds twin critics (the TD target uses the lower of the two target
    critics' estimates), delayed actor updates and target policy smoothing, against DDPG's overestimation
    of Q.
    The actor minimises ``−Q₁(s, π_θ(s)) + λ · Σᵢ (θᵢ − θᵢᴷ)²`` at each (delayed) actor update, and each critic
    the Huber loss of its TD error. Everything else is SB3's :class:`~stable_baselines3.TD3`, whose
    arguments are all accepted unchanged.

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
    :param n_steps: n-step returns for the critic target (see SB3's TD3)
    :param policy_delay: update the actor and the target networks once every ``policy_delay`` critic updates
    :param target_policy_noise: standard deviation of the Gaussian noise added to the target policy's action
        (target policy smoothing)
    :param target_noise_clip: bound on the absolute value of that noise
    :param stats_window_size: window size for the rollout logging, in episodes
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param prior: the prior knowledge θᴷ: a path to an SB3 ``.zip`` saved by DDPG, TD3, KRegDDPG or KRegTD3
        (only its weights are read; nothing in it is unpickled), a ``.pth`` actor state dict, the name of
        a shipped prior, a loaded SB3 model, a ``TD3Policy``, its actor, or an actor state dict.
        It must have the same spaces and actor architecture. ``None`` trains without a prior
        (then ``kreg_coef`` must be 0 or left out).
    :param kreg_coef: λ, the strength of the knowledge regularizer: a float >= 0 or a schedule
        ``f(progress_remaining) -> float`` like SB3's learning-rate schedules. ``None`` (the default): the
        paper's best value, 0.1, when a prior is given, else 0 (so that the model is a drop-in for SB3's).
    :param critic_loss: ``"huber"`` (the paper's bounded-gradient loss) or ``"mse"`` (SB3's TD3)
    :param huber_delta: σ, the bound of the Huber loss: quadratic for ``|δ| <= σ``, linear outside
    :param init_from_prior: start the actor and target actor at θᴷ (naive fine-tuning); the paper
        starts from random weights, which is the default
    :param step: the training step: ``"fast"`` (the default) computes the update of ``"exact"`` up to
        floating-point reassociation with less work (fused Adam, a one-pass Polyak update, no critic weight
        gradients in the actor update, no zero target-noise draw, no per-step mode switch, lean replay
        sampling and action selection, and, for SB3's plain MLP actor and critic, forward and backward passes
        written out without autograd); ``"exact"`` runs SB3's own training step and action selection, op for
        op: with ``kreg_coef=0`` and ``critic_loss="mse"`` training is then bitwise identical to stock
        TD3. See ``docs/performance.md``
    :param precision: ``"float32"`` or ``"bf16"``: run the networks' matrix work in bfloat16 (CPU or CUDA;
        weights, gradients, Adam and the losses stay float32), about 3× cheaper on CPUs with AMX. Opt-in:
        see ``docs/performance.md`` for its effect on learning. Not available with ``step="exact"``
    :param kreg_space: where the regularizer acts: ``"weights"`` (the paper's ``λ · Σ(θ − θᴷ)²``; the prior
        must have the actor's architecture) or ``"actions"`` (``λ · E_s ‖π_θ(s) − πᴷ(s)‖²`` over the replay
        batch, in the normalised action space; the prior may be any policy with the same spaces: a prior file
        of any layer sizes, an SB3 model or policy of any algorithm, or a callable ``obs_batch -> action_batch``
        in the env's units). See ``docs/priors.md``
    :param prior_steps: for the first N environment steps the prior acts (with ``prior_noise``, else the
        exploration noise) instead of SB3's uniform random warm-up and of the learning actor, so that the replay
        buffer starts with the prior's behaviour; 0 (the default): SB3's warm-up. See ``docs/finetuning.md``
    :param prior_noise: the std of the Gaussian noise on the prior's actions during ``prior_steps``, in the
        normalised action space [-1, 1] (``None``: the algorithm's ``action_noise``)
    :param critic_warmup_steps: the first M gradient steps update only the critic (and its target); the actor,
        its target and the actor's optimizer state stay exactly as they were
    :param actor_learning_rate: the actor's own learning rate, a float or a schedule (``None``: ``learning_rate``)
    :param conservative_coef: α of a conservative critic penalty (CQL-style): each critic's loss gains
        ``α · E_s[½ (Q(s, π(s)) + Q(s, a_U)) − Q(s, a)]`` (``a_U`` uniform actions, ``a`` the batch's), so that the
        critic learns low values off the data's actions instead of extrapolating; 0 (the default): none
    :param normalize_q: divide the actor's critic term by the replay batch's mean ``|Q₁|`` (not differentiated), as
        TD3+BC does, so that λ keeps its weight against it however large the values grow (the logged actor loss
        stays ``−E[Q₁]``). A fresh critic's values are near 0, which makes its term's gradient large: pair it with
        ``critic_warmup_steps``
    :param residual: make the actor the prior's action plus a learned residual that starts at exactly zero,
        ``clip(πᴷ(s) + tanh(f_θ(s)), -1, 1)`` in the normalised action space (``f_θ``: the actor's network, its
        last layer zeroed); λ then pulls the residual toward zero. Needs ``kreg_space="actions"``
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    algo_name: ClassVar[str] = "kreg_td3"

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
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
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
        precision: str = "float32",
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
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            # A copy: SB3 writes its own keys (DDPG's n_critics) into the dict it is given, and the
            # caller's dict may be passed to another model next.
            policy_kwargs=None if policy_kwargs is None else dict(policy_kwargs),
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if isinstance(policy_delay, bool) or not isinstance(policy_delay, int) or policy_delay < 1:
            raise ValueError(f"policy_delay must be an int >= 1, got {policy_delay!r}")
        for name, value in (("target_policy_noise", target_policy_noise), ("target_noise_clip", target_noise_clip)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{name} must be a float >= 0, got {value!r}")
        self._init_kreg(prior, kreg_coef, critic_loss, huber_delta, init_from_prior, step, precision, kreg_space)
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

    def learn(
        self: SelfKRegTD3,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "KRegTD3",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfKRegTD3:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
