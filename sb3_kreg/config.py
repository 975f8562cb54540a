"""Configuration: zoo-style hyperparameter files, experiment files and the resolved config of one run.

- :func:`parse_literal`: read ``"dict(net_arch=[400, 300])"`` and other Python literals without ``eval``.
- :func:`load_hyperparams`: the entry of a hyperparameter file (rl-zoo3's format) for one env id.
- :func:`check_hyperparams`: validate keys and types of a hyperparameter mapping against the algorithm's
  constructor; unknown keys are an error naming the closest valid key.
- :class:`RunSpec`: everything that defines one run (algorithm, env id, seed, hyperparameters); written to
  the run folder as ``config.yml``.
- :func:`make_spec`: layers of hyperparameters (file entry, experiment, preset, arm, command line) merged
  and validated into a :class:`RunSpec`.
- :class:`Experiment` and :func:`load_experiment`: an experiment file (arms × seeds, presets).
- :func:`model_kwargs`: a spec's hyperparameters as constructor arguments (noise, schedules, classes).

**Hyperparameter file.** One entry per env id (or ``default``), in rl-zoo3's format: rl-zoo3's own loader
reads our files as they are. Keys the loader consumes itself (:data:`RUN_KEYS`): ``n_timesteps``, ``policy``,
``n_envs``, ``normalize`` (false only), ``env_kwargs``, ``noise_type``/``noise_std`` and ``callback``. Every
other key is an argument of the algorithm's constructor (``gamma``, ``kreg_coef``, ``prior``, ...), checked
against its signature and type hints.

**Callbacks.** Scoring and demonstrations are rl-zoo3 ``callback:`` entries, e.g.
``- sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 2000, score: bipedal}`` and
``- sb3_kreg.callbacks.DemonstrationCallback: {n_steps: 10000}``. Internally (in a run's ``config.yml``, in
experiment files, presets and ``--set``) their arguments are flat keys (:data:`CALLBACK_KEYS`):
``epoch_steps``, ``n_eval_episodes``, ``eval_seed``, ``score``, ``score_kwargs``, ``eval_env_kwargs``, and
``demonstrations``, ``demonstrator`` (the demonstration callback's ``n_steps`` and ``demonstrator``).
:func:`flatten_callbacks` is the one place that maps the entries to the keys, so both spellings give the
same run (and the same :meth:`RunSpec.identity`). Other ``callback:`` entries must be registered callbacks
(:data:`sb3_kreg.registry.CALLBACKS`) or classes of modules trusted with ``--trust-module``; they stay in
``callback`` and the runner adds them to its own.

YAML reads ``1e-3`` (no dot) as a string: write ``1.0e-3`` or ``!!float 1e-3``. Strings ``"dict(...)"`` are
parsed as literals (:func:`parse_literal`), never evaluated; ``nn.ReLU``-style names are allowed for
activation functions and optimizers. ``"lin_<value>"`` is a linear schedule from ``value`` to 0 for
schedule arguments (``learning_rate``, ``kreg_coef``).

Example:

>>> parse_literal("dict(net_arch=[400, 300], activation_fn=nn.ReLU)")
{'net_arch': [400, 300], 'activation_fn': 'nn.ReLU'}
"""

from __future__ import annotations

import ast
import copy
import difflib
import importlib
import math
import os
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from sb3_kreg.registry import CALLBACKS, check_callback, check_registered
from sb3_kreg.safe_yaml import YamlError, load_yaml_file, load_yaml_text

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = [
    "ALGOS",
    "CALLBACK_KEYS",
    "DEMONSTRATORS",
    "EXPERIMENTS_DIR",
    "HYPERPARAMS_DIR",
    "RUN_KEYS",
    "ConfigError",
    "Experiment",
    "LinearSchedule",
    "Preset",
    "RunSpec",
    "algo_class",
    "check_env_id",
    "check_hyperparams",
    "flatten_callbacks",
    "load_experiment",
    "load_hyperparams",
    "load_yaml",
    "make_spec",
    "model_kwargs",
    "parse_assignment",
    "parse_literal",
    "resolve_experiment_path",
    "resolve_hyperparams_path",
]

PACKAGE_DIR = Path(__file__).resolve().parent
#: Shipped hyperparameter files, ``<algo>.yml`` (the repository's top-level ``hyperparams/`` links here).
HYPERPARAMS_DIR = PACKAGE_DIR / "hyperparams"
#: Shipped experiment files, ``<name>.yml`` (``fig2``, ``fig3``, ``fig4``).
EXPERIMENTS_DIR = PACKAGE_DIR / "experiments"

#: Algorithms by the name configs and the CLI use: ``module:class``, imported on demand.
ALGOS: dict[str, str] = {
    "kreg_ddpg": "sb3_kreg.kreg_ddpg:KRegDDPG",
    "kreg_td3": "sb3_kreg.kreg_td3:KRegTD3",
    "kreg_sac": "sb3_kreg.kreg_sac:KRegSAC",
    "ddpg": "stable_baselines3:DDPG",
    "td3": "stable_baselines3:TD3",
}

#: Demonstrators for ``demonstrator:`` by name (a ``"module:attribute"`` path is accepted too).
DEMONSTRATORS: dict[str, str] = {"bipedal_heuristic": "sb3_kreg.demonstrations:BipedalHeuristic"}

NOISE_TYPES = ("normal", "ornstein-uhlenbeck")


class ConfigError(ValueError):
    """A bad configuration. The message names the bad value, where it came from and what was expected."""


# --- literals ------------------------------------------------------------------------------------------

#: Class names a literal may contain, by canonical spelling; ``th.``/``torch.`` prefixes are accepted too.
ALLOWED_CLASSES: dict[str, str] = {
    **{f"nn.{name}": f"torch.nn:{name}" for name in ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid")},
    **{f"th.optim.{name}": f"torch.optim:{name}" for name in ("Adam", "AdamW", "SGD", "RMSprop")},
}
_CLASS_KEYS = ("activation_fn", "optimizer_class")


def _canonical_class_name(dotted: str) -> str | None:
    for prefix in ("torch.", "th.", ""):
        if dotted.startswith(prefix):
            rest = dotted[len(prefix) :]
            for candidate in (rest, f"th.{rest}"):
                if candidate in ALLOWED_CLASSES:
                    return candidate
    return None


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def _literal(node: ast.AST, text: str, where: str) -> Any:
    def fail(what: str) -> ConfigError:
        return ConfigError(
            f"{where}: {what} in {text!r}: only literals (numbers, strings, True/False/None, lists, dicts), "
            f"dict(key=value, ...) and the names {sorted(ALLOWED_CLASSES)} are allowed"
        )

    if isinstance(node, ast.Constant):
        if isinstance(node.value, (bytes, complex)) or node.value is Ellipsis:
            raise fail(f"{type(node.value).__name__} constant")
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        operand = _literal(node.operand, text, where)
        if isinstance(operand, bool) or not isinstance(operand, (int, float)):
            raise fail("a sign before a non-number")
        return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, (ast.List, ast.Tuple)):
        return [_literal(element, text, where) for element in node.elts]
    if isinstance(node, ast.Dict):
        result: dict[str, Any] = {}
        for key_node, value_node in zip(node.keys, node.values, strict=True):
            if key_node is None:
                raise fail("'**' unpacking")
            key = _literal(key_node, text, where)
            if not isinstance(key, str):
                raise fail(f"non-string key {key!r}")
            result[key] = _literal(value_node, text, where)
        return result
    if isinstance(node, ast.Call):
        if not (isinstance(node.func, ast.Name) and node.func.id == "dict") or node.args:
            raise fail(f"call of {_dotted(node.func) or 'an expression'}")
        result = {}
        for keyword in node.keywords:
            if keyword.arg is None:
                raise fail("'**' unpacking")
            result[keyword.arg] = _literal(keyword.value, text, where)
        return result
    dotted = _dotted(node)
    if dotted is not None:
        canonical = _canonical_class_name(dotted)
        if canonical is None:
            raise fail(f"name {dotted!r}")
        return canonical
    raise fail(f"a {type(node).__name__} expression")


def parse_literal(text: str, where: str = "value") -> Any:
    """Parse a Python literal such as ``"dict(net_arch=[400, 300])"`` with :mod:`ast`, never evaluating it.

    Tuples become lists (YAML has no tuples); class names such as ``nn.ReLU`` become their canonical
    spelling as a string (see :data:`ALLOWED_CLASSES`), resolved only when the model is built.

    :param text: the literal.
    :param where: how to name the value in errors.
    :return: plain data (dict, list, str, int, float, bool, None).
    :raises ConfigError: on a syntax error or anything that is not a literal.
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise ConfigError(f"{where}: cannot parse {text!r}: {error.msg}") from None
    return _literal(tree.body, text, where)


_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def parse_assignment(text: str, where: str = "--set") -> tuple[str, Any]:
    """Parse a command-line ``key=value``; the value is read as YAML (``0.1``, ``true``, ``[16]``, ``null``),
    as a number (``1e-3``), or as a literal (``dict(net_arch=[16])``).

    :param text: ``key=value``.
    :param where: the option, for errors.
    :return: the key and the parsed value.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"{where}: expected key=value, got {text!r}")
    raw = raw.strip()
    if raw.startswith("dict("):
        return key, parse_literal(raw, f"{where} {key}")
    if _NUMBER.match(raw):
        number = float(raw)
        return key, int(raw) if re.fullmatch(r"[+-]?\d+", raw) else number
    try:
        value = load_yaml_text(raw, f"{where} {key}") if raw else ""
    except YamlError as error:
        raise ConfigError(f"{where} {key}: cannot read {raw!r} as YAML ({error})") from None
    return key, value


# --- YAML --------------------------------------------------------------------------------------------


def load_yaml(path: Path) -> Any:
    """Read a YAML file safely (bounded size, depth and aliases, no duplicate keys: :mod:`sb3_kreg.safe_yaml`).

    :param path: the file.
    :raises ConfigError: if it is missing, not UTF-8 text or not valid YAML (naming the line and column).
    """
    try:
        return load_yaml_file(path)
    except YamlError as error:
        raise ConfigError(str(error)) from None


def _suggest(key: str, valid: Sequence[str]) -> str:
    matches = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.6)
    return f"; did you mean {matches[0]!r}?" if matches else ""


def _check_keys(mapping: Mapping[str, Any], valid: Sequence[str], where: str) -> None:
    for key in mapping:
        if key not in valid:
            raise ConfigError(f"{where}: unknown key {key!r}{_suggest(str(key), valid)} (valid keys: {sorted(valid)})")


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a mapping of key: value, got {type(value).__name__} {value!r}")
    for key in value:
        if not isinstance(key, str):
            raise ConfigError(f"{where}: keys must be strings, got {key!r}")
    return dict(value)


# --- algorithms and their arguments ---------------------------------------------------------------------


def _import(path: str) -> Any:
    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)


def algo_class(algo: str) -> type[BaseAlgorithm]:
    """The algorithm class of a name in :data:`ALGOS`.

    :param algo: a name of :data:`ALGOS` (``"kreg_ddpg"``, ``"kreg_td3"``, ``"ddpg"``, ``"td3"``).
    :raises ConfigError: for an unknown name, suggesting the closest.
    """
    if algo not in ALGOS:
        raise ConfigError(f"unknown algo {algo!r}{_suggest(algo, list(ALGOS))} (expected one of {sorted(ALGOS)})")
    return _import(ALGOS[algo])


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


def _constructor_hints(cls: type) -> dict[str, Any]:
    """Each settable constructor argument and its type hint (``Any`` where the hint cannot be resolved)."""
    import inspect

    init = cls.__init__  # type: ignore[misc]
    signature = inspect.signature(init)
    hints: dict[str, Any] = {}
    for name, parameter in signature.parameters.items():
        if name == "self" or parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
            continue
        annotation = init.__annotations__.get(name, Any)

        def stub() -> None: ...

        stub.__annotations__ = {"value": annotation}
        try:
            hints[name] = typing.get_type_hints(stub, globalns=init.__globals__)["value"]
        except Exception:
            hints[name] = Any
    return hints


@dataclass(frozen=True)
class LinearSchedule:
    """A linear schedule from ``start`` (``progress_remaining=1``) to 0, for ``"lin_<start>"`` values.

    :param start: the initial value.
    """

    start: float

    def __call__(self, progress_remaining: float) -> float:
        """:param progress_remaining: from 1 (start of training) to 0 (end).
        :return: the value now.
        """
        return progress_remaining * self.start


_LIN = re.compile(r"^lin_([+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?)$")


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(dict.fromkeys(_describe(arg) for arg in typing.get_args(hint)))
    if hint is type(None):
        return "null"
    if hint in (int, float, str, bool):
        return hint.__name__
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        return "a mapping"
    if origin in (list, Sequence) or hint is list:
        return "a list"
    if origin is tuple:
        return "a list [" + ", ".join(_describe(arg) for arg in typing.get_args(hint)) + "]"
    if origin is type:
        return "a class (cannot be set from a config)"
    if origin is Callable or hint is Callable:
        return "a schedule 'lin_<value>'"
    return getattr(hint, "__name__", str(hint))


class _Mismatch(Exception):
    pass


def _coerce(value: Any, hint: Any) -> Any:
    """``value`` if it fits ``hint`` (ints for floats, integral floats for ints, lists for tuples), in plain
    form; raises :class:`_Mismatch` otherwise."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            try:
                return _coerce(value, arg)
            except _Mismatch:
                continue
        raise _Mismatch
    if hint is type(None):
        if value is None:
            return None
        raise _Mismatch
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _Mismatch
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if isinstance(value, str) and value.strip().startswith("dict("):
            value = parse_literal(value)
        if isinstance(value, Mapping):
            return dict(value)
        raise _Mismatch
    if origin is tuple:
        args = typing.get_args(hint)
        if isinstance(value, str) and value.strip().startswith("("):
            value = parse_literal(value)
        if isinstance(value, (list, tuple)) and len(value) == len(args):
            return [_coerce(item, arg) for item, arg in zip(value, args, strict=True)]
        raise _Mismatch
    if origin in (list, Sequence) or hint is list:
        if isinstance(value, list):
            return value
        raise _Mismatch
    if origin is Callable or hint is Callable:
        # A schedule cannot be written in YAML; "lin_<value>" names a linear one.
        if isinstance(value, str) and _LIN.match(value):
            return value
        raise _Mismatch
    raise _Mismatch


def _check_value(value: Any, hint: Any, where: str) -> Any:
    try:
        return _coerce(value, hint)
    except _Mismatch:
        expected = _describe(hint)
        hint_text = ""
        if isinstance(value, str) and _NUMBER.match(value):
            hint_text = f" (YAML reads {value} as a string: write it with a dot, e.g. 1.0e-3, or as !!float {value})"
        raise ConfigError(f"{where}: expected {expected}, got {type(value).__name__} {value!r}{hint_text}") from None
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None


# --- the keys the runner consumes --------------------------------------------------------------------


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{where}: expected an int >= 1, got {type(value).__name__} {value!r}")
    return value


def _non_negative_int(value: Any, where: str) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"{where}: expected an int >= 0, got {type(value).__name__} {value!r}")
    return value


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where}: expected an int, got {type(value).__name__} {value!r}")
    return value


def _str(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where}: expected a non-empty string, got {type(value).__name__} {value!r}")
    return value


def _dict(value: Any, where: str) -> dict[str, Any]:
    if isinstance(value, str) and value.strip().startswith("dict("):
        value = parse_literal(value, where)
    return _mapping(value, where)


def _optional_dict(value: Any, where: str) -> dict[str, Any] | None:
    return None if value is None else _dict(value, where)


def _n_envs(value: Any, where: str) -> int:
    return _positive_int(value, where)


def _normalize(value: Any, where: str) -> bool:
    if value is not False:
        raise ConfigError(
            f"{where}: only normalize: false is supported, got {value!r}: the knowledge regularizer compares "
            "actor weights, which are only comparable under the same observation scaling as the prior's"
        )
    return False


def _noise_type(value: Any, where: str) -> str | None:
    if value is not None and value not in NOISE_TYPES:
        suggestion = _suggest(value, NOISE_TYPES) if isinstance(value, str) else ""
        raise ConfigError(f"{where}: expected one of {list(NOISE_TYPES)} or null, got {value!r}{suggestion}")
    return value


def _noise_std(value: Any, where: str) -> float | list[float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0:
        return float(value)
    if (
        isinstance(value, list)
        and value
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in value)
    ):
        return [float(v) for v in value]
    raise ConfigError(f"{where}: expected a float >= 0 or a list of them (one per action), got {value!r}")


#: Keys consumed by the runner (not passed to the constructor), with their checks.
RUN_KEYS: dict[str, Callable[[Any, str], Any]] = {
    "n_timesteps": _positive_int,
    "policy": _str,
    "n_envs": _n_envs,
    "normalize": _normalize,
    "env_kwargs": _dict,
    "noise_type": _noise_type,
    "noise_std": _noise_std,
    "epoch_steps": _positive_int,
    "n_eval_episodes": _positive_int,
    "eval_seed": _non_negative_int,
    "score": _str,
    "score_kwargs": _dict,
    "eval_env_kwargs": _optional_dict,
    "demonstrations": _non_negative_int,
    "demonstrator": _str,
    "callback": lambda value, where: _other_callbacks(value, where),  # defined with the callback entries below
}

#: Defaults of the runner's keys (``score`` and ``demonstrator`` default by env, see :func:`check_hyperparams`).
RUN_DEFAULTS: dict[str, Any] = {
    "policy": "MlpPolicy",
    "env_kwargs": {},
    "epoch_steps": 10_000,
    "n_eval_episodes": 10,
    "eval_seed": 1_000_000,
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
        raise ConfigError(f"{where}: unknown env id {env_id!r}{hint}")
    return env_id


def _is_walker(env_id: str) -> bool:
    return "BipedalWalker" in env_id


def _check_prior(value: Any, where: str) -> str | None:
    from sb3_kreg.common.prior import SHIPPED_PRIORS_DIR, shipped_priors

    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ConfigError(
            f"{where}: expected a path to a .zip/.pth file or a shipped prior name, got {type(value).__name__} "
            f"{value!r}"
        )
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


SCORE_CALLBACK = "sb3_kreg.callbacks.ScoreCallback"
DEMONSTRATION_CALLBACK = "sb3_kreg.callbacks.DemonstrationCallback"

#: The flat keys of this package's ``callback:`` entries: ``{callback: {argument: key}}``.
CALLBACK_KEYS: dict[str, dict[str, str]] = {
    SCORE_CALLBACK: {
        key: key for key in ("epoch_steps", "n_eval_episodes", "eval_seed", "score", "score_kwargs", "eval_env_kwargs")
    },
    DEMONSTRATION_CALLBACK: {"n_steps": "demonstrations", "demonstrator": "demonstrator"},
}

#: Arguments of our callbacks that ``sb3-kreg train`` sets itself, and why.
_RUNNER_CALLBACK_ARGS: dict[str, str] = {
    "eval_env_id": "is the run's env (--env)",
    "run_dir": "is the run folder (--run_dir)",
    "csv_name": "is scores.csv, the run folder's",
    "epoch_episodes": "is not supported: epochs are counted in steps (epoch_steps)",
    "deterministic": "is true: the paper scores the deterministic policy",
    "seed": "is the run's seed",
}


def _callback_entries(value: Any, where: str) -> list[tuple[str, dict[str, Any]]]:
    """``callback:`` as rl-zoo3 reads it (a name, a ``{name: kwargs}``, or a list of them) as pairs."""
    if value is None:
        return []
    items = value if isinstance(value, list) else [value]
    entries = []
    for item in items:
        kwargs: dict[str, Any] = {}
        if isinstance(item, str):
            name = item
        elif isinstance(item, Mapping) and len(item) == 1:
            name, raw = next(iter(item.items()))
            kwargs = _mapping(raw, f"{where}: {name}")
        else:
            raise ConfigError(
                f"{where}: expected a callback class path or a mapping {{path: {{argument: value}}}} (one per list "
                f"item), got {item!r}"
            )
        try:
            check_callback(name)
        except ValueError as error:
            raise ConfigError(f"{where}: {error}") from None
        dotted = {path: dotted for dotted, path in CALLBACKS.items()}
        entries.append((dotted.get(name, name), kwargs))  # "module:Class" of a registered one: its dotted name
    return entries


def _other_callbacks(value: Any, where: str) -> list[dict[str, dict[str, Any]]]:
    """The ``callback`` key as stored: entries other than ours, each ``{path: kwargs}``."""
    entries = _callback_entries(value, where)
    for name, _ in entries:
        if name in CALLBACK_KEYS:
            raise ConfigError(f"{where}: {name} is given as its flat keys here (e.g. epoch_steps), not as an entry")
    return [{name: kwargs} for name, kwargs in entries]


def flatten_callbacks(hyperparams: Mapping[str, Any], where: str = "hyperparams") -> dict[str, Any]:
    """A hyperparameter mapping with its ``ScoreCallback``/``DemonstrationCallback`` entries as flat keys.

    ``callback: [{sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 2000}}]`` becomes ``epoch_steps: 2000``;
    the demonstration callback's ``n_steps`` becomes ``demonstrations``. Other entries stay in ``callback``
    (dropped when none is left). Every entry is checked against the registry first: nothing is imported.

    :param hyperparams: one layer of hyperparameters (a file's entry, an experiment's, the command line).
    :param where: the layer's source, for errors.
    :raises ConfigError: for an unregistered or untrusted callback, an argument ``sb3-kreg train`` sets itself
        or does not know, or a key given both flat and in an entry.
    """
    if "callback" not in hyperparams:
        return dict(hyperparams)
    out = {key: value for key, value in hyperparams.items() if key != "callback"}
    others = []
    for name, kwargs in _callback_entries(hyperparams["callback"], f"{where}: callback"):
        if name not in CALLBACK_KEYS:
            others.append({name: kwargs})
            continue
        keys = CALLBACK_KEYS[name]
        for argument, value in kwargs.items():
            at = f"{where}: callback: {name}: {argument}"
            if argument == "verbose":
                continue  # the runner prints its own progress lines
            if argument in _RUNNER_CALLBACK_ARGS:
                raise ConfigError(f"{at} {_RUNNER_CALLBACK_ARGS[argument]}: sb3-kreg train sets it")
            if argument not in keys:
                raise ConfigError(
                    f"{at}: unknown argument{_suggest(argument, list(keys))} (sb3-kreg train reads {sorted(keys)})"
                )
            key = keys[argument]
            if key in out:
                raise ConfigError(f"{at}: {key} is also set as a key of its own here: set it in one place")
            out[key] = value
    if others:
        out["callback"] = others
    return out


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
    hints = _constructor_hints(cls)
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
            others = [name for name in ALGOS if name != algo and key in _constructor_hints(algo_class(name))]
            elsewhere = f"; it is an argument of algo {others[0]!r}" if others else ""
            raise ConfigError(
                f"{sources.get(key, 'hyperparams')}: unknown key {key!r}{_suggest(key, valid)} "
                f"(not a key of the loader nor an argument of {cls.__name__}, algo {algo!r}{elsewhere})"
            )
        if key in RUN_KEYS:
            out[key] = RUN_KEYS[key](value, where(key))
        elif key == "prior":
            out[key] = _check_prior(value, where(key))
        else:
            out[key] = _check_value(value, hints[key], where(key))
    for key, default in RUN_DEFAULTS.items():
        out.setdefault(key, copy.deepcopy(default))

    if "n_timesteps" not in out:
        raise ConfigError(f"hyperparams for {env_id!r}: n_timesteps is missing (the training budget in env steps)")
    policy_aliases = getattr(cls, "policy_aliases", {})
    if out["policy"] not in policy_aliases:
        raise ConfigError(
            f"{where('policy')}: unknown policy {out['policy']!r}{_suggest(out['policy'], list(policy_aliases))} "
            f"(expected one of {sorted(policy_aliases)})"
        )
    n_envs = out.get("n_envs", 1)
    if out["epoch_steps"] % n_envs:
        raise ConfigError(
            f"{where('n_envs')}: epoch_steps ({out['epoch_steps']}) is not a multiple of n_envs ({n_envs}): the "
            "envs step together, so every epoch must end after a whole number of steps of all of them"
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
        if not _is_walker(env_id):
            raise ConfigError(
                f"hyperparams for {env_id!r}: score is missing; the default 'bipedal' only fits BipedalWalker envs "
                "(e.g. score: normalized_return with score_kwargs: {low: -1600, high: -150} for Pendulum)"
            )
        out["score"] = "bipedal"
    from sb3_kreg.evaluation import make_score

    try:
        make_score(out["score"], out["score_kwargs"])
    except (ValueError, TypeError, ImportError, AttributeError) as error:
        raise ConfigError(f"{where('score')}: {error}") from None
    if out["demonstrations"] > 0:
        if "demonstrator" not in out:
            if not _is_walker(env_id):
                raise ConfigError(
                    f"{where('demonstrations')}: demonstrations need a demonstrator for {env_id!r} "
                    "(the default 'bipedal_heuristic' only fits BipedalWalker envs)"
                )
            out["demonstrator"] = "bipedal_heuristic"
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
            raise ConfigError(f"{where('demonstrator')}: {error}{_suggest(name, list(DEMONSTRATORS))}") from None
    for key in ("learning_rate", "kreg_coef"):
        if isinstance(out.get(key), (int, float)) and not math.isfinite(out[key]):
            raise ConfigError(f"{where(key)}: expected a finite number, got {out[key]!r}")
    _check_ranges(out, where)
    return dict(sorted(out.items()))


def _in_range(value: Any, ok: Callable[[float], bool], allowed: str, where: str) -> None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and not (math.isfinite(value) and ok(value)):
        raise ConfigError(f"{where}: expected {allowed}, got {value!r}")


def _check_net_arch(value: Any, where: str) -> None:
    layers = value if isinstance(value, list) else None
    if isinstance(value, dict):
        for key, sizes in value.items():
            _check_net_arch(sizes, f"{where}.{key}")
        return
    if layers is None:
        raise ConfigError(f"{where}: expected a list of layer sizes (ints >= 1) or a dict of them, got {value!r}")
    for size in layers:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ConfigError(f"{where}: layer sizes must be ints >= 1, got {size!r} in {layers}")


def _check_ranges(out: Mapping[str, Any], where: Callable[[str], str]) -> None:
    """Refuse values of the right type that cannot train (a batch of 0, a discount above 1, ...)."""
    limits: dict[str, tuple[Callable[[float], bool], str]] = {
        "batch_size": (lambda v: v >= 1, "an int >= 1"),
        "buffer_size": (lambda v: v >= 1, "an int >= 1"),
        "learning_starts": (lambda v: v >= 0, "an int >= 0"),
        "gamma": (lambda v: 0 <= v <= 1, "a float in [0, 1]"),
        "tau": (lambda v: 0 < v <= 1, "a float in (0, 1]"),
        "huber_delta": (lambda v: v > 0, "a finite float > 0"),
        "learning_rate": (lambda v: v > 0, "a finite float > 0"),
        "gradient_steps": (lambda v: v >= 1 or v == -1, "an int >= 1, or -1 (as many as env steps)"),
        "policy_delay": (lambda v: v >= 1, "an int >= 1"),
        "target_policy_noise": (lambda v: v >= 0, "a finite float >= 0"),
        "target_noise_clip": (lambda v: v >= 0, "a finite float >= 0"),
    }
    for key, (ok, allowed) in limits.items():
        if key in out:
            _in_range(out[key], ok, allowed, where(key))
    train_freq = out.get("train_freq")
    if train_freq is not None:
        frequency = train_freq[0] if isinstance(train_freq, list) else train_freq
        _in_range(frequency, lambda v: v >= 1, "a train frequency >= 1", where("train_freq"))
        if isinstance(train_freq, list) and train_freq[1] not in ("step", "episode"):
            raise ConfigError(f"{where('train_freq')}: the unit must be 'step' or 'episode', got {train_freq[1]!r}")
    policy_kwargs = out.get("policy_kwargs")
    if isinstance(policy_kwargs, dict) and "net_arch" in policy_kwargs:
        _check_net_arch(policy_kwargs["net_arch"], f"{where('policy_kwargs')}: net_arch")
    if "step" in out:
        from sb3_kreg.common.kreg_mixin import STEPS

        if out["step"] not in STEPS:
            raise ConfigError(f"{where('step')}: expected one of {', '.join(map(repr, STEPS))}, got {out['step']!r}")
        if out["step"] == "exact" and out.get("exact") is False:
            raise ConfigError(f"{where('exact')}: exact: false contradicts step: exact (exact is deprecated: drop it)")


# --- the resolved config of one run -------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one run. Two specs with equal :meth:`identity` give the same run.

    :param algo: algorithm name (:data:`ALGOS`).
    :param env: Gymnasium env id.
    :param seed: the run's seed.
    :param hyperparams: validated hyperparameters (:func:`check_hyperparams`).
    :param prior_sha256: hash of θᴷ when a prior is set (a changed prior file makes a different run).
    :param origin: where the spec came from (files, experiment, preset, arm); not part of the identity.
    """

    algo: str
    env: str
    seed: int
    hyperparams: dict[str, Any]
    prior_sha256: str | None = None
    origin: dict[str, Any] = field(default_factory=dict, compare=False)

    def identity(self) -> dict[str, Any]:
        """What makes two runs the same: everything but :attr:`origin`."""
        return {
            "algo": self.algo,
            "env": self.env,
            "seed": self.seed,
            "hyperparams": self.hyperparams,
            "prior_sha256": self.prior_sha256,
        }

    def differences(self, other: RunSpec) -> list[str]:
        """Human-readable differences of the identities, ``"key: mine != theirs"``.

        :param other: the other spec.
        """
        mine, theirs = self.identity(), other.identity()
        out = []
        for key in mine:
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
            elif mine[key] != theirs[key]:
                out.append(f"{key}: {mine[key]!r} != {theirs[key]!r}")
        return out

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain data, the content of a run's ``config.yml``."""
        from sb3_kreg import __version__

        return {**self.identity(), "origin": self.origin, "sb3_kreg_version": __version__}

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
        data = _mapping(data, where)
        _check_keys(data, ["algo", "env", "seed", "hyperparams", "prior_sha256", "origin", "sb3_kreg_version"], where)
        for key in ("algo", "env", "seed", "hyperparams"):
            if key not in data:
                raise ConfigError(f"{where}: {key} is missing")
        spec = make_spec(
            data["algo"], data["env"], data["seed"], [(where, _mapping(data["hyperparams"], f"{where}: hyperparams"))]
        )
        if data.get("prior_sha256") != spec.prior_sha256:
            raise ConfigError(
                f"{where}: the prior has changed since this run started (sha256 {data.get('prior_sha256')} then, "
                f"{spec.prior_sha256} now)"
            )
        return RunSpec(
            spec.algo, spec.env, spec.seed, spec.hyperparams, spec.prior_sha256, dict(data.get("origin") or {})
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
            raise ConfigError(f"hyperparameter file {str(path)!r} does not exist")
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
            f"{path} has no entry for env id {env_id!r} nor a 'default' entry{_suggest(env_id, ids)} "
            f"(entries: {ids}); add one, or pass --hyperparams FILE"
        )
    return _mapping(data[key], f"{path}: {key}")


def _prior_sha(hyperparams: Mapping[str, Any], where: str) -> str | None:
    prior = hyperparams.get("prior")
    if prior is None:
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
) -> RunSpec:
    """Merge layers of hyperparameters (later layers win) and validate them into a :class:`RunSpec`.

    Each layer's ``callback:`` entries of ours become flat keys first (:func:`flatten_callbacks`), so that a
    later layer's ``epoch_steps`` overrides an earlier one's ``ScoreCallback`` entry. ``env_kwargs`` and
    ``score_kwargs`` merge key by key; other keys (the other callbacks' list included) are replaced whole.

    :param algo: algorithm name.
    :param env: env id.
    :param seed: seed.
    :param layers: ``(source, mapping)`` pairs, e.g. the file entry, then the experiment, the arm, the CLI.
    :param origin: provenance stored with the spec.
    :raises ConfigError: on the first bad value, naming its source.
    """
    if not isinstance(algo, str):
        raise ConfigError(f"algo: expected one of {sorted(ALGOS)}, got {algo!r}")
    algo_class(algo)
    env = check_env_id(env)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: expected an int >= 0, got {seed!r}")
    merged: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for source, layer in layers:
        for key, value in flatten_callbacks(layer, source).items():
            if key in ("env_kwargs", "score_kwargs") and isinstance(merged.get(key), dict):
                value = {**merged[key], **_dict(value, f"{source}: {key}")}
            merged[key] = copy.deepcopy(value)
            sources[key] = source
    hyperparams = check_hyperparams(algo, merged, env, sources)
    return RunSpec(algo, env, seed, hyperparams, _prior_sha(hyperparams, sources.get("prior", "")), dict(origin or {}))


# --- from a spec to constructor arguments -----------------------------------------------------------


def _resolve_classes(value: Any) -> Any:
    if isinstance(value, dict):
        return {
            key: _import(ALLOWED_CLASSES[_canonical_class_name(item) or ""])
            if key in _CLASS_KEYS and isinstance(item, str) and _canonical_class_name(item)
            else _resolve_classes(item)
            for key, item in value.items()
        }
    if isinstance(value, list):
        return [_resolve_classes(item) for item in value]
    return value


def _schedule(value: Any) -> Any:
    if isinstance(value, str):
        match = _LIN.match(value)
        if match:
            return LinearSchedule(float(match.group(1)))
    return value


def model_kwargs(spec: RunSpec, n_actions: int) -> dict[str, Any]:
    """The constructor arguments of a spec: its constructor keys, with ``action_noise`` built from
    ``noise_type``/``noise_std``, ``"lin_<x>"`` schedules, class names and ``train_freq`` tuples resolved.

    :param spec: the spec.
    :param n_actions: the action dimension (for the noise).
    """
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    kwargs = {key: copy.deepcopy(value) for key, value in spec.hyperparams.items() if key not in RUN_KEYS}
    for key in ("learning_rate", "kreg_coef"):
        if key in kwargs:
            kwargs[key] = _schedule(kwargs[key])
    if "policy_kwargs" in kwargs:
        kwargs["policy_kwargs"] = _resolve_classes(kwargs["policy_kwargs"])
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


# --- experiments -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Preset:
    """A budget of an experiment: how many seeds, which hyperparameters change, which arms run.

    :param name: the preset's name (``paper``, ``cpu``).
    :param seeds: the seeds of each arm.
    :param hyperparams: hyperparameters applied to every arm (below the arm's own).
    :param arms: the arms run under this preset (all when the file names none).
    :param robustness: overrides of the experiment's ``robustness`` section.
    :param description: what the preset is for.
    """

    name: str
    seeds: tuple[int, ...]
    hyperparams: dict[str, Any]
    arms: tuple[str, ...]
    robustness: dict[str, Any]
    description: str = ""


EXPERIMENT_KEYS = (
    "name",
    "description",
    "algo",
    "env",
    "hyperparams_file",
    "hyperparams",
    "threshold",
    "reference",
    "default_preset",
    "presets",
    "arms",
    "robustness",
    "analysis",
)

#: Transfer metrics an experiment's pre-registered ``analysis`` may name (see :mod:`sb3_kreg.metrics`).
ANALYSIS_METRICS = ("mean_score", "asymptotic", "min_asymptotic", "initial", "time_to_threshold")
#: Keys of an experiment's ``analysis`` section.
ANALYSIS_KEYS = ("registered", "primary", "secondary", "comparisons", "test", "order", "alpha", "stages", "notes")
ANALYSIS_TESTS = ("permutation", "permutation+welch")
PRESET_KEYS = ("description", "seeds", "hyperparams", "arms", "robustness")
ARM_RESERVED_KEYS = ("algo", "env", "label", "paper")
PAPER_KEYS = (
    "figure",
    "threshold",
    "time_to_threshold",
    "asymptotic",
    "asymptotic_delta",
    "min_asymptotic_delta",
    "claim",
)
ROBUSTNESS_KEYS = ("arms", "mass_scales", "n_eval_episodes", "env", "env_kwargs", "select", "eval_seed")
SELECT_RULES = ("asymptotic", "min_asymptotic", "all")


@dataclass(frozen=True)
class Experiment:
    """An experiment file: arms (variants of one setup) × seeds, under a preset budget.

    Top-level keys: ``name``, ``description``, ``algo`` (default ``kreg_ddpg``), ``env``, ``hyperparams_file``
    (default: the shipped ``<algo>.yml``), ``hyperparams`` (applied to every arm), ``threshold`` (for
    time-to-threshold), ``reference`` (the arm other arms are compared with), ``default_preset``,
    ``presets`` (``{name: {seeds, hyperparams, arms, robustness, description}}``), ``arms``
    (``{name: {hyperparameter: value, ..., algo?, env?, label?, paper?}}``) and ``robustness`` (Fig. 4:
    ``arms``, ``mass_scales``, ``n_eval_episodes``, ``env``, ``env_kwargs``, ``select``, ``eval_seed``), and
    ``analysis``: the analysis fixed before the first run (:data:`ANALYSIS_KEYS`: the date ``registered``, the
    ``primary`` metric, the ``secondary`` ones in testing order, the arms ``comparisons`` makes with the
    reference, the ``test``, ``order``, ``alpha``, the ``stages`` in runs per arm, ``notes``).
    An arm's ``paper`` holds what the paper reports for it (:data:`PAPER_KEYS`: ``figure``,
    ``time_to_threshold`` in the paper's epochs or ``never`` with the ``threshold`` it refers to,
    ``asymptotic``, ``asymptotic_delta`` and ``min_asymptotic_delta`` to the paper's reference, ``claim``),
    which ``report`` prints beside ours.

    Hyperparameters of a run, lowest priority first: the hyperparameter file's entry for the env id, the
    experiment's ``hyperparams``, the preset's ``hyperparams``, the arm's keys.
    """

    name: str
    path: Path
    description: str
    algo: str
    env: str
    hyperparams_file: Path | None
    hyperparams: dict[str, Any]
    threshold: float
    reference: str | None
    default_preset: str
    presets: dict[str, Preset]
    arms: dict[str, dict[str, Any]]
    robustness: dict[str, Any] | None
    analysis: dict[str, Any] | None = None

    def preset(self, name: str | None) -> Preset:
        """A preset by name (``None``: :attr:`default_preset`).

        :param name: the preset's name.
        """
        name = self.default_preset if name is None else name
        if name not in self.presets:
            raise ConfigError(
                f"{self.path}: unknown preset {name!r}{_suggest(name, list(self.presets))} "
                f"(presets: {sorted(self.presets)})"
            )
        return self.presets[name]

    def arm_label(self, arm: str) -> str:
        """The arm's display name (its ``label``, or its name).

        :param arm: the arm.
        """
        return str(self.arms[arm].get("label", arm))

    def arm_paper(self, arm: str) -> dict[str, Any]:
        """What the paper reports for the arm (its ``paper`` mapping; empty when it has none).

        :param arm: the arm.
        """
        return dict(self.arms[arm].get("paper") or {})

    def spec(
        self,
        arm: str,
        seed: int,
        preset: str | None = None,
        overrides: Sequence[tuple[str, Mapping[str, Any]]] = (),
    ) -> RunSpec:
        """The resolved spec of one run.

        :param arm: the arm's name.
        :param seed: the seed.
        :param preset: the preset's name (``None``: the default).
        :param overrides: further ``(source, hyperparameters)`` layers above the arm's (e.g. the command line).
        """
        chosen = self.preset(preset)
        if arm not in self.arms:
            raise ConfigError(
                f"{self.path}: unknown arm {arm!r}{_suggest(arm, list(self.arms))} (arms: {list(self.arms)})"
            )
        arm_keys = dict(self.arms[arm])
        algo = arm_keys.pop("algo", self.algo)
        env = check_env_id(arm_keys.pop("env", self.env), f"{self.path}: arms: {arm}: env")
        arm_keys.pop("label", None)
        arm_keys.pop("paper", None)
        hyperparams_file = self.hyperparams_file if algo == self.algo else None
        file = resolve_hyperparams_path(algo, hyperparams_file)
        layers = [
            (f"{file} ({env})", load_hyperparams(file, env)),
            (f"{self.path}: hyperparams", self.hyperparams),
            (f"{self.path}: presets: {chosen.name}: hyperparams", chosen.hyperparams),
            (f"{self.path}: arms: {arm}", arm_keys),
            *overrides,
        ]
        origin = {
            "hyperparams_file": str(file),
            "experiment": self.name,
            "experiment_file": str(self.path),
            "preset": chosen.name,
            "arm": arm,
        }
        return make_spec(algo, env, seed, layers, origin)

    def runs(self, preset: str | None = None) -> list[tuple[str, int, RunSpec]]:
        """Every run of a preset, arm by arm: ``(arm, seed, spec)``. Validates all of them.

        :param preset: the preset's name (``None``: the default).
        """
        chosen = self.preset(preset)
        return [(arm, seed, self.spec(arm, seed, chosen.name)) for arm in chosen.arms for seed in chosen.seeds]

    def robustness_settings(self, preset: str | None = None) -> dict[str, Any] | None:
        """The ``robustness`` section with the preset's overrides, ``None`` if the experiment has none.

        :param preset: the preset's name.
        """
        if self.robustness is None:
            return None
        return {**self.robustness, **self.preset(preset).robustness}


def resolve_experiment_path(name: str | os.PathLike) -> Path:
    """An experiment file: a path, or the name of a shipped one (``fig2``, ``fig3``, ``fig4``).

    :param name: a path or a name.
    """
    text = os.fspath(name)
    path = Path(text).expanduser()
    if path.is_file():
        return path.resolve()
    shipped = EXPERIMENTS_DIR / f"{text}.yml"
    if "/" not in text and shipped.is_file():
        return shipped
    names = sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.yml"))
    raise ConfigError(f"experiment {text!r} not found: expected a file or a shipped experiment {names}")


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise ConfigError(f"{where}: expected a number of seeds >= 1 or a list of seeds, got {value!r}")
        return tuple(range(value))
    if (
        isinstance(value, list)
        and value
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)
        and len(set(value)) == len(value)
    ):
        return tuple(value)
    raise ConfigError(f"{where}: expected a number of seeds >= 1 or a list of distinct ints >= 0, got {value!r}")


def _check_paper(section: Any, where: str) -> dict[str, Any]:
    """An arm's ``paper`` mapping, checked (see :data:`PAPER_KEYS`)."""
    section = _mapping(section, where)
    _check_keys(section, PAPER_KEYS, where)
    for key in ("figure", "claim"):
        if key in section:
            _str(section[key], f"{where}: {key}")
    if "time_to_threshold" in section:
        value = section["time_to_threshold"]
        if value != "never" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ConfigError(f"{where}: time_to_threshold: expected an epoch >= 1 or 'never', got {value!r}")
        if "threshold" not in section:
            raise ConfigError(f"{where}: time_to_threshold needs the threshold it refers to (threshold: 0.9, …)")
    bounds = {
        "threshold": (0.0, 1.0),
        "asymptotic": (0.0, 1.0),
        "asymptotic_delta": (-1.0, 1.0),
        "min_asymptotic_delta": (-1.0, 1.0),
    }
    for key, (low, high) in bounds.items():
        value = section.get(key)
        if key in section and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high
        ):
            raise ConfigError(f"{where}: {key}: expected a number in [{low:g}, {high:g}], got {value!r}")
    return section


def _check_robustness(section: Any, where: str, arms: Sequence[str]) -> dict[str, Any]:
    section = _mapping(section, where)
    _check_keys(section, ROBUSTNESS_KEYS, where)
    if "arms" in section:
        if not isinstance(section["arms"], list) or not section["arms"]:
            raise ConfigError(f"{where}: arms: expected a list of arm names, got {section['arms']!r}")
        for arm in section["arms"]:
            if arm not in arms:
                raise ConfigError(f"{where}: arms: unknown arm {arm!r}{_suggest(str(arm), list(arms))}")
    if "mass_scales" in section:
        scales = section["mass_scales"]
        if (
            not isinstance(scales, list)
            or not scales
            or not all(isinstance(s, (int, float)) and not isinstance(s, bool) and s > 0 for s in scales)
        ):
            raise ConfigError(f"{where}: mass_scales: expected a list of numbers > 0, got {scales!r}")
    if "n_eval_episodes" in section:
        _positive_int(section["n_eval_episodes"], f"{where}: n_eval_episodes")
    if "eval_seed" in section:
        _int(section["eval_seed"], f"{where}: eval_seed")
    if "env" in section:
        check_env_id(section["env"], f"{where}: env")
    if "env_kwargs" in section:
        section["env_kwargs"] = _dict(section["env_kwargs"], f"{where}: env_kwargs")
    if "select" in section and section["select"] not in SELECT_RULES:
        raise ConfigError(f"{where}: select: expected one of {list(SELECT_RULES)}, got {section['select']!r}")
    return section


def load_experiment(name: str | os.PathLike) -> Experiment:
    """Read and check an experiment file (a path or a shipped name). Every run's spec is validated by
    :meth:`Experiment.runs`.

    :param name: a path, or ``fig2``, ``fig3``, ``fig4``.
    :raises ConfigError: on the first bad key or value.
    """
    path = resolve_experiment_path(name)
    where = str(path)
    data = _mapping(load_yaml(path), where)
    _check_keys(data, EXPERIMENT_KEYS, where)
    for key in ("env", "arms", "presets"):
        if key not in data:
            raise ConfigError(f"{where}: {key} is missing")
    algo = data.get("algo", "kreg_ddpg")
    algo_class(algo)
    env = check_env_id(data["env"], f"{where}: env")
    hyperparams_file = None
    if data.get("hyperparams_file") is not None:
        file = Path(_str(data["hyperparams_file"], f"{where}: hyperparams_file"))
        hyperparams_file = file if file.is_absolute() else (path.parent / file)
        resolve_hyperparams_path(algo, hyperparams_file)
    arms_data = _mapping(data["arms"], f"{where}: arms")
    if not arms_data:
        raise ConfigError(f"{where}: arms is empty")
    arms = {arm: _mapping(value, f"{where}: arms: {arm}") for arm, value in arms_data.items()}
    for arm in arms:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", arm):
            raise ConfigError(f"{where}: arms: arm name {arm!r} must be a folder name (letters, digits, . _ -)")
        if "paper" in arms[arm]:
            arms[arm]["paper"] = _check_paper(arms[arm]["paper"], f"{where}: arms: {arm}: paper")
    presets_data = _mapping(data["presets"], f"{where}: presets")
    if not presets_data:
        raise ConfigError(f"{where}: presets is empty")
    presets = {}
    for preset_name, value in presets_data.items():
        pwhere = f"{where}: presets: {preset_name}"
        value = _mapping(value, pwhere)
        _check_keys(value, PRESET_KEYS, pwhere)
        preset_arms = value.get("arms", list(arms))
        if not isinstance(preset_arms, list) or not preset_arms:
            raise ConfigError(f"{pwhere}: arms: expected a list of arm names, got {preset_arms!r}")
        for arm in preset_arms:
            if arm not in arms:
                raise ConfigError(f"{pwhere}: arms: unknown arm {arm!r}{_suggest(str(arm), list(arms))}")
        presets[preset_name] = Preset(
            name=preset_name,
            seeds=_seeds(value.get("seeds", 1), f"{pwhere}: seeds"),
            hyperparams=_mapping(value.get("hyperparams"), f"{pwhere}: hyperparams"),
            arms=tuple(preset_arms),
            robustness=_check_robustness(value.get("robustness"), f"{pwhere}: robustness", list(arms)),
            description=str(value.get("description", "")),
        )
    default_preset = data.get("default_preset", "cpu" if "cpu" in presets else next(iter(presets)))
    if default_preset not in presets:
        raise ConfigError(f"{where}: default_preset: unknown preset {default_preset!r} (presets: {sorted(presets)})")
    threshold = data.get("threshold", 0.9)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 <= threshold <= 1:
        raise ConfigError(f"{where}: threshold: expected a score in [0, 1], got {threshold!r}")
    reference = data.get("reference")
    if reference is not None and reference not in arms:
        raise ConfigError(f"{where}: reference: unknown arm {reference!r}{_suggest(str(reference), list(arms))}")
    robustness = None
    if data.get("robustness") is not None:
        robustness = _check_robustness(data["robustness"], f"{where}: robustness", list(arms))
        if "arms" not in robustness:
            raise ConfigError(f"{where}: robustness: arms is missing (the arms whose policies are tested)")
    return Experiment(
        name=str(data.get("name", path.stem)),
        path=path,
        description=str(data.get("description", "")).strip(),
        algo=algo,
        env=env,
        hyperparams_file=hyperparams_file,
        hyperparams=_mapping(data.get("hyperparams"), f"{where}: hyperparams"),
        threshold=float(threshold),
        reference=reference,
        default_preset=default_preset,
        presets=presets,
        arms=arms,
        robustness=robustness,
        analysis=_check_analysis(data.get("analysis"), f"{where}: analysis", list(arms), reference),
    )


def _check_analysis(section: Any, where: str, arms: Sequence[str], reference: str | None) -> dict[str, Any] | None:
    """Validate a pre-registered analysis (see :class:`Experiment`)."""
    if section is None:
        return None
    data = _mapping(section, where)
    _check_keys(data, ANALYSIS_KEYS, where)
    for key in ("registered", "primary", "comparisons"):
        if key not in data:
            raise ConfigError(f"{where}: {key} is missing")
    if reference is None:
        raise ConfigError(f"{where}: needs the experiment's reference arm (the comparisons are made with it)")
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", str(data["registered"])):
        raise ConfigError(f"{where}: registered: expected a date YYYY-MM-DD, got {data['registered']!r}")
    data["registered"] = str(data["registered"])
    metrics = [data["primary"], *(data.get("secondary") or [])]
    for metric in metrics:
        if metric not in ANALYSIS_METRICS:
            raise ConfigError(f"{where}: unknown metric {metric!r}{_suggest(str(metric), ANALYSIS_METRICS)}")
    comparisons = data["comparisons"]
    if not isinstance(comparisons, list) or not comparisons:
        raise ConfigError(f"{where}: comparisons: expected a list of arms, got {comparisons!r}")
    for arm in comparisons:
        if arm not in arms or arm == reference:
            raise ConfigError(f"{where}: comparisons: {arm!r} is not an arm other than the reference {reference!r}")
    test = data.get("test", "permutation+welch")
    if test not in ANALYSIS_TESTS:
        raise ConfigError(f"{where}: test: expected one of {list(ANALYSIS_TESTS)}, got {test!r}")
    data["test"] = test
    alpha = data.get("alpha", 0.05)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha <= 0.5:
        raise ConfigError(f"{where}: alpha: expected a number in (0, 0.5], got {alpha!r}")
    data["alpha"] = float(alpha)
    stages = data.get("stages", [])
    if (
        not isinstance(stages, list)
        or any(isinstance(n, bool) or not isinstance(n, int) or n < 2 for n in stages)
        or stages != sorted(set(stages))
    ):
        raise ConfigError(f"{where}: stages: expected increasing runs per arm (ints >= 2), got {stages!r}")
    return data
