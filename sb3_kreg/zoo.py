"""rl-zoo3 for KRegDDPG and KRegTD3: ``sb3-kreg zoo <script> [rl-zoo3's own arguments]``.

rl-zoo3 (``pip install "sb3-kreg[zoo]"``) keeps its algorithms, Optuna samplers and schedule parsing in
module-level tables and has no plugin hook, so :func:`register` adds this package's entries to them; every
script then runs unchanged, as ``python -m rl_zoo3.<script>`` would (:func:`run_script`).

- :func:`register`: ``kreg_ddpg``, ``kreg_td3`` and ``kreg_sac`` in rl-zoo3's algorithms, their Optuna sampler and
  converter, and ``kreg_coef`` among the keys whose ``lin_<value>`` spellings rl-zoo3 turns into schedules.
  The ``sb3_kreg/…`` env ids are registered by importing this package.
- :func:`sample_kreg_params`: the Optuna sampler: λ (log-uniform) and the usual off-policy learning settings,
  never the network architecture (the prior's θᴷ must keep fitting the actor).
- :func:`main`: the ``sb3-kreg zoo`` command: registers, defaults ``--conf-file`` to the shipped
  ``<algo>.yml`` for our algorithms, hands over to rl-zoo3.

Our hyperparameter files are rl-zoo3's format as they are: the paper's score and demonstrations are
``callback:`` entries (:class:`~sb3_kreg.callbacks.ScoreCallback`,
:class:`~sb3_kreg.callbacks.DemonstrationCallback`), which rl-zoo3 builds from their keyword arguments.

Example::

    sb3-kreg zoo train --algo kreg_ddpg --env sb3_kreg/BipedalWalkerHalfMass-v0 -n 50000
    sb3-kreg zoo enjoy --algo kreg_ddpg --env sb3_kreg/BipedalWalkerHalfMass-v0 -f logs
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.utils import LinearSchedule

from sb3_kreg.config import HYPERPARAMS_DIR
from sb3_kreg.kreg_ddpg import KRegDDPG
from sb3_kreg.kreg_sac import KRegSAC
from sb3_kreg.kreg_td3 import KRegTD3

__all__ = [
    "KREG_COEF_RANGE",
    "ZOO_ALGOS",
    "convert_kreg_params",
    "main",
    "register",
    "run_script",
    "sample_kreg_params",
    "sample_kreg_sac_params",
]

#: Our algorithms by their rl-zoo3 name (``--algo``).
ZOO_ALGOS: dict[str, type[KRegDDPG] | type[KRegTD3] | type[KRegSAC]] = {
    "kreg_ddpg": KRegDDPG,
    "kreg_td3": KRegTD3,
    "kreg_sac": KRegSAC,
}

#: The λ range of the Optuna sampler (log-uniform): the decades the paper compares, 1e-4 to 1.
KREG_COEF_RANGE = (1e-4, 1.0)

_NOISE = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}
_MISSING = 'rl-zoo3 is not installed: pip install "sb3-kreg[zoo]" (or rl_zoo3 optuna)'


def _suggest_learning_params(trial: Any) -> dict[str, Any]:
    """λ and the learning settings every algorithm of ours shares, by the names Optuna records."""
    return {
        "kreg_coef": trial.suggest_float("kreg_coef", *KREG_COEF_RANGE, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 2e-3, log=True),
        "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256, 512]),
        "gamma": trial.suggest_categorical("gamma", [0.95, 0.98, 0.99, 0.995]),
        "tau": trial.suggest_float("tau", 1e-3, 0.08, log=True),
        "train_freq": trial.suggest_int("train_freq", 1, 10),
    }


def _suggest_kreg_params(trial: Any) -> dict[str, Any]:
    """The sampled values, by the names Optuna records (and :func:`convert_kreg_params` reads)."""
    return {
        **_suggest_learning_params(trial),
        "noise_type": trial.suggest_categorical("noise_type", list(_NOISE)),
        "noise_std": trial.suggest_float("noise_std", 0.0, 0.5),
    }


def convert_kreg_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    A trial's sampled values as hyperparameters (rl-zoo3's converter, used to reload a trial's settings).

    One gradient step per env step (``gradient_steps = train_freq``); ``noise_type``/``noise_std`` stay keys
    of the hyperparameter file, which rl-zoo3 turns into the action noise.

    :param sampled_params: a trial's ``params``
    :return: hyperparameters for the hyperparameter file's entry
    """
    hyperparams = dict(sampled_params)
    if "train_freq" in hyperparams:
        hyperparams["gradient_steps"] = hyperparams["train_freq"]
    return hyperparams


def sample_kreg_params(trial: Any, n_actions: int, n_envs: int, additional_args: Mapping[str, Any]) -> dict[str, Any]:
    """
    rl-zoo3's Optuna sampler for ``kreg_ddpg`` and ``kreg_td3``: λ and the learning settings.

    λ is log-uniform on :data:`KREG_COEF_RANGE`; the learning rate, batch size, γ, τ, train frequency and
    exploration noise are sampled as rl-zoo3 samples TD3's. The network architecture (``policy_kwargs``) is
    never sampled: it stays the hyperparameter file's, so that the prior's θᴷ keeps fitting the actor.

    :param trial: the Optuna trial
    :param n_actions: the action dimension (for the noise)
    :param n_envs: the number of envs (unused: one gradient step per env step)
    :param additional_args: rl-zoo3's extra arguments (HER settings; unused)
    :return: constructor arguments
    """
    hyperparams = convert_kreg_params(_suggest_kreg_params(trial))
    noise_class = _NOISE[hyperparams.pop("noise_type")]
    sigma = hyperparams.pop("noise_std") * np.ones(n_actions)
    noise: ActionNoise = noise_class(mean=np.zeros(n_actions), sigma=sigma)
    hyperparams["action_noise"] = noise
    return hyperparams


def sample_kreg_sac_params(
    trial: Any, n_actions: int, n_envs: int, additional_args: Mapping[str, Any]
) -> dict[str, Any]:
    """
    rl-zoo3's Optuna sampler for ``kreg_sac``: λ and the learning settings of :func:`sample_kreg_params`,
    without action noise (SAC explores with its own stochastic policy), never the architecture.

    :param trial: the Optuna trial
    :param n_actions: the action dimension (unused)
    :param n_envs: the number of envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return convert_kreg_params(_suggest_learning_params(trial))


def _with_kreg_coef_schedule(preprocess: Callable[[dict[str, Any]], dict[str, Any]]) -> Callable[..., Any]:
    """rl-zoo3's schedule step, extended to ``kreg_coef``: its strings parsed as rl-zoo3 parses a learning rate."""

    def preprocess_schedules(hyperparams: dict[str, Any]) -> dict[str, Any]:
        hyperparams = preprocess(hyperparams)
        value = hyperparams.get("kreg_coef")
        if isinstance(value, str):
            schedule = preprocess({"learning_rate": value})["learning_rate"]
            # Kept as SB3's LinearSchedule (same values, start → 0), so that a saved model needs no rl-zoo3.
            hyperparams["kreg_coef"] = LinearSchedule(float(schedule(1.0)), 0.0, 1.0)
        return hyperparams

    preprocess_schedules.sb3_kreg = True  # type: ignore[attr-defined]
    return preprocess_schedules


def register() -> None:
    """
    Add ``kreg_ddpg``, ``kreg_td3`` and ``kreg_sac`` to rl-zoo3: algorithms, Optuna sampler and converter, ``kreg_coef``
    schedules. Idempotent.

    :raises ImportError: if rl-zoo3 is not installed
    """
    try:
        from rl_zoo3 import hyperparams_opt, utils
        from rl_zoo3.exp_manager import ExperimentManager
    except ImportError as error:
        raise ImportError(_MISSING) from error
    for name, algo in ZOO_ALGOS.items():
        utils.ALGOS[name] = algo
        sampler = sample_kreg_sac_params if name == "kreg_sac" else sample_kreg_params
        hyperparams_opt.HYPERPARAMS_SAMPLER[name] = sampler
        hyperparams_opt.HYPERPARAMS_CONVERTER[name] = convert_kreg_params
    preprocess = ExperimentManager._preprocess_schedules
    if not getattr(preprocess, "sb3_kreg", False):
        ExperimentManager._preprocess_schedules = staticmethod(_with_kreg_coef_schedule(preprocess))  # type: ignore[method-assign]


def _module(script: str) -> str:
    """The rl-zoo3 module of a script name: ``train`` → ``rl_zoo3.train``, ``plot_train`` → ``rl_zoo3.plots.…``."""
    spec = importlib.util.find_spec("rl_zoo3")
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError(_MISSING)
    if re.fullmatch(r"[a-z][a-z0-9_]*", script):
        # Looked up as files: importing rl_zoo3.plots needs its optional plotting packages.
        package = Path(next(iter(spec.submodule_search_locations)))
        for module, path in ((f"rl_zoo3.{script}", package), (f"rl_zoo3.plots.{script}", package / "plots")):
            if (path / f"{script}.py").is_file() and not script.startswith("_"):
                return module
    raise ValueError(
        f"unknown rl-zoo3 script {script!r} (e.g. train, enjoy, record_video, record_training, plot_train, all_plots)"
    )


def run_script(script: str, args: Sequence[str]) -> None:
    """
    Run an rl-zoo3 script as ``python -m rl_zoo3.<script> ARGS`` does, with our algorithms registered.

    :param script: ``train``, ``enjoy``, ``record_video``, ...
    :param args: its command line
    """
    import runpy

    register()
    module = _module(script)
    argv = sys.argv
    sys.argv = [module, *args]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        sys.argv = argv


def _conf_args(args: Sequence[str]) -> list[str]:
    """``train``'s arguments, with ``--conf-file`` defaulting to our shipped file for our algorithms."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo")
    parser.add_argument("-conf", "--conf-file", dest="conf")
    known, _ = parser.parse_known_args(list(args))
    if known.algo not in ZOO_ALGOS or known.conf is not None:
        return list(args)
    return [*args, "--conf-file", str(HYPERPARAMS_DIR / f"{known.algo}.yml")]


def main(argv: Sequence[str]) -> int:
    """
    The ``sb3-kreg zoo`` command.

    :param argv: an rl-zoo3 script name and its arguments
    :return: the exit status
    """
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: sb3-kreg zoo SCRIPT [rl-zoo3's arguments]\n\n"
            "Runs rl-zoo3's SCRIPT (train, enjoy, record_video, record_training, plot_train, ...) with --algo\n"
            "kreg_ddpg, kreg_td3 and kreg_sac registered; for them `train` defaults --conf-file to sb3-kreg's\n"
            "shipped file.\n"
            "`sb3-kreg zoo SCRIPT --help` shows rl-zoo3's own help."
        )
        return 0 if argv else 2
    script, args = argv[0], list(argv[1:])
    try:
        register()
        _module(script)
    except (ImportError, ValueError) as error:
        print(f"sb3-kreg zoo: error: {error}", file=sys.stderr)
        return 2
    if script == "train":
        args = _conf_args(args)
    try:
        run_script(script, args)
    except SystemExit as exit_:
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    return 0
