"""The prior policy πᴷ of the action-space regularizer (``kreg_space="actions"``).

In the action space the prior need not share the actor's architecture, nor even be a network:

- :class:`PriorActor`: an MLP actor rebuilt from weights alone (SB3's TD3-family actor, ``mu.*``, or its
  SAC actor, ``latent_pi.*``/``mu``/``log_std``), for any layer sizes. Saved with the model as weights.
- :class:`ActionPrior`: πᴷ as the regularizer calls it, ``obs_batch -> normalised action batch``, checked at
  every call (shape, type, finite values), from a :class:`PriorActor`, an SB3 model or policy of any
  algorithm with the same spaces, or a plain callable ``obs_batch -> action_batch`` in the env's units.
- :func:`load_action_prior`: any of those, a prior file read as :func:`~sb3_kreg.load_prior` reads it
  (weights only, nothing unpickled), or a controller named as a config names one (``"bipedal-heuristic"``).
- :class:`PerState`: a controller of one observation (``BipedalHeuristic``) as a callable of a batch.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_obs_shape, is_image_space
from torch import nn

from sb3_kreg.common.prior import Prior, actor_state_from_policy_state, load_prior
from sb3_kreg.common.prior_space import SpaceSummary
from sb3_kreg.common.regularizer import tensor_hash
from sb3_kreg.registry import controller_name, make_controller

__all__ = ["ACTIVATIONS", "ActionPrior", "ActionPriorSource", "PerState", "PriorActor", "load_action_prior"]

#: Everything accepted as ``prior=`` with ``kreg_space="actions"``.
ActionPriorSource = str | os.PathLike | BaseAlgorithm | nn.Module | Mapping[str, th.Tensor] | Prior | Callable[..., Any]

#: The activations a :class:`PriorActor` can be rebuilt with, by class name.
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "ReLU": nn.ReLU,
    "Tanh": nn.Tanh,
    "ELU": nn.ELU,
    "GELU": nn.GELU,
    "SiLU": nn.SiLU,
    "LeakyReLU": nn.LeakyReLU,
}


class PriorActor(nn.Module):
    """
    An SB3 MLP actor rebuilt from its weights, computing its deterministic action in [-1, 1].

    ``kind="deterministic"``: DDPG/TD3's ``mu = [Linear, act, ..., Linear, Tanh]``; ``kind="gaussian"``: SAC's
    ``tanh(mu(latent_pi(x)))`` (its mean action; ``log_std`` is kept so that the weights load as saved).
    Parameter names are SB3's, so an SB3 actor's state dict loads into it unchanged.

    :param kind: ``"deterministic"`` or ``"gaussian"``
    :param sizes: the layer widths from the flattened observation to the action, e.g. ``[24, 64, 64, 4]``
    :param activation: the hidden activation's class name (a key of :data:`ACTIVATIONS`)
    """

    def __init__(self, kind: str, sizes: list[int], activation: str = "ReLU") -> None:
        super().__init__()
        if kind not in ("deterministic", "gaussian"):
            raise ValueError(f"kind must be 'deterministic' or 'gaussian', got {kind!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        if len(sizes) < 2 or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in sizes):
            raise ValueError(f"sizes must list at least 2 positive ints, got {sizes!r}")
        self.kind, self.sizes, self.activation = kind, list(sizes), activation
        act = ACTIVATIONS[activation]
        hidden: list[nn.Module] = []
        for n_in, n_out in itertools.pairwise(sizes[:-1]):
            hidden += [nn.Linear(n_in, n_out), act()]
        self.mu: nn.Module
        if kind == "deterministic":
            self.mu = nn.Sequential(*hidden, nn.Linear(sizes[-2], sizes[-1]), nn.Tanh())
        else:
            self.latent_pi = nn.Sequential(*hidden)
            self.mu = nn.Linear(sizes[-2], sizes[-1])
            self.log_std = nn.Linear(sizes[-2], sizes[-1])
        self.requires_grad_(False)

    @property
    def spec(self) -> dict[str, Any]:
        """What rebuilds this network: ``PriorActor(**spec)``."""
        return {"kind": self.kind, "sizes": list(self.sizes), "activation": self.activation}

    def forward(self, features: th.Tensor) -> th.Tensor:
        if self.kind == "deterministic":
            return self.mu(features)
        return th.tanh(self.mu(self.latent_pi(features)))

    @classmethod
    def from_state(cls, state: Mapping[str, th.Tensor], activation: str = "ReLU", where: str = "prior") -> PriorActor:
        """
        Rebuild an actor from its state dict (the layer sizes are read from the weights' shapes).

        :param state: an SB3 TD3-family or SAC actor's state dict
        :param activation: the hidden activation (a file records none: SB3's default, ReLU)
        :param where: what to name in errors
        :raises ValueError: if the state dict is neither layout, or its layers do not chain
        """
        if any(key.startswith("latent_pi.") for key in state):
            kind, prefix = "gaussian", "latent_pi."
        elif any(key.startswith("mu.") for key in state):
            kind, prefix = "deterministic", "mu."
        else:
            raise ValueError(
                f"{where}: not an SB3 MLP actor (expected weights 'mu.0.weight', ... of DDPG/TD3 or "
                f"'latent_pi.0.weight', 'mu.weight', ... of SAC), got keys {sorted(state)[:6]}"
            )
        layer_ids = sorted({int(key.split(".")[1]) for key in state if key.startswith(prefix) and key.count(".") == 2})
        weights = [state[f"{prefix}{i}.weight"] for i in layer_ids if f"{prefix}{i}.weight" in state]
        if kind == "gaussian":
            if "mu.weight" not in state:
                raise ValueError(f"{where}: a SAC actor needs 'mu.weight' (its use_sde layout is not supported)")
            weights.append(state["mu.weight"])
        if not weights or any(w.dim() != 2 for w in weights):
            raise ValueError(f"{where}: the actor's layers must be 2-d Linear weights")
        sizes = [int(weights[0].shape[1])] + [int(w.shape[0]) for w in weights]
        for index, (w, n_in) in enumerate(zip(weights, sizes[:-1], strict=True)):
            if int(w.shape[1]) != n_in:
                raise ValueError(
                    f"{where}: layer {index} takes {int(w.shape[1])} inputs, the layer before gives {n_in}"
                )
        network = cls(kind, sizes, activation)
        own = network.state_dict()
        if set(own) != set(state) or any(tuple(own[k].shape) != tuple(state[k].shape) for k in own):
            raise ValueError(f"{where}: its weights do not form an SB3 {kind} MLP actor of sizes {sizes}")
        network.load_state_dict({key: value.to(th.float32) for key, value in state.items()})
        return network

    @classmethod
    def from_module(cls, actor: nn.Module) -> PriorActor | None:
        """A copy of an SB3 TD3-family or SAC actor with flattened features (``FlattenExtractor``, or a
        ``CombinedExtractor`` that flattens every key), or None for any other module."""
        from stable_baselines3.common.torch_layers import CombinedExtractor, FlattenExtractor
        from stable_baselines3.sac.policies import Actor as SACActor
        from stable_baselines3.td3.policies import Actor as TD3Actor

        extractor = getattr(actor, "features_extractor", None)
        flattens = type(extractor) is FlattenExtractor or (
            type(extractor) is CombinedExtractor and all(type(m) is nn.Flatten for m in extractor.extractors.values())
        )
        if type(actor) not in (TD3Actor, SACActor) or not flattens:
            return None
        if actor._forward_hooks:  # its output is not its network's alone (e.g. a residual on a prior)
            return None
        space = getattr(actor, "observation_space", None)
        parts = list(space.spaces.values()) if isinstance(space, spaces.Dict) else [space]
        if not all(
            isinstance(part, (spaces.Box, spaces.MultiBinary)) and not is_image_space(part, check_channels=False)
            for part in parts
        ):
            return None  # SB3 one-hot encodes discrete parts and scales images: its own predict does that
        if getattr(actor, "use_sde", False):
            return None
        body = actor.mu if type(actor) is TD3Actor else actor.latent_pi
        assert isinstance(body, nn.Sequential)
        activations = {type(m).__name__ for m in body if not isinstance(m, (nn.Linear, nn.Tanh))} - {"Identity"}
        if type(actor) is TD3Actor and any(isinstance(m, nn.Tanh) for m in list(body)[:-1]):
            activations.add("Tanh")
        if len(activations) > 1 or not activations <= set(ACTIVATIONS):
            return None
        activation = next(iter(activations), "ReLU")
        state = {key: value for key, value in actor.state_dict().items() if not key.startswith("features_extractor")}
        try:
            return cls.from_state(state, activation)
        except ValueError:
            return None


class PerState:
    """
    A controller of one observation as a callable of a batch: calls it state by state.

    :param controller: ``controller(obs) -> action`` for a single observation (``BipedalHeuristic()``).
        A stateful controller keeps its state across the calls (it is never reset here).
    """

    def __init__(self, controller: Callable[[np.ndarray], Any]) -> None:
        self.controller = controller

    def __call__(self, obs_batch: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
        if isinstance(obs_batch, Mapping):  # Dict observations: the controller gets one dict per state
            size = len(next(iter(obs_batch.values())))
            states: Any = [{key: value[i] for key, value in obs_batch.items()} for i in range(size)]
        else:
            states = obs_batch
        return np.stack([np.asarray(self.controller(obs), dtype=np.float32) for obs in states])

    def __repr__(self) -> str:
        return f"PerState({type(self.controller).__name__})"


class ActionPrior:
    """
    πᴷ for the action-space regularizer: a batch of observations to a batch of actions in [-1, 1].

    Build it with :func:`load_action_prior`. What πᴷ returns is checked at every call: a numeric array or
    tensor of shape ``(B, *action_shape)`` with finite values, else one error naming the prior.

    With Dict observations (goal-conditioned tasks) a network sees the keys flattened and concatenated in the
    observation space's order, as SB3's ``CombinedExtractor`` of ``MultiInputPolicy`` does, and a callable
    gets a dict of arrays (a :class:`PerState` controller one dict per state).

    :param source: what to name the prior in messages and in the saved model
    :param network: a :class:`PriorActor` (saved with the model as weights), or None
    :param function: a callable ``obs_batch -> action_batch`` (numpy in, array-like out), or None
    :param action_space: the model's action space
    :param env_units: whether ``function`` returns actions in the env's units (scaled to [-1, 1] and
        clipped here) rather than normalised ones
    """

    def __init__(
        self,
        source: str,
        action_space: spaces.Box,
        network: PriorActor | None = None,
        function: Callable[[Any], Any] | None = None,
        env_units: bool = True,
    ) -> None:
        if (network is None) == (function is None):
            raise ValueError("ActionPrior needs exactly one of network and function")
        self.source = source
        self.network = network
        self.function = function
        self.env_units = env_units
        self.action_shape = tuple(action_space.shape)
        #: The observation keys in the order a network concatenates them (``None``: array observations).
        self.observation_keys: tuple[str, ...] | None = None
        self._low = th.as_tensor(action_space.low, dtype=th.float32)
        self._high = th.as_tensor(action_space.high, dtype=th.float32)

    @property
    def saveable(self) -> bool:
        """Whether the prior is weights (saved with the model) rather than code (re-supplied on load)."""
        return self.network is not None

    @property
    def info(self) -> dict[str, str]:
        """Provenance saved with the model: its source, the hash of its weights (if any), and its kind."""
        sha = tensor_hash(self.network.state_dict()) if self.network is not None else ""
        return {"source": self.source, "sha256": sha, "kind": "weights" if self.saveable else "callable"}

    def to(self, device: th.device) -> ActionPrior:
        """Move the network (and the action bounds) to ``device``."""
        if self.network is not None:
            self.network.to(device)
        self._low, self._high = self._low.to(device), self._high.to(device)
        return self

    def fit(self, observation_space: spaces.Space) -> ActionPrior:
        """Check that the network takes the model's observations (flattened), and settle a Dict space's key
        order: the prior's own (:attr:`observation_keys`, from its record or its SB3 space), else the model's.

        :param observation_space: the model's observation space
        :raises ValueError: if the network's input size is not the observations' flattened size, a network
            would see image observations (SB3 scales them first), or the prior's keys are not the model's
        """
        if isinstance(observation_space, spaces.Dict):
            keys = tuple(observation_space.spaces)
            if self.observation_keys is not None:
                if sorted(self.observation_keys) != sorted(keys):
                    raise ValueError(
                        f"Action prior {self.source!r} takes the observation keys {list(self.observation_keys)}, "
                        f"but the model's are {list(keys)}"
                    )
                keys = self.observation_keys
            self.observation_keys = keys
        if self.network is not None:
            parts: list[spaces.Space] = (
                list(observation_space.spaces.values())
                if isinstance(observation_space, spaces.Dict)
                else [observation_space]
            )
            if not all(isinstance(part, (spaces.Box, spaces.MultiBinary)) for part in parts):
                raise ValueError(
                    f"Action prior {self.source!r} is a network of flattened observations, which needs Box or "
                    f"MultiBinary observations (or a Dict of them), got {observation_space}; pass the SB3 model "
                    "or a callable obs_batch -> action_batch instead"
                )
            if any(is_image_space(part, check_channels=False) for part in parts):
                raise ValueError(
                    f"Action prior {self.source!r} is a network of flattened observations, but {observation_space} "
                    "holds images, which an SB3 policy scales to [0, 1] first: pass the SB3 model or policy instead"
                )
            size = spaces.flatdim(observation_space)
            if self.network.sizes[0] != size:
                raise ValueError(
                    f"Action prior {self.source!r} takes observations of {self.network.sizes[0]} values, but the "
                    f"model's observation space {observation_space} flattens to {size}"
                )
        return self

    @th.no_grad()
    def __call__(self, observations: th.Tensor | Mapping[str, th.Tensor]) -> th.Tensor:
        """
        :param observations: a batch of observations as the replay buffer gives them (a dict of tensors for
            Dict observations)
        :return: ``πᴷ(s)`` in [-1, 1], float32, shape ``(B, *action_shape)``, on the observations' device
        """
        where = f"Action prior {self.source!r}"
        if isinstance(observations, Mapping):
            keys = self.observation_keys or tuple(observations)
            missing = [key for key in keys if key not in observations]
            if missing:
                raise ValueError(
                    f"{where} takes observations with the keys {list(keys)}, got a batch without {missing}"
                )
            parts = [observations[key] for key in keys]
            batch, device = parts[0].shape[0], parts[0].device
        else:
            batch, device = observations.shape[0], observations.device
        if self.network is not None:
            if isinstance(observations, Mapping):
                features = th.cat([part.float().flatten(1) for part in parts], dim=1)
            else:
                features = observations.float().flatten(1)
            actions = self.network(features)
        else:
            assert self.function is not None
            if isinstance(observations, Mapping):
                raw = self.function({key: part.detach().cpu().numpy() for key, part in zip(keys, parts, strict=True)})
            else:
                raw = self.function(observations.detach().cpu().numpy())
            actions = _as_action_tensor(raw, where).to(device)
        expected = (batch, *self.action_shape)
        if tuple(actions.shape) != expected:
            if actions.numel() == batch * int(np.prod(self.action_shape)) and actions.dim() == 1 and batch == 1:
                actions = actions.reshape(expected)
            else:
                raise ValueError(
                    f"{where} returned actions of shape {tuple(actions.shape)} for {batch} observations; "
                    f"expected shape {expected} (one action per observation)"
                )
        actions = actions.float()
        if not bool(th.isfinite(actions).all()):
            n_bad = int((~th.isfinite(actions)).sum())
            raise ValueError(f"{where} returned {n_bad} non-finite action values (NaN or inf) for {batch} observations")
        if self.function is not None and self.env_units:
            actions = (2.0 * (actions - self._low) / (self._high - self._low) - 1.0).clamp(-1.0, 1.0)
        return actions


def _as_action_tensor(raw: object, where: str) -> th.Tensor:
    """What a callable prior returned, as a float tensor; TypeError for anything that is not numeric."""
    if isinstance(raw, th.Tensor):
        tensor = raw.detach()
    else:
        try:
            array = np.asarray(raw)
        except (TypeError, ValueError) as error:
            raise TypeError(
                f"{where} returned a {type(raw).__name__}, expected an array of actions ({error})"
            ) from None
        if array.dtype.kind not in "fiu":
            raise TypeError(
                f"{where} returned a {type(raw).__name__} of dtype {array.dtype}, expected a numeric array of actions"
            )
        tensor = th.as_tensor(array)
    if tensor.dtype == th.bool or tensor.is_complex() or tensor.layout != th.strided:
        raise TypeError(f"{where} returned a tensor of dtype {tensor.dtype}, expected real-valued actions")
    return tensor.float()


def _check_spaces(
    source: str,
    prior_obs: SpaceSummary | None,
    prior_act: SpaceSummary | None,
    observation_space: spaces.Space,
    action_space: spaces.Space,
) -> None:
    for label, theirs, space in (("observation", prior_obs, observation_space), ("action", prior_act, action_space)):
        mine = SpaceSummary.of(space).unordered()  # fed by key: a Dict's order is the prior's own (fit)
        difference = theirs.unordered().difference(mine) if theirs is not None else None
        if difference is not None:
            raise ValueError(
                f"Action prior {source!r} was trained for {label} space {theirs}, but the model's {label} space "
                f"is {mine}: {difference}"
            )


def _from_policy(policy: BasePolicy, source: str, action_space: spaces.Box) -> ActionPrior:
    # SB3's TD3-family and SAC actors are policies themselves: such an actor is the network
    actor = PriorActor.from_module(policy)
    if actor is None and isinstance(getattr(policy, "actor", None), nn.Module):
        actor = PriorActor.from_module(policy.actor)  # type: ignore[arg-type]
    network = actor
    if network is not None:
        return ActionPrior(source, action_space, network=network)

    def predict(obs: np.ndarray | dict[str, np.ndarray]) -> th.Tensor:
        from stable_baselines3.common.utils import obs_as_tensor

        with th.no_grad():
            return policy._predict(obs_as_tensor(obs, policy.device), deterministic=True)

    # A squashing policy (SAC, TD3) predicts in [-1, 1]; others (PPO, A2C) in the env's units.
    return ActionPrior(source, action_space, function=predict, env_units=not policy.squash_output)


def load_action_prior(
    source: ActionPriorSource,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: th.device | str = "cpu",
) -> ActionPrior:
    """
    πᴷ for ``kreg_space="actions"`` from any supported source, checked against the model's spaces and probed
    once on two sampled observations (so that a bad prior fails here, naming itself).

    :param source: a prior file or shipped prior name (an SB3 DDPG/TD3/SAC zip or ``.pth`` actor of any
        layer sizes; read for its weights only, hidden activation ReLU, SB3's default); the name of a controller
        of one observation (``"bipedal-heuristic"``, or a ``"module:attribute"`` of a trusted module, see
        :func:`~sb3_kreg.registry.make_controller`), called through :class:`PerState`; an SB3 model or policy
        of any algorithm; an SB3 actor or its state dict; a :class:`PriorActor`; an :class:`ActionPrior`; or a
        callable ``obs_batch -> action_batch`` returning actions in the env's units
    :param observation_space: the model's observation space
    :param action_space: the model's action space (a Box)
    :param device: where the prior's network runs
    :raises TypeError: for a source of an unsupported type, or a callable returning non-numeric actions
    :raises ValueError: naming the prior, for mismatched spaces, a network whose input size is not the
        observations' flattened size, wrongly shaped or non-finite actions, a controller path whose module is
        not trusted, or an action space that is not a Box
    """
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"kreg_space='actions' needs a Box action space, got {action_space}")
    named = controller_name(source) if isinstance(source, str) else None
    if isinstance(source, ActionPrior):
        prior = source
    elif named is not None:
        prior = ActionPrior(named, action_space, function=PerState(make_controller(named)))
    elif isinstance(source, PriorActor):
        prior = ActionPrior(type(source).__name__, action_space, network=source)
    elif isinstance(source, (str, os.PathLike, Prior, Mapping)):
        loaded = load_prior(source)
        _check_spaces(loaded.source, loaded.observation_space, loaded.action_space, observation_space, action_space)
        network = PriorActor.from_state(loaded.actor_state, where=f"Action prior {loaded.source!r}")
        prior = ActionPrior(loaded.source, action_space, network=network)
        recorded = loaded.observation_space.keys if loaded.observation_space is not None else None
        if recorded is not None:  # a sidecar that records a Dict's keys: its network's order
            prior.observation_keys = tuple(key for key, _ in recorded)
    elif isinstance(source, (BaseAlgorithm, BasePolicy)):
        policy = source.policy if isinstance(source, BaseAlgorithm) else source
        name = f"{type(source).__name__} {'model' if isinstance(source, BaseAlgorithm) else 'policy'}"
        _check_spaces(
            name,
            SpaceSummary.of(policy.observation_space),
            SpaceSummary.of(policy.action_space),
            observation_space,
            action_space,
        )
        prior = _from_policy(policy, name, action_space)
        if isinstance(policy.observation_space, spaces.Dict):  # its network concatenates them in this order
            prior.observation_keys = tuple(policy.observation_space.spaces)
    elif isinstance(source, nn.Module):
        module_network = PriorActor.from_module(source)
        if module_network is None:
            raise TypeError(
                f"Action prior {type(source).__name__}: a module must be an SB3 DDPG/TD3/SAC actor with flattened "
                "Box observations; pass the SB3 model or policy, or a callable obs_batch -> action_batch"
            )
        prior = ActionPrior(type(source).__name__, action_space, network=module_network)
    elif callable(source):
        prior = ActionPrior(_callable_name(source), action_space, function=source)
    else:
        raise TypeError(
            "prior (kreg_space='actions') must be a prior file, an SB3 model, policy or actor, a state dict or a "
            f"callable obs_batch -> action_batch, got {type(source).__name__}"
        )
    prior.fit(observation_space).to(th.device(device) if isinstance(device, str) else device)
    prior(_sample_batch(observation_space, 2, device))
    return prior


def _sample_batch(observation_space: spaces.Space, size: int, device: th.device | str) -> Any:
    """``size`` sampled observations as the replay buffer gives them: a float tensor, or a dict of them."""
    samples = [observation_space.sample() for _ in range(size)]

    def batch(values: list[Any], space: spaces.Space) -> th.Tensor:
        array = np.asarray(values, dtype=np.float32).reshape((size, *get_obs_shape(space)))
        return th.as_tensor(array, device=device)

    if isinstance(observation_space, spaces.Dict):
        return {key: batch([sample[key] for sample in samples], part) for key, part in observation_space.spaces.items()}
    return batch(samples, observation_space)


def _callable_name(function: object) -> str:
    name = getattr(function, "__qualname__", None) or type(function).__name__
    return repr(function) if isinstance(function, PerState) else str(name)


def prior_actor_from_saved(saved: object, where: str) -> PriorActor:
    """
    Rebuild the :class:`PriorActor` a model saved (``{"spec": ..., "state": ...}``, read with ``weights_only``).

    :param saved: what the zip entry holds
    :param where: what to name in errors
    :raises ValueError: if it is malformed
    """
    if not isinstance(saved, Mapping) or not isinstance(saved.get("spec"), Mapping):
        raise ValueError(f"{where}: expected a mapping with 'spec' and 'state'")
    spec = saved["spec"]
    state = actor_state_from_policy_state(saved.get("state") or {}, where)
    network = PriorActor.from_state(state, str(spec.get("activation", "ReLU")), where)
    if network.spec != {**network.spec, **spec}:
        raise ValueError(f"{where}: its spec {dict(spec)} does not match its weights ({network.spec})")
    return network
