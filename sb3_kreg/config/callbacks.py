"""``callback:`` entries of a hyperparameter mapping: this package's own as flat keys, others checked.

Scoring and demonstrations are rl-zoo3 ``callback:`` entries, e.g.
``- sb3_kreg.callbacks.ScoreCallback: {epoch_steps: 2000, score: bipedal}``; internally their arguments are
flat keys (:data:`CALLBACK_KEYS`), and :func:`flatten_callbacks` is the one place that maps the entries to the
keys. Other entries must be registered callbacks (:data:`sb3_kreg.registry.CALLBACKS`) or classes of trusted
modules (:func:`other_callbacks` checks them).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from sb3_kreg.config.ranges import Range, check_range
from sb3_kreg.config.values import ConfigError, as_mapping, check_value, constructor_hints, suggest
from sb3_kreg.registry import CALLBACKS, check_callback, import_callback, trusted_modules

__all__ = [
    "CALLBACK_COUNTS",
    "CALLBACK_KEYS",
    "DEMONSTRATION_CALLBACK",
    "SCORE_CALLBACK",
    "flatten_callbacks",
    "other_callbacks",
    "sb3_callbacks_trusted",
]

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
            kwargs = as_mapping(raw, f"{where}: {name}")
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


#: The counts SB3's registered callbacks take: a 0 divides by zero once training starts, or stops it at once.
CALLBACK_COUNTS: dict[str, Range] = {
    "save_freq": Range(1, 1_000_000_000, integer=True),
    "n_steps": Range(1, 1_000_000_000, integer=True),
    "max_episodes": Range(1, 1_000_000_000, integer=True),
    "verbose": Range(0, 2, integer=True),
}


def sb3_callbacks_trusted() -> bool:
    """Whether ``stable_baselines3`` is a trusted module: then SB3's callbacks may write outside the run folder."""
    return "stable_baselines3" in trusted_modules()


def _check_registered_callback(name: str, kwargs: Mapping[str, Any], where: str) -> None:
    """The arguments of a registered SB3 callback against its signature and type hints, its counts against
    :data:`CALLBACK_COUNTS`, and ``name_prefix`` as a plain file name (its ``save_path`` needs the run
    folder: :func:`sb3_kreg.runs.preparation.check_callback_paths`)."""
    import inspect

    cls = import_callback(name)  # registered: SB3's own module
    hints = constructor_hints(cls)
    for argument, value in kwargs.items():
        at = f"{where}: {name}: {argument}"
        if argument not in hints:
            shown = sorted(hints) or "no arguments"
            raise ConfigError(f"{at}: unknown argument{suggest(argument, list(hints))} ({name} takes {shown})")
        check_value(value, hints[argument], at)
        if argument in CALLBACK_COUNTS:
            check_range(value, CALLBACK_COUNTS[argument], at)
    parameters = inspect.signature(cls.__init__).parameters.values()
    missing = [p.name for p in parameters if p.name in hints and p.default is p.empty and p.name not in kwargs]
    if missing:
        raise ConfigError(f"{where}: {name}: missing argument(s) {missing}")
    prefix = kwargs.get("name_prefix")
    if isinstance(prefix, str) and "\0" in prefix:
        raise ConfigError(f"{where}: {name}: name_prefix {prefix!r} contains a NUL character")
    separators = {"/", "\\", os.sep, os.altsep or "/"}
    if isinstance(prefix, str) and any(sep in prefix for sep in separators) and not sb3_callbacks_trusted():
        raise ConfigError(
            f"{where}: {name}: name_prefix {prefix!r} is not a plain file name (no '/' or '\\'): the files go into "
            "save_path, inside the run folder (--trust-module stable_baselines3 lifts this)"
        )


def other_callbacks(value: Any, where: str) -> list[dict[str, dict[str, Any]]]:
    """The ``callback`` key as stored: entries other than ours, each ``{path: kwargs}``; the arguments of
    registered ones are checked (:func:`_check_registered_callback`)."""
    entries = _callback_entries(value, where)
    for name, kwargs in entries:
        if name in CALLBACK_KEYS:
            raise ConfigError(f"{where}: {name} is given as its flat keys here (e.g. epoch_steps), not as an entry")
        if name in CALLBACKS:
            _check_registered_callback(name, kwargs, where)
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
                    f"{at}: unknown argument{suggest(argument, list(keys))} (sb3-kreg train reads {sorted(keys)})"
                )
            key = keys[argument]
            if key in out:
                raise ConfigError(f"{at}: {key} is also set as a key of its own here: set it in one place")
            out[key] = value
    if others:
        out["callback"] = others
    return out
