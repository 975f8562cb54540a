"""Command bodies that the module owning them cannot hold without an import cycle.

- :func:`evaluate_command`: ``sb3-kreg evaluate`` (it needs :mod:`sb3_kreg.runs.preparation`, which imports
  :mod:`sb3_kreg.evaluation`).
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym

from sb3_kreg.config.resolve import EvalSettings
from sb3_kreg.evaluation import evaluate_score, one_torch_thread
from sb3_kreg.runs.preparation import make_env, open_model

__all__ = ["evaluate_command"]


def evaluate_command(
    model_path: Path, settings: EvalSettings, n_episodes: int = 10, trust_pickle: bool = False, as_json: bool = False
) -> int:
    """``sb3-kreg evaluate``: score a saved model and print the result.

    :param model_path: the model zip.
    :param settings: env, score and seed (:func:`sb3_kreg.config.resolve.eval_settings`).
    :param n_episodes: episodes to score.
    :param trust_pickle: open the model with SB3's full ``load()`` (trusted files only).
    :param as_json: print the summary as JSON instead of one line.
    :return: the exit status, 0.
    """
    env: gym.Env = make_env(settings.env, settings.env_kwargs, "--env")
    try:
        model = open_model(model_path, settings.algo, settings.env, settings.env_kwargs, trust_pickle, env)
        with one_torch_thread():  # as `train` evaluates by default, so best.json's scores reproduce
            result = evaluate_score(
                model,
                env,
                n_episodes=n_episodes,
                seed=settings.eval_seed,
                score_fn=settings.score,
                score_kwargs=settings.score_kwargs,
            )
    finally:
        env.close()
    summary = result.summary()
    if as_json:
        out = {"model": str(model_path), "env": settings.env, "env_kwargs": settings.env_kwargs, **summary}
        print(json.dumps(out, indent=1))
    else:
        print(
            f"{model_path}: score {summary['score_mean']:.3f} (min {summary['score_min']:.3f}, max "
            f"{summary['score_max']:.3f}) over {n_episodes} episodes on {settings.env} "
            f"{settings.env_kwargs or ''}; return {summary['return_mean']:.1f}, length {summary['length_mean']:.0f}"
        )
    return 0
