"""Loading the prior knowledge θᴷ: an actor's weights from a file, a model, a policy or a state dict.

A prior file is read for its weights only. From an SB3 ``.zip`` we read ``policy.pth`` with
``torch.load(weights_only=True)`` and the JSON ``data`` entry with :mod:`json`; the pickled
objects inside ``data`` are never unpickled, so a prior from an untrusted source cannot run code.

Files are treated as untrusted input: what is read is capped before it is read (file sizes from the file
system, entry sizes from the zip directory, see :data:`MAX_ACTOR_BYTES`), the weights must be dense, finite
floating-point tensors, and every defect is reported as a :class:`ValueError` naming the file. The bounded
reading is :mod:`sb3_kreg.common.untrusted_file`; what a prior records about its spaces,
:mod:`sb3_kreg.common.prior_space`.
"""

from __future__ import annotations

import os
import stat
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Union

import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from sb3_kreg.common.prior_space import SpaceSummary, sidecar_spaces, zip_data_spaces
from sb3_kreg.common.regularizer import tensor_hash
from sb3_kreg.common.untrusted_file import (
    TORCH_FILE_OVERHEAD_BYTES,
    MiB,
    file_kind,
    human_bytes,
    open_regular,
    open_zip,
    parse_json,
    read_capped,
    read_entry,
    safe_torch_load,
    short_repr,
)

#: Everything accepted as ``prior=``.
PriorSource = Union[str, os.PathLike, BaseAlgorithm, nn.Module, Mapping[str, th.Tensor], "Prior"]

#: Folder of the priors shipped with the package, addressable by name (``prior="walker-original-mass"``).
SHIPPED_PRIORS_DIR = Path(__file__).resolve().parent.parent / "priors"

#: The most bytes of actor weights a prior file may hold (16 MiB: 4 Mi float32 parameters, 32 times the
#: walker's ``net_arch=[400, 300]`` actor). What is read from a file is capped relative to it, before it is
#: read: a ``.pth`` actor file at this plus 1 MiB; an SB3 zip's ``policy.pth`` entry (actor, critics and
#: their targets) at :data:`POLICY_TO_ACTOR` times this, as its size in the zip directory says before it is
#: inflated; the zip's ``data`` entry and a ``.pth`` prior's sidecar at :data:`MAX_JSON_BYTES`; the zip's
#: directory at :data:`~sb3_kreg.common.untrusted_file.MAX_ZIP_DIRECTORY_BYTES`. Pass ``max_actor_bytes`` to
#: :func:`load_prior` for a larger actor.
MAX_ACTOR_BYTES = 16 * MiB

#: How many times the actor's bytes an SB3 zip's ``policy.pth`` may take.
POLICY_TO_ACTOR = 8

#: The most bytes of a zip's ``data`` entry or of a ``.pth`` prior's sidecar ``.json``.
MAX_JSON_BYTES = 16 * MiB

#: The dtypes a prior's tensors may have.
PRIOR_DTYPES = (th.float16, th.float32, th.float64)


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


def _check_tensor(name: str, value: th.Tensor, where: str) -> None:
    """Refuse what cannot be θᴷ: sparse, nested, quantized or meta tensors, non-float dtypes, NaN or inf."""
    if value.is_nested or value.layout != th.strided or value.is_quantized:
        kind = "nested" if value.is_nested else "quantized" if value.is_quantized else str(value.layout)
        raise ValueError(f"{where}: parameter {name!r} is a {kind} tensor; a prior holds dense tensors only")
    if value.is_meta:
        raise ValueError(f"{where}: parameter {name!r} is a meta tensor and has no values")
    if value.dtype not in PRIOR_DTYPES:
        raise ValueError(
            f"{where}: parameter {name!r} has dtype {value.dtype}; a prior holds floating-point tensors only "
            f"({', '.join(str(dtype) for dtype in PRIOR_DTYPES)})"
        )


def _check_finite(name: str, value: th.Tensor, where: str) -> None:
    finite = th.isfinite(value)
    if not bool(finite.all()):
        n_bad = int(finite.numel() - finite.sum())
        raise ValueError(
            f"{where}: parameter {name!r} has {n_bad} non-finite value{'s' if n_bad > 1 else ''} (NaN or inf) "
            f"of {value.numel()}"
        )


def actor_state_from_policy_state(
    state: Mapping[Any, Any], where: str, max_actor_bytes: int | None = None
) -> dict[str, th.Tensor]:
    """
    Pick the actor's entries out of a state dict of a whole policy, or take an actor's state dict as is.

    :param state: the state dict
    :param where: what to name in errors
    :param max_actor_bytes: the most bytes the actor's tensors may take (None: no cap, for objects in memory)
    :return: checked, detached, contiguous CPU copies of the actor's tensors
    :raises ValueError: naming the first entry that is not a dense, finite floating-point tensor, or if the
        actor's tensors take more than ``max_actor_bytes``
    """
    for key, value in state.items():
        if not isinstance(key, str):
            raise ValueError(
                f"{where}: state dict key {short_repr(key)} is not a string; a prior must map names to tensors"
            )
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
    total = 0
    for key, value in actor_state.items():
        _check_tensor(key, value, where)
        # The element count, not the storage: a view with zero strides can claim far more than its file holds.
        total += value.numel() * value.element_size()
        if max_actor_bytes is not None and total > max_actor_bytes:
            raise ValueError(
                f"{where}: the actor's tensors take more than {human_bytes(max_actor_bytes)} (at {key!r}, shape "
                f"{tuple(value.shape)}), the most allowed for a prior; pass max_actor_bytes to load_prior for a "
                "larger actor"
            )
    for key, value in actor_state.items():
        _check_finite(key, value, where)
    return {key: value.detach().cpu().clone(memory_format=th.contiguous_format) for key, value in actor_state.items()}


#: Why a model trained with ``residual=True`` is no prior of weights.
RESIDUAL_NOT_A_PRIOR = (
    "{where} was trained with residual=True: its actor's weights are a residual on its own prior, not a policy; "
    "use it as an action-space prior (kreg_space='actions', prior=the loaded model) instead"
)


def _load_zip(archive: zipfile.ZipFile, where: str, name: str, max_actor_bytes: int) -> Prior:
    names = archive.namelist()
    policy_limit = POLICY_TO_ACTOR * max_actor_bytes
    why = (
        f"for the policy of an actor of at most {human_bytes(max_actor_bytes)} "
        f"({POLICY_TO_ACTOR} times the actor: actor, critics and their targets)"
    )
    policy_raw = read_entry(archive, "policy.pth", policy_limit, why, where)
    data_raw = None
    if "data" in names:
        data_raw = read_entry(archive, "data", MAX_JSON_BYTES, "for the JSON of a prior zip's 'data'", where)
    state = safe_torch_load(policy_raw, f"{where}: policy.pth")
    if not isinstance(state, Mapping):
        raise ValueError(f"{where}: policy.pth holds a {type(state).__name__}, expected a state dict of tensors")
    observation_space = action_space = None
    if data_raw is not None:
        data = parse_json(data_raw, f"{where}: its 'data' entry")
        if isinstance(data, Mapping) and data.get("residual") is True:
            raise ValueError(RESIDUAL_NOT_A_PRIOR.format(where=where))
        observation_space, action_space = zip_data_spaces(data, where)
    actor_state = actor_state_from_policy_state(state, f"{where}: policy.pth", max_actor_bytes)
    return Prior(actor_state, name, observation_space, action_space)


def _load_sidecar(path: Path, where: str) -> dict[str, Any] | None:
    """The parsed sidecar ``<stem>.json`` of a ``.pth`` prior, or None if there is none."""
    sidecar = path.with_suffix(".json")
    label = f"{where}: its sidecar {sidecar.name!r}"
    if not os.path.lexists(sidecar):
        return None
    try:
        file = open_regular(sidecar, label)
    except FileNotFoundError:  # a dangling link: no sidecar
        return None
    with file:
        raw = read_capped(file, MAX_JSON_BYTES, "for a prior's sidecar", label)
    return parse_json(raw, label)


def _load_pth(file: IO[bytes], path: Path, where: str, max_actor_bytes: int) -> Prior:
    raw = read_capped(
        file,
        max_actor_bytes + TORCH_FILE_OVERHEAD_BYTES,
        f"for an actor of at most {human_bytes(max_actor_bytes)}",
        where,
    )
    state = safe_torch_load(raw, where)
    if not isinstance(state, Mapping):
        raise ValueError(f"{where} holds a {type(state).__name__}, expected a state dict of tensors")
    meta = _load_sidecar(path, where)
    observation_space = action_space = None
    if meta is not None:
        observation_space, action_space = sidecar_spaces(
            meta, f"{where}: its sidecar {path.with_suffix('.json').name!r}"
        )
    prior = Prior(
        actor_state_from_policy_state(state, where, max_actor_bytes), path.name, observation_space, action_space
    )
    recorded = None if meta is None else meta.get("sha256")
    if recorded is not None and recorded != prior.sha256:
        raise ValueError(
            f"{where}: its sidecar {path.with_suffix('.json').name!r} records sha256 {short_repr(recorded)}, but the "
            f"weights hash to {prior.sha256!r}: the sidecar belongs to other weights"
        )
    return prior


def _load_file(path: Path, max_actor_bytes: int = MAX_ACTOR_BYTES) -> Prior:
    where = f"Prior {str(path)!r}"
    with open_regular(path, where) as file:
        size = os.fstat(file.fileno()).st_size
        archive = open_zip(file, size, where)
        if archive is None:
            if path.suffix == ".zip":
                raise ValueError(f"{where} is not a readable SB3 model zip (it is not a zip file)")
            return _load_pth(file, path, where, max_actor_bytes)
        with archive:
            names = archive.namelist()
            if "policy.pth" in names:
                zip_limit = (POLICY_TO_ACTOR + 1) * max_actor_bytes + MAX_JSON_BYTES
                if size > zip_limit:
                    raise ValueError(
                        f"{where} takes {human_bytes(size)}, more than the {human_bytes(zip_limit)} allowed for the "
                        f"model zip of an actor of at most {human_bytes(max_actor_bytes)}"
                    )
                return _load_zip(archive, where, path.name, max_actor_bytes)
            if path.suffix == ".zip":
                shown = [name[:60] for name in names[:10]]
                more = f" and {len(names) - 10} more" if len(names) > 10 else ""
                raise ValueError(
                    f"{where} is a zip but not an SB3 model: it has no 'policy.pth' (entries: {shown}{more})"
                )
        return _load_pth(file, path, where, max_actor_bytes)


def resolve_prior_path(name: str | os.PathLike) -> Path:
    """
    The file behind ``prior=``: a shipped prior's name or a path.

    :param name: a shipped prior's name (see :func:`shipped_priors`) or a path to a ``.zip`` / ``.pth``
    :raises FileNotFoundError: naming the path and the shipped priors
    :raises ValueError: if the path exists but is not a regular file (a directory, a FIFO, ...)
    """
    text = os.fspath(name)
    if not isinstance(text, str):
        raise TypeError(f"prior path must be a str or os.PathLike of str, got {type(text).__name__}")
    shipped = SHIPPED_PRIORS_DIR / f"{text}.pth"
    if text and os.sep not in text and "/" not in text and "\0" not in text and shipped.is_file():
        return shipped
    if "\0" in text:
        raise ValueError(f"Prior path {text!r} contains a NUL character")
    try:
        path = Path(text).expanduser()
    except RuntimeError as error:  # '~user' of no known user
        raise FileNotFoundError(f"Prior {text!r} not found: {error}") from None
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        mode = None
    except OSError as error:
        raise ValueError(f"Prior {text!r} cannot be read ({error.strerror or error})") from None
    if mode is None:
        raise FileNotFoundError(
            f"Prior {text!r} not found: expected an existing .zip/.pth file or a shipped prior name {shipped_priors()}"
        )
    if not stat.S_ISREG(mode):
        raise ValueError(f"Prior {text!r} is {file_kind(mode)}, not a .zip/.pth prior file")
    return path


def load_prior(source: PriorSource, max_actor_bytes: int | None = None) -> Prior:
    """
    Read θᴷ from any supported source.

    :param source: a path to an SB3 ``.zip`` saved by DDPG, TD3, SAC or their KReg variants, or to a ``.pth``
        actor state dict; a shipped prior's name; a loaded SB3 model; a ``TD3Policy``; its actor; an actor
        (or policy) state dict; or a :class:`Prior`
    :param max_actor_bytes: for files, the most bytes of actor weights accepted (default
        :data:`MAX_ACTOR_BYTES`); what is read from the file is capped relative to it
    :return: the prior
    :raises FileNotFoundError: if a path does not exist
    :raises ValueError: naming the file and what is wrong with it, for any damaged or unsuitable file
    :raises TypeError: for a source of an unsupported type
    """
    if isinstance(source, Prior):
        return source
    if isinstance(source, (str, os.PathLike)):
        limit = MAX_ACTOR_BYTES if max_actor_bytes is None else max_actor_bytes
        if isinstance(limit, bool) or not isinstance(limit, int) or limit <= 0:
            raise ValueError(f"max_actor_bytes must be a positive int, got {limit!r}")
        return _load_file(resolve_prior_path(source), limit)
    if isinstance(source, BaseAlgorithm):
        if getattr(source, "residual", False) is True:
            raise ValueError(RESIDUAL_NOT_A_PRIOR.format(where=f"this {type(source).__name__} model"))
        return _from_module(source.policy, f"{type(source).__name__} model")
    if isinstance(source, nn.Module):
        return _from_module(source, type(source).__name__)
    if isinstance(source, Mapping):
        return Prior(actor_state_from_policy_state(source, "Prior state dict"), "state dict")
    raise TypeError(
        f"prior must be a path, a shipped prior name, an SB3 model, a TD3Policy, an actor or a state dict, "
        f"got {type(source).__name__}"
    )


def _from_module(module: nn.Module, where: str) -> Prior:
    actor = getattr(module, "actor", None)
    if isinstance(actor, nn.Module):
        module, where = actor, f"{where} (its actor)"
    elif not hasattr(module, "mu"):
        raise TypeError(f"prior {where} has no actor (expected a DDPG/TD3/SAC policy or its actor)")
    observation_space = getattr(module, "observation_space", None)
    action_space = getattr(module, "action_space", None)
    return Prior(
        actor_state_from_policy_state(module.state_dict(), f"Prior {where}"),
        where,
        SpaceSummary.of(observation_space) if isinstance(observation_space, spaces.Space) else None,
        SpaceSummary.of(action_space) if isinstance(action_space, spaces.Space) else None,
    )


def check_prior_fits(
    prior: Prior, actor: nn.Module, observation_space: spaces.Space, action_space: spaces.Space
) -> dict[str, th.Tensor]:
    """
    Check that a prior fits an actor and return θᴷ for the actor's parameters.

    Spaces are compared as far as the prior records them: kind, shape and bounds from an SB3 zip, a model or a
    sidecar; nothing from a bare state dict or a ``.pth`` without a sidecar (then only the
    parameters' shapes are checked).

    :param prior: the prior
    :param actor: the actor to regularize
    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :return: θᴷ by parameter name, with the actor's dtypes
    :raises ValueError: naming both spaces and what differs, or the first mismatching parameter and both shapes
    """
    for label, theirs, space in (
        ("observation", prior.observation_space, observation_space),
        ("action", prior.action_space, action_space),
    ):
        mine = SpaceSummary.of(space)
        difference = theirs.difference(mine) if theirs is not None else None
        if difference is not None:
            raise ValueError(
                f"Prior {prior.source!r} was trained for {label} space {theirs}, "
                f"but the model's {label} space is {mine}: {difference}"
            )
    names = [name for name, _ in actor.named_parameters()]
    prior_family, actor_family = _actor_family(prior.actor_state), _actor_family(names)
    if prior_family is not None and actor_family is not None and prior_family != actor_family:
        raise ValueError(
            f"Prior {prior.source!r} is {_FAMILY_NAMES[prior_family]}, but the model's actor is "
            f"{_FAMILY_NAMES[actor_family]}: their weights do not correspond, so a weight-space prior must come "
            "from the same kind of actor. Pass kreg_space='actions' to regularize toward its actions instead"
        )
    fitted: dict[str, th.Tensor] = {}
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
        if not bool(th.isfinite(fitted[name]).all()):
            raise ValueError(
                f"Prior {prior.source!r}: parameter {name!r} has values beyond the range of the actor's dtype "
                f"{param.dtype} (they become inf when cast from {tensor.dtype})"
            )
    known = set(names) | {name for name, _ in actor.named_buffers()}
    extra = [name for name in prior.actor_state if name not in known]
    if extra:
        raise ValueError(
            f"Prior {prior.source!r} does not fit the actor: it has parameter {extra[0]!r} "
            f"(shape {tuple(prior.actor_state[extra[0]].shape)}) that the actor lacks; "
            "the prior needs the same actor architecture (net_arch)"
        )
    return fitted


_FAMILY_NAMES = {
    "deterministic": "a DDPG/TD3 actor (deterministic, layers 'mu.*')",
    "gaussian": "a SAC actor (Gaussian, layers 'latent_pi.*', 'mu', 'log_std')",
}


def _actor_family(names: Iterable[str]) -> str | None:
    """Which SB3 actor a set of parameter names belongs to: 'deterministic' (DDPG/TD3), 'gaussian' (SAC) or None."""
    names = list(names)
    if any(name.startswith("latent_pi.") or name.startswith("log_std") for name in names):
        return "gaussian"
    if any(name.startswith("mu.") for name in names):
        return "deterministic"
    return None
