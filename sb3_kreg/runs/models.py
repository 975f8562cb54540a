"""Saved models: which algorithm a zip holds, the config of the run it comes from, and loading it.

- :func:`detect_algo`: the algorithm of a model zip, read without unpickling anything.
- :func:`read_run_config`: the ``config.yml`` of a run folder, or of the run folder a model zip is in.
- :func:`load_model`: load a model zip with the class of its algorithm; by default without unpickling
  anything in it (:func:`sb3_kreg.runs.safe_load.load_model_safely`), for prediction.
- :func:`controller_prior`: ``load``'s ``prior=`` for a run trained with a controller as its action-space prior.
"""

from __future__ import annotations

import contextlib
import os
import zipfile
from pathlib import Path
from typing import Any

from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_kreg.config import ConfigError, algo_class
from sb3_kreg.config.safe_yaml import YamlError, load_yaml_file
from sb3_kreg.registry import controller_name
from sb3_kreg.runs.run_folder import CONFIG

__all__ = ["controller_prior", "detect_algo", "load_model", "read_run_config"]


def detect_algo(path: Path) -> str:
    """The algorithm of a saved model: from the ``config.yml`` of its run folder, else from the readable
    JSON of the zip; nothing is unpickled. A KRegDDPG, KRegTD3 or KRegSAC model stores its name as ``kreg_algo``;
    of stock zips, a DDPG is a TD3 with one critic, ``policy_delay`` 1 and no target policy smoothing.

    :param path: a model zip (``final_model.zip``, ``checkpoints/epoch-*/model.zip`` or any SB3 zip).
    """
    config = read_run_config(path)
    if config is not None and isinstance(config.get("algo"), str):
        return config["algo"]
    try:
        data = _read_data(path)
    except (OSError, ValueError) as error:
        raise ConfigError(f"{str(path)!r} is not an SB3 model zip ({error})") from None
    if not data:
        raise ConfigError(f"{str(path)!r} is not an SB3 model zip (it has no 'data' entry)")
    if data.get("kreg_algo") == "kreg_sac":
        return "kreg_sac"
    if "policy_delay" not in data or "target_noise_clip" not in data:
        stock_sac = "target_entropy" in data and "ent_coef" in data
        raise ConfigError(
            f"{str(path)!r} is not a model of SB3's TD3 family (expected DDPG, TD3, KRegDDPG or KRegTD3) nor a "
            "KRegSAC: its data has no policy_delay or target_noise_clip, nor kreg_algo 'kreg_sac'"
            + (
                "; it looks like a stock SAC, which opens as a KRegSAC without a prior: --algo kreg_sac"
                if stock_sac
                else ""
            )
        )
    if data.get("kreg_algo") in ("kreg_ddpg", "kreg_td3"):
        return str(data["kreg_algo"])
    policy_kwargs = data.get("policy_kwargs")
    n_critics = policy_kwargs.get("n_critics", 2) if isinstance(policy_kwargs, dict) else None
    is_ddpg = data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0 and n_critics in (1, None)
    return "ddpg" if is_ddpg else "td3"


def _read_data(path: Path) -> dict[str, Any]:
    """A model zip's ``data`` as a JSON object, capped as every member of a model is; nothing is unpickled."""
    from sb3_kreg.common.model_zip import read_model_zip

    return read_model_zip(path, names=("data",)).data()


def read_run_config(model_or_run: Path) -> dict[str, Any] | None:
    """The ``config.yml`` of a run folder as plain data, without validating it again (its prior file may
    have moved since); for a model zip, that of the run folder it is in.

    :param model_or_run: a run folder, its ``final_model.zip`` or a checkpoint's ``model.zip``.
    :return: the parsed file, ``None`` if there is none or it is not a run config.
    """
    folders = [model_or_run] if model_or_run.is_dir() else [model_or_run.parent, model_or_run.parent.parent.parent]
    for folder in folders:
        config = folder / CONFIG
        if config.is_file():
            with contextlib.suppress(YamlError):
                data = load_yaml_file(config)
                if isinstance(data, dict) and isinstance(data.get("hyperparams"), dict) and "env" in data:
                    return data
    return None


def controller_prior(hyperparams: Any) -> dict[str, Any]:
    """``load``'s ``prior=`` for a model trained with a controller as its action-space prior (code, not saved
    with the model: re-supplied from the run's config), else nothing.

    :param hyperparams: the run's hyperparameters (its ``config.yml``'s ``hyperparams``).
    :return: ``{"prior": name}`` for a controller ``prior`` (``bipedal-heuristic``), else ``{}``.
    """
    named = controller_name(hyperparams.get("prior")) if isinstance(hyperparams, dict) else None
    return {"prior": named} if named is not None else {}


def _trained_with_her(model_path: Path, config: dict[str, Any] | None) -> bool:
    """Whether a model zip was saved with SB3's ``HerReplayBuffer``: from its run's ``config.yml``, else from
    the readable fields SB3 writes beside a class in the zip's JSON (nothing is unpickled)."""
    if config is not None and isinstance(config.get("hyperparams"), dict):
        return config["hyperparams"].get("replay_buffer_class") == "HerReplayBuffer"
    try:
        data = _read_data(model_path)
    except (OSError, ValueError):
        return False  # the loader says what is wrong with the file
    entry = data.get("replay_buffer_class")
    return isinstance(entry, dict) and entry.get("__module__") == "stable_baselines3.her.her_replay_buffer"


def load_model(
    path: str | os.PathLike,
    algo: str | None = None,
    env: Any = None,
    *,
    safe: bool = True,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> BaseAlgorithm:
    """Load a saved model with the class of its algorithm.

    By default (``safe=True``) nothing in the zip is unpickled, so a file from elsewhere runs no code: the
    model is rebuilt for prediction from its plain data and weights (:func:`sb3_kreg.runs.safe_load.load_model_safely`:
    no optimizer state, no replay buffer, no env). ``safe=False`` is SB3's full ``load()``, which unpickles the
    ``:serialized:`` entries of the zip's ``data``: **a zip can run any code then**; use it only for files you
    trust (your own runs), e.g. to train on. Either way every member read is capped as ``prior=`` caps a prior
    file. A model of a run folder trained with a controller as its prior (``prior: bipedal-heuristic``) gets it
    again from the run's ``config.yml``.

    :param path: the model zip.
    :param algo: its algorithm (default: :func:`detect_algo`).
    :param env: ``safe=False`` only: an env to attach (for training), or ``None`` for prediction (a model trained
        with SB3's ``HerReplayBuffer``, which needs an env, then gets a plain replay buffer).
    :param safe: open it without unpickling anything (the default), or with SB3's ``load()`` (``False``).
    :param observation_space: ``safe=True``: the env's observation space (default: the zip's readable Box;
        a Dict space must be given).
    :param action_space: ``safe=True``: the env's action space (default: the zip's readable Box).
    :raises ConfigError: naming the file and what cannot be read.
    """
    model_path = Path(path)
    if not model_path.is_file():
        raise ConfigError(f"model {str(path)!r} does not exist")
    cls = algo_class(algo or detect_algo(model_path))
    config = read_run_config(model_path)
    resupply = controller_prior(config["hyperparams"]) if config is not None else {}
    if safe:
        if env is not None:
            raise ConfigError(
                "load_model(env=...) attaches an env for training, which needs SB3's full load: pass safe=False "
                "for a file you trust (a safe load is for prediction; pass the env's spaces instead)"
            )
        from sb3_kreg.runs.safe_load import load_model_safely

        try:
            return load_model_safely(model_path, cls, observation_space, action_space, prior=resupply.get("prior"))
        except (ValueError, TypeError) as error:
            raise ConfigError(_cannot_load(model_path, cls, error)) from None
    return _load_trusted(model_path, cls, env, config, resupply)


def _cannot_load(path: Path, cls: type[BaseAlgorithm], error: Exception) -> str:
    """One line for a model that cannot be opened, naming the file once."""
    detail, named = str(error), f"Model {str(path)!r}"
    if detail.startswith(f"{named}: "):
        detail = detail[len(named) + 2 :]
    elif detail.startswith(f"{named} "):
        detail = "it " + detail[len(named) + 1 :]
    return f"{str(path)!r} could not be loaded as a {cls.__name__} model ({detail})"


def _load_trusted(
    model_path: Path, cls: type[BaseAlgorithm], env: Any, config: dict[str, Any] | None, resupply: dict[str, Any]
) -> BaseAlgorithm:
    """SB3's ``load()`` of a file the user trusts (it unpickles), reading a capped copy of its members."""
    from sb3_kreg.common.kreg_mixin import KRegMixin
    from sb3_kreg.common.model_zip import read_model_zip

    # SB3 builds a HerReplayBuffer only with an env; for prediction the model needs no replay buffer of that
    # kind, so it gets the smallest plain one its observation space calls for (saved again, it would no longer
    # name HER). Known from the run's config or the zip's readable JSON; a subclass of HerReplayBuffer of
    # another module shows only as SB3's assertion, caught below.
    no_her: dict[str, Any] = {"replay_buffer_class": None, "replay_buffer_kwargs": {}, "buffer_size": 1}

    def source() -> Any:  # our classes read the file capped themselves; SB3's read a capped copy
        if issubclass(cls, KRegMixin):
            return model_path
        zipped = read_model_zip(model_path)
        zipped.data()  # a JSON object, or one error naming the entry
        return zipped.as_file()

    try:
        if env is None and _trained_with_her(model_path, config):
            return cls.load(source(), env=None, device="cpu", custom_objects=no_her, **resupply)
        try:
            return cls.load(source(), env=env, device="cpu", **resupply)
        except AssertionError as error:
            if env is not None or "HerReplayBuffer" not in str(error):
                raise
            return cls.load(source(), env=None, device="cpu", custom_objects=no_her, **resupply)
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError) as error:  # not a zip, without SB3's members, …
        raise ConfigError(_cannot_load(model_path, cls, error)) from None
