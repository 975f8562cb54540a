"""Export a trained policy as a small prior file: its actor's weights plus a provenance record.

A prior file pair ``<name>.pth`` (the actor's ``state_dict``, tensors only, loadable with
``torch.load(weights_only=True)``) and ``<name>.json`` (where it came from, the observation and action
spaces it was trained on, bounds included, and how well it scores) is what this package ships in
``sb3_kreg/priors/`` and what ``prior=<name>`` or ``prior=<path>.pth`` loads; the loader refuses the prior
for a model whose spaces differ from the recorded ones.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_kreg.common.atomic import atomic_write, atomic_write_text
from sb3_kreg.common.prior_space import space_records
from sb3_kreg.common.regularizer import tensor_hash
from sb3_kreg.evaluation import (
    DEFAULT_EVAL_SEED,
    PRIOR_MASS_SCALES,
    evaluate_score,
    evaluation_machine,
    one_torch_thread,
    torch_threads,
)

if TYPE_CHECKING:
    from sb3_kreg.config.resolve import EvalSettings

__all__ = ["add_rescored", "export_command", "export_prior", "rescore_prior", "scores_for_this_machine"]


def export_prior(
    model: BaseAlgorithm,
    name: str,
    output: str | Path,
    env_id: str,
    mass_scales: Sequence[float] = PRIOR_MASS_SCALES,
    n_episodes: int = 10,
    eval_seed: int = DEFAULT_EVAL_SEED,
    score: str = "bipedal",
    score_kwargs: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """
    Write ``<output>/<name>.pth`` and ``<output>/<name>.json``, scoring the policy on each mass scale (the
    sidecar's ``scores_by_mass_scale``), or, with no mass scales, once on the env as it is (``scores``).

    :param model: a trained DDPG, TD3, SAC or KReg model
    :param name: the prior's name (file stem; ``prior=<name>`` once it is in ``sb3_kreg/priors/``)
    :param output: the folder to write into
    :param env_id: the env to score it on, with a ``mass_scale`` kwarg when ``mass_scales`` are given
    :param mass_scales: the masses to score it on; empty for an env without masses
    :param n_episodes: evaluation episodes per mass (episode ``i`` seeded ``eval_seed + i``)
    :param eval_seed: seed of the first evaluation episode
    :param score: the score function's name
    :param score_kwargs: its arguments
    :param provenance: anything else to record (command, run config, selection)
    :param env_kwargs: the env's other kwargs (e.g. a goal env's); each mass scale is set over them
    :return: the two paths
    """
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"name must be a plain file stem, got {name!r}")
    if getattr(model, "residual", False) is True:
        raise ValueError(
            f"{type(model).__name__} was trained with residual=True: its actor's weights are a residual on its "
            "prior, not a policy, so they cannot be exported as a prior file"
        )
    actor = getattr(model.policy, "actor", None)
    if not isinstance(actor, th.nn.Module):
        raise TypeError(f"{type(model).__name__} has no deterministic actor to export")
    state = {key: value.detach().cpu().clone() for key, value in actor.state_dict().items()}

    def score_on(kwargs: dict[str, Any]) -> dict[str, float]:
        env = gym.make(env_id, **kwargs)
        try:
            with one_torch_thread():  # as `train` evaluates: the walker is chaotic under reassociation
                summary = evaluate_score(
                    model, env, n_episodes=n_episodes, seed=eval_seed, score_fn=score, score_kwargs=score_kwargs
                ).summary()
        finally:
            env.close()
        return {key: round(value, 4) for key, value in summary.items()}

    base = dict(env_kwargs or {})
    scored: dict[str, Any]
    if mass_scales:
        scored = {
            "scores_by_mass_scale": {str(scale): score_on({**base, "mass_scale": scale}) for scale in mass_scales}
        }
    else:
        scored = {"scores": score_on(base)}
    record = {
        "name": name,
        "sha256": tensor_hash(state),
        "algo": type(model).__name__,
        "net_arch": [int(state[key].shape[0]) for key in state if key.endswith("weight")][:-1],
        **space_records(model.observation_space, model.action_space),
        "num_timesteps": int(model.num_timesteps),
        "evaluation": {
            "env": env_id,
            "n_episodes": n_episodes,
            "eval_seed": eval_seed,
            "score": score,
            **({"env_kwargs": base} if base else {}),
            "torch_threads": 1,
            "machine": evaluation_machine(),
        },
        **scored,
        "exported_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **(provenance or {}),
    }
    return write_prior_files(state, record, output, name)


def write_prior_files(
    state: dict[str, th.Tensor], record: dict[str, Any], output: str | Path, name: str
) -> tuple[Path, Path]:
    """Write a prior's weights and sidecar, ``<output>/<name>.pth`` and ``<output>/<name>.json``, atomically.

    :param state: the actor's state dict
    :param record: the sidecar's content
    :param output: the folder (made if missing)
    :param name: the file stem
    :return: the two paths
    """
    folder = Path(output)
    folder.mkdir(parents=True, exist_ok=True)
    weights, meta = folder / f"{name}.pth", folder / f"{name}.json"
    atomic_write(weights, lambda file: th.save(state, file))
    atomic_write_text(meta, json.dumps(record, indent=1, ensure_ascii=False) + "\n")
    return weights, meta


def export_command(
    model_path: Path,
    settings: EvalSettings,
    name: str,
    output: str | Path,
    *,
    mass_scales: Sequence[float] | None = None,
    n_episodes: int = 10,
    train_command: str | None = None,
    selection: str | None = None,
    trust_pickle: bool = False,
) -> int:
    """``sb3-kreg export-prior``: write a saved model's actor as a prior file pair, with its provenance (the run
    config next to it, the rule that picked it) and its scores, and print them.

    :param model_path: the model zip.
    :param settings: env, score and seed to score it with (:func:`sb3_kreg.config.resolve.eval_settings`).
    :param name: the prior's name (file stem).
    :param output: the folder written into.
    :param mass_scales: masses to score it on (default :data:`PRIOR_MASS_SCALES` for an env with a
        ``mass_scale`` kwarg; an env without one is scored once, as it is, and takes none).
    :param n_episodes: episodes per mass.
    :param train_command: the command that trained it, recorded.
    :param selection: how it was picked, recorded (default for a run's ``best_model.zip``: its best epoch).
    :param trust_pickle: open the model with SB3's full ``load()`` (trusted files only).
    :return: the exit status, 0.
    :raises ConfigError: for mass scales the env cannot take, or a model the prior format cannot hold.
    """
    from sb3_kreg.config import ConfigError
    from sb3_kreg.evaluation_defaults import mass_scale_advice, mass_scaled_env, takes_mass_scale
    from sb3_kreg.runs.models import read_run_config
    from sb3_kreg.runs.preparation import open_model
    from sb3_kreg.runs.run_folder import BEST, BEST_MODEL

    env_id = mass_scaled_env(settings.env)
    env_kwargs = {key: value for key, value in settings.env_kwargs.items() if key != "mass_scale"}
    if not takes_mass_scale(env_id):  # scored as the run's env is, with its kwargs
        if mass_scales is not None:
            raise ConfigError(
                f"--mass_scales: env {env_id!r} has no mass_scale kwarg; leave --mass_scales out, or "
                f"{mass_scale_advice(env_id)}"
            )
        env_id, env_kwargs, mass_scales = settings.env, settings.env_kwargs, []
    elif mass_scales is None:
        mass_scales = list(PRIOR_MASS_SCALES)
    elif any(scale <= 0 for scale in mass_scales):
        raise ConfigError(f"--mass_scales: expected numbers > 0, got {list(mass_scales)}")
    provenance: dict[str, object] = {"source_model": str(model_path)}
    if train_command:
        provenance["train_command"] = train_command
    config = read_run_config(model_path)
    if config is not None:
        provenance["run_config"] = config
    best = model_path.parent / BEST
    if selection:
        provenance["selection"] = {"rule": selection}
    elif model_path.name == BEST_MODEL and best.is_file():
        provenance["selection"] = {
            "rule": "epoch with the highest score_mean (ties: score_min)",
            **json.loads(best.read_text()),
        }
    model = open_model(model_path, settings.algo, settings.env, settings.env_kwargs, trust_pickle)
    try:
        weights, meta = export_prior(
            model,
            name,
            output,
            env_id,
            mass_scales=mass_scales,
            env_kwargs=env_kwargs,
            n_episodes=n_episodes,
            eval_seed=settings.eval_seed,
            score=settings.score,
            score_kwargs=settings.score_kwargs,
            provenance=provenance,
        )
    except (ValueError, TypeError) as error:
        raise ConfigError(str(error)) from None
    record = json.loads(meta.read_text())
    by_scale = record.get("scores_by_mass_scale") or {settings.env: record["scores"]}
    for where, summary in by_scale.items():
        print(
            f"{'mass_scale ' if 'scores_by_mass_scale' in record else ''}{where}: score {summary['score_mean']:.3f} "
            f"[{summary['score_min']:.3f}, {summary['score_max']:.3f}] over {n_episodes} episodes"
        )
    print(f"wrote {weights} and {meta}")
    return 0


def rescore_prior(path: str | Path) -> dict[str, Any]:
    """Score a ``.pth`` prior again as its sidecar's ``evaluation`` says (env, episodes, seed, score, torch
    threads), on each of its sidecar's mass scales, here.

    :param path: the prior's ``.pth`` file (its sidecar ``.json`` beside it, with ``scores_by_mass_scale``).
    :return: ``{"machine": ..., "scores_by_mass_scale": {scale: summary}}``, the summaries rounded as the sidecar's.
    """
    from sb3_kreg.kreg_ddpg import KRegDDPG

    path = Path(path)
    record = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
    evaluation = record["evaluation"]
    model = KRegDDPG(
        "MlpPolicy",
        evaluation["env"],
        prior=path,
        init_from_prior=True,
        kreg_coef=0.0,
        policy_kwargs={"net_arch": record["net_arch"]},
        seed=0,
    )
    scores: dict[str, dict[str, float]] = {}
    with torch_threads(int(evaluation.get("torch_threads", 2))):  # sidecars from before it was recorded: 2
        for mass_scale in record["scores_by_mass_scale"]:
            env = gym.make(evaluation["env"], **evaluation.get("env_kwargs", {}), mass_scale=float(mass_scale))
            try:
                summary = evaluate_score(
                    model,
                    env,
                    n_episodes=evaluation["n_episodes"],
                    seed=evaluation["eval_seed"],
                    score_fn=evaluation["score"],
                ).summary()
            finally:
                env.close()
            scores[mass_scale] = {key: round(value, 4) for key, value in summary.items()}
    return {"machine": evaluation_machine(), "scores_by_mass_scale": scores}


def scores_for_this_machine(record: dict[str, Any]) -> dict[str, Any] | None:
    """The scores a sidecar recorded on this machine (:func:`~sb3_kreg.evaluation.evaluation_machine`): its own
    ``scores_by_mass_scale`` when its ``evaluation.machine`` is this one, else those of a ``rescored`` entry
    (:func:`rescore_prior`'s results, added by ``scripts/rescore_priors.py``) for this machine; ``None`` if none.

    :param record: the parsed sidecar.
    """
    here = evaluation_machine()
    if record.get("evaluation", {}).get("machine") == here:
        return dict(record["scores_by_mass_scale"])
    for entry in record.get("rescored", []):
        if entry.get("machine") == here:
            return dict(entry["scores_by_mass_scale"])
    return None


def add_rescored(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """Score a ``.pth`` prior here (:func:`rescore_prior`) and append the result, dated, to its sidecar's
    ``rescored`` list (atomically), unless the sidecar holds this machine's scores already. The sidecar's own
    scores are never changed, nor are the weights (their ``sha256`` stays valid).

    :param path: the prior's ``.pth`` file.
    :return: the new entry and the sidecar's own ``scores_by_mass_scale``; ``None`` if nothing was added.
    """
    from datetime import date

    sidecar = Path(path).with_suffix(".json")
    record = json.loads(sidecar.read_text(encoding="utf-8"))
    if scores_for_this_machine(record) is not None:
        return None
    entry = {**rescore_prior(path), "rescored_at": date.today().isoformat()}
    record.setdefault("rescored", []).append(entry)
    atomic_write_text(sidecar, json.dumps(record, indent=1, ensure_ascii=False) + "\n")
    return entry, record["scores_by_mass_scale"]
