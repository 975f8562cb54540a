"""The resolved config of one run (:class:`RunSpec`), hyperparameter files, and a spec's constructor arguments.

- :func:`load_hyperparams`: the entry of a hyperparameter file (rl-zoo3's format) for one env id.
- :func:`make_spec`: layers of hyperparameters (file entry, experiment, preset, arm, command line) merged
  and validated (:func:`~sb3_kreg.config.hyperparams.check_hyperparams`) into a :class:`RunSpec`, written to
  the run folder as ``config.yml``.
- :func:`model_kwargs`: a spec's hyperparameters as constructor arguments (noise, schedules, classes).

A spec with a prior holds the hash of θᴷ, so a changed prior file makes another run: :func:`make_spec`
loads the prior to hash it (:func:`sb3_kreg.common.prior.load_prior`, imported then, not with this module).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_kreg.config.callbacks import flatten_callbacks
from sb3_kreg.config.hyperparams import (
    ALGOS,
    RUN_KEYS,
    algo_class,
    check_env_id,
    check_gym_packages,
    check_hyperparams,
)
from sb3_kreg.config.ranges import SEED_RANGE, check_range
from sb3_kreg.config.values import (
    REPLAY_BUFFER_CLASSES,
    SCHEDULE_KEYS,
    ConfigError,
    as_dict,
    as_mapping,
    check_keys,
    import_object,
    load_yaml,
    resolve_classes,
    resolve_schedule,
    suggest,
)
from sb3_kreg.registry import controller_name

__all__ = [
    "HYPERPARAMS_DIR",
    "RunSpec",
    "load_hyperparams",
    "make_spec",
    "model_kwargs",
    "resolve_hyperparams_path",
]

#: Shipped hyperparameter files, ``<algo>.yml`` (the repository's top-level ``hyperparams/`` links here).
HYPERPARAMS_DIR = Path(__file__).resolve().parent.parent / "hyperparams"


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one run. Two specs with equal :meth:`identity` give the same run.

    :param algo: algorithm name (:data:`~sb3_kreg.config.hyperparams.ALGOS`).
    :param env: Gymnasium env id.
    :param seed: the run's seed.
    :param hyperparams: validated hyperparameters (:func:`~sb3_kreg.config.hyperparams.check_hyperparams`).
    :param prior_sha256: hash of θᴷ when a prior is set (a changed prior file makes a different run).
    :param origin: where the spec came from (files, experiment, preset, arm); not part of the identity.
    :param gym_packages: packages imported to register :attr:`env` (rl-zoo3's ``--gym-packages``); a resume
        imports them again, once the command line trusts them.
    """

    algo: str
    env: str
    seed: int
    hyperparams: dict[str, Any]
    prior_sha256: str | None = None
    origin: dict[str, Any] = field(default_factory=dict, compare=False)
    gym_packages: tuple[str, ...] = ()

    def identity(self) -> dict[str, Any]:
        """What makes two runs the same: everything but :attr:`origin` (``gym_packages`` only when set, so
        the identity of a run without them is what it always was, and sorted)."""
        identity = {
            "algo": self.algo,
            "env": self.env,
            "seed": self.seed,
            "hyperparams": self.hyperparams,
            "prior_sha256": self.prior_sha256,
        }
        if self.gym_packages:
            identity["gym_packages"] = sorted(self.gym_packages)  # the same run whatever order they were named in
        return identity

    def differences(self, other: RunSpec) -> list[str]:
        """Human-readable differences of the identities, ``"key: mine != theirs"``.

        :param other: the other spec.
        """
        mine, theirs = self.identity(), other.identity()
        out = []
        for key in {**mine, **theirs}:
            if key == "hyperparams":
                names = sorted(set(mine[key]) | set(theirs[key]))
                unset = "(unset)"
                out += [
                    f"{name}: {mine[key].get(name, unset)!r} != {theirs[key].get(name, unset)!r}".replace(
                        repr(unset), unset
                    )
                    for name in names
                    if name not in mine[key] or name not in theirs[key] or mine[key][name] != theirs[key][name]
                ]
            elif mine.get(key) != theirs.get(key):
                out.append(f"{key}: {mine.get(key, '(unset)')!r} != {theirs.get(key, '(unset)')!r}")
        return out

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain data, the content of a run's ``config.yml``."""
        from sb3_kreg import __version__

        data = {**self.identity(), "origin": self.origin, "sb3_kreg_version": __version__}
        if self.gym_packages:
            data["gym_packages"] = list(self.gym_packages)  # imported in the order they were named
        return data

    def to_yaml(self) -> str:
        """The spec as YAML (``config.yml``)."""
        header = "# sb3-kreg run config, as resolved. Resume or redo with: sb3-kreg train --run_dir <this folder>\n"
        return header + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    @classmethod
    def from_dict(cls, data: Any, where: str) -> RunSpec:
        """Read a spec written by :meth:`to_dict`, validating it again.

        :param data: the parsed ``config.yml``.
        :param where: the file, for errors.
        """
        data = as_mapping(data, where)
        keys = ["algo", "env", "seed", "hyperparams", "prior_sha256", "origin", "sb3_kreg_version", "gym_packages"]
        check_keys(data, keys, where)
        for key in ("algo", "env", "seed", "hyperparams"):
            if key not in data:
                raise ConfigError(f"{where}: {key} is missing")
        spec = make_spec(
            data["algo"],
            data["env"],
            data["seed"],
            [(where, as_mapping(data["hyperparams"], f"{where}: hyperparams"))],
            gym_packages=check_gym_packages(data.get("gym_packages"), f"{where}: gym_packages"),
        )
        if data.get("prior_sha256") != spec.prior_sha256:
            raise ConfigError(
                f"{where}: the prior has changed since this run started (sha256 {data.get('prior_sha256')} then, "
                f"{spec.prior_sha256} now)"
            )
        return RunSpec(
            spec.algo,
            spec.env,
            spec.seed,
            spec.hyperparams,
            spec.prior_sha256,
            dict(data.get("origin") or {}),
            spec.gym_packages,
        )

    @classmethod
    def from_file(cls, path: Path) -> RunSpec:
        """Read a ``config.yml``.

        :param path: the file.
        """
        return cls.from_dict(load_yaml(path), str(path))


def resolve_hyperparams_path(algo: str, path: str | os.PathLike | None = None) -> Path:
    """The hyperparameter file to use: ``path``, or the shipped ``<algo>.yml``.

    :param algo: the algorithm's name.
    :param path: a file given by the user, or ``None``.
    """
    if path is not None:
        candidate = Path(path).expanduser()
        if not candidate.is_file():
            what = "is not a regular file" if candidate.exists() else "does not exist"
            raise ConfigError(f"hyperparameter file {str(path)!r} {what}")
        return candidate.resolve()
    algo_class(algo)
    return HYPERPARAMS_DIR / f"{algo}.yml"


def load_hyperparams(path: Path, env_id: str) -> dict[str, Any]:
    """The entry of a hyperparameter file for ``env_id`` (or its ``default`` entry).

    :param path: the file.
    :param env_id: the env id.
    :raises ConfigError: when the file is not a mapping of env ids, or has neither entry.
    """
    data = load_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of env id -> hyperparameters, got {type(data).__name__}")
    key = env_id if env_id in data else "default" if "default" in data else None
    if key is None:
        ids = [str(k) for k in data]
        raise ConfigError(
            f"{path} has no entry for env id {env_id!r} nor a 'default' entry{suggest(env_id, ids)} "
            f"(entries: {ids}); add one, or pass --hyperparams FILE"
        )
    return as_mapping(data[key], f"{path}: {key}")


def _prior_sha(hyperparams: Mapping[str, Any], where: str) -> str | None:
    prior = hyperparams.get("prior")
    if prior is None or controller_name(prior) is not None:  # a controller is code, not weights to hash
        return None
    from sb3_kreg.common.prior import load_prior

    try:
        return load_prior(prior).sha256
    except (ValueError, TypeError, OSError) as error:
        raise ConfigError(f"{where}: prior: {error}") from None


def make_spec(
    algo: Any,
    env: Any,
    seed: Any,
    layers: Sequence[tuple[str, Mapping[str, Any]]],
    origin: Mapping[str, Any] | None = None,
    gym_packages: Sequence[str] = (),
) -> RunSpec:
    """Merge layers of hyperparameters (later layers win) and validate them into a :class:`RunSpec`.

    Each layer's ``callback:`` entries of ours become flat keys first
    (:func:`~sb3_kreg.config.hyperparams.flatten_callbacks`), so that a later layer's ``epoch_steps`` overrides
    an earlier one's ``ScoreCallback`` entry. ``env_kwargs`` and ``score_kwargs`` merge key by key; other keys
    (the other callbacks' list included) are replaced whole.

    :param algo: algorithm name.
    :param env: env id.
    :param seed: seed.
    :param layers: ``(source, mapping)`` pairs, e.g. the file entry, then the experiment, the arm, the CLI.
    :param origin: provenance stored with the spec.
    :param gym_packages: packages to import (trusted ones only) before ``env`` is looked up, recorded in the spec.
    :raises ConfigError: on the first bad value, naming its source.
    """
    if not isinstance(algo, str):
        raise ConfigError(f"algo: expected one of {sorted(ALGOS)}, got {algo!r}")
    algo_class(algo)
    packages = check_gym_packages(gym_packages)
    env = check_env_id(env)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: expected an int >= 0, got {seed!r}")
    check_range(seed, SEED_RANGE, "seed")
    merged: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for source, layer in layers:
        for key, value in flatten_callbacks(layer, source).items():
            if key in ("env_kwargs", "score_kwargs") and isinstance(merged.get(key), dict):
                value = {**merged[key], **as_dict(value, f"{source}: {key}")}
            merged[key] = copy.deepcopy(value)
            sources[key] = source
    hyperparams = check_hyperparams(algo, merged, env, sources)
    prior_sha = _prior_sha(hyperparams, sources.get("prior", ""))
    return RunSpec(algo, env, seed, hyperparams, prior_sha, dict(origin or {}), packages)


# --- from a spec to constructor arguments -----------------------------------------------------------


def model_kwargs(spec: RunSpec, n_actions: int) -> dict[str, Any]:
    """The constructor arguments of a spec: its constructor keys, with ``action_noise`` built from
    ``noise_type``/``noise_std``, ``"lin_<x>"`` schedules, class names (in ``policy_kwargs`` and
    ``replay_buffer_class``) and ``train_freq`` tuples resolved.

    :param spec: the spec.
    :param n_actions: the action dimension (for the noise).
    """
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    kwargs = {key: copy.deepcopy(value) for key, value in spec.hyperparams.items() if key not in RUN_KEYS}
    for key in SCHEDULE_KEYS:
        if key in kwargs:
            kwargs[key] = resolve_schedule(kwargs[key])
    if "policy_kwargs" in kwargs:
        kwargs["policy_kwargs"] = resolve_classes(kwargs["policy_kwargs"])
    if isinstance(kwargs.get("replay_buffer_class"), str):
        kwargs["replay_buffer_class"] = import_object(REPLAY_BUFFER_CLASSES[kwargs["replay_buffer_class"]])
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type = spec.hyperparams.get("noise_type")
    if noise_type is not None:
        std = np.asarray(spec.hyperparams["noise_std"], dtype=np.float64)
        if std.ndim == 1 and std.size != n_actions:
            raise ConfigError(f"noise_std has {std.size} values, the action space {n_actions} dimensions")
        sigma = np.broadcast_to(std, (n_actions,)).copy()
        noise_class = NormalActionNoise if noise_type == "normal" else OrnsteinUhlenbeckActionNoise
        kwargs["action_noise"] = noise_class(mean=np.zeros(n_actions), sigma=sigma)
    return kwargs
