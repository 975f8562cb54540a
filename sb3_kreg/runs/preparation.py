"""A run validated and built, with nothing written: its envs, model (fresh, or loaded from its latest
checkpoint), callbacks, demonstrator and score (:func:`prepare_run`), and the checks behind it: the folder
(:func:`~sb3_kreg.runs.run_state.inspect_run`), the replay buffer's memory (:func:`check_buffer_memory`) and kind
(:func:`check_replay_buffer`), envs that fail when they run (:func:`make_env`), a score that cannot score the
eval env's episodes (:func:`check_score`). :mod:`sb3_kreg.runs.runner` trains what :func:`prepare_run` returns.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_kreg.callbacks import ScoreCallback
from sb3_kreg.config import DEMONSTRATORS, ConfigError, RunSpec, algo_class, model_kwargs, sb3_callbacks_trusted
from sb3_kreg.registry import CALLBACKS, import_callback, import_registered
from sb3_kreg.runs.checkpoints import Checkpoint, DamagedCheckpointError
from sb3_kreg.runs.models import controller_prior, load_model
from sb3_kreg.runs.run_folder import RUN_FOLDER_NAMES, TENSORBOARD
from sb3_kreg.runs.run_state import RunFolderState, inspect_run

__all__ = [
    "PreparedRun",
    "check_buffer_memory",
    "check_callback_paths",
    "check_demonstrator",
    "check_policy",
    "check_replay_buffer",
    "check_score",
    "make_env",
    "open_model",
    "prepare_run",
]

#: The observation keys of a goal env, which ``HerReplayBuffer`` relabels.
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
#: ``HerReplayBuffer``'s own keyword arguments (SB3 sets ``env`` and the buffer's sizes itself).
HER_KWARGS = ("n_sampled_goal", "goal_selection_strategy", "copy_info_dict")
HER_STRATEGIES = ("future", "final", "episode")


def make_env(env_id: str, kwargs: dict[str, Any], what: str, check: bool = False) -> gym.Env:
    """Make an env; with ``check``, also reset it and take one step, so that settings the env only rejects
    when it runs (a mass that overflows the physics engine, say) are refused before anything is written.

    :param env_id: a Gymnasium id (the ``sb3_kreg/`` ids are registered here).
    :param kwargs: its ``gym.make`` kwargs.
    :param what: how errors name it (``"env"``, ``"evaluation env"``, ``"--env"``).
    :param check: also reset it and take one step.
    :raises ConfigError: if it cannot be made, or fails when it runs.
    """
    import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ ids)

    try:
        env = gym.make(env_id, **kwargs)
    except (TypeError, ValueError, ImportError, AttributeError, gym.error.Error) as error:  # its entry point, too
        raise ConfigError(f"{what}: cannot make {env_id!r} with env_kwargs {kwargs}: {error}") from None
    if check:
        try:
            env.reset(seed=0)
            env.step(env.action_space.sample())
            env.reset(seed=0)
        except Exception as error:  # whatever the env raises: it cannot run with these settings
            env.close()
            raise ConfigError(
                f"{what}: {env_id!r} with env_kwargs {kwargs} fails when it runs ({type(error).__name__}: {error})"
            ) from None
    return env


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux: ``MemAvailable``), ``None`` if unknown."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    with contextlib.suppress(AttributeError, ValueError, OSError):
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    return None


def check_buffer_memory(spec: RunSpec, env: gym.Env | VecEnv) -> None:
    """Refuse a ``buffer_size`` whose replay buffer would not fit in the memory available.

    :param spec: the run's config.
    :param env: its env (for the sizes of an observation and an action).
    :raises ConfigError: saying how much the buffer needs and how much is available.
    """
    from gymnasium import spaces

    size = spec.hyperparams.get("buffer_size", 1_000_000)
    obs_space, action_space = env.observation_space, env.action_space
    # A Dict observation is stored key by key (HerReplayBuffer also keeps two int64 episode indices).
    parts = list(obs_space.spaces.values()) if isinstance(obs_space, spaces.Dict) else [obs_space]
    shapes = [part.shape for part in parts]
    if not isinstance(size, int) or None in shapes or action_space.shape is None:
        return
    obs_bytes = 0
    for part, shape in zip(parts, shapes, strict=True):
        assert shape is not None
        obs_bytes += int(np.prod(shape)) * np.dtype(part.dtype or np.float32).itemsize
    action_bytes = int(np.prod(action_space.shape)) * np.dtype(action_space.dtype or np.float32).itemsize
    episode_bytes = 16 if spec.hyperparams.get("replay_buffer_class") == "HerReplayBuffer" else 0
    # obs, next obs, action, reward, done, timeout
    needed = size * (2 * obs_bytes + action_bytes + 3 * 4 + episode_bytes)
    available = _available_memory()
    if available is not None and needed > available:
        raise ConfigError(
            f"buffer_size: {size} transitions of {spec.env!r} need {needed / 2**30:.1f} GiB of memory for the "
            f"replay buffer, but {available / 2**30:.1f} GiB is available: lower buffer_size"
        )


def check_policy(spec: RunSpec, env: gym.Env | VecEnv) -> None:
    """Refuse ``MultiInputPolicy`` for an env without Dict observations (SB3 fails on it with an AttributeError).

    :param spec: the run's config.
    :param env: its training env.
    :raises ConfigError: naming the policy and the observations.
    """
    from gymnasium import spaces

    kind = type(env.observation_space).__name__
    if spec.hyperparams["policy"] == "MultiInputPolicy" and not isinstance(env.observation_space, spaces.Dict):
        raise ConfigError(
            f"policy: MultiInputPolicy takes Dict observations, and {spec.env!r} has {kind} observations: use MlpPolicy"
        )


def check_replay_buffer(spec: RunSpec, env: gym.Env | VecEnv) -> None:
    """Refuse a ``replay_buffer_class`` that does not fit the env, and ``HerReplayBuffer`` settings SB3 would
    only fail on when it samples: each with one error naming the setting and what was expected.

    :param spec: the run's config.
    :param env: its training env.
    :raises ConfigError: on the first problem.
    """
    from gymnasium import spaces

    hp = spec.hyperparams
    name = hp.get("replay_buffer_class")
    obs_space = env.observation_space
    is_dict = isinstance(obs_space, spaces.Dict)
    kind = type(obs_space).__name__
    if name == "ReplayBuffer" and is_dict:
        raise ConfigError(
            f"replay_buffer_class: ReplayBuffer stores Box observations, and {spec.env!r} has Dict observations: "
            "name DictReplayBuffer or HerReplayBuffer, or leave it out"
        )
    if name == "DictReplayBuffer" and not is_dict:
        raise ConfigError(
            f"replay_buffer_class: DictReplayBuffer stores Dict observations, and {spec.env!r} has {kind} "
            "observations: name ReplayBuffer, or leave it out"
        )
    if name != "HerReplayBuffer":
        return
    keys = list(obs_space.spaces) if isinstance(obs_space, spaces.Dict) else []
    if not is_dict or any(key not in keys for key in GOAL_KEYS):
        has = f"Dict observations with the keys {keys}" if is_dict else f"{kind} observations"
        raise ConfigError(
            f"replay_buffer_class: HerReplayBuffer needs a goal env, whose Dict observations have the keys "
            f"{list(GOAL_KEYS)} (and a compute_reward method); {spec.env!r} has {has}"
        )
    her_kwargs = hp.get("replay_buffer_kwargs") or {}
    for key in her_kwargs:
        if key not in HER_KWARGS:
            raise ConfigError(
                f"replay_buffer_kwargs: unknown HerReplayBuffer argument {key!r} (expected some of {list(HER_KWARGS)})"
            )
    n_goals = her_kwargs.get("n_sampled_goal", 4)
    if isinstance(n_goals, bool) or not isinstance(n_goals, int) or n_goals < 1:
        raise ConfigError(f"replay_buffer_kwargs: n_sampled_goal: expected an int >= 1, got {n_goals!r}")
    strategy = her_kwargs.get("goal_selection_strategy", "future")
    if strategy not in HER_STRATEGIES:
        raise ConfigError(
            f"replay_buffer_kwargs: goal_selection_strategy: expected one of {list(HER_STRATEGIES)}, got {strategy!r}"
        )
    copy_info = her_kwargs.get("copy_info_dict", False)
    if not isinstance(copy_info, bool):
        raise ConfigError(f"replay_buffer_kwargs: copy_info_dict: expected a bool, got {copy_info!r}")
    if hp.get("optimize_memory_usage"):
        raise ConfigError("optimize_memory_usage: HerReplayBuffer does not support it; leave it out")
    first_env = env.envs[0] if isinstance(env, DummyVecEnv) else env
    episode_steps = getattr(getattr(first_env, "spec", None), "max_episode_steps", None)
    learning_starts = hp.get("learning_starts", 100)
    if isinstance(learning_starts, int) and learning_starts < (episode_steps or 1):
        longest = f" ({spec.env!r} ends an episode after at most {episode_steps} steps)" if episode_steps else ""
        raise ConfigError(
            f"learning_starts: HerReplayBuffer samples only finished episodes, so training must start after the "
            f"longest one{longest}, got learning_starts {learning_starts}"
        )


def check_score(spec: RunSpec, env: gym.Env | None = None) -> None:
    """Refuse a score that cannot score the evaluation env's episodes: the score is called once on a one-step
    episode of that env (e.g. ``success`` on an env whose ``info`` has no ``is_success``).

    :param spec: the run's config.
    :param env: the evaluation env, if made already (it is reset; the caller closes it); ``None``: made here.
    :raises ConfigError: naming the score, the env and what it raised.
    """
    from sb3_kreg.evaluation import EpisodeSummary, episode_final_x, make_score

    hp = spec.hyperparams
    owned = env is None
    if env is None:
        env = make_env(spec.env, _eval_env_kwargs(spec), "evaluation env")
    try:
        score = make_score(hp["score"], hp["score_kwargs"])
        env.reset(seed=0)
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        episode = EpisodeSummary(float(reward), 1, episode_final_x(env, info), terminated, truncated, info)
        score(episode)
    except Exception as error:  # a score of the user's may raise anything; the config is what is wrong
        raise ConfigError(
            f"score: {hp['score']!r} cannot score an episode of {spec.env!r} ({type(error).__name__}: {error})"
        ) from None
    finally:
        if owned:
            env.close()


def _eval_env_kwargs(spec: RunSpec) -> dict[str, Any]:
    kwargs = spec.hyperparams.get("eval_env_kwargs")
    return dict(spec.hyperparams["env_kwargs"] if kwargs is None else kwargs)


def _make_training_env(spec: RunSpec) -> gym.Env | VecEnv:
    """The run's env: one env, or a :class:`~stable_baselines3.common.vec_env.DummyVecEnv` of ``n_envs``
    (SB3 wraps each in a ``Monitor``, as it wraps a single env). A separate instance is tried first, so the
    training env starts as fresh as it did before the check (a walker's world carries state across resets)."""
    kwargs = spec.hyperparams["env_kwargs"]
    n_envs = spec.hyperparams.get("n_envs", 1)
    make_env(spec.env, kwargs, "env", check=True).close()
    if n_envs == 1:
        return make_env(spec.env, kwargs, "env")
    from stable_baselines3.common.monitor import Monitor

    def make() -> gym.Env:
        return Monitor(make_env(spec.env, kwargs, "env"))

    return DummyVecEnv([make] * n_envs)


def check_callback_paths(name: str, kwargs: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """The arguments of a registered SB3 callback with its ``save_path`` inside the run folder: a relative path
    is taken inside it, and a path outside it (or into the files of the run itself: ``checkpoints/``, ``tb/``,
    ``scores.csv``, ...) is refused unless ``stable_baselines3`` is trusted (``--trust-module``).

    :param name: the callback's dotted path (:data:`~sb3_kreg.registry.CALLBACKS`).
    :param kwargs: its arguments, as the config gives them.
    :param run_dir: the run folder (may not exist yet).
    :return: the arguments to build it with.
    :raises ConfigError: naming the path and the run folder.
    """
    if not isinstance(kwargs.get("save_path"), str):
        return kwargs
    given = kwargs["save_path"]
    path = Path(given) if Path(given).is_absolute() else run_dir / given
    if not sb3_callbacks_trusted():
        folder = run_dir.resolve()
        resolved = path.resolve()
        inside = resolved == folder or folder in resolved.parents
        parts = resolved.relative_to(folder).parts if inside else ()
        if not inside:
            raise ConfigError(
                f"callback: {name}: save_path {given!r} is outside the run folder {str(run_dir)!r}: a config's "
                "callbacks write into their run folder only (a relative save_path is taken inside it, e.g. "
                "save_path: saves); --trust-module stable_baselines3 lets SB3's callbacks write anywhere"
            )
        if parts and parts[0] in RUN_FOLDER_NAMES:
            raise ConfigError(
                f"callback: {name}: save_path {given!r} is the run's own {parts[0]!r}, which the run writes itself: "
                "choose another folder inside the run folder, e.g. save_path: saves"
            )
    return {**kwargs, "save_path": str(path)}


def _make_extra_callbacks(spec: RunSpec, run_dir: Path) -> list[BaseCallback]:
    """The spec's ``callback`` entries other than the score and demonstrations (registered or trusted): each
    must name a class of SB3's :class:`BaseCallback`, checked before it is called."""
    import inspect

    callbacks = []
    for entry in spec.hyperparams.get("callback") or []:
        ((name, kwargs),) = entry.items()
        try:
            factory = import_callback(name)
        except (ImportError, ValueError) as error:
            raise ConfigError(f"callback: {name}: {type(error).__name__}: {error}") from None
        if not (isinstance(factory, type) and issubclass(factory, BaseCallback)):
            what = f"the class {factory.__name__}" if isinstance(factory, type) else f"a {type(factory).__name__}"
            raise ConfigError(
                f"callback: {name} is {what}, not a subclass of SB3's BaseCallback: a callback entry names a "
                "callback class, built with its arguments"
            )
        if name in CALLBACKS:
            kwargs = check_callback_paths(name, kwargs, run_dir)
        try:
            inspect.signature(factory).bind(**kwargs)
        except TypeError as error:
            raise ConfigError(f"callback: {name} with {kwargs}: {error}") from None
        try:
            callbacks.append(factory(**kwargs))
        except (ValueError, TypeError, ImportError) as error:  # ProgressBarCallback without tqdm and rich
            raise ConfigError(f"callback: {name} with {kwargs}: {type(error).__name__}: {error}") from None
    return callbacks


def _make_model(spec: RunSpec, env: gym.Env | VecEnv, tensorboard_log: str) -> BaseAlgorithm:
    cls = algo_class(spec.algo)
    assert env.action_space.shape is not None
    kwargs = model_kwargs(spec, int(np.prod(env.action_space.shape)))
    try:
        return cls(
            spec.hyperparams["policy"], env, seed=spec.seed, tensorboard_log=tensorboard_log, verbose=0, **kwargs
        )
    except (ValueError, TypeError, KeyError, FileNotFoundError, AssertionError) as error:
        raise ConfigError(f"{cls.__name__} rejects the config: {error}") from None


def _make_demonstrator(name: str) -> Any:
    try:
        factory = import_registered(name, DEMONSTRATORS, "demonstrator")
    except (ImportError, AttributeError, ValueError) as error:
        raise ConfigError(f"demonstrator {name!r} cannot be imported: {error}") from None
    controller = factory() if isinstance(factory, type) else factory
    if not callable(controller):
        raise ConfigError(f"demonstrator {name!r} is not a controller (callable)")
    return controller


def check_demonstrator(spec: RunSpec, demonstrator: Any) -> None:
    """Refuse a demonstrator that cannot act in the run's env: it is asked for the action of the first
    observation, which must have the action space's shape and be finite (a walker's controller on Pendulum's
    three observations fails here, not after the run folder is written).

    :param spec: the run's config.
    :param demonstrator: the controller (reset again afterwards, when it can be).
    :raises ConfigError: naming the demonstrator, the env and what went wrong.
    """
    name = spec.hyperparams.get("demonstrator")
    env = make_env(spec.env, spec.hyperparams["env_kwargs"], "demonstration env")
    try:
        obs, _ = env.reset(seed=spec.seed)
        reset = getattr(demonstrator, "reset", None)
        if callable(reset):
            reset()
        action = np.asarray(demonstrator(obs), dtype=np.float64)
    except Exception as error:  # a controller of the user's may raise anything; the config is what is wrong
        raise ConfigError(
            f"demonstrator {name!r} cannot act in {spec.env!r} ({type(error).__name__}: {error}): it is a "
            "controller of another env"
        ) from None
    finally:
        env.close()
    expected = env.action_space.shape
    if action.shape != expected or not np.all(np.isfinite(action)):
        raise ConfigError(
            f"demonstrator {name!r} gives actions of shape {action.shape} for {spec.env!r}, whose actions have "
            f"shape {expected} (finite): it is a controller of another env"
        )
    reset = getattr(demonstrator, "reset", None)
    if callable(reset):
        reset()


def _make_score_callback(spec: RunSpec, run_dir: Path) -> ScoreCallback:
    hp = spec.hyperparams
    try:
        return ScoreCallback(
            spec.env,
            eval_env_kwargs=_eval_env_kwargs(spec),
            epoch_steps=hp["epoch_steps"],
            n_eval_episodes=hp["n_eval_episodes"],
            eval_seed=hp["eval_seed"],
            score=hp["score"],
            score_kwargs=hp["score_kwargs"],
            run_dir=str(run_dir),
        )
    except (ValueError, TypeError) as error:
        raise ConfigError(f"evaluation settings: {error}") from None


@dataclass
class PreparedRun:
    """A validated run, ready to write its folder and train (see :func:`prepare_run`)."""

    spec: RunSpec
    run_dir: Path
    env: gym.Env | VecEnv
    model: BaseAlgorithm
    checkpoint: Checkpoint | None
    score_callback: ScoreCallback
    demonstrator: Any
    callbacks: list[BaseCallback] = field(default_factory=list)


def prepare_run(
    spec: RunSpec, run_dir: Path, replace_plan: bool = False, state: RunFolderState | None = None
) -> PreparedRun:
    """Validate everything a run needs without writing anything: envs, model (fresh, or loaded from the
    latest checkpoint), demonstrator, score.

    :param spec: the run's config.
    :param run_dir: the run folder (may not exist yet).
    :param replace_plan: see :func:`~sb3_kreg.runs.run_state.inspect_run`
    :param state: the folder as the caller inspected it with ``spec`` (under the run's lock); ``None``: inspected
        here (:func:`~sb3_kreg.runs.run_state.inspect_run`).
    :raises ConfigError: on the first problem.
    """
    if state is None:
        state = inspect_run(run_dir, spec, replace_plan=replace_plan)
    extra_callbacks = _make_extra_callbacks(spec, run_dir)
    env = _make_training_env(spec)
    try:
        eval_env = make_env(spec.env, _eval_env_kwargs(spec), "evaluation env", check=True)
        try:
            check_score(spec, eval_env)
        finally:
            eval_env.close()
        check_policy(spec, env)
        check_replay_buffer(spec, env)
        check_buffer_memory(spec, env)
        checkpoint = None if state.finished else state.checkpoint
    except ConfigError:
        env.close()
        raise
    tensorboard_log = str(run_dir / TENSORBOARD)
    model = _make_model(spec, env, tensorboard_log)
    if checkpoint is not None:
        # Built fresh first (the config is validated the same way); then replaced by the checkpoint.
        if not checkpoint.replay_buffer.is_file():
            raise ConfigError(f"checkpoint {checkpoint.path} has no replay buffer: the run cannot be resumed")
        try:
            model = algo_class(spec.algo).load(
                checkpoint.model,
                env=env,
                device=model.device,
                tensorboard_log=tensorboard_log,
                verbose=0,
                **controller_prior(spec.hyperparams),
            )
        except Exception as error:  # a checkpoint this code did not write, or a damaged disk
            raise DamagedCheckpointError(
                f"checkpoint {checkpoint.model} cannot be loaded ({type(error).__name__}: {error}); nothing was "
                "changed; restore it from a backup, or delete the run folder to start again"
            ) from None
    demonstrator = None
    if spec.hyperparams["demonstrations"] > 0 and checkpoint is None:
        demonstrator = _make_demonstrator(spec.hyperparams["demonstrator"])
        check_demonstrator(spec, demonstrator)
    return PreparedRun(
        spec, run_dir, env, model, checkpoint, _make_score_callback(spec, run_dir), demonstrator, extra_callbacks
    )


def open_model(
    path: Path,
    algo: str | None,
    env_id: str,
    env_kwargs: dict[str, Any],
    trust_pickle: bool = False,
    env: Any = None,
) -> BaseAlgorithm:
    """A model a command names: opened without unpickling anything, on the spaces of ``env`` (default: an env
    made from ``env_id`` and ``env_kwargs``), or with ``trust_pickle`` by SB3's full ``load()``.

    :param path: the model zip.
    :param algo: its algorithm (``None``: detected).
    :param env_id: the env whose spaces it acts on.
    :param env_kwargs: that env's kwargs.
    :param trust_pickle: open it with SB3's ``load()``, which unpickles the zip's data (trusted files only).
    :param env: an env already made for it (left open).
    """
    if trust_pickle:
        return load_model(path, algo, safe=False)
    probe = env if env is not None else make_env(env_id, env_kwargs, "--env")
    try:
        return load_model(path, algo, observation_space=probe.observation_space, action_space=probe.action_space)
    finally:
        if env is None:
            probe.close()
