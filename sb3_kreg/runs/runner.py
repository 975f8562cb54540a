"""One training run in its own folder: build, validate, train, checkpoint every epoch, resume.

The folder's files are those of :mod:`sb3_kreg.runs.run_folder`, read with :func:`~sb3_kreg.runs.run_state.inspect_run`;
:func:`train_folder` trains one (``sb3-kreg train`` and a sweep's runs call it).

**Checkpoints.** After every epoch, once its row is in ``scores.csv`` and the step's transition and gradient
steps are done (see :class:`EpochEnd`), the model and replay buffer are written as a checkpoint
(:func:`~sb3_kreg.runs.checkpoints.write_checkpoint`, atomic); only then is the previous checkpoint deleted. A kill at
any moment leaves the previous checkpoint or the new one, complete.

**Resume.** A folder with a checkpoint and no ``done`` is resumed: the model and its replay buffer are
loaded, rows of ``scores.csv`` after the checkpoint's epoch are dropped (a kill between a row and its
checkpoint), the random generators are reseeded from ``(seed, epoch)``, and training goes on with
``learn(remaining, reset_num_timesteps=False)``: no epoch is missing or repeated. The episode that was
running at the checkpoint is not continued (the env restarts), and TensorBoard keeps the events written
after the checkpoint, so its curves may show that stretch twice.

Validating and building a run (:func:`~sb3_kreg.runs.preparation.prepare_run`) lives in
:mod:`sb3_kreg.runs.preparation`, model loading (:func:`~sb3_kreg.runs.models.load_model`,
:func:`~sb3_kreg.runs.models.detect_algo`) in :mod:`sb3_kreg.runs.models`.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_kreg.callbacks import ScoreCallback
from sb3_kreg.common.atomic import atomic_write, atomic_write_text
from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.config import ConfigError, RunSpec
from sb3_kreg.evaluation import training_machine
from sb3_kreg.runs.checkpoints import (
    Checkpoint,
    DamagedCheckpointError,
    buffer_transitions,
    clean_checkpoints,
    drop_replay_buffers,
    write_checkpoint,
)
from sb3_kreg.runs.exit_codes import EXIT_BUSY, result_exit_code
from sb3_kreg.runs.preparation import PreparedRun, make_env, prepare_run
from sb3_kreg.runs.progress import EpochBar, SpeedEstimate
from sb3_kreg.runs.run_folder import CONFIG, FINAL_MODEL, SCORES, clear_results, mark_finished, write_run_marker
from sb3_kreg.runs.run_lock import RunBusyError, RunLock
from sb3_kreg.runs.run_state import inspect_run
from sb3_kreg.runs.scores import best_rank, promote_best, read_scores, truncate_scores, write_best_candidate

__all__ = [
    "EpochEnd",
    "RunResult",
    "finish_run",
    "start_run",
    "stopped_run",
    "train_folder",
    "train_run",
]


# --- training -----------------------------------------------------------------------------------------


@dataclass
class RunResult:
    """How :func:`train_run` (or :func:`train_folder`) ended.

    :param status: ``finished``, ``already_finished``, ``interrupted``, ``non_finite``, or ``valid`` (a dry run
        of :func:`train_folder` that found nothing wrong).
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
        """The ``sb3-kreg`` exit status for this result (:func:`sb3_kreg.runs.exit_codes.result_exit_code`)."""
        return result_exit_code(self.status)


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
    :param resumed_from: the checkpoint this process resumes the run from (``None``: a fresh run), which tells
        the training time of the earlier processes and the epochs after which they stopped.
    """

    def __init__(
        self,
        score_callback: ScoreCallback,
        run_dir: Path,
        n_timesteps: int,
        name: str,
        echo: Callable[[str], None] | None,
        resumed_from: Checkpoint | None = None,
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
        self._earlier_train_time = 0.0 if resumed_from is None else resumed_from.train_time_s
        #: the epochs after which the run was resumed, this process's start included (``None``: not known)
        self.resumed_after: tuple[int, ...] | None = ()
        #: the machine and releases of each process that trained the run, this one last
        self.machines: tuple[dict[str, str] | None, ...] = (training_machine(),)
        if resumed_from is not None:
            earlier = resumed_from.resumed_after
            self.resumed_after = None if earlier is None else (*earlier, resumed_from.epoch)
            # a checkpoint from before machines were recorded: one unknown per process that trained up to it
            unknown = (None,) * (1 + len(earlier or ()))
            self.machines = (*(resumed_from.machines or unknown), *self.machines)
        self._speed: SpeedEstimate | None = None
        self._bar = EpochBar(score_callback.epoch_steps, name, enabled=None if echo is not None else False)

    def _on_training_start(self) -> None:
        self.checkpointed_epoch = self.score_callback.epoch
        self.best_checked_epoch = self.score_callback.epoch
        self._start_time = time.perf_counter()
        self._speed = SpeedEstimate(getattr(self.model, "learning_starts", 0), self.n_timesteps)
        self._speed.update(self.num_timesteps, self._start_time)
        if self.score_callback.epoch == 0 and read_scores(self.run_dir).initial() is not None:
            # The initial policy (epoch 0, the prior's when training starts from it) competes for the best model
            # too: a run never hands back a policy that scored lower than the one it started from.
            self._keep_best(0)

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
            self.last_checkpoint = write_checkpoint(
                self.model, self.run_dir, epoch, self.train_time_s(), self.resumed_after, self.machines
            )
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
        (:func:`~sb3_kreg.runs.scores.promote_best`): a kill before that drops the epoch on resume, and its
        candidate with it.
        """
        row = read_scores(self.run_dir).last()
        if not row:
            return
        rank = (row["score_mean"], row["score_min"])
        if not all(np.isfinite(rank)):
            return
        best = best_rank(self.run_dir)
        if best is not None and rank <= best:
            return
        record: dict[str, Any] = {"epoch": epoch, "num_timesteps": int(self.num_timesteps)}
        record.update({key: row[key] for key in ("score_mean", "score_min", "score_max")})
        write_best_candidate(self.run_dir, self.model.save, record)

    def _progress(self, epoch: int) -> None:
        if self.echo is None:
            return
        score = read_scores(self.run_dir).last()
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


def train_folder(
    run_dir: Path,
    spec: RunSpec | None = None,
    name: str | None = None,
    echo: Callable[[str], None] | None = print,
    resume: bool = False,
    dry_run: bool = False,
    title: str | None = None,
) -> RunResult:
    """Train (or resume) a run folder to the end of its budget: what ``sb3-kreg train`` and a sweep's runs do.

    The folder is read once (:func:`~sb3_kreg.runs.run_state.inspect_run`): whose it is, then its lock is taken before
    the checkpoints are read (a run another process is resuming is busy, not damaged), a started run must hold
    the same config, then the run is validated (:func:`prepare_run`) and trained (:func:`train_run`). A
    finished run is left as it is (status ``already_finished``).

    :param run_dir: the run folder.
    :param spec: the run's config; ``None``: the folder's ``config.yml`` (written by a sweep or an earlier run).
    :param name: the run's name in progress lines (default: the folder's name).
    :param echo: where progress lines go (``None``: nowhere).
    :param resume: refuse a folder without a checkpoint to resume from.
    :param dry_run: validate everything and write nothing: status ``valid``, the message saying what a run
        would do.
    :param title: what the first progress line says before the run's description (e.g. that it is the main job).
    :raises ConfigError: for a folder that holds no run or another config, a bad config, or a damaged checkpoint.
    :raises RunBusyError: if another process trains the run.
    """
    lock = RunLock(run_dir)
    try:
        # The lock is taken before the checkpoints are read; a finished run never changes: nothing to lock.
        state = inspect_run(
            run_dir,
            spec,
            replace_plan=True,
            read_config=spec is None,
            lock=None if dry_run else lock,
            probe_lock=dry_run,
        )
        if spec is None:
            assert state.stored_spec is not None
            spec = state.stored_spec
        if resume and state.checkpoint is None:
            raise ConfigError(f"--resume: run folder {str(run_dir)!r} has no checkpoint to resume from")
        if state.finished:
            return RunResult("already_finished", run_dir, _epochs(run_dir), spec.hyperparams["n_timesteps"])
        prepared = prepare_run(spec, run_dir, replace_plan=True, state=state)
        if dry_run:
            prepared.env.close()
            last = prepared.checkpoint
            plan = f"resumes after epoch {last.epoch}" if last else "starts afresh"
            message = f"valid; would train into {run_dir} ({plan}); nothing written"
            return RunResult("valid", run_dir, _epochs(run_dir), int(prepared.model.num_timesteps), message)
        name = name or run_dir.name
        if echo is not None:
            what = f"{spec.algo} on {spec.env}, seed {spec.seed}, {spec.hyperparams['n_timesteps']} steps"
            echo(f"[{name}] {title + ': ' if title else ''}{what} -> {run_dir}")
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
    state = inspect_run(run_dir, strict=False)
    if state.finished:
        return RunResult("already_finished", run_dir, _epochs(run_dir), spec.hyperparams["n_timesteps"]), None
    checkpoint = state.checkpoint
    if (checkpoint and checkpoint.path) != (prepared.checkpoint and prepared.checkpoint.path):
        raise RunBusyError(f"run {str(run_dir)!r} changed while it was being prepared; start it again")
    if checkpoint is not None:
        # Read before anything changes: a damaged buffer stops the resume with the folder as it was.
        try:
            with warnings.catch_warnings():
                # HerReplayBuffer ends the episode the checkpoint cut, and says so: right here, since the
                # resumed run starts a new episode.
                warnings.filterwarnings("ignore", "The last trajectory in the replay buffer will be truncated")
                model.load_replay_buffer(checkpoint.replay_buffer)  # type: ignore[attr-defined]
        except Exception as error:  # truncated, garbled or missing: pickle and numpy raise many kinds
            raise DamagedCheckpointError(
                f"checkpoint {checkpoint.path} cannot be resumed: its replay buffer "
                f"{checkpoint.replay_buffer.name} is damaged ({type(error).__name__}: {error}); nothing was "
                "changed; restore it from a backup, or delete the run folder to start again"
            ) from None
    write_run_marker(run_dir)  # a run from before the marker gets one on its first resume
    clean_checkpoints(run_dir, checkpoint)
    if checkpoint is None:
        clear_results(run_dir)
        config_text = spec.to_yaml()
        config = run_dir / CONFIG
        if not config.is_file() or config.read_text() != config_text:
            atomic_write_text(config, config_text)
        if prepared.demonstrator is not None:
            from sb3_kreg.priors.demonstrations import fill_model_replay_buffer

            demo_env = make_env(spec.env, spec.hyperparams["env_kwargs"], "demonstration env")
            try:
                fill_model_replay_buffer(
                    model, demo_env, prepared.demonstrator, spec.hyperparams["demonstrations"], seed=spec.seed
                )
            finally:
                demo_env.close()
            say(f"[{name}] replay buffer filled with {spec.hyperparams['demonstrations']} demonstration steps")
    else:
        truncate_scores(run_dir, checkpoint.epoch)
        promote_best(run_dir, checkpoint.epoch)
        model.set_random_seed(_resume_seed(spec.seed, checkpoint.epoch))
        say(
            f"[{name}] resuming after epoch {checkpoint.epoch} (step {checkpoint.num_timesteps}, "
            f"replay buffer {checkpoint.replay_buffer_size} transitions)"
        )
    return None, checkpoint


def _epochs(run_dir: Path) -> int:
    return len(read_scores(run_dir))


def _learn(prepared: PreparedRun, checkpoint: Checkpoint | None, name: str, echo: Any) -> RunResult:
    spec, run_dir, model = prepared.spec, prepared.run_dir, prepared.model
    n_timesteps = spec.hyperparams["n_timesteps"]
    epoch_end = EpochEnd(prepared.score_callback, run_dir, n_timesteps, name, echo, checkpoint)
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


def finish_run(
    prepared: PreparedRun, epoch_end: EpochEnd, name: str, start: float, population: int | None = None
) -> RunResult:
    """Write a trained run's final model and ``done`` marker, and drop its replay buffer.

    :param prepared: the run, trained to the end of its budget.
    :param epoch_end: its epoch callback (for the training time).
    :param name: the run's name in the message.
    :param start: ``time.perf_counter()`` when this process started training it.
    :param population: the number of runs this process trained together with it (``None``: it trained alone);
        recorded as ``population`` in ``done``, since their times are the whole process's.
    """
    run_dir, model = prepared.run_dir, prepared.model
    atomic_write(run_dir / FINAL_MODEL, model.save)
    buffer = getattr(model, "replay_buffer", None)
    scores = read_scores(run_dir)
    last_row = scores.last()
    done = {
        "epochs": len(scores),
        "num_timesteps": int(model.num_timesteps),
        "replay_buffer_size": buffer_transitions(buffer),
        "score_mean": last_row.get("score_mean"),
        "wall_time_s": round(time.perf_counter() - start, 1),  # this process only
        "train_time_s": None if (train_time := epoch_end.train_time_s()) is None else round(train_time, 1),
        "resumed_after": None if epoch_end.resumed_after is None else list(epoch_end.resumed_after),
        "machines": list(epoch_end.machines),
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **({"population": population} if population is not None else {}),
    }
    mark_finished(run_dir, done)
    drop_replay_buffers(run_dir)  # the run is finished: its replay buffer is no longer needed
    message = f"[{name}] finished: {len(scores)} epochs, {model.num_timesteps} steps, results in {run_dir}"
    return RunResult("finished", run_dir, len(scores), int(model.num_timesteps), message)


def train_command(
    spec: RunSpec,
    run_dir: Path,
    *,
    name: str | None = None,
    threads: int = 1,
    quiet: bool = False,
    resume: bool = False,
    dry_run: bool = False,
    title: str | None = None,
) -> int:
    """``sb3-kreg train``: train (or resume, or validate) one run folder and say where its results are.

    :param spec: the run's config (:func:`sb3_kreg.config.resolve.resolve_train`).
    :param run_dir: the run folder.
    :param name: the prefix of the progress lines (default: the run folder).
    :param threads: torch threads, >= 1.
    :param quiet: no progress lines and no closing summary.
    :param resume: refuse a folder without a checkpoint to resume from.
    :param dry_run: validate, print the config and write nothing.
    :param title: what the first progress line says the run is (the main job).
    :return: the exit status (:mod:`sb3_kreg.runs.exit_codes`).
    :raises ConfigError: for a bad thread count, config or run folder.
    """
    import sys

    import torch as th

    from sb3_kreg.runs.run_folder import TENSORBOARD

    if threads < 1:
        raise ConfigError(f"--threads: expected an int >= 1, got {threads}")
    th.set_num_threads(threads)
    echo = None if quiet else (lambda line: print(line, flush=True))
    try:
        result = train_folder(
            run_dir, spec, name=name or str(run_dir), echo=echo, resume=resume, dry_run=dry_run, title=title
        )
    except RunBusyError as error:
        print(f"sb3-kreg train: error: {error}", file=sys.stderr)
        return EXIT_BUSY
    if dry_run:
        print(spec.to_yaml(), end="")
    if result.status == "already_finished":
        print(f"{run_dir} is already finished (it has a 'done' marker); nothing to do")
        return 0
    if result.status == "valid":
        print(f"# {result.message}")
        return 0
    if result.status in ("interrupted", "non_finite"):
        print(result.message, file=sys.stderr)
        return result_exit_code(result.status)
    if not quiet:
        print(result.message)
        print(f"  scores:      {run_dir / SCORES}")
        print(f"  model:       {run_dir / FINAL_MODEL}")
        print(f"  TensorBoard: tensorboard --logdir {run_dir / TENSORBOARD}")
        print(f"  figure:      sb3-kreg plot {run_dir}")
    return 0
