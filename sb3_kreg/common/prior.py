"""Loading the prior knowledge θᴷ: an actor's weights from a file, a model, a policy or a state dict.

A prior file is read for its weights only. From an SB3 ``.zip`` we read ``policy.pth`` with
``torch.load(weights_only=True)`` and the JSON ``data`` entry with :mod:`json`; the pickled
objects inside ``data`` are never unpickled, so a prior from an untrusted source cannot run code.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from sb3_kreg.common.regularizer import tensor_hash

#: Everything accepted as ``prior=``.
PriorSource = Union[str, os.PathLike, BaseAlgorithm, nn.Module, Mapping[str, th.Tensor], "Prior"]

#: Folder of the priors shipped with the package, addressable by name (``prior="walker-original-mass"``).
SHIPPED_PRIORS_DIR = Path(__file__).resolve().parent.parent / "priors"


@dataclass(frozen=True)
class SpaceSummary:
    """What can be read about a space without unpickling it: its kind, shape and bounds."""

    kind: str
    shape: tuple[int, ...] | None
    low: np.ndarray | None = None
    high: np.ndarray | None = None

    @classmethod
    def of(cls, space: spaces.Space) -> SpaceSummary:
        """Summarise a live gymnasium space."""
        if isinstance(space, spaces.Box):
            return cls(
                "Box",
                tuple(space.shape),
                np.asarray(space.low, dtype=np.float64),
                np.asarray(space.high, dtype=np.float64),
            )
        return cls(type(space).__name__, tuple(space.shape) if space.shape is not None else None)

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> SpaceSummary:
        """Summarise a space from the readable fields SB3 writes next to its pickle in ``data``."""
        kind = str(entry.get(":type:", "?")).rsplit(".", 1)[-1].rstrip("'>")
        shape = entry.get("_shape")
        return cls(
            kind,
            tuple(int(s) for s in shape) if isinstance(shape, list) else None,
            _parse_array(entry.get("low")),
            _parse_array(entry.get("high")),
        )

    def matches(self, other: SpaceSummary) -> bool:
        """Same kind and shape, and the same bounds where both are known."""
        if self.kind != other.kind or self.shape != other.shape:
            return False
        for mine, theirs in ((self.low, other.low), (self.high, other.high)):
            if (
                mine is not None
                and theirs is not None
                and (mine.shape != theirs.shape or not np.allclose(mine, theirs))
            ):
                return False
        return True

    def __str__(self) -> str:
        text = f"{self.kind}(shape={self.shape}"
        if self.low is not None and self.high is not None and self.low.size <= 8:
            text += f", low={np.array2string(self.low)}, high={np.array2string(self.high)}"
        return text + ")"


def _parse_array(text: object) -> np.ndarray | None:
    """Parse numpy's printed form of a 1-d array ('[-1. -1. -8.]'); None if it was abridged or is not one."""
    if not isinstance(text, str) or "..." in text or "[[" in text:
        return None
    try:
        return np.array([float(tok) for tok in text.strip().strip("[]").split()], dtype=np.float64)
    except ValueError:
        return None


@dataclass(frozen=True)
class Prior:
    """
    Prior knowledge θᴷ: an actor's weights by parameter name, and what is known about its origin.

    :param actor_state: the actor's state dict (parameter names as in ``policy.actor``, e.g. ``mu.0.weight``)
    :param source: human-readable origin (a file name, or the type of object it came from)
    :param observation_space: the observation space the prior was trained on, if known
    :param action_space: the action space the prior was trained on, if known
    """

    actor_state: dict[str, th.Tensor]
    source: str
    observation_space: SpaceSummary | None = None
    action_space: SpaceSummary | None = None
    sha256: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if not self.sha256:
            object.__setattr__(self, "sha256", tensor_hash(self.actor_state))

    @property
    def info(self) -> dict[str, str]:
        """Plain provenance, stored in saved models: where the prior came from and the hash of θᴷ."""
        return {"source": self.source, "sha256": self.sha256}


def shipped_priors() -> list[str]:
    """Names of the priors shipped with the package."""
    if not SHIPPED_PRIORS_DIR.is_dir():
        return []
    return sorted(path.stem for path in SHIPPED_PRIORS_DIR.glob("*.pth"))


def _actor_state_from_policy_state(state: Mapping[str, Any], where: str) -> dict[str, th.Tensor]:
    """Pick the actor's entries out of a state dict of a whole policy, or take an actor's state dict as is."""
    for key, value in state.items():
        if not isinstance(key, str):
            raise ValueError(f"{where}: state dict key {key!r} is not a string; a prior must map names to tensors")
        if not isinstance(value, th.Tensor):
            raise ValueError(
                f"{where}: entry {key!r} is a {type(value).__name__}, not a tensor; a prior must hold tensors only"
            )
    if any(key.startswith("actor.") for key in state):
        actor_state = {key[len("actor.") :]: value for key, value in state.items() if key.startswith("actor.")}
    else:
        actor_state = dict(state)
    if not actor_state:
        raise ValueError(f"{where}: no actor weights found (expected keys like 'mu.0.weight' or 'actor.mu.0.weight')")
    return {key: value.detach().cpu().clone() for key, value in actor_state.items()}


def _safe_torch_load(raw: bytes, where: str) -> Any:
    """``torch.load`` that only rebuilds tensors and plain containers, never arbitrary objects."""
    try:
        return th.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, ImportError) as error:
        raise ValueError(
            f"{where} is not a plain tensor file and was refused (weights-only load failed: {error})"
        ) from None


def _load_zip(path: Path) -> Prior:
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if "policy.pth" not in names:
                raise ValueError(
                    f"Prior {str(path)!r} is a zip but not an SB3 model: it has no 'policy.pth' (entries: {names})"
                )
            policy_raw = archive.read("policy.pth")
            data_raw = archive.read("data") if "data" in names else None
    except (zipfile.BadZipFile, EOFError, OSError) as error:
        raise ValueError(f"Prior {str(path)!r} is not a readable SB3 model zip ({error})") from None
    where = f"Prior {str(path)!r}: policy.pth"
    state = _safe_torch_load(policy_raw, where)
    if not isinstance(state, Mapping):
        raise ValueError(f"{where} holds a {type(state).__name__}, expected a state dict of tensors")
    observation_space = action_space = None
    if data_raw is not None:
        try:
            data = json.loads(data_raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(f"Prior {str(path)!r}: its 'data' entry is not JSON ({error})") from None
        if isinstance(data.get("observation_space"), dict):
            observation_space = SpaceSummary.from_json(data["observation_space"])
        if isinstance(data.get("action_space"), dict):
            action_space = SpaceSummary.from_json(data["action_space"])
    return Prior(_actor_state_from_policy_state(state, where), path.name, observation_space, action_space)


def _is_sb3_zip(path: Path) -> bool:
    """An SB3 model zip has a ``policy.pth``; a ``torch.save`` file is a zip too, but has none."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return "policy.pth" in archive.namelist()


def _load_file(path: Path) -> Prior:
    if path.suffix == ".zip" or _is_sb3_zip(path):
        return _load_zip(path)
    where = f"Prior {str(path)!r}"
    state = _safe_torch_load(path.read_bytes(), where)
    if not isinstance(state, Mapping):
        raise ValueError(f"{where} holds a {type(state).__name__}, expected a state dict of tensors")
    observation_space = action_space = None
    sidecar = path.with_suffix(".json")
    if sidecar.is_file():
        try:
            meta = json.loads(sidecar.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(
                f"Prior {str(path)!r}: its provenance file {sidecar.name!r} is not JSON ({error})"
            ) from None
        if isinstance(meta.get("observation_shape"), list):
            observation_space = SpaceSummary("Box", tuple(meta["observation_shape"]))
        if isinstance(meta.get("action_shape"), list):
            action_space = SpaceSummary("Box", tuple(meta["action_shape"]))
    return Prior(_actor_state_from_policy_state(state, where), path.name, observation_space, action_space)


def resolve_prior_path(name: str | os.PathLike) -> Path:
    """
    The file behind ``prior=``: a shipped prior's name or a path.

    :param name: a shipped prior's name (see :func:`shipped_priors`) or a path to a ``.zip`` / ``.pth``
    :raises FileNotFoundError: naming the path and the shipped priors
    """
    text = os.fspath(name)
    shipped = SHIPPED_PRIORS_DIR / f"{text}.pth"
    if os.sep not in text and "/" not in text and shipped.is_file():
        return shipped
    path = Path(text).expanduser()
    if path.is_file():
        return path
    raise FileNotFoundError(
        f"Prior {text!r} not found: expected an existing .zip/.pth file or a shipped prior name {shipped_priors()}"
    )


def load_prior(source: PriorSource) -> Prior:
    """
    Read θᴷ from any supported source.

    :param source: a path to an SB3 ``.zip`` saved by DDPG, TD3, KRegDDPG or KRegTD3, or to a ``.pth``
        actor state dict; a shipped prior's name; a loaded SB3 model; a ``TD3Policy``; its actor; an actor
        (or policy) state dict; or a :class:`Prior`
    :return: the prior
    """
    if isinstance(source, Prior):
        return source
    if isinstance(source, (str, os.PathLike)):
        return _load_file(resolve_prior_path(source))
    if isinstance(source, BaseAlgorithm):
        return _from_module(source.policy, f"{type(source).__name__} model")
    if isinstance(source, nn.Module):
        return _from_module(source, type(source).__name__)
    if isinstance(source, Mapping):
        return Prior(_actor_state_from_policy_state(source, "Prior state dict"), "state dict")
    raise TypeError(
        f"prior must be a path, a shipped prior name, an SB3 model, a TD3Policy, an actor or a state dict, "
        f"got {type(source).__name__}"
    )


def _from_module(module: nn.Module, where: str) -> Prior:
    actor = getattr(module, "actor", None)
    if isinstance(actor, nn.Module):
        module, where = actor, f"{where} (its actor)"
    elif not hasattr(module, "mu"):
        raise TypeError(f"prior {where} has no deterministic actor (expected a DDPG/TD3 policy or its actor)")
    observation_space = getattr(module, "observation_space", None)
    action_space = getattr(module, "action_space", None)
    return Prior(
        _actor_state_from_policy_state(module.state_dict(), f"Prior {where}"),
        where,
        SpaceSummary.of(observation_space) if isinstance(observation_space, spaces.Space) else None,
        SpaceSummary.of(action_space) if isinstance(action_space, spaces.Space) else None,
    )


def check_prior_fits(
    prior: Prior, actor: nn.Module, observation_space: spaces.Space, action_space: spaces.Space
) -> dict[str, th.Tensor]:
    """
    Check that a prior fits an actor and return θᴷ for the actor's parameters.

    :param prior: the prior
    :param actor: the actor to regularize
    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :return: θᴷ by parameter name, with the actor's dtypes
    :raises ValueError: naming both spaces, or the first mismatching parameter and both shapes
    """
    for label, theirs, space in (
        ("observation", prior.observation_space, observation_space),
        ("action", prior.action_space, action_space),
    ):
        mine = SpaceSummary.of(space)
        if theirs is not None and not theirs.matches(mine):
            raise ValueError(
                f"Prior {prior.source!r} was trained for {label} space {theirs}, "
                f"but the model's {label} space is {mine}"
            )
    fitted: dict[str, th.Tensor] = {}
    names = [name for name, _ in actor.named_parameters()]
    for name, param in actor.named_parameters():
        if name not in prior.actor_state:
            raise ValueError(
                f"Prior {prior.source!r} does not fit the actor: it has no parameter {name!r} "
                f"(actor shape {tuple(param.shape)}); the prior needs the same actor architecture (net_arch)"
            )
        tensor = prior.actor_state[name]
        if tuple(tensor.shape) != tuple(param.shape):
            raise ValueError(
                f"Prior {prior.source!r} does not fit the actor: parameter {name!r} has shape {tuple(tensor.shape)} "
                f"in the prior but {tuple(param.shape)} in the actor; the prior needs the same actor architecture "
                "and spaces"
            )
        fitted[name] = tensor.to(dtype=param.dtype)
    known = set(names) | {name for name, _ in actor.named_buffers()}
    extra = [name for name in prior.actor_state if name not in known]
    if extra:
        raise ValueError(
            f"Prior {prior.source!r} does not fit the actor: it has parameter {extra[0]!r} "
            f"(shape {tuple(prior.actor_state[extra[0]].shape)}) that the actor lacks; "
            "the prior needs the same actor architecture (net_arch)"
        )
    return fitted
