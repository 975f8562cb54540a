"""Fine-tuning that keeps what the prior knows: the options every KReg algorithm shares.

A prior that already does the task is easily thrown away once learning starts: the fresh critic's action
gradient points away from the prior's actions (it has seen only actions near them), and the first actor steps
follow it. :class:`KeepPriorMixin` gives each algorithm the remedies, all off by default:

- ``prior_steps``: the prior acts for the first N environment steps (with exploration noise), in place of SB3's
  uniform random warm-up and of the learning actor, so that the replay buffer holds the prior's behaviour;
- ``prior_noise``: the exploration noise of those steps (a Gaussian std in the normalised action space), e.g.
  wider than the algorithm's, so that the critic sees actions away from the prior's;
- ``critic_warmup_steps``: the first M gradient steps update only the critic and its target; the actor, its
  target and the actor's optimizer state stay exactly as they were;
- ``actor_learning_rate``: the actor's own step size (a float or a schedule; default: ``learning_rate``);
- ``conservative_coef``: α of a conservative critic penalty (CQL-style): each critic's loss gains
  ``α · E_s[½ (Q(s, π(s)) + Q(s, a_U)) − Q(s, a)]`` (``a_U`` uniform in the action bounds, ``a`` the replay
  batch's action), so that the critic learns low values off the data's actions instead of extrapolating;
- ``normalize_q`` (the TD3 family): the actor's critic term is divided by the batch's mean ``|Q₁|``, as TD3+BC
  does, so that λ keeps its weight against it however large the values grow;
- ``residual`` (the TD3 family): the actor is the prior's action plus a learned residual that starts at exactly
  zero, ``π(s) = clip(πᴷ(s) + tanh(f_θ(s)), -1, 1)`` in the normalised action space, where ``f_θ`` is SB3's actor
  network before its tanh with its last layer zeroed; λ then pulls the residual toward zero (it needs
  ``kreg_space="actions"``: ``λ · E_s ‖π(s) − πᴷ(s)‖²`` is ``λ · E_s ‖residual‖²`` inside the bounds).

See ``docs/finetuning.md``.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import FloatSchedule
from torch import nn

#: The keys of the options, as constructor arguments, YAML keys and ``--set`` keys.
KEEP_PRIOR_KEYS = (
    "prior_steps",
    "prior_noise",
    "critic_warmup_steps",
    "actor_learning_rate",
    "conservative_coef",
    "normalize_q",
    "residual",
)


def _count(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return value


class ResidualActorHook:
    """A forward hook that makes an actor's output a residual on the prior's action: ``clip(πᴷ(s) + out, ±1)``.

    It holds its model weakly (the hook lives in the model's actor) and reads ``model.action_prior`` at each
    call, so that a prior restored after the networks were built (on load) is the one used.

    :param model: the model whose action prior is the base policy
    """

    def __init__(self, model: KeepPriorMixin) -> None:
        self._model = weakref.ref(model)

    def __call__(self, module: nn.Module, args: tuple[Any, ...], output: th.Tensor) -> th.Tensor:
        model = self._model()
        prior = None if model is None else getattr(model, "action_prior", None)
        if prior is None:
            raise RuntimeError("a residual actor needs its model's action prior, which is not set")
        return (prior(args[0]).to(output.dtype) + output).clamp(-1.0, 1.0)


def zero_last_linear_(module: nn.Module) -> None:
    """Zero the weights and bias of the last ``nn.Linear`` of ``module`` (a residual then starts at 0)."""
    linears = [layer for layer in module.modules() if isinstance(layer, nn.Linear)]
    if not linears:
        raise ValueError(f"residual=True needs an actor with a linear output layer, got {type(module).__name__}")
    with th.no_grad():
        linears[-1].weight.zero_()
        if linears[-1].bias is not None:
            linears[-1].bias.zero_()


class KeepPriorMixin(OffPolicyAlgorithm):
    """
    The keep-the-prior options (see the module's docstring), for a KReg algorithm placed before its SB3 parent.

    A subclass's ``__init__`` calls :meth:`_init_keep_prior` after ``_init_kreg``; its ``_setup_model`` calls
    :meth:`_setup_keep_prior` once the prior is set up; its ``train()`` skips the actor's update while
    :meth:`_in_critic_warmup` says so.
    """

    actor: Any
    actor_target: Any
    critic: Any
    #: Whether the algorithm can make its actor a residual on the prior and normalise its critic term (its actor
    #: is deterministic and its actor loss ``−E[Q₁]``).
    supports_deterministic_options: ClassVar[bool] = True
    prior_steps: int = 0
    prior_noise: float | None = None
    critic_warmup_steps: int = 0
    actor_learning_rate: float | Callable[[float], float] | None = None
    conservative_coef: float = 0.0
    normalize_q: bool = False
    residual: bool = False

    def _init_keep_prior(
        self,
        prior: object,
        kreg_space: str,
        init_from_prior: bool,
        prior_steps: int,
        prior_noise: float | None,
        critic_warmup_steps: int,
        actor_learning_rate: float | Callable[[float], float] | None,
        residual: bool,
        conservative_coef: float = 0.0,
        normalize_q: bool = False,
    ) -> None:
        """Validate and set the options (see the subclasses' ``:param:`` entries)."""
        self.prior_steps = _count("prior_steps", prior_steps)
        self.critic_warmup_steps = _count("critic_warmup_steps", critic_warmup_steps)
        if prior_steps > 0 and prior is None:
            raise ValueError(f"prior_steps={prior_steps} lets the prior act, which needs a prior: pass prior=...")
        if prior_noise is not None:
            if isinstance(prior_noise, bool) or not isinstance(prior_noise, (int, float)):
                raise ValueError(f"prior_noise must be a float >= 0 or None, got {prior_noise!r}")
            if not (math.isfinite(prior_noise) and prior_noise >= 0):
                raise ValueError(f"prior_noise must be a finite float >= 0, got {prior_noise!r}")
            if self.prior_steps == 0:
                raise ValueError(
                    f"prior_noise={prior_noise!r} is the noise of the prior's steps: set prior_steps > 0 as well"
                )
            prior_noise = float(prior_noise)
        self.prior_noise = prior_noise
        if actor_learning_rate is not None and not callable(actor_learning_rate):
            if isinstance(actor_learning_rate, bool) or not isinstance(actor_learning_rate, (int, float)):
                raise ValueError(
                    f"actor_learning_rate must be a float > 0, a schedule or None, got {actor_learning_rate!r}"
                )
            if not (math.isfinite(actor_learning_rate) and actor_learning_rate > 0):
                raise ValueError(f"actor_learning_rate must be a finite float > 0, got {actor_learning_rate!r}")
            actor_learning_rate = float(actor_learning_rate)
        self.actor_learning_rate = actor_learning_rate
        if (
            isinstance(conservative_coef, bool)
            or not isinstance(conservative_coef, (int, float))
            or not (math.isfinite(conservative_coef) and conservative_coef >= 0)
        ):
            raise ValueError(f"conservative_coef must be a finite float >= 0, got {conservative_coef!r}")
        self.conservative_coef = float(conservative_coef)
        if not isinstance(normalize_q, bool):
            raise TypeError(f"normalize_q must be a bool, got {normalize_q!r}")
        if normalize_q and not self.supports_deterministic_options:
            raise ValueError(
                f"normalize_q=True is not available for {type(self).__name__}: its actor loss has an entropy term "
                "beside −Q; use KRegDDPG or KRegTD3"
            )
        self.normalize_q = normalize_q
        if not isinstance(residual, bool):
            raise TypeError(f"residual must be a bool, got {residual!r}")
        if residual:
            if not self.supports_deterministic_options:
                raise ValueError(
                    f"residual=True is not available for {type(self).__name__}: its actor is a squashed Gaussian; "
                    "use KRegDDPG or KRegTD3"
                )
            if prior is None:
                raise ValueError("residual=True adds a residual to the prior's action, which needs a prior")
            if kreg_space != "actions":
                raise ValueError(
                    f"residual=True pulls the residual toward zero in action space, which needs "
                    f"kreg_space='actions', got kreg_space={kreg_space!r}"
                )
            if init_from_prior:
                raise ValueError("residual=True starts at the prior's action already: drop init_from_prior=True")
        self.residual = residual

    def _check_keep_prior_options(self) -> None:
        """Check the options as they are now (set by ``load``'s keyword arguments, which SB3 sets unchecked), as
        :meth:`_init_keep_prior` checks them; the actor's learning rate is then set up again.

        :raises ValueError, TypeError: as the constructor would.
        """
        has_prior = getattr(self, "kreg", None) is not None or getattr(self, "action_prior", None) is not None
        self._init_keep_prior(
            True if has_prior else None,
            getattr(self, "kreg_space", "weights"),
            bool(getattr(self, "init_from_prior", False)) and not self.residual,
            self.prior_steps,
            self.prior_noise,
            self.critic_warmup_steps,
            self.actor_learning_rate,
            self.residual,
            self.conservative_coef,
            self.normalize_q,
        )
        self.actor_lr_schedule = None if self.actor_learning_rate is None else FloatSchedule(self.actor_learning_rate)

    def _setup_keep_prior(self) -> None:
        """Once the networks and the prior exist: the actor's learning rate and the residual's hooks."""
        self.actor_lr_schedule = None if self.actor_learning_rate is None else FloatSchedule(self.actor_learning_rate)
        if self.actor_lr_schedule is not None:
            for group in self.actor.optimizer.param_groups:
                group["lr"] = float(self.actor_lr_schedule(1.0))
        #: A frozen copy of the actor at θᴷ that acts during ``prior_steps`` (weight-space priors; built lazily).
        self._prior_policy: nn.Module | None = None
        if self.residual:
            zero_last_linear_(self.actor)
            self.actor_target.load_state_dict(self.actor.state_dict())
            self._add_residual_hooks()

    def _add_residual_hooks(self) -> None:
        """Make the actor and its target (if any) residuals on ``action_prior`` (see :class:`ResidualActorHook`)."""
        for actor in (self.actor, getattr(self, "actor_target", None)):
            if actor is not None:
                actor.register_forward_hook(ResidualActorHook(self))

    def _conservative_penalty(self, observations: Any, data_q_values: tuple[th.Tensor, ...]) -> th.Tensor | None:
        """The conservative critic penalty of a replay batch (``conservative_coef``; None when it is 0).

        :param observations: the batch's observations
        :param data_q_values: each critic's ``Q(s, a)`` of the batch's actions, differentiable
        :return: ``α · Σ_critics E_s[½ (Q(s, π(s)) + Q(s, a_U)) − Q(s, a)]``, to add to the critics' loss
        """
        if self.conservative_coef == 0.0:
            return None
        with th.no_grad():
            policy_actions = self._actor_action(self.actor, observations, stochastic=True).float()
            uniform_actions = th.empty_like(policy_actions).uniform_(-1.0, 1.0)
        policy_q = self.critic(observations, policy_actions)
        uniform_q = self.critic(observations, uniform_actions)
        gaps = [
            (0.5 * (q_pi.float() + q_u.float()) - q_data.float()).mean()
            for q_pi, q_u, q_data in zip(policy_q, uniform_q, data_q_values, strict=True)
        ]
        penalty = self.conservative_coef * th.stack(gaps).sum()
        self.__dict__.setdefault("_conservative_losses", []).append(penalty.item())
        return penalty

    def _record_conservative(self) -> None:
        """Log ``train/conservative_loss``: the mean penalty over the gradient steps of this ``train()`` call, as SB3
        logs its losses (then forget them); nothing without the penalty."""
        values = self.__dict__.pop("_conservative_losses", None)
        if values:
            self.logger.record("train/conservative_loss", float(np.mean(values)))

    def _in_critic_warmup(self, update: int) -> bool:
        """Whether gradient step ``update`` (counted from 1 over the whole run) updates only the critic."""
        return update <= self.critic_warmup_steps

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """SB3's learning-rate update, with the actor's optimizer at ``actor_learning_rate`` when that is set. Every
        ``train()`` starts with it, so it also forgets the conservative penalties of a ``train()`` call that an
        error ended before they were logged."""
        self.__dict__.pop("_conservative_losses", None)
        schedule = getattr(self, "actor_lr_schedule", None)
        if schedule is None:
            super()._update_learning_rate(optimizers)
            return
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        others = [optimizer for optimizer in optimizers if optimizer is not self.actor.optimizer]
        if others:
            super()._update_learning_rate(others)
        if len(others) < len(optimizers):
            learning_rate = float(schedule(self._current_progress_remaining))
            for group in self.actor.optimizer.param_groups:
                group["lr"] = learning_rate
            self.logger.record("train/actor_learning_rate", learning_rate)

    # --- the prior's steps --------------------------------------------------------------------------------

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < self.prior_steps:
            return self._prior_step_action(action_noise, n_envs)
        return super()._sample_action(learning_starts, action_noise, n_envs)

    def _prior_step_action(self, action_noise: ActionNoise | None, n_envs: int) -> tuple[np.ndarray, np.ndarray]:
        """The action of a prior step, for the env and for the buffer (in [-1, 1]), as ``_sample_action``'s.

        The prior's deterministic action plus ``prior_noise`` (Gaussian) or else the algorithm's
        ``action_noise``; SAC with a weight-space prior and neither noise samples the prior's own policy.
        """
        assert isinstance(self.action_space, spaces.Box) and self._last_obs is not None
        obs, _ = self.policy.obs_to_tensor(self._last_obs)
        stochastic = self.prior_noise is None and action_noise is None
        with th.no_grad():
            scaled = self._prior_scaled_action(obs, stochastic).float().cpu().numpy()
        scaled = scaled.reshape((n_envs, *self.action_space.shape))
        if self.prior_noise is not None:
            scaled = scaled + np.random.normal(0.0, self.prior_noise, size=scaled.shape)
        elif action_noise is not None:
            scaled = scaled + action_noise()
        scaled = np.clip(scaled, -1.0, 1.0).astype(np.float32)
        return self.policy.unscale_action(scaled), scaled

    def _prior_scaled_action(self, obs: Any, stochastic: bool = False) -> th.Tensor:
        """πᴷ(s) in [-1, 1]: the action prior's, or that of a frozen copy of the actor at θᴷ."""
        action_prior = getattr(self, "action_prior", None)
        if action_prior is not None:
            return action_prior(obs)
        if self._prior_policy is None:
            self._prior_policy = self._make_prior_policy()
        return self._actor_action(self._prior_policy, obs, stochastic)

    def _actor_action(self, actor: nn.Module, obs: Any, stochastic: bool) -> th.Tensor:
        """An actor's action for ``obs`` (the TD3 family's actor is deterministic; SAC overrides this)."""
        return actor(obs)

    def _make_prior_policy(self) -> nn.Module:
        """A frozen copy of the actor with θᴷ as its weights."""
        kreg = getattr(self, "kreg", None)
        if kreg is None:
            raise ValueError("prior_steps needs a prior, and this model has none")
        actor = self.policy.make_actor()  # type: ignore[operator]  # TD3Policy and SACPolicy build one
        actor.load_state_dict(self.actor.state_dict())
        with th.no_grad():
            named = dict(actor.named_parameters())
            for name, value in kreg.prior_state_dict().items():
                named[name].copy_(value)
        actor.requires_grad_(False)
        actor.set_training_mode(False)
        return actor

    def _keep_prior_excluded_save_params(self) -> list[str]:
        # Rebuilt in _setup_model: the actor's schedule from actor_learning_rate, the prior copy from θᴷ.
        return ["actor_lr_schedule", "_prior_policy", "_conservative_losses"]
