"""Saved models: which algorithm a zip holds, the config of the run it comes from, and loading it.

- :func:`detect_algo`: the algorithm of a model zip, read without unpickling anything.
- :func:`read_run_config`: the ``config.yml`` of a run folder, or of the run folder a model zip is in.
- :func:`load_model`: load a model zip with the class of its algorithm.
- :func:`controller_prior`: ``load``'s ``prior=`` for a run trained with a controller as its action-space prior.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_kreg.config import ConfigError, algo_class
from sb3_kreg.registry import controller_name
from sb3_kreg.run_folder import CONFIG
from sb3_kreg.safe_yaml import YamlError, load_yaml_file

__all__ = ["controller_prior", "detect_algo", "load_model", "read_run_config"]


def detect_algo(path: Path) -> str:
    """The algorithm of a saved model: from the ``config.yml`` of its run folder, else from the readable
    JSON of the zip; nothing is unpickled. A KRegDDPG, KRegTD3 or KRegSAC model stores its name as ``kreg_algo`` (older
    ones only ``kreg_coef``); a DDPG is a TD3 with one critic, ``policy_delay`` 1 and no target policy smoothing.

    :param path: a model zip (``final_model.zip``, ``checkpoints/epoch-*/model.zip`` or any SB3 zip).
    """
    import zipfile

    config = read_run_config(path)
    if config is not None and isinstance(config.get("algo"), str):
        return config["algo"]
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
        raise ConfigError(f"{str(path)!r} is not an SB3 model zip ({error})") from None
    if data.get("kreg_algo") == "kreg_sac":
        return "kreg_sac"
    if "policy_delay" not in data or "target_noise_clip" not in data:
        raise ConfigError(
            f"{str(path)!r} is not a model of SB3's TD3 family (expected DDPG, TD3, KRegDDPG or KRegTD3) nor a "
            "KRegSAC: its data has no policy_delay or target_noise_clip, nor kreg_algo 'kreg_sac'"
        )
    if data.get("kreg_algo") in ("kreg_ddpg", "kreg_td3"):  # saved since 0.1.0 (older zips: the heuristic below)
        return str(data["kreg_algo"])
    policy_kwargs = data.get("policy_kwargs")
    n_critics = policy_kwargs.get("n_critics", 2) if isinstance(policy_kwargs, dict) else None
    is_ddpg = data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0 and n_critics in (1, None)
    family = "ddpg" if is_ddpg else "td3"
    return f"kreg_{family}" if "kreg_coef" in data else family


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
    import zipfile

    if config is not None and isinstance(config.get("hyperparams"), dict):
        return config["hyperparams"].get("replay_buffer_class") == "HerReplayBuffer"
    try:
        with zipfile.ZipFile(model_path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return False  # the loader says what is wrong with the file
    entry = data.get("replay_buffer_class") if isinstance(data, dict) else None
    return isinstance(entry, dict) and entry.get("__module__") == "stable_baselines3.her.her_replay_buffer"


def load_model(path: str | os.PathLike, algo: str | None = None, env: Any = None) -> BaseAlgorithm:
    """Load a saved model (our own files: SB3's loader unpickles them). A model of a run folder trained with a
    controller as its prior (``prior: bipedal-heuristic``) gets it again from the run's ``config.yml``.

    :param path: the model zip.
    :param algo: its algorithm (default: :func:`detect_algo`).
    :param env: an env to attach (for training), or ``None`` for prediction (a model trained with SB3's
        ``HerReplayBuffer``, which needs an env, then gets a plain replay buffer).
    """
    model_path = Path(path)
    if not model_path.is_file():
        raise ConfigError(f"model {str(path)!r} does not exist")
    import zipfile

    cls = algo_class(algo or detect_algo(model_path))
    config = read_run_config(model_path)
    resupply = controller_prior(config["hyperparams"]) if config is not None else {}
    # SB3 builds a HerReplayBuffer only with an env; for prediction the model needs no replay buffer of that
    # kind, so it gets the smallest plain one its observation space calls for (saved again, it would no longer
    # name HER). Known from the run's config or the zip's readable JSON; a subclass of HerReplayBuffer of
    # another module shows only as SB3's assertion, caught below.
    no_her: dict[str, Any] = {"replay_buffer_class": None, "replay_buffer_kwargs": {}, "buffer_size": 1}
    try:
        if env is None and _trained_with_her(model_path, config):
            return cls.load(model_path, env=None, device="cpu", custom_objects=no_her, **resupply)
        try:
            return cls.load(model_path, env=env, device="cpu", **resupply)
        except AssertionError as error:
            if env is not None or "HerReplayBuffer" not in str(error):
                raise
            return cls.load(model_path, env=None, device="cpu", custom_objects=no_her, **resupply)
    except (zipfile.BadZipFile, KeyError, ValueError) as error:  # not a zip, a zip without SB3's members, …
        raise ConfigError(f"{str(path)!r} could not be loaded as a {cls.__name__} model ({error})") from None
