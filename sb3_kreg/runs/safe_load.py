"""Opening a saved model without running anything in it: for prediction, from its weights and plain data.

SB3's ``load()`` unpickles the ``:serialized:`` entries of a zip's ``data`` (the policy class, the spaces,
schedules, ...), so a zip from elsewhere can run any code when it is opened. :func:`load_model_safely`
never unpickles: it reads ``data`` as JSON, takes the spaces from the env (or from the readable fields SB3
writes beside a pickled ``Box``), the policy class from the readable name of SB3's class and the
algorithm, ``policy_kwargs`` from plain JSON (activation functions and optimizers of a fixed list from
their readable names), builds the model with the algorithm's constructor, and copies in ``policy.pth``
(and θᴷ or an action prior) read with ``torch.load(weights_only=True)``. Every member is capped as
``prior=`` caps a prior file (:func:`~sb3_kreg.common.model_zip.read_model_zip`). What cannot be rebuilt
so is one :class:`ValueError` naming the entry; schedules and other pickled objects that prediction does not
need are replaced by constants or left out. The model is for prediction: no optimizer state, no replay
buffer, no env attached.
"""

from __future__ import annotations

import inspect
import io
import itertools
import math
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_kreg.common.action_prior import load_action_prior
from sb3_kreg.common.kreg_mixin import (
    ACTION_PRIOR_ENTRY,
    CRITIC_LOSSES,
    PRECISIONS,
    STEPS,
    THETA_K_ENTRY,
    KRegMixin,
    read_kreg_entries,
)
from sb3_kreg.common.model_zip import read_model_zip
from sb3_kreg.common.prior import MAX_ACTOR_BYTES, POLICY_TO_ACTOR
from sb3_kreg.common.regularizer import make_kreg_coef_schedule
from sb3_kreg.config.values import ALLOWED_CLASSES, import_object

__all__ = ["SAFE_MEMBERS", "load_model_safely"]

#: The members a safe load reads; the optimizers' states, the version and system texts are not read.
SAFE_MEMBERS = ("data", "policy.pth", THETA_K_ENTRY, ACTION_PRIOR_ENTRY)

#: SB3's policy classes by (module, class name), as the alias of the algorithm that rebuilds them.
_POLICY_CLASSES: dict[str, dict[str, str]] = {
    "stable_baselines3.td3.policies": {
        "TD3Policy": "MlpPolicy",
        "MlpPolicy": "MlpPolicy",
        "CnnPolicy": "CnnPolicy",
        "MultiInputPolicy": "MultiInputPolicy",
    },
    "stable_baselines3.sac.policies": {
        "SACPolicy": "MlpPolicy",
        "MlpPolicy": "MlpPolicy",
        "CnnPolicy": "CnnPolicy",
        "MultiInputPolicy": "MultiInputPolicy",
    },
    "sb3_kreg.common.policies": {"MlpPolicy": "MlpPolicy"},  # saved as SB3's TD3Policy since 0.1.0
}
#: Which modules' policies each family of algorithms takes (its SB3 parent's).
_FAMILY_MODULES = {
    "td3": ("stable_baselines3.td3.policies", "sb3_kreg.common.policies"),
    "sac": ("stable_baselines3.sac.policies",),
}

_BOX_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32")
_METHOD_OWNER = re.compile(r"^<function (\w+)\.\w+ at 0x[0-9a-f]+>$")
_MAX_BOX_ELEMENTS = 1 << 20
_CLASS_KEYS = ("activation_fn", "optimizer_class")


class _SpacesOnly(gym.Env):
    """An env that has the model's spaces and nothing else: the constructor builds the networks from them."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        raise RuntimeError("a model opened for prediction has no env: pass observations to predict()")

    def step(self, action: Any) -> Any:
        raise RuntimeError("a model opened for prediction has no env: pass observations to predict()")


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_pickled(entry: object) -> bool:
    return isinstance(entry, dict) and ":serialized:" in entry


def _kind(entry: Mapping[str, Any]) -> str:
    """The class name in a pickled entry's readable ``:type:`` (``"<class 'gymnasium.spaces.box.Box'>"``)."""
    return str(entry.get(":type:", "?")).rsplit(".", 1)[-1].rstrip("'>")[:64]


def _parse_bounds(text: object, shape: tuple[int, ...]) -> np.ndarray | None:
    """Bounds from numpy's printed form of an array (nested brackets allowed); None if it was abridged
    (``...``), is not numbers, or has another number of elements than ``shape`` holds."""
    if not isinstance(text, str) or "..." in text or math.prod(shape) > _MAX_BOX_ELEMENTS:
        return None
    try:
        values = [float(token) for token in text.replace("[", " ").replace("]", " ").split()]
    except ValueError:
        return None
    if len(values) != math.prod(shape) or any(math.isnan(value) for value in values):
        return None
    return np.asarray(values, dtype=np.float64).reshape(shape)


def _saved_box(entry: Mapping[str, Any], where: str) -> spaces.Box | None:
    """A ``Box`` from the readable fields SB3 writes beside its pickle; None if they do not give it whole."""
    if _kind(entry) != "Box":
        return None
    shape, dtype = entry.get("_shape"), entry.get("dtype")
    if (
        not isinstance(shape, list)
        or len(shape) > 32
        or not all(isinstance(size, int) and not isinstance(size, bool) and 0 < size < 2**31 for size in shape)
        or dtype not in _BOX_DTYPES
    ):
        return None
    low, high = _parse_bounds(entry.get("low"), tuple(shape)), _parse_bounds(entry.get("high"), tuple(shape))
    if low is None or high is None or bool((low > high).any()):
        return None
    kind = np.dtype(dtype)
    if kind.kind in "iu" and not (np.isfinite(low).all() and np.isfinite(high).all()):
        return None
    try:
        with np.errstate(over="ignore"):  # printed float32 bounds are exact; float32's max prints as 3.4028235e+38
            low, high = low.astype(kind), high.astype(kind)
        return spaces.Box(low, high, tuple(shape), kind)
    except (ValueError, TypeError) as error:  # bounds beyond the dtype's range, say
        raise ValueError(f"{where}: its readable Box fields do not make a space ({error})") from None


def _space(data: Mapping[str, Any], key: str, given: spaces.Space | None, where: str) -> spaces.Space:
    """The model's space ``key``: the one given (checked against the readable entry), else the readable Box."""
    label = key.replace("_", " ")
    entry = data.get(key)
    if entry is not None and not _is_pickled(entry):
        raise ValueError(f"{where}: data.{key} is {_short(entry)}, expected SB3's entry of a space")
    saved = _saved_box(entry, f"{where}: data.{key}") if entry is not None else None
    if given is not None:
        if entry is not None:
            saved_kind, given_kind = _kind(entry), type(given).__name__
            if saved_kind != given_kind:
                raise ValueError(
                    f"{where} was trained for a {saved_kind} {label}, but the env's {label} is a {given_kind}"
                )
            saved_shape = entry.get("_shape")
            if isinstance(saved_shape, list) and given.shape is not None and tuple(saved_shape) != given.shape:
                raise ValueError(
                    f"{where} was trained for an {label} of shape {tuple(saved_shape)}, but the env's has shape "
                    f"{given.shape}"
                )
            if saved is not None and isinstance(given, spaces.Box):
                for bound, mine, theirs in (("low", saved.low, given.low), ("high", saved.high, given.high)):
                    if not np.allclose(mine, theirs, rtol=1e-5, atol=1e-6):
                        raise ValueError(
                            f"{where} was trained for an {label} with {bound} bound {np.array2string(mine)}, but the "
                            f"env's is {np.array2string(theirs)}"
                        )
        return given
    if entry is None:
        raise ValueError(f"{where}: its data has no {key}: pass the env's spaces (on the command line, --env)")
    if saved is None:
        raise ValueError(
            f"{where}: data.{key} is a {_kind(entry)} whose readable fields do not give the space (only a Box's "
            f"do, unabridged); it is not unpickled: pass the env's spaces (on the command line, --env)"
        )
    return saved


def _policy_alias(
    data: Mapping[str, Any], cls: type[BaseAlgorithm], observation_space: spaces.Space, where: str
) -> str:
    """The alias (``MlpPolicy``, ...) of the algorithm's policy class that the zip's readable entry names."""
    entry = data.get("policy_class")
    if isinstance(entry, str) and entry in cls.policy_aliases:
        return entry
    family = "sac" if "SAC" in [base.__name__ for base in cls.__mro__] else "td3"
    fallback = "MultiInputPolicy" if isinstance(observation_space, spaces.Dict) else "MlpPolicy"
    if entry is None:
        return fallback
    if not _is_pickled(entry):
        raise ValueError(f"{where}: data.policy_class is {_short(entry)}, expected SB3's entry of a policy class")
    module = entry.get("__module__")
    if module not in _POLICY_CLASSES:
        raise ValueError(
            f"{where}: data.policy_class is a class of module {_short(module)}; only SB3's TD3 and SAC policies are "
            "rebuilt without unpickling: open the file with --trust-pickle (safe=False) only if you trust it"
        )
    if module not in _FAMILY_MODULES[family]:
        raise ValueError(f"{where}: data.policy_class is a policy of {module!r}, not one of {cls.__name__}")
    owners = {
        match.group(1) for value in entry.values() if isinstance(value, str) and (match := _METHOD_OWNER.match(value))
    }
    names = [name for name in owners if name in _POLICY_CLASSES[module]]
    return _POLICY_CLASSES[module][names[0]] if len(names) == 1 else fallback


def _allowed_class(text: str) -> type | None:
    """The class of :data:`~sb3_kreg.config.ALLOWED_CLASSES` whose ``str()`` is ``text``, if any."""
    for path in ALLOWED_CLASSES.values():
        candidate = import_object(path)
        if str(candidate) == text:
            return candidate
    return None


def _policy_kwargs(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    """``policy_kwargs`` from plain JSON, or from the readable fields of a pickled dict whose classes are
    activation functions or optimizers of the fixed list."""
    entry = data.get("policy_kwargs")
    if entry is None:
        return {}
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: data.policy_kwargs is {_short(entry)}, expected an object")
    kwargs = dict(entry)
    if _is_pickled(entry):
        if entry.get(":type:") != "<class 'dict'>":
            raise ValueError(
                f"{where}: data.policy_kwargs is a pickled {_kind(entry)}, which is not unpickled; expected a dict"
            )
        kwargs = {key: value for key, value in entry.items() if key not in (":type:", ":serialized:")}
        for key, value in kwargs.items():
            if not isinstance(value, str) or not value.startswith("<"):
                continue
            found = _allowed_class(value) if key in _CLASS_KEYS else None
            if found is None:
                allowed = sorted(ALLOWED_CLASSES)
                raise ValueError(
                    f"{where}: data.policy_kwargs.{key} is {_short(value)}, an object that is not unpickled; without "
                    f"unpickling only activation_fn and optimizer_class of {allowed} are rebuilt (open the file with "
                    "--trust-pickle, safe=False, only if you trust it)"
                )
            kwargs[key] = found
    kwargs.pop("device", None)  # as SB3's load: the device is the loader's
    net_arch = kwargs.get("net_arch")
    if isinstance(net_arch, list) and net_arch and isinstance(net_arch[0], dict):  # SB3 < 1.8's format
        kwargs["net_arch"] = net_arch[0]
    return kwargs


def _number(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def _constructor_kwargs(data: Mapping[str, Any], cls: type[BaseAlgorithm], where: str) -> dict[str, Any]:
    """The algorithm's arguments that shape its policy and its predictions; the rest keep their defaults."""
    kwargs: dict[str, Any] = {
        "policy_kwargs": _policy_kwargs(data, where),
        "buffer_size": 1,  # no replay buffer is needed for prediction
        "learning_starts": 0,
        "replay_buffer_class": None,
        "verbose": 0,
    }
    learning_rate = _number(data.get("learning_rate"))  # a schedule (pickled) becomes the default constant
    if learning_rate is not None and learning_rate > 0:
        kwargs["learning_rate"] = learning_rate
    if "use_sde" in data and isinstance(data["use_sde"], bool) and "SAC" in [base.__name__ for base in cls.__mro__]:
        kwargs["use_sde"] = data["use_sde"]
    if issubclass(cls, KRegMixin):
        kwargs["kreg_coef"] = 0.0  # restored below once the prior is
        step = data.get("step")
        if step in STEPS:
            kwargs["step"] = step
        if data.get("precision") in PRECISIONS and not (data["precision"] != "float32" and step == "exact"):
            kwargs["precision"] = data["precision"]
        if data.get("critic_loss") in CRITIC_LOSSES:
            kwargs["critic_loss"] = data["critic_loss"]
        elif "kreg_algo" not in data:  # a stock SB3 zip: trained with SB3's loss, as load() keeps it
            kwargs["critic_loss"] = "mse"
        huber_delta = _number(data.get("huber_delta"))
        if huber_delta is not None and huber_delta > 0:
            kwargs["huber_delta"] = huber_delta
        kwargs["kreg_space"] = data.get("kreg_space", "weights")  # checked by read_kreg_entries
    accepted = inspect.signature(cls.__init__).parameters
    return {key: value for key, value in kwargs.items() if key in accepted}


def _mlp_parameters(sizes: list[int], n_in: int, n_out: int) -> int:
    widths = [n_in, *sizes, n_out]
    return sum((a + 1) * b for a, b in itertools.pairwise(widths))


def _check_network_size(
    policy_kwargs: Mapping[str, Any],
    observation_space: spaces.Space,
    action_space: spaces.Box,
    max_actor_bytes: int | None,
    where: str,
) -> None:
    """Refuse, before they are built, networks that would take more than a ``policy.pth`` may hold: their
    sizes come from the file, and building them allocates their weights."""
    net_arch = policy_kwargs.get("net_arch")
    n_critics = policy_kwargs.get("n_critics", 2)
    if net_arch is None or isinstance(n_critics, bool) or not isinstance(n_critics, int) or n_critics < 0:
        return  # the defaults, or arguments the constructor refuses
    parts = net_arch if isinstance(net_arch, dict) else {"pi": net_arch, "qf": net_arch}
    layers = {key: parts.get(key, []) for key in ("pi", "qf")}
    for sizes in layers.values():
        if not isinstance(sizes, list) or not all(
            isinstance(size, int) and not isinstance(size, bool) and size > 0 for size in sizes
        ):
            raise ValueError(f"{where}: data.policy_kwargs.net_arch is {_short(net_arch)}, expected layer sizes")
    n_obs = spaces.flatdim(observation_space)  # the size the flattening extractors feed the networks
    n_act = spaces.flatdim(action_space)
    actor = _mlp_parameters(layers["pi"], n_obs, 2 * n_act)  # SAC's mean and log std
    critics = n_critics * _mlp_parameters(layers["qf"], n_obs + n_act, 1)
    n_bytes = 4 * 2 * (actor + critics)  # float32, with their targets
    limit = POLICY_TO_ACTOR * (MAX_ACTOR_BYTES if max_actor_bytes is None else max_actor_bytes)
    if n_bytes > limit:
        raise ValueError(
            f"{where}: the networks its data.policy_kwargs asks for (net_arch {_short(net_arch)}, n_critics "
            f"{n_critics}) would take {n_bytes / (1 << 20):.0f} MiB, more than the {limit >> 20} MiB a policy may "
            "take (pass max_actor_bytes for a larger actor)"
        )


def _policy_state(saved: object, where: str) -> dict[str, th.Tensor]:
    if saved is None:
        raise ValueError(f"{where} has no policy.pth: it is not an SB3 model zip")
    if not isinstance(saved, Mapping) or not all(
        isinstance(key, str) and isinstance(value, th.Tensor) for key, value in saved.items()
    ):
        raise ValueError(f"{where}: policy.pth holds a {type(saved).__name__}, expected a state dict of tensors")
    return dict(saved)


def load_model_safely(
    path: str | pathlib.Path | io.BufferedIOBase,
    cls: type[BaseAlgorithm],
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    device: th.device | str = "cpu",
    max_actor_bytes: int | None = None,
    prior: Any = None,
) -> BaseAlgorithm:
    """
    Open a model zip for prediction without unpickling anything in it (see the module's docstring).

    :param path: the zip (``.zip`` may be left out), or a file-like
    :param cls: its algorithm: SB3's ``DDPG``, ``TD3`` or ``SAC``, or ``KRegDDPG``, ``KRegTD3`` or ``KRegSAC``
    :param observation_space: the env's observation space (default: the zip's readable Box; a Dict space, as
        goal envs have, must be given)
    :param action_space: the env's action space (default: the zip's readable Box)
    :param device: where the networks go
    :param max_actor_bytes: the most bytes of actor weights (default
        :data:`~sb3_kreg.common.prior.MAX_ACTOR_BYTES`); every member's cap follows from it
    :param prior: a KReg model's action-space prior that is not saved with it (a controller), to re-supply as
        ``load(path, prior=...)`` does; prediction does not need it
    :return: the model, with its policy's weights (and θᴷ or an action-space prior network), no env
    :raises ValueError: naming the file and the entry or member that cannot be read or rebuilt
    """
    zipped = read_model_zip(path, max_actor_bytes, names=SAFE_MEMBERS)
    where = zipped.where
    data, theta_k, action_saved = read_kreg_entries(zipped, "cpu")
    observation_space = _space(data, "observation_space", observation_space, where)
    action_space = _space(data, "action_space", action_space, where)
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"{where}: its action space is a {type(action_space).__name__}, expected a Box")
    state = _policy_state(zipped.tensors("policy.pth"), where)
    policy = _policy_alias(data, cls, observation_space, where)
    kwargs = _constructor_kwargs(data, cls, where)
    _check_network_size(kwargs["policy_kwargs"], observation_space, action_space, max_actor_bytes, where)
    try:
        model = cls(policy, _SpacesOnly(observation_space, action_space), device=device, **kwargs)
    except (ValueError, TypeError, KeyError, AssertionError) as error:  # policy_kwargs the policy does not take
        raise ValueError(
            f"{where}: a {cls.__name__} {policy} cannot be built from its data (policy_kwargs "
            f"{_short(kwargs['policy_kwargs'], 200)}: {type(error).__name__}: {error})"
        ) from None
    model.env = None  # built on the spaces only: learn() asks for an env
    try:
        model.policy.load_state_dict(state, strict=True)
    except RuntimeError as error:  # missing, extra or other-shaped tensors
        reason = " ".join(str(error).split())
        raise ValueError(
            f"{where}: policy.pth does not fit the {cls.__name__} {policy} built from its data "
            f"({reason[:400]}{'...' if len(reason) > 400 else ''})"
        ) from None
    if isinstance(model, KRegMixin):
        _restore_kreg(model, data, theta_k, action_saved, prior, where)
    steps = data.get("num_timesteps")
    if isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0:
        model.num_timesteps = steps
    return model


def _restore_kreg(
    model: KRegMixin,
    data: Mapping[str, Any],
    theta_k: dict[str, th.Tensor] | None,
    action_saved: object,
    prior: Any,
    where: str,
) -> None:
    """θᴷ or the action prior's network (or the callable ``prior`` re-supplied), the prior's provenance and λ,
    as saved. Without ``prior``, a callable action prior, which is not saved, stays out."""
    if theta_k is not None:
        model._set_theta_k(theta_k, where)
    if prior is not None and model.kreg_space == "actions":
        model.action_prior = load_action_prior(prior, model.observation_space, model.action_space, model.device)
    elif action_saved is not None:
        model._set_action_prior_weights(action_saved, where)
    if data.get("residual") is True:  # the actor is a residual on the action prior: it predicts only with it
        if model.action_prior is None:
            raise ValueError(
                f"{where}: the model was trained with residual=True on a callable prior, which is not saved with "
                "it: re-supply it (prior=...)"
            )
        model.residual = True
        model._add_residual_hooks()
    prior_info = data.get("prior_info")
    if isinstance(prior_info, dict):  # checked by read_kreg_entries
        model.prior_info = dict(prior_info)
    kreg_coef = _number(data.get("kreg_coef"))  # a schedule (pickled) leaves λ at 0
    if kreg_coef is not None and kreg_coef >= 0 and (model.kreg is not None or model.action_prior is not None):
        model.kreg_coef = kreg_coef
        model.kreg_coef_schedule = make_kreg_coef_schedule(kreg_coef)
