"""One training run in its own folder: build, validate, train, checkpoint every epoch, resume.

Run folder layout (``<run_dir>/``):

- ``config.yml``: the resolved :class:`~sb3_kreg.config.RunSpec`, written after validation, before anything else.
- ``scores.csv``: one row per epoch, the paper's score (:class:`~sb3_kreg.callbacks.ScoreCallback`).
- ``tb/<algo>_1/``: TensorBoard events: SB3's ``train/*`` and ``rollout/*``, and ``eval/score_*``.
- ``checkpoints/epoch-<k>/``: ``model.zip``, ``replay_buffer.pkl`` and ``state.json`` after epoch ``k``; only
  the latest complete one is kept. The replay buffer is deleted once the run is done.
- ``final_model.zip``: the model after the last epoch.
- ``best_model.zip`` and ``best.json``: the policy scored best so far (highest ``score_mean``, ties: the
  higher ``score_min``), as SB3's ``EvalCallback`` keeps one; ``best.json`` says which epoch. It is saved
  the moment it is scored, and becomes ``best_model.zip`` once that epoch's checkpoint exists.
- ``done``: written last (JSON: epochs, timesteps, final score, wall time); a folder with it is finished.
- ``.lock``: held (``flock``) by the process training the run; a second process refuses to start.
- ``train.log``: the run's console output, when a sweep runs it.

**Checkpoints.** After every epoch, once its row is in ``scores.csv`` and the step's transition and gradient
steps are done (see :class:`EpochEnd`), the model and replay buffer are written into
``checkpoints/.epoch-<k>.tmp-<pid>/`` (each file fsynced), which is then renamed to ``checkpoints/epoch-<k>/``,
an atomic step; only then is the previous checkpoint deleted. A kill at any moment leaves the previous
checkpoint or the new one, complete.

**Resume.** A folder with a checkpoint and no ``done`` is resumed: the model and its replay buffer are
loaded, rows of ``scores.csv`` after the checkpoint's epoch are dropped (a kill between a row and its
checkpoint), the random generators are reseeded from ``(seed, epoch)``, and training goes on with
``learn(remaining, reset_num_timesteps=False)``: no epoch is missing or repeated. The episode that was
running at the checkpoint is not continued (the env restarts), and TensorBoard keeps the events written
after the checkpoint, so its curves may show that stretch twice.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TextIO

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_kreg.callbacks import ScoreCallback
from sb3_kreg.common.atomic import atomic_write, atomic_write_text, fsync_dir
from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.config import DEMONSTRATORS, ConfigError, RunSpec, algo_class, model_kwargs
from sb3_kreg.progress import EpochBar, SpeedEstimate
from sb3_kreg.registry import import_callback, import_registered
from sb3_kreg.safe_yaml import YamlError, load_yaml_file

__all__ = [
    "CHECKPOINTS",
    "Checkpoint",
    "DamagedCheckpointError",
    "RunBusyError",
    "RunLock",
    "RunResult",
    "check_buffer_memory",
    "check_run_folder",
    "detect_algo",
    "is_finished",
    "latest_checkpoint",
    "load_model",
    "prepare_run",
    "read_run_config",
    "train_folder",
    "train_run",
    "write_checkpoint",
]

CHECKPOINTS = "checkpoints"
CONFIG = "config.yml"
SCORES = "scores.csv"
DONE = "done"
FINAL_MODEL = "final_model.zip"
BEST_MODEL = "best_model.zip"
BEST = "best.json"
# The best model of an epoch waits here until that epoch's checkpoint exists (see promote_best).
BEST_PENDING_MODEL = ".best_model.pending.zip"
BEST_PENDING = ".best.pending.json"


class RunBusyError(RuntimeError):
    """Another process holds the run folder's lock."""


class DamagedCheckpointError(ConfigError):
    """A checkpoint of a run folder is damaged (a file missing, truncated or garbled); nothing was changed."""


#: The exit status of ``sb3-kreg train`` when another process holds the run's lock (``EX_TEMPFAIL``).
EXIT_BUSY = 75


# --- checkpoints --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Checkpoint:
    """A complete checkpoint.

    :param path: its folder, ``checkpoints/epoch-<k>``.
    :param epoch: the last epoch scored before it.
    :param num_timesteps: the model's step count.
    :param replay_buffer_size: transitions in its replay buffer.
    :param train_time_s: seconds spent training up to it, summed over the processes that trained the run
        (resumes included; the lost work after a kill's last checkpoint is not counted). ``None`` for a
        checkpoint from before this was recorded.
    """

    path: Path
    epoch: int
    num_timesteps: int
    replay_buffer_size: int
    train_time_s: float | None = None

    @property
    def model(self) -> Path:
        """The model zip."""
        return self.path / "model.zip"

    @property
    def replay_buffer(self) -> Path:
        """The pickled replay buffer."""
        return self.path / "replay_buffer.pkl"


def _checkpoint_name(epoch: int) -> str:
    return f"epoch-{epoch:06d}"


def _read_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint in ``path``, checked for what a resume needs; raises ``ValueError`` saying what is wrong."""
    import zipfile

    state_file = path / "state.json"
    if not state_file.is_file():
        raise ValueError("it has no state.json")
    try:
        state = json.loads(state_file.read_text())
        if not isinstance(state, dict):
            raise TypeError(f"a JSON {type(state).__name__}, not an object")
        train_time = state.get("train_time_s")
        checkpoint = Checkpoint(
            path,
            int(state["epoch"]),
            int(state["num_timesteps"]),
            int(state["replay_buffer_size"]),
            None if train_time is None else float(train_time),
        )
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"its state.json is unreadable ({type(error).__name__}: {error})") from None
    if not checkpoint.model.is_file() or checkpoint.model.stat().st_size == 0:
        raise ValueError("its model.zip is missing or empty")
    try:
        with zipfile.ZipFile(checkpoint.model) as archive:
            missing = {"data", "policy.pth"} - set(archive.namelist())
            damaged = archive.testzip()
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as error:
        raise ValueError(f"its model.zip is not a readable zip ({error})") from None
    if missing or damaged is not None:
        what = f"lacks {sorted(missing)}" if missing else f"has a damaged entry {damaged!r}"
        raise ValueError(f"its model.zip {what}")
    return checkpoint


def latest_checkpoint(run_dir: Path) -> Checkpoint | None:
    """The newest checkpoint of a run folder, ``None`` if there is none.

    Temporary folders of a checkpoint being written (``.epoch-*``) are ignored. A damaged newest checkpoint
    is never taken for "no checkpoint" (which would start the run afresh and delete its training).

    :param run_dir: the run folder.
    :raises DamagedCheckpointError: if the newest checkpoint is damaged, naming it, what is wrong, and
        whether an earlier intact one is there to resume from.
    """
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return None
    paths = sorted(path for path in folder.glob("epoch-*") if path.is_dir())
    if not paths:
        return None
    try:
        return _read_checkpoint(paths[-1])
    except ValueError as error:
        problem = str(error)
    earlier = None
    for path in reversed(paths[:-1]):
        with contextlib.suppress(ValueError):
            earlier = _read_checkpoint(path)
            break
    hint = (
        f"the earlier checkpoint {earlier.path} (epoch {earlier.epoch}) is intact: move the damaged one out of "
        f"{folder} to resume from it"
        if earlier is not None
        else "no intact checkpoint is left: restore the folder from a backup, or delete the run folder to start again"
    )
    raise DamagedCheckpointError(f"checkpoint {paths[-1]} is damaged: {problem}; nothing was changed; {hint}")


def _write_synced(path: Path, write: Callable[[Any], object]) -> None:
    with open(path, "wb") as file:
        write(file)
        file.flush()
        os.fsync(file.fileno())


def _transitions(buffer: Any) -> int:
    """Transitions in a replay buffer (SB3's ``size()`` counts rows, one transition per env each)."""
    return 0 if buffer is None else int(buffer.size()) * int(getattr(buffer, "n_envs", 1))


def write_checkpoint(model: BaseAlgorithm, run_dir: Path, epoch: int, train_time_s: float | None = None) -> Checkpoint:
    """Write a checkpoint atomically (see the module docstring) and delete the older ones.

    :param model: the model, whose replay buffer is saved too.
    :param run_dir: the run folder.
    :param epoch: the last epoch scored.
    :param train_time_s: seconds of training so far, all processes together (``None``: unknown).
    :return: the new checkpoint.
    """
    folder = run_dir / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / _checkpoint_name(epoch)
    tmp = folder / f".{final.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    buffer = getattr(model, "replay_buffer", None)
    size = _transitions(buffer)
    try:
        _write_synced(tmp / "model.zip", model.save)
        if buffer is not None:
            _write_synced(tmp / "replay_buffer.pkl", model.save_replay_buffer)  # type: ignore[attr-defined]
        state = {
            "epoch": epoch,
            "num_timesteps": int(model.num_timesteps),
            "replay_buffer_size": size,
            "saved_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        if train_time_s is not None:
            state["train_time_s"] = round(train_time_s, 1)
        _write_synced(tmp / "state.json", lambda file: file.write(json.dumps(state, indent=1).encode()))
        fsync_dir(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        fsync_dir(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # Only now that the new checkpoint is complete do the older ones go.
    for old in folder.glob("epoch-*"):
        if old.name < final.name:
            shutil.rmtree(old, ignore_errors=True)
    return Checkpoint(final, epoch, int(model.num_timesteps), size, train_time_s)


def _clean_checkpoints(run_dir: Path, keep: Checkpoint | None) -> None:
    """Remove temporary checkpoint folders, and every checkpoint other than ``keep``."""
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        if keep is None or path != keep.path:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)


#: What a run folder may hold before its ``config.yml`` exists (the lock, a sweep's log of a run it starts).
_OWN_BEFORE_CONFIG = frozenset({".lock", "train.log"})


def check_run_folder(run_dir: Path) -> None:
    """Refuse a folder that exists and holds something other than a run of this package.

    A run folder is new, empty, or has a ``config.yml``. Anything else (a folder of the user's own files) is
    refused without touching it: a fresh start deletes ``tb/``, ``checkpoints/`` and the score files.

    :param run_dir: the run folder.
    :raises ConfigError: naming the folder and some of what it holds.
    """
    if not run_dir.exists():
        return
    if not run_dir.is_dir():
        raise ConfigError(f"run folder {str(run_dir)!r} exists but is not a folder")
    if (run_dir / CONFIG).is_file():
        return
    foreign = sorted(path.name for path in run_dir.iterdir() if path.name not in _OWN_BEFORE_CONFIG)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ConfigError(
            f"run folder {str(run_dir)!r} is not empty and holds no sb3-kreg run (no {CONFIG}; it holds {shown}): "
            "choose a new or empty folder; nothing in it was touched"
        )


def is_finished(run_dir: Path) -> bool:
    """Whether a run folder holds a finished run (its ``done`` marker).

    :param run_dir: the run folder.
    """
    return (run_dir / DONE).is_file()


# --- the lock -----------------------------------------------------------------------------------------


class RunLock:
    """An exclusive ``flock`` on ``<run_dir>/.lock``, released when the process ends, even by SIGKILL.

    :param run_dir: the run folder (must exist).
    """

    def __init__(self, run_dir: Path):
        self.path = run_dir / ".lock"
        self._file: TextIO | None = None

    def acquire(self) -> None:
        """Take the lock, or raise :class:`RunBusyError` naming the holder's pid."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not on Unix: no lock
            return
        file = open(self.path, "a+")  # noqa: SIM115 - held open: the lock lives as long as the file
        try:
            fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            file.seek(0)
            holder = file.read().strip() or "?"
            file.close()
            raise RunBusyError(
                f"run {str(self.path.parent)!r} is being trained by another process (pid {holder})"
            ) from None
        file.seek(0)
        file.truncate()
        file.write(str(os.getpid()))
        file.flush()
        self._file = file

    def release(self) -> None:
        """Release the lock."""
        if self._file is not None:
            self._file.close()
            self._file = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._file is not None

    def held_elsewhere(self) -> bool:
        """Whether another process holds the lock now (checked by taking and releasing it; the folder must exist)."""
        if self.held:
            return False
        try:
            self.acquire()
        except RunBusyError:
            return True
        self.release()
        return False


# --- building the pieces ------------------------------------------------------------------------------


def _make_env(env_id: str, kwargs: dict[str, Any], what: str, check: bool = False) -> gym.Env:
    """Make an env; with ``check``, also reset it and take one step, so that settings the env only rejects
    when it runs (a mass that overflows the physics engine, say) are refused before anything is written."""
    import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ ids)

    try:
        env = gym.make(env_id, **kwargs)
    except (TypeError, ValueError, gym.error.Error) as error:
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
    size = spec.hyperparams.get("buffer_size", 1_000_000)
    obs_space, action_space = env.observation_space, env.action_space
    if not isinstance(size, int) or obs_space.shape is None or action_space.shape is None:
        return
    obs_bytes = int(np.prod(obs_space.shape)) * np.dtype(obs_space.dtype or np.float32).itemsize
    action_bytes = int(np.prod(action_space.shape)) * np.dtype(action_space.dtype or np.float32).itemsize
    needed = size * (2 * obs_bytes + action_bytes + 3 * 4)  # obs, next obs, action, reward, done, timeout
    available = _available_memory()
    if available is not None and needed > available:
        raise ConfigError(
            f"buffer_size: {size} transitions of {spec.env!r} need {needed / 2**30:.1f} GiB of memory for the "
            f"replay buffer, but {available / 2**30:.1f} GiB is available: lower buffer_size"
        )


def _eval_env_kwargs(spec: RunSpec) -> dict[str, Any]:
    kwargs = spec.hyperparams.get("eval_env_kwargs")
    return dict(spec.hyperparams["env_kwargs"] if kwargs is None else kwargs)


def _make_training_env(spec: RunSpec) -> gym.Env | VecEnv:
    """The run's env: one env, or a :class:`~stable_baselines3.common.vec_env.DummyVecEnv` of ``n_envs``
    (SB3 wraps each in a ``Monitor``, as it wraps a single env). A separate instance is tried first, so the
    training env starts as fresh as it did before the check (a walker's world carries state across resets)."""
    kwargs = spec.hyperparams["env_kwargs"]
    n_envs = spec.hyperparams.get("n_envs", 1)
    _make_env(spec.env, kwargs, "env", check=True).close()
    if n_envs == 1:
        return _make_env(spec.env, kwargs, "env")
    from stable_baselines3.common.monitor import Monitor

    def make() -> gym.Env:
        return Monitor(_make_env(spec.env, kwargs, "env"))

    return DummyVecEnv([make] * n_envs)


def _make_extra_callbacks(spec: RunSpec) -> list[BaseCallback]:
    """The spec's ``callback`` entries other than the score and demonstrations (registered or trusted)."""
    callbacks = []
    for entry in spec.hyperparams.get("callback") or []:
        ((name, kwargs),) = entry.items()
        try:
            callback = import_callback(name)(**kwargs)
        except (ImportError, ValueError, TypeError) as error:
            raise ConfigError(f"callback: {name} with {kwargs}: {type(error).__name__}: {error}") from None
        if not isinstance(callback, BaseCallback):
            raise ConfigError(f"callback: {name} is not an SB3 callback (BaseCallback), got {type(callback).__name__}")
        callbacks.append(callback)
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


def load_model(path: str | os.PathLike, algo: str | None = None, env: Any = None) -> BaseAlgorithm:
    """Load a saved model (our own files: SB3's loader unpickles them).

    :param path: the model zip.
    :param algo: its algorithm (default: :func:`detect_algo`).
    :param env: an env to attach (for training), or ``None`` for prediction.
    """
    model_path = Path(path)
    if not model_path.is_file():
        raise ConfigError(f"model {str(path)!r} does not exist")
    import zipfile

    cls = algo_class(algo or detect_algo(model_path))
    try:
        return cls.load(model_path, env=env, device="cpu")
    except (zipfile.BadZipFile, KeyError, ValueError) as error:  # not a zip, a zip without SB3's members, …
        raise ConfigError(f"{str(path)!r} could not be loaded as a {cls.__name__} model ({error})") from None


# --- training -----------------------------------------------------------------------------------------


@dataclass
class RunResult:
    """How :func:`train_run` ended.

    :param status: ``finished``, ``already_finished``, ``interrupted`` or ``non_finite``.
    :param run_dir: the run folder.
    :param epochs: epochs in ``scores.csv``.
    :param num_timesteps: the model's step count at the end.
    :param message: what to tell the user.
    """

    status: str
    run_dir: Path
    epochs: int
    num_timesteps: int
    message: str = ""

    @property
    def exit_code(self) -> int:
        """The CLI's exit status for this result."""
        return {"finished": 0, "already_finished": 0, "interrupted": 130, "non_finite": 3}[self.status]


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


def _stored_spec(run_dir: Path) -> RunSpec | None:
    config = run_dir / CONFIG
    return RunSpec.from_file(config) if config.is_file() else None


def run_started(run_dir: Path) -> bool:
    """Whether a run folder has training to lose: it is finished, has a checkpoint or has scores.

    A folder with only the ``config.yml`` a sweep planned (or a first epoch cut short, which restarts from
    scratch) has not started.

    :param run_dir: the run folder.
    """
    if is_finished(run_dir) or (run_dir / SCORES).is_file():
        return True
    try:
        return latest_checkpoint(run_dir) is not None
    except DamagedCheckpointError:
        return True  # a damaged checkpoint is still training to lose


def check_same_spec(spec: RunSpec, run_dir: Path, replace_plan: bool = False) -> None:
    """Refuse a run folder that holds another config.

    :param spec: the config to run.
    :param run_dir: the run folder.
    :param replace_plan: accept another config in a folder that has not started (:func:`run_started`),
        whose ``config.yml`` is only a plan (a sweep replaces it; ``train`` refuses it)
    :raises ConfigError: listing the differences.
    """
    if replace_plan and not run_started(run_dir):
        return
    stored = _stored_spec(run_dir)
    if stored is not None and stored.identity() != spec.identity():
        raise ConfigError(
            f"run folder {str(run_dir)!r} holds a different config ({'; '.join(spec.differences(stored))}, "
            "given != stored): choose another run folder, or delete this one to start again"
        )


def prepare_run(spec: RunSpec, run_dir: Path, replace_plan: bool = False) -> PreparedRun:
    """Validate everything a run needs without writing anything: envs, model (fresh, or loaded from the
    latest checkpoint), demonstrator, score.

    :param spec: the run's config.
    :param run_dir: the run folder (may not exist yet).
    :param replace_plan: see :func:`check_same_spec`
    :raises ConfigError: on the first problem.
    """
    check_run_folder(run_dir)
    check_same_spec(spec, run_dir, replace_plan)
    extra_callbacks = _make_extra_callbacks(spec)
    env = _make_training_env(spec)
    _make_env(spec.env, _eval_env_kwargs(spec), "evaluation env", check=True).close()
    try:
        check_buffer_memory(spec, env)
        checkpoint = latest_checkpoint(run_dir) if not is_finished(run_dir) else None
    except ConfigError:
        env.close()
        raise
    tensorboard_log = str(run_dir / "tb")
    model = _make_model(spec, env, tensorboard_log)
    if checkpoint is not None:
        # Built fresh first (the config is validated the same way); then replaced by the checkpoint.
        if not checkpoint.replay_buffer.is_file():
            raise ConfigError(f"checkpoint {checkpoint.path} has no replay buffer: the run cannot be resumed")
        try:
            model = algo_class(spec.algo).load(
                checkpoint.model, env=env, device=model.device, tensorboard_log=tensorboard_log, verbose=0
            )
        except Exception as error:  # a checkpoint this code did not write, or a damaged disk
            raise DamagedCheckpointError(
                f"checkpoint {checkpoint.model} cannot be loaded ({type(error).__name__}: {error}); nothing was "
                "changed; restore it from a backup, or delete the run folder to start again"
            ) from None
    demonstrator = None
    if spec.hyperparams["demonstrations"] > 0 and checkpoint is None:
        demonstrator = _make_demonstrator(spec.hyperparams["demonstrator"])
    return PreparedRun(
        spec, run_dir, env, model, checkpoint, _make_score_callback(spec, run_dir), demonstrator, extra_callbacks
    )


def _read_scores(path: Path) -> tuple[list[str], list[list[str]]]:
    if not path.is_file():
        return [], []
    rows = list(csv.reader(io.StringIO(path.read_text())))
    return (rows[0], rows[1:]) if rows else ([], [])


def _truncate_scores(run_dir: Path, epoch: int) -> None:
    """Drop the rows of ``scores.csv`` after ``epoch``: they were scored after the checkpoint."""
    path = run_dir / SCORES
    header, rows = _read_scores(path)
    if not header:
        return
    kept = [row for row in rows if int(row[0]) <= epoch]
    if len(kept) < epoch:
        raise RuntimeError(f"{path} has {len(kept)} epochs, but the checkpoint was written after epoch {epoch}")
    if len(kept) != len(rows):
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(kept)
        atomic_write_text(path, buffer.getvalue())


def _duration(seconds: float) -> str:
    seconds = max(0, int(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


class EpochEnd(BaseCallback):
    """After each epoch's score: write a checkpoint and print one progress line.

    SB3 calls ``on_step`` before it stores the step's transition, and trains after the rollout, so the
    checkpoint waits for the start of the next rollout: then the replay buffer holds every transition up
    to ``num_timesteps``, the gradient steps that follow them are done, and the next step is not taken yet.
    Resuming from there continues the run as if it had not stopped (up to random draws and the episode in
    progress). ``scores.csv`` already has the epoch's row.

    :param score_callback: the run's score callback.
    :param run_dir: the run folder.
    :param n_timesteps: the run's budget, for the progress line.
    :param name: prefix of the progress line.
    :param echo: where progress lines go (``print``; ``None``: nowhere).
    :param train_time_s: seconds of training before this process (from the checkpoint it resumes; 0 for a
        fresh run, ``None`` if unknown).
    """

    def __init__(
        self,
        score_callback: ScoreCallback,
        run_dir: Path,
        n_timesteps: int,
        name: str,
        echo: Callable[[str], None] | None,
        train_time_s: float | None = 0.0,
    ):
        super().__init__()
        self.score_callback = score_callback
        self.run_dir = run_dir
        self.n_timesteps = n_timesteps
        self.name = name
        self.echo = echo
        self.checkpointed_epoch = -1
        self.best_checked_epoch = -1
        self.last_checkpoint: Checkpoint | None = None
        self._start_time = time.perf_counter()
        self._earlier_train_time = train_time_s
        self._speed: SpeedEstimate | None = None
        self._bar = EpochBar(score_callback.epoch_steps, name, enabled=None if echo is not None else False)

    def _on_training_start(self) -> None:
        self.checkpointed_epoch = self.score_callback.epoch
        self.best_checked_epoch = self.score_callback.epoch
        self._start_time = time.perf_counter()
        self._speed = SpeedEstimate(getattr(self.model, "learning_starts", 0), self.n_timesteps)
        self._speed.update(self.num_timesteps, self._start_time)

    def _on_step(self) -> bool:
        self._bar.update(self.num_timesteps)
        # Runs right after the score callback in the same step, before the step's gradient update: the
        # model now is exactly the policy that was just scored, so that is the one kept as the best.
        epoch = self.score_callback.epoch
        if epoch != self.best_checked_epoch:
            self.best_checked_epoch = epoch
            self._keep_best(epoch)
        return True

    def _on_rollout_start(self) -> None:
        epoch = self.score_callback.epoch
        if epoch != self.checkpointed_epoch:
            self.checkpointed_epoch = epoch
            self.last_checkpoint = write_checkpoint(self.model, self.run_dir, epoch, self.train_time_s())
            promote_best(self.run_dir, epoch)
            self._progress(epoch)

    def train_time_s(self) -> float | None:
        """Seconds of training so far, this process and the earlier ones (``None`` if those are unknown)."""
        if self._earlier_train_time is None:
            return None
        return self._earlier_train_time + time.perf_counter() - self._start_time

    def _on_training_end(self) -> None:
        self._on_rollout_start()  # the last epoch: no rollout follows, the last gradient steps are done
        self._bar.close()

    def _keep_best(self, epoch: int) -> None:
        """Keep this epoch's model as the best candidate when its score beats every earlier epoch's.

        The candidate is promoted to ``best_model.zip`` only once the epoch's checkpoint is written
        (:func:`promote_best`): a kill before that drops the epoch on resume, and its candidate with it.
        """
        header, rows = _read_scores(self.run_dir / SCORES)
        if not rows:
            return
        row = {key: float(value) for key, value in zip(header, rows[-1], strict=True)}
        rank = (row["score_mean"], row["score_min"])
        if not all(np.isfinite(rank)):
            return
        for path in (self.run_dir / BEST, self.run_dir / BEST_PENDING):
            if path.is_file():
                best = json.loads(path.read_text())
                if rank <= (best["score_mean"], best["score_min"]):
                    return
        atomic_write(self.run_dir / BEST_PENDING_MODEL, self.model.save)
        best = {"epoch": epoch, "num_timesteps": int(self.num_timesteps)}
        best.update({key: row[key] for key in ("score_mean", "score_min", "score_max")})
        atomic_write_text(self.run_dir / BEST_PENDING, json.dumps(best, indent=1) + "\n")

    def _progress(self, epoch: int) -> None:
        if self.echo is None:
            return
        header, rows = _read_scores(self.run_dir / SCORES)
        score = {key: float(value) for key, value in zip(header, rows[-1], strict=True)} if rows else {}
        # Speed and ETA from the steps after the warm-up (random actions, no gradient steps), smoothed.
        assert self._speed is not None
        self._speed.update(self.num_timesteps, time.perf_counter())
        eta = self._speed.eta(self.num_timesteps)
        if self._speed.speed is not None:
            speed = f"{self._speed.speed:.1f} steps/s"
        else:
            speed = f"{self._speed.warmup_speed or 0.0:.1f} steps/s (warm-up)"
        epochs = self.n_timesteps // self.score_callback.epoch_steps if self.score_callback.epoch_steps else "?"
        nan = float("nan")
        self._bar.close()
        self.echo(
            f"[{self.name}] epoch {epoch}/{epochs} | {self.num_timesteps}/{self.n_timesteps} steps | "
            f"{speed} | score {score.get('score_mean', nan):.3f} "
            f"[{score.get('score_min', nan):.3f}, {score.get('score_max', nan):.3f}] | "
            f"ETA {'?' if eta is None else _duration(eta)}"
        )


def promote_best(run_dir: Path, checkpoint_epoch: int) -> None:
    """Make the pending best model (if any) ``best_model.zip``, once its epoch is checkpointed.

    A candidate from an epoch after ``checkpoint_epoch`` belongs to a stretch that a resume trains again:
    it is dropped. The model is moved before its record, so a kill between the two renames is finished
    by the next call (on resume).

    :param run_dir: the run folder.
    :param checkpoint_epoch: the epoch of the latest complete checkpoint.
    """
    pending, pending_model = run_dir / BEST_PENDING, run_dir / BEST_PENDING_MODEL
    if not pending.is_file():
        pending_model.unlink(missing_ok=True)
        return
    if json.loads(pending.read_text())["epoch"] > checkpoint_epoch:
        pending_model.unlink(missing_ok=True)
        pending.unlink()
        return
    if pending_model.is_file():
        os.replace(pending_model, run_dir / BEST_MODEL)
    os.replace(pending, run_dir / BEST)
    fsync_dir(run_dir)


def _resume_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def train_run(
    prepared: PreparedRun,
    name: str | None = None,
    echo: Callable[[str], None] | None = print,
    lock: RunLock | None = None,
) -> RunResult:
    """Write the run folder and train (or resume) to the end of the budget.

    Ctrl-C stops the run (status ``interrupted``); a ``FloatingPointError`` from training (e.g.
    :class:`~sb3_kreg.common.errors.NonFiniteError`) stops it with status ``non_finite``. Either way the
    last checkpoint stays, and the run resumes from it when started again.

    :param prepared: from :func:`prepare_run`.
    :param name: the run's name in progress lines (default: the folder's name).
    :param echo: where progress lines go (``None``: nowhere).
    :param lock: the run's lock, if the caller took it before :func:`prepare_run` read the checkpoints (it is
        released here); ``None``: taken here.
    """
    run_dir = prepared.run_dir
    name = name or run_dir.name
    run_dir.mkdir(parents=True, exist_ok=True)
    if lock is None or not lock.held:
        lock = RunLock(run_dir)
        lock.acquire()
    try:
        finished, checkpoint = start_run(prepared, name, echo)
        if finished is not None:
            return finished
        return _learn(prepared, checkpoint, name, echo)
    finally:
        lock.release()
        prepared.env.close()


def train_folder(run_dir: Path, name: str | None = None, echo: Callable[[str], None] | None = print) -> RunResult:
    """Train (or resume) the run that a folder's ``config.yml`` describes, as ``sb3-kreg train --run_dir``
    does: the folder is checked, and the lock is taken before the checkpoints are read.

    :param run_dir: the run folder (its ``config.yml`` written by a sweep or an earlier ``train``).
    :param name: the run's name in progress lines (default: the folder's name).
    :param echo: where progress lines go (``None``: nowhere).
    :raises ConfigError: for a folder that holds no run, a bad config or a damaged checkpoint.
    :raises RunBusyError: if another process trains the run.
    """
    check_run_folder(run_dir)
    if not (run_dir / CONFIG).is_file():
        raise ConfigError(f"run folder {str(run_dir)!r} has no {CONFIG}: plan it with a sweep, or use train")
    spec = RunSpec.from_file(run_dir / CONFIG)
    if is_finished(run_dir):
        return RunResult("already_finished", run_dir, _epochs(run_dir), spec.hyperparams["n_timesteps"])
    lock = RunLock(run_dir)
    lock.acquire()
    try:
        prepared = prepare_run(spec, run_dir, replace_plan=True)
        return train_run(prepared, name=name, echo=echo, lock=lock)
    finally:
        lock.release()


def start_run(
    prepared: PreparedRun, name: str, echo: Callable[[str], None] | None = print
) -> tuple[RunResult | None, Checkpoint | None]:
    """Set a locked run folder up for training: a fresh start (config, demonstrations) or a resume (scores
    truncated to the checkpoint, replay buffer loaded). :func:`train_run` calls it with the run's lock held.

    :param prepared: from :func:`prepare_run`.
    :param name: the run's name in progress lines.
    :param echo: where progress lines go (``None``: nowhere).
    :return: ``(already_finished result, None)`` for a finished run, else ``(None, the checkpoint it resumes)``.
    """
    spec, run_dir, model = prepared.spec, prepared.run_dir, prepared.model
    say = echo or (lambda _line: None)
    if is_finished(run_dir):
        return RunResult("already_finished", run_dir, _epochs(run_dir), spec.hyperparams["n_timesteps"]), None
    checkpoint = latest_checkpoint(run_dir)
    if (checkpoint and checkpoint.path) != (prepared.checkpoint and prepared.checkpoint.path):
        raise RunBusyError(f"run {str(run_dir)!r} changed while it was being prepared; start it again")
    if checkpoint is not None:
        # Read before anything changes: a damaged buffer stops the resume with the folder as it was.
        try:
            model.load_replay_buffer(checkpoint.replay_buffer)  # type: ignore[attr-defined]
        except Exception as error:  # truncated, garbled or missing: pickle and numpy raise many kinds
            raise DamagedCheckpointError(
                f"checkpoint {checkpoint.path} cannot be resumed: its replay buffer "
                f"{checkpoint.replay_buffer.name} is damaged ({type(error).__name__}: {error}); nothing was "
                "changed; restore it from a backup, or delete the run folder to start again"
            ) from None
    _clean_checkpoints(run_dir, checkpoint)
    if checkpoint is None:
        for stale in (SCORES, FINAL_MODEL, BEST_MODEL, BEST, BEST_PENDING_MODEL, BEST_PENDING):
            (run_dir / stale).unlink(missing_ok=True)
        shutil.rmtree(run_dir / "tb", ignore_errors=True)
        config_text = spec.to_yaml()
        config = run_dir / CONFIG
        if not config.is_file() or config.read_text() != config_text:
            atomic_write_text(config, config_text)
        if prepared.demonstrator is not None:
            from sb3_kreg.demonstrations import fill_model_replay_buffer

            demo_env = _make_env(spec.env, spec.hyperparams["env_kwargs"], "demonstration env")
            try:
                fill_model_replay_buffer(
                    model, demo_env, prepared.demonstrator, spec.hyperparams["demonstrations"], seed=spec.seed
                )
            finally:
                demo_env.close()
            say(f"[{name}] replay buffer filled with {spec.hyperparams['demonstrations']} demonstration steps")
    else:
        _truncate_scores(run_dir, checkpoint.epoch)
        promote_best(run_dir, checkpoint.epoch)
        model.set_random_seed(_resume_seed(spec.seed, checkpoint.epoch))
        say(
            f"[{name}] resuming after epoch {checkpoint.epoch} (step {checkpoint.num_timesteps}, "
            f"replay buffer {checkpoint.replay_buffer_size} transitions)"
        )
    return None, checkpoint


def _epochs(run_dir: Path) -> int:
    return len(_read_scores(run_dir / SCORES)[1])


def _learn(prepared: PreparedRun, checkpoint: Checkpoint | None, name: str, echo: Any) -> RunResult:
    spec, run_dir, model = prepared.spec, prepared.run_dir, prepared.model
    n_timesteps = spec.hyperparams["n_timesteps"]
    earlier = 0.0 if checkpoint is None else checkpoint.train_time_s
    epoch_end = EpochEnd(prepared.score_callback, run_dir, n_timesteps, name, echo, earlier)
    start = time.perf_counter()
    remaining = n_timesteps - model.num_timesteps
    try:
        if remaining > 0:
            model.learn(
                remaining,
                callback=[prepared.score_callback, epoch_end, *prepared.callbacks],
                reset_num_timesteps=checkpoint is None,
                tb_log_name=spec.algo,
            )
    except KeyboardInterrupt:
        return stopped_run(prepared, epoch_end.last_checkpoint or checkpoint, name)
    except FloatingPointError as error:
        return stopped_run(prepared, epoch_end.last_checkpoint or checkpoint, name, error)
    return finish_run(prepared, epoch_end, name, start)


def stopped_run(
    prepared: PreparedRun, last: Checkpoint | None, name: str, error: FloatingPointError | None = None
) -> RunResult:
    """The result of a run stopped by Ctrl-C (``error=None``) or by a non-finite loss; its checkpoint stays.

    :param prepared: the run.
    :param last: its last complete checkpoint (``None``: none yet).
    :param name: the run's name in the message.
    :param error: the error that stopped it.
    """
    run_dir, model = prepared.run_dir, prepared.model
    if error is None:
        where = f"epoch {last.epoch}, step {last.num_timesteps}" if last else "none yet: it starts afresh"
        message = (
            f"[{name}] interrupted at step {model.num_timesteps}; last checkpoint: {where}. "
            f"Resume with: sb3-kreg train --run_dir {run_dir}"
        )
        return RunResult("interrupted", run_dir, _epochs(run_dir), int(model.num_timesteps), message)
    where = f"{last.path} (epoch {last.epoch}, step {last.num_timesteps})" if last else "none (no epoch finished)"
    advice = "Change the settings (e.g. a smaller learning_rate) in a new run folder, or resume this one"
    if not isinstance(error, NonFiniteError):  # not the training: the evaluation env or the score
        advice = "Fix the evaluation env or score, then resume"
    message = (
        f"[{name}] training stopped: {type(error).__name__}: {error}. The last good checkpoint is {where}; "
        f"it is kept. {advice} with: sb3-kreg train --run_dir {run_dir}"
    )
    return RunResult("non_finite", run_dir, _epochs(run_dir), int(model.num_timesteps), message)


def finish_run(prepared: PreparedRun, epoch_end: EpochEnd, name: str, start: float) -> RunResult:
    """Write a trained run's final model and ``done`` marker, and drop its replay buffer.

    :param prepared: the run, trained to the end of its budget.
    :param epoch_end: its epoch callback (for the training time).
    :param name: the run's name in the message.
    :param start: ``time.perf_counter()`` when this process started training it.
    """
    run_dir, model = prepared.run_dir, prepared.model
    atomic_write(run_dir / FINAL_MODEL, model.save)
    buffer = getattr(model, "replay_buffer", None)
    header, rows = _read_scores(run_dir / SCORES)
    last_row = dict(zip(header, rows[-1], strict=True)) if rows else {}
    done = {
        "epochs": len(rows),
        "num_timesteps": int(model.num_timesteps),
        "replay_buffer_size": _transitions(buffer),
        "score_mean": float(last_row["score_mean"]) if "score_mean" in last_row else None,
        "wall_time_s": round(time.perf_counter() - start, 1),  # this process only
        "train_time_s": None if (train_time := epoch_end.train_time_s()) is None else round(train_time, 1),
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    atomic_write_text(run_dir / DONE, json.dumps(done, indent=1) + "\n")
    # The run is finished: its replay buffer is no longer needed (the checkpoint's model stays).
    for buffer in (run_dir / CHECKPOINTS).glob("epoch-*/replay_buffer.pkl"):
        buffer.unlink(missing_ok=True)
    message = f"[{name}] finished: {len(rows)} epochs, {model.num_timesteps} steps, results in {run_dir}"
    return RunResult("finished", run_dir, len(rows), int(model.num_timesteps), message)
