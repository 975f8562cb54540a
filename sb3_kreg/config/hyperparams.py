"""The hyperparameters of one run: the algorithm's constructor arguments and the keys the runner consumes.

**Hyperparameter file.** One entry per env id (or ``default``), in rl-zoo3's format: rl-zoo3's own loader
reads our files as they are. Keys the loader consumes itself (:data:`RUN_KEYS`): ``n_timesteps``, ``policy``,
``n_envs``, ``normalize`` (false only), ``env_kwargs``, ``noise_type``/``noise_std`` and ``callback``. Every
other key is an argument of the algorithm's constructor (``gamma``, ``kreg_coef``, ``prior``, ...), checked
against its signature and type hints (:func:`check_hyperparams`); unknown keys are an error naming the
closest valid key.

**Callbacks.** Scoring and demonstrations are rl-zoo3 ``callback:`` entries, e.g.
``- sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 2000, score: bipedal}`` and
``- sb3_kreg.callbacks.DemonstrationCallback: {n_steps: 10000}``. Internally (in a run's ``config.yml``, in
experiment files, presets and ``--set``) their arguments are flat keys
(:data:`~sb3_kreg.config.callbacks.CALLBACK_KEYS`): ``epoch_steps``, ``n_eval_episodes``, ``eval_seed``,
``score``, ``score_kwargs``, ``eval_env_kwargs``, and ``demonstrations``, ``demonstrator`` (the demonstration
callback's ``n_steps`` and ``demonstrator``). :func:`~sb3_kreg.config.callbacks.flatten_callbacks` is the one
place that maps the entries to the keys, so both spellings give the same run (and the same
:meth:`~sb3_kreg.config.spec.RunSpec.identity`). Other ``callback:`` entries must be registered callbacks
(:data:`sb3_kreg.registry.CALLBACKS`) or classes of modules trusted with ``--trust-module``; they stay in
``callback`` and the runner adds them to its own.

Validation imports nothing at import time beyond :mod:`sb3_kreg.registry`: the score (to check its
arguments, :mod:`sb3_kreg.evaluation`), the shipped priors' folder (:mod:`sb3_kreg.common.prior`) and the
algorithm classes are imported when :func:`check_hyperparams` needs them.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_kreg.config.callbacks import flatten_callbacks, other_callbacks
from sb3_kreg.config.ranges import (
    MAX_EPISODE_STEPS_RANGE,
    NET_ARCH_MAX_LAYERS,
    NET_ARCH_RANGE,
    NUMERIC_RANGES,
    check_range,
)
from sb3_kreg.config.values import (
    REPLAY_BUFFER_CLASSES,
    SCHEDULE_KEYS,
    ConfigError,
    as_dict,
    check_value,
    constructor_hints,
    import_object,
    non_empty_str,
    non_negative_int,
    optional_dict,
    positive_int,
    schedule_start,
    suggest,
)
from sb3_kreg.evaluation_defaults import DEFAULT_EVAL_SEED, default_demonstrator, default_score
from sb3_kreg.registry import CONTROLLERS, check_registered, controller_name

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = [
    "ALGOS",
    "DEMONSTRATORS",
    "RESERVED_KEYS",
    "RUN_DEFAULTS",
    "RUN_KEYS",
    "UNSUPPORTED_KEYS",
    "GymPackageError",
    "algo_class",
    "check_env_id",
    "check_gym_packages",
    "check_hyperparams",
]

#: Algorithms by the name configs and the CLI use: ``module:class``, imported on demand.
ALGOS: dict[str, str] = {
    "kreg_ddpg": "sb3_kreg.kreg_ddpg:KRegDDPG",
    "kreg_td3": "sb3_kreg.kreg_td3:KRegTD3",
    "kreg_sac": "sb3_kreg.kreg_sac:KRegSAC",
    "ddpg": "stable_baselines3:DDPG",
    "td3": "stable_baselines3:TD3",
}

#: Demonstrators for ``demonstrator:`` by name (a ``"module:attribute"`` path is accepted too).
DEMONSTRATORS: dict[str, str] = {name.replace("-", "_"): path for name, path in CONTROLLERS.items()}

NOISE_TYPES = ("normal", "ornstein-uhlenbeck")


# --- algorithms and their arguments ---------------------------------------------------------------------


def algo_class(algo: str) -> type[BaseAlgorithm]:
    """The algorithm class of a name in :data:`ALGOS`.

    :param algo: a name of :data:`ALGOS` (``"kreg_ddpg"``, ``"kreg_td3"``, ``"ddpg"``, ``"td3"``).
    :raises ConfigError: for an unknown name, suggesting the closest.
    """
    if algo not in ALGOS:
        raise ConfigError(f"unknown algo {algo!r}{suggest(algo, list(ALGOS))} (expected one of {sorted(ALGOS)})")
    return import_object(ALGOS[algo])


#: Constructor arguments a config may not set, and why.
RESERVED_KEYS: dict[str, str] = {
    "env": "is the env id: give it as the run's env (--env), not as a hyperparameter",
    "seed": "is set per run (--seed, or an experiment's seeds), not as a hyperparameter",
    "action_noise": "is built from noise_type and noise_std",
    "tensorboard_log": "is set by the runner (the run folder's tb/)",
    "verbose": "is set by the runner",
    "_init_setup_model": "is internal to SB3",
}

#: rl-zoo3 keys this package does not support, and why.
UNSUPPORTED_KEYS: dict[str, str] = {
    "frame_stack": "is not supported (the paper's tasks have state observations)",
    "env_wrapper": "is not supported: register a Gymnasium id with the wrapper instead",
    "vec_env_wrapper": "is not supported",
    "hyperparams": "is not a hyperparameter key (hyperparameter entries are flat mappings)",
}


# --- the keys the runner consumes --------------------------------------------------------------------


def _n_envs(value: Any, where: str) -> int:
    return positive_int(value, where)


def _normalize(value: Any, where: str) -> bool:
    if value is not False:
        raise ConfigError(
            f"{where}: only normalize: false is supported, got {value!r}: the knowledge regularizer compares "
            "actor weights, which are only comparable under the same observation scaling as the prior's"
        )
    return False


def _noise_type(value: Any, where: str) -> str | None:
    if value is not None and value not in NOISE_TYPES:
        suggestion = suggest(value, NOISE_TYPES) if isinstance(value, str) else ""
        raise ConfigError(f"{where}: expected one of {list(NOISE_TYPES)} or null, got {value!r}{suggestion}")
    return value


def _non_negative_float(value: Any) -> bool:
    """Whether ``value`` is a finite number >= 0 that a float holds."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value)) and value >= 0
    except OverflowError:  # an int too large for a float
        return False


def _noise_std(value: Any, where: str) -> float | list[float]:
    if _non_negative_float(value):
        return float(value)
    if isinstance(value, list) and value and all(_non_negative_float(v) for v in value):
        return [float(v) for v in value]
    raise ConfigError(f"{where}: expected a float >= 0 or a list of them (one per action), got {value!r}")


#: Keys consumed by the runner (not passed to the constructor), with their checks.
RUN_KEYS: dict[str, Callable[[Any, str], Any]] = {
    "n_timesteps": positive_int,
    "policy": non_empty_str,
    "n_envs": _n_envs,
    "normalize": _normalize,
    "env_kwargs": as_dict,
    "noise_type": _noise_type,
    "noise_std": _noise_std,
    "epoch_steps": positive_int,
    "n_eval_episodes": positive_int,
    "eval_seed": non_negative_int,
    "score": non_empty_str,
    "score_kwargs": as_dict,
    "eval_env_kwargs": optional_dict,
    "demonstrations": non_negative_int,
    "demonstrator": non_empty_str,
    "callback": other_callbacks,
}

#: Defaults of the runner's keys (``score`` and ``demonstrator`` default by env, see :func:`check_hyperparams`).
RUN_DEFAULTS: dict[str, Any] = {
    "policy": "MlpPolicy",
    "env_kwargs": {},
    "epoch_steps": 10_000,
    "n_eval_episodes": 10,
    "eval_seed": DEFAULT_EVAL_SEED,
    "score_kwargs": {},
    "demonstrations": 0,
}


def check_env_id(env_id: Any, where: str = "env") -> str:
    """Check that a Gymnasium id is registered (the ``sb3_kreg/`` ids included).

    :param env_id: the id.
    :param where: how to name it in errors.
    :raises ConfigError: naming the closest registered ids.
    """
    import gymnasium as gym

    import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ ids)

    if not isinstance(env_id, str) or not env_id:
        raise ConfigError(f"{where}: expected a Gymnasium env id (string), got {env_id!r}")
    if env_id not in gym.registry:
        matches = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(repr(m) for m in matches)}?" if matches else ""
        raise ConfigError(
            f"{where}: unknown env id {env_id!r}{hint} (an env of another package is registered when that package "
            "is imported: --gym_packages PACKAGE)"
        )
    return env_id


class GymPackageError(ConfigError):
    """A config's ``gym_packages`` that cannot be imported: a bad name, an untrusted or a failing package."""


def check_gym_packages(value: Any, where: str = "gym_packages") -> tuple[str, ...]:
    """Import the packages a config names to register its envs (:func:`sb3_kreg.registry.import_gym_packages`:
    only trusted ones).

    :param value: a list of module names (``None``: none).
    :param where: how to name it in errors.
    :return: the names, without repeats.
    :raises GymPackageError: for a bad or untrusted name (nothing is imported then), or one that cannot be
        imported.
    """
    from sb3_kreg.registry import import_gym_packages

    if value is None:
        return ()
    if not isinstance(value, (list, tuple)):
        raise GymPackageError(f"{where}: expected a list of Python module names, got {type(value).__name__} {value!r}")
    try:
        return import_gym_packages(value, where)
    except (ValueError, ImportError) as error:
        raise GymPackageError(str(error)) from None


def _check_replay_buffer_class(value: Any, where: str) -> str | None:
    """A replay buffer's name from :data:`REPLAY_BUFFER_CLASSES` (kept as the name; built by ``model_kwargs``)."""
    if value is None or (isinstance(value, str) and value in REPLAY_BUFFER_CLASSES):
        return value
    shown = f"{type(value).__name__} {value!r}"
    raise ConfigError(
        f"{where}: expected one of {sorted(REPLAY_BUFFER_CLASSES)} or null, got {shown}"
        f"{suggest(value, list(REPLAY_BUFFER_CLASSES)) if isinstance(value, str) else ''}"
    )


def _check_prior(value: Any, where: str) -> str | None:
    from sb3_kreg.common.prior import SHIPPED_PRIORS_DIR, shipped_priors

    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ConfigError(
            f"{where}: expected a path to a .zip/.pth file, a shipped prior name or a controller, got "
            f"{type(value).__name__} {value!r}"
        )
    named = controller_name(value)  # an action-space prior: a registered controller or a trusted module's
    if named is not None:
        try:
            check_registered(named, CONTROLLERS, "controller")
        except ValueError as error:
            raise ConfigError(f"{where}: {error}") from None
        return named
    looks_like_name = "/" not in value and os.sep not in value and not value.endswith((".zip", ".pth"))
    if looks_like_name:
        if (SHIPPED_PRIORS_DIR / f"{value}.pth").is_file():
            return value
        raise ConfigError(
            f"{where}: shipped prior {value!r} is not installed (installed: {shipped_priors() or 'none'}; "
            f"expected {SHIPPED_PRIORS_DIR / (value + '.pth')}): pass a prior file instead, e.g. "
            "--prior runs/<source-run>/final_model.zip"
        )
    path = Path(value).expanduser()
    if path.exists() and not path.is_file():
        kind = "a directory" if path.is_dir() else "not a regular file"
        raise ConfigError(f"{where}: prior {value!r} is {kind} (expected an SB3 .zip or a .pth file)")
    if not path.is_file():
        raise ConfigError(f"{where}: prior file {value!r} does not exist (expected an SB3 .zip or a .pth file)")
    return str(path.resolve())


def check_hyperparams(
    algo: str, hyperparams: Mapping[str, Any], env_id: str, sources: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """Validate a merged hyperparameter mapping and fill in the runner's defaults.

    :param algo: the algorithm's name (:data:`ALGOS`).
    :param hyperparams: the mapping.
    :param env_id: the run's env id (for env-dependent defaults: the walker's score and demonstrator).
    :param sources: where each key came from, for error messages (default: ``"hyperparams"``).
    :return: the normalized mapping (plain YAML data), with defaults of :data:`RUN_DEFAULTS` filled in.
    :raises ConfigError: on the first bad key or value, naming it and what was expected.
    """
    cls = algo_class(algo)
    hints = constructor_hints(cls)
    constructor_keys = [k for k in hints if k not in RESERVED_KEYS and k not in ("policy", "env")]
    valid = sorted(set(RUN_KEYS) | set(constructor_keys))
    sources = sources or {}

    def where(key: str) -> str:
        return f"{sources.get(key, 'hyperparams')}: {key}"

    out: dict[str, Any] = {}
    for key in hyperparams:
        if not isinstance(key, str):
            raise ConfigError(f"hyperparams: keys must be strings, got {key!r}")
    hyperparams = flatten_callbacks(hyperparams, sources.get("callback", "hyperparams"))
    for key, value in hyperparams.items():
        if not isinstance(key, str):
            raise ConfigError(f"hyperparams: keys must be strings, got {key!r}")
        if key in RESERVED_KEYS:
            raise ConfigError(f"{where(key)} {RESERVED_KEYS[key]}")
        if key in UNSUPPORTED_KEYS:
            raise ConfigError(f"{where(key)} {UNSUPPORTED_KEYS[key]}")
        if key not in valid:
            others = [name for name in ALGOS if name != algo and key in constructor_hints(algo_class(name))]
            elsewhere = f"; it is an argument of algo {others[0]!r}" if others else ""
            raise ConfigError(
                f"{sources.get(key, 'hyperparams')}: unknown key {key!r}{suggest(key, valid)} "
                f"(not a key of the loader nor an argument of {cls.__name__}, algo {algo!r}{elsewhere})"
            )
        if key in RUN_KEYS:
            out[key] = RUN_KEYS[key](value, where(key))
        elif key == "prior":
            out[key] = _check_prior(value, where(key))
        elif key == "replay_buffer_class":
            out[key] = _check_replay_buffer_class(value, where(key))
        else:
            out[key] = check_value(value, hints[key], where(key))
    for key, default in RUN_DEFAULTS.items():
        out.setdefault(key, copy.deepcopy(default))

    if "n_timesteps" not in out:
        raise ConfigError(f"hyperparams for {env_id!r}: n_timesteps is missing (the training budget in env steps)")
    policy_aliases = getattr(cls, "policy_aliases", {})
    if out["policy"] not in policy_aliases:
        raise ConfigError(
            f"{where('policy')}: unknown policy {out['policy']!r}{suggest(out['policy'], list(policy_aliases))} "
            f"(expected one of {sorted(policy_aliases)})"
        )
    n_envs = out.get("n_envs", 1)
    if out["epoch_steps"] % n_envs:
        raise ConfigError(
            f"{where('n_envs')}: epoch_steps ({out['epoch_steps']}) is not a multiple of n_envs ({n_envs}): the "
            "envs step together, so every epoch must end after a whole number of steps of all of them"
        )
    train_freq = out.get("train_freq")
    if n_envs > 1 and isinstance(train_freq, list) and train_freq[1:] == ["episode"]:
        raise ConfigError(
            f"{where('train_freq')}: train_freq {train_freq} counts episodes, which SB3 trains on with one env only, "
            f"got n_envs {n_envs}: count steps ([{train_freq[0]}, step]) or use n_envs: 1"
        )
    if n_envs > 1 and out["demonstrations"] > 0:
        raise ConfigError(
            f"{where('demonstrations')}: demonstrations need n_envs: 1 (the demonstrator fills a replay buffer of "
            f"one env), got n_envs {n_envs}"
        )
    if out["n_timesteps"] % out["epoch_steps"]:
        raise ConfigError(
            f"{where('n_timesteps')}: {out['n_timesteps']} is not a multiple of epoch_steps ({out['epoch_steps']}): "
            "every epoch, the last one included, must end with a score"
        )
    if "noise_std" in out and out.get("noise_type") is None:
        raise ConfigError(f"{where('noise_std')}: noise_std is set but noise_type is not (expected 'normal')")
    if out.get("noise_type") is not None and "noise_std" not in out:
        raise ConfigError(f"{where('noise_type')}: noise_type needs noise_std")
    if "score" not in out:
        score = default_score(env_id)
        if score is None:
            raise ConfigError(
                f"hyperparams for {env_id!r}: score is missing; the default 'bipedal' only fits BipedalWalker envs "
                "(e.g. score: normalized_return with score_kwargs: {low: -1600, high: -150} for Pendulum)"
            )
        out["score"] = score
    from sb3_kreg.evaluation import make_score

    try:
        make_score(out["score"], out["score_kwargs"])
    except (ValueError, TypeError, ImportError, AttributeError) as error:
        raise ConfigError(f"{where('score')}: {error}") from None
    if out["demonstrations"] > 0:
        if "demonstrator" not in out:
            demonstrator = default_demonstrator(env_id)
            if demonstrator is None:
                raise ConfigError(
                    f"{where('demonstrations')}: demonstrations need a demonstrator for {env_id!r} "
                    "(the default 'bipedal_heuristic' only fits BipedalWalker envs)"
                )
            out["demonstrator"] = demonstrator
        buffer_size = out.get("buffer_size", 1_000_000)
        if out["demonstrations"] > buffer_size:
            raise ConfigError(
                f"{where('demonstrations')}: {out['demonstrations']} demonstrations exceed buffer_size {buffer_size}"
            )
    if "demonstrator" in out:
        name = out["demonstrator"]
        try:
            check_registered(name, DEMONSTRATORS, "demonstrator")
        except ValueError as error:
            raise ConfigError(f"{where('demonstrator')}: {error}{suggest(name, list(DEMONSTRATORS))}") from None
    named = controller_name(out.get("prior"))
    if named is not None and out.get("kreg_space", "weights") != "actions":
        raise ConfigError(
            f"{where('prior')}: {named!r} is a controller, a prior for kreg_space: actions only (the weight-space "
            f"regularizer needs θᴷ, a file of the actor's architecture: sb3-kreg clone-prior {named} --name ... "
            "writes one)"
        )
    for key in SCHEDULE_KEYS:
        if isinstance(out.get(key), (int, float)) and not math.isfinite(out[key]):
            raise ConfigError(f"{where(key)}: expected a finite number, got {out[key]!r}")
    _check_ranges(out, where)
    return dict(sorted(out.items()))


def _check_net_arch(value: Any, where: str) -> None:
    layers = value if isinstance(value, list) else None
    if isinstance(value, dict):
        for key, sizes in value.items():
            _check_net_arch(sizes, f"{where}.{key}")
        return
    if layers is None:
        raise ConfigError(f"{where}: expected a list of layer sizes (ints >= 1) or a dict of them, got {value!r}")
    if len(layers) > NET_ARCH_MAX_LAYERS:
        raise ConfigError(f"{where}: expected at most {NET_ARCH_MAX_LAYERS} layers, got {len(layers)}")
    for size in layers:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ConfigError(f"{where}: layer sizes must be ints >= 1, got {size!r} in {layers}")
        check_range(size, NET_ARCH_RANGE, f"{where}: layer size")


_DEVICES = ("auto", "cpu", "cuda", "cuda:<index>", "mps")


def _check_device(value: Any, where: str) -> None:
    """Refuse a torch device that torch cannot parse, or that this machine does not have."""
    import torch as th

    if isinstance(value, th.device):
        value = str(value)
    if value == "auto":
        return
    expected = f"one of {', '.join(map(repr, _DEVICES))}"
    try:
        device = th.device(value)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"{where}: expected a torch device, {expected}, got {value!r}") from None
    if device.type == "cpu":
        return
    if device.type == "cuda":
        count = th.cuda.device_count() if th.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(
                f"{where}: {value!r} needs a CUDA GPU and this machine has none: use 'cpu', or 'auto' (a GPU where "
                "there is one)"
            )
        if device.index is not None and device.index >= count:
            raise ConfigError(
                f"{where}: {value!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}"
            )
        return
    if device.type == "mps":
        if not (hasattr(th.backends, "mps") and th.backends.mps.is_available()):
            raise ConfigError(f"{where}: {value!r} needs Apple's MPS and this machine has none: use 'cpu' or 'auto'")
        return
    raise ConfigError(f"{where}: expected {expected}, got {value!r} (a {device.type} device cannot train SB3 models)")


def _check_auto(value: Any, key: str, where: str) -> None:
    """SAC's ``ent_coef`` (``'auto'``, ``'auto_<initial value>'`` or a number) and ``target_entropy``
    (``'auto'`` or a number)."""
    if not isinstance(value, str):
        check_range(value, NUMERIC_RANGES[key], where)
        return
    if value == "auto":
        return
    head, _, initial = value.partition("_")
    if key == "ent_coef" and head == "auto" and initial:
        try:
            number = float(initial)
        except ValueError:
            number = math.nan
        if NUMERIC_RANGES[key].contains(number):
            return
    shown = "'auto', 'auto_<initial value in (0, 100]>' or " if key == "ent_coef" else "'auto' or "
    raise ConfigError(f"{where}: expected {shown}{NUMERIC_RANGES[key].describe()}, got {value!r}")


def _check_episode_steps(kwargs: Any, where: str) -> None:
    """``max_episode_steps`` of ``env_kwargs``/``eval_env_kwargs`` (``gym.make``'s argument): an episode that
    never ends would stall the first evaluation."""
    if isinstance(kwargs, dict) and "max_episode_steps" in kwargs:
        steps = kwargs["max_episode_steps"]
        if steps is not None:
            if isinstance(steps, bool) or not isinstance(steps, int):
                raise ConfigError(f"{where}: max_episode_steps: expected an int or null, got {steps!r}")
            check_range(steps, MAX_EPISODE_STEPS_RANGE, f"{where}: max_episode_steps")


def _check_ranges(out: Mapping[str, Any], where: Callable[[str], str]) -> None:
    """Refuse values of the right type that cannot train or would not finish (a batch of 0, a discount
    above 1, an evaluation of 10¹² episodes: :data:`~sb3_kreg.config.ranges.NUMERIC_RANGES`)."""
    for key, allowed in NUMERIC_RANGES.items():
        if key not in out or key in ("ent_coef", "target_entropy"):
            continue
        value = out[key]
        if key == "train_freq" and isinstance(value, list):
            value = value[0]
        start = schedule_start(value) if key in SCHEDULE_KEYS else None
        if start is not None:
            check_range(start, allowed, f"{where(key)}: the schedule's start")
        for item in value if isinstance(value, list) else [value]:
            check_range(item, allowed, where(key))
    for key in ("ent_coef", "target_entropy"):
        if key in out:
            _check_auto(out[key], key, where(key))
    if "device" in out:
        _check_device(out["device"], where("device"))
    for key in ("env_kwargs", "eval_env_kwargs"):
        _check_episode_steps(out.get(key), where(key))
    train_freq = out.get("train_freq")
    if isinstance(train_freq, list) and train_freq[1] not in ("step", "episode"):
        raise ConfigError(f"{where('train_freq')}: the unit must be 'step' or 'episode', got {train_freq[1]!r}")
    policy_kwargs = out.get("policy_kwargs")
    if isinstance(policy_kwargs, dict) and "net_arch" in policy_kwargs:
        _check_net_arch(policy_kwargs["net_arch"], f"{where('policy_kwargs')}: net_arch")
    if "step" in out:
        from sb3_kreg.common.kreg_mixin import STEPS

        if out["step"] not in STEPS:
            raise ConfigError(f"{where('step')}: expected one of {', '.join(map(repr, STEPS))}, got {out['step']!r}")
