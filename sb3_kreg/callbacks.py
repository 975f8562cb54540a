"""SB3 callbacks.

- :class:`ScoreCallback`: the paper's per-epoch score (section IV.A), to TensorBoard and to ``scores.csv``.
- :class:`DemonstrationCallback`: the paper's learning-from-demonstration baseline: fills the replay buffer
  with a controller's transitions when training starts.

Both are built from plain keyword arguments and find the task from the training env, so a hyperparameter
file can name them in rl-zoo3's ``callback:`` key (``sb3-kreg train`` reads the same entries).

Example:

>>> from stable_baselines3 import DDPG
>>> from sb3_kreg.callbacks import ScoreCallback
>>> callback = ScoreCallback("sb3_kreg/BipedalWalkerHalfMass-v0", run_dir="runs/half_mass/seed0")
>>> # DDPG("MlpPolicy", "sb3_kreg/BipedalWalkerHalfMass-v0").learn(1_000_000, callback=callback)
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_kreg.evaluation import DEFAULT_EVAL_SEED, default_demonstrator, evaluate_score, make_score
from sb3_kreg.runs.run_folder import SCORES
from sb3_kreg.runs.scores import read_scores, write_scores

__all__ = ["DEFAULT_EPOCH_STEPS", "DEFAULT_EVAL_SEED", "DemonstrationCallback", "ScoreCallback", "training_env_spec"]

#: Training steps per epoch unless told otherwise; see :class:`ScoreCallback`.
DEFAULT_EPOCH_STEPS = 10_000
# DEFAULT_EVAL_SEED, the seed of the first evaluation episode, is sb3_kreg.evaluation's (re-exported here).


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


def training_env_spec(callback: BaseCallback) -> tuple[str, dict[str, Any]]:
    """The id and ``gym.make`` kwargs of a callback's training env (its first env, for a VecEnv of several),
    without ``render_mode``.

    :param callback: a callback whose ``init_callback`` has run.
    :raises ValueError: if the training env has no Gymnasium spec (not made by ``gym.make``).
    """
    env = callback.training_env
    spec = env.get_attr("spec", indices=[0])[0] if env is not None else None
    if spec is None:
        raise ValueError(
            f"{type(callback).__name__}: the training env has no Gymnasium spec (it was not made with gym.make): "
            "give the env id explicitly"
        )
    kwargs = dict(spec.kwargs or {})
    kwargs.pop("render_mode", None)  # a SubprocVecEnv's envs render to arrays; scoring needs no rendering
    return spec.id, kwargs


class ScoreCallback(BaseCallback):
    """Every epoch, score the policy on a separate env and record it (the paper's evaluation protocol).

    Each epoch runs ``n_eval_episodes`` deterministic episodes on its own env, episode ``i`` seeded with
    ``eval_seed + i``: every epoch sees the same start states, so changes in the score come from the policy,
    not from the draw of terrains. It records ``eval/score_mean``, ``eval/score_min``, ``eval/score_max``,
    ``eval/<subscore>_mean`` (``distance_score``, ``reward_score`` for the walker), ``eval/return_mean``,
    ``eval/length_mean`` and ``eval/epoch`` to the model's logger (TensorBoard when ``tensorboard_log`` is set),
    and appends one row per epoch to ``<run_dir>/scores.csv``.

    **Epoch.** The paper's epoch is "several training episodes" followed by the score. The default is
    :data:`DEFAULT_EPOCH_STEPS` (10 000) training steps, not a number of episodes: an episode lasts from
    about 50 steps (an early fall) to 1600 (the time limit), so an epoch counted in episodes would grow
    30-fold as the policy improves, and arms would not share an x-axis. 10 000 steps are about six
    full-length walker episodes, i.e. several episodes of a policy that walks. Steps are counted from
    timestep 0: epochs end at multiples of ``epoch_steps`` (the first one after the callback starts).
    Pass ``epoch_episodes`` to count training episodes instead.

    **Epoch 0.** Before the first step of a fresh run (``initial_eval=True``, the default) the initial policy is
    scored too, with the same episodes and seeds, as epoch 0: the prior's own score when training starts from
    it (``init_from_prior``, ``residual``), the reference for a run's retention of it. Epoch 0 is not an epoch
    of the paper's metrics (:meth:`sb3_kreg.runs.scores.Scores.initial` reads it apart).

    **Resuming.** When ``scores.csv`` already exists, numbering goes on after its last epoch, and rows
    already there are kept. Each row is written by replacing the file atomically, so after a crash a row
    is either fully present or absent. To continue a run's timeline, resume with
    ``learn(..., reset_num_timesteps=False)``.

    All arguments are plain values, so a YAML config can name this callback (rl-zoo3's ``callback:`` key):
    without ``eval_env_id`` it scores on the training env's id and kwargs.

    :param eval_env_id: Gymnasium id of the evaluation env, e.g. ``"sb3_kreg/BipedalWalkerHalfMass-v0"``;
        ``None``: the training env's id.
    :param eval_env_kwargs: kwargs for ``gym.make`` (e.g. ``{"mass_scale": 0.5}``); ``None``: the training
        env's kwargs when ``eval_env_id`` is ``None`` too, else none.
    :param epoch_steps: training steps per epoch (default :data:`DEFAULT_EPOCH_STEPS` when
        ``epoch_episodes`` is not given).
    :param epoch_episodes: training episodes per epoch, instead of ``epoch_steps``.
    :param n_eval_episodes: evaluation episodes per epoch (the paper: 10).
    :param eval_seed: seed of the first evaluation episode.
    :param score: score name or ``"module:attribute"`` path, see :func:`sb3_kreg.evaluation.make_score`
        (``"bipedal"``, ``"normalized_return"`` or ``"success"``).
    :param score_kwargs: keyword arguments of the score, e.g. ``{"low": -1600, "high": -150}``.
    :param run_dir: folder of ``scores.csv``; defaults to the model logger's folder (under rl-zoo3: the
        TensorBoard run folder of ``-tb DIR``, else SB3's default, ``$SB3_LOGDIR`` or a temporary folder), which
        changes on every ``learn()`` with ``reset_num_timesteps=True``: give it explicitly to resume.
    :param csv_name: name of the CSV file.
    :param deterministic: whether the policy acts deterministically during evaluation.
    :param initial_eval: score the initial policy as epoch 0 when a run starts with no epoch recorded.
    :param verbose: 1 prints a line per epoch.
    """

    def __init__(
        self,
        eval_env_id: str | None = None,
        eval_env_kwargs: dict[str, Any] | None = None,
        epoch_steps: int | None = None,
        epoch_episodes: int | None = None,
        n_eval_episodes: int = 10,
        eval_seed: int = DEFAULT_EVAL_SEED,
        score: str = "bipedal",
        score_kwargs: dict[str, Any] | None = None,
        run_dir: str | None = None,
        csv_name: str = SCORES,
        deterministic: bool = True,
        initial_eval: bool = True,
        verbose: int = 0,
    ):
        super().__init__(verbose=verbose)
        if eval_env_id is not None and (not isinstance(eval_env_id, str) or not eval_env_id):
            raise TypeError(f"eval_env_id must be a Gymnasium id (str) or None, got {eval_env_id!r}")
        if eval_env_kwargs is not None and not isinstance(eval_env_kwargs, dict):
            raise TypeError(f"eval_env_kwargs must be a dict or None, got {eval_env_kwargs!r}")
        if epoch_steps is not None and epoch_episodes is not None:
            raise ValueError(
                f"give epoch_steps or epoch_episodes, not both (got {epoch_steps!r} and {epoch_episodes!r})"
            )
        if epoch_episodes is None and epoch_steps is None:
            epoch_steps = DEFAULT_EPOCH_STEPS
        if not isinstance(score, str):
            raise TypeError(f"score must be a name or 'module:attribute' path (str), got {score!r}")
        if isinstance(eval_seed, bool) or not isinstance(eval_seed, (int, np.integer)):
            raise TypeError(f"eval_seed must be an int, got {eval_seed!r}")
        if not isinstance(csv_name, str) or not csv_name or os.sep in csv_name:
            raise ValueError(f"csv_name must be a file name, got {csv_name!r}")
        self.eval_env_id = eval_env_id
        self.eval_env_kwargs = None if eval_env_kwargs is None else dict(eval_env_kwargs)
        self.epoch_steps = None if epoch_steps is None else _positive_int("epoch_steps", epoch_steps)
        self.epoch_episodes = None if epoch_episodes is None else _positive_int("epoch_episodes", epoch_episodes)
        self.n_eval_episodes = _positive_int("n_eval_episodes", n_eval_episodes)
        self.eval_seed = int(eval_seed)
        self.score_name = score
        self.score_kwargs = dict(score_kwargs or {})
        self.score_fn = make_score(score, self.score_kwargs)  # fail at construction on a bad name
        self.run_dir = run_dir
        self.csv_name = csv_name
        self.deterministic = deterministic
        if not isinstance(initial_eval, bool):
            raise TypeError(f"initial_eval must be a bool, got {initial_eval!r}")
        self.initial_eval = initial_eval

        self.csv_path: Path | None = None
        self.epoch = 0
        self._eval_env: gym.Env | None = None
        self._header: list[str] | None = None
        self._rows: list[list[str]] = []
        self._next_epoch_at = 0
        self._episodes_in_epoch = 0

    # --- setup -----------------------------------------------------------------------------------------

    def _init_callback(self) -> None:
        import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ ids)

        run_dir = self.run_dir if self.run_dir is not None else self.logger.get_dir()
        if run_dir is None:
            raise ValueError("ScoreCallback needs run_dir: the model's logger has no folder")
        self.csv_path = Path(run_dir) / self.csv_name
        if self.verbose >= 1:
            print(f"ScoreCallback: scores to {self.csv_path}")
        scores = read_scores(self.csv_path)
        self._header = list(scores.header) or None
        self._rows = [list(row) for row in scores.rows]
        self.epoch = scores.last_epoch
        if self.eval_env_id is None:
            self.eval_env_id, training_kwargs = training_env_spec(self)
            if self.eval_env_kwargs is None:
                self.eval_env_kwargs = training_kwargs
        if self._eval_env is None:
            self._eval_env = gym.make(self.eval_env_id, **(self.eval_env_kwargs or {}))

    def _on_training_start(self) -> None:
        timesteps = self.model.num_timesteps
        if self.epoch_steps is not None:
            self._next_epoch_at = (timesteps // self.epoch_steps + 1) * self.epoch_steps
        self._episodes_in_epoch = 0
        if self.initial_eval and not self._rows and timesteps == 0:
            self._score(0)
        if self._rows and self._header is not None and "timesteps" in self._header:
            last = int(self._rows[-1][self._header.index("timesteps")])
            if timesteps < last:
                warnings.warn(
                    f"{self.csv_path} ends at timestep {last} but training starts at {timesteps}: epoch numbers "
                    "go on, timesteps restart (use learn(..., reset_num_timesteps=False) to continue a run)",
                    stacklevel=2,
                )

    def _on_training_end(self) -> None:
        if self._eval_env is not None:
            self._eval_env.close()
            self._eval_env = None

    # --- per step ----------------------------------------------------------------------------------------

    def _on_step(self) -> bool:
        if self.epoch_episodes is not None:
            self._episodes_in_epoch += int(np.sum(self.locals.get("dones", 0)))
            due = self._episodes_in_epoch >= self.epoch_episodes
            if due:
                self._episodes_in_epoch = 0
        else:
            assert self.epoch_steps is not None  # set in __init__ whenever epoch_episodes is None
            due = self.num_timesteps >= self._next_epoch_at
            if due:
                self._next_epoch_at = (self.num_timesteps // self.epoch_steps + 1) * self.epoch_steps
        if due:
            self.evaluate_epoch()
        return True

    def evaluate_epoch(self) -> dict[str, float]:
        """Score the current policy, record it and append the next epoch's row.

        :return: the recorded values (``epoch``, ``timesteps``, ``score_mean``, ...).
        """
        return self._score(self.epoch + 1)

    def _score(self, epoch: int) -> dict[str, float]:
        """Score the current policy as ``epoch`` (0: the initial evaluation) and append its row."""
        if self._eval_env is None or self.csv_path is None:
            raise RuntimeError("ScoreCallback is not initialized: pass it to model.learn()")
        result = evaluate_score(
            self.model,
            self._eval_env,
            n_episodes=self.n_eval_episodes,
            seed=self.eval_seed,
            score_fn=self.score_fn,
            deterministic=self.deterministic,
        )
        summary = result.summary()
        if not all(math.isfinite(value) for key, value in summary.items() if key.startswith("score")):
            raise FloatingPointError(
                f"epoch {epoch} could not be scored: score_mean is {summary.get('score_mean')} (episode "
                f"returns {[round(float(r), 3) for r in result.returns]}): the evaluation env "
                f"{self.eval_env_id!r} returned a non-finite reward, or the score function a non-finite value; "
                "the epoch was not recorded"
            )
        self.epoch = epoch
        values: dict[str, float] = {"epoch": epoch, "timesteps": self.num_timesteps, **summary}
        for key, value in values.items():
            if key != "timesteps":
                self.logger.record(f"eval/{key}", value)
        self.logger.dump(self.num_timesteps)
        self._append_row(values)
        if self.verbose >= 1:
            print(
                f"epoch {self.epoch} (timestep {self.num_timesteps}): score "
                f"{values['score_mean']:.3f} [{values['score_min']:.3f}, {values['score_max']:.3f}]"
            )
        return values

    def _append_row(self, values: dict[str, float]) -> None:
        assert self.csv_path is not None  # set by _init_callback
        columns = list(values)
        if self._header is None:
            self._header = columns
        elif self._header != columns:
            raise ValueError(
                f"{self.csv_path} has columns {self._header}, this score writes {columns}: use another run_dir"
            )
        self._rows.append([repr(v) if isinstance(v, float) else str(v) for v in values.values()])
        # The whole file is replaced atomically: a reader or a crash never sees half a row.
        self.csv_path.parent.mkdir(parents=True, exist_ok=True)
        write_scores(self.csv_path, self._header, self._rows)


class DemonstrationCallback(BaseCallback):
    """Fill the model's replay buffer with ``n_steps`` transitions of a demonstrator when training starts.

    The paper's learning-from-demonstration baseline, as a callback a hyperparameter file can name. It fills
    only a fresh model (no timesteps, an empty buffer), so a resumed run or a second ``learn()`` is never
    filled twice. The demonstrations run on their own env, made like the training env (same id and kwargs).

    :param n_steps: transitions to add; 0 adds none.
    :param demonstrator: a registered demonstrator (``"bipedal_heuristic"``) or a trusted ``"module:attribute"``;
        ``None``: ``bipedal_heuristic`` on BipedalWalker envs.
    :param seed: seed of the first demonstration episode; ``None``: the model's seed (0 if it has none).
    :param verbose: 1 prints a line when the buffer is filled.
    """

    def __init__(self, n_steps: int, demonstrator: str | None = None, seed: int | None = None, verbose: int = 0):
        super().__init__(verbose=verbose)
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
            raise ValueError(f"n_steps must be an int >= 0, got {n_steps!r}")
        if demonstrator is not None and (not isinstance(demonstrator, str) or not demonstrator):
            raise TypeError(f"demonstrator must be a name or 'module:attribute' path (str), got {demonstrator!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise TypeError(f"seed must be an int or None, got {seed!r}")
        if demonstrator is not None:
            from sb3_kreg.config import DEMONSTRATORS
            from sb3_kreg.registry import check_registered

            check_registered(demonstrator, DEMONSTRATORS, "demonstrator")
        self.n_steps = int(n_steps)
        self.demonstrator = demonstrator
        self.seed = seed
        self.filled = 0

    def _on_training_start(self) -> None:
        from sb3_kreg.config import DEMONSTRATORS
        from sb3_kreg.priors.demonstrations import fill_model_replay_buffer
        from sb3_kreg.registry import import_registered

        buffer = getattr(self.model, "replay_buffer", None)
        if self.n_steps == 0 or self.model.num_timesteps > 0 or (buffer is not None and buffer.size() > 0):
            return
        env_id, env_kwargs = training_env_spec(self)
        name = self.demonstrator or default_demonstrator(env_id)
        if name is None:
            raise ValueError(
                f"DemonstrationCallback needs a demonstrator for {env_id!r} (the default 'bipedal_heuristic' "
                "only fits BipedalWalker envs)"
            )
        factory = import_registered(name, DEMONSTRATORS, "demonstrator")
        controller = factory() if isinstance(factory, type) else factory
        seed = self.seed if self.seed is not None else (self.model.seed if self.model.seed is not None else 0)
        env = gym.make(env_id, **env_kwargs)
        try:
            fill_model_replay_buffer(self.model, env, controller, self.n_steps, seed=seed)
        finally:
            env.close()
        self.filled = self.n_steps
        if self.verbose >= 1:
            print(f"DemonstrationCallback: replay buffer filled with {self.n_steps} steps of {name}")

    def _on_step(self) -> bool:
        return True
