"""Train prepared runs as one population: each member writes a normal run folder.

Each member is a run prepared by :func:`~sb3_kreg.runs.preparation.prepare_run` (its own env, model, replay buffer,
score and epoch callbacks) and set up by :func:`~sb3_kreg.runs.runner.start_run` under its own lock, exactly as
``sb3-kreg train`` does. Every member then collects its env steps with its callbacks (which score the
epochs, keep the best model and write the checkpoints): SB3's own ``collect_rollouts`` while actions are
random, then :func:`~sb3_kreg.population.rollout.collect_population_rollouts`, whose actions come from one
batched forward of the population's actors. One batched :class:`~sb3_kreg.population.core.Population` update
replaces the K ``train()`` calls. Before anything reads or saves a member's model (an epoch's score, the best
model, a checkpoint, the final model) the member's slice of the population is written back into it;
between those times a model's networks are as of its last write-back.

Members resumed from checkpoints of different epochs (a kill between two members' checkpoints) are
brought level first: the members furthest behind train as their own population until they reach the next
ones, so that no member loses or repeats an epoch and all share an update count when they train together.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from stable_baselines3.common.callbacks import BaseCallback

from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.population.core import Population, PopulationUpdate
from sb3_kreg.population.rollout import can_act_batched, collect_population_rollouts
from sb3_kreg.runs.checkpoints import Checkpoint
from sb3_kreg.runs.preparation import PreparedRun
from sb3_kreg.runs.run_lock import RunLock
from sb3_kreg.runs.runner import EpochEnd, RunResult, finish_run, start_run, stopped_run

__all__ = ["population_command", "population_step", "train_population"]


@dataclass
class _Member:
    prepared: PreparedRun
    name: str
    lock: RunLock
    checkpoint: Checkpoint | None = None
    epoch_end: EpochEnd | None = None
    callback: BaseCallback | None = None
    total: int = 0
    start: float = field(default_factory=time.perf_counter)
    result: RunResult | None = None

    @property
    def model(self) -> KRegBase:
        model = self.prepared.model
        assert isinstance(model, KRegBase)
        return model

    def needs_write_back(self) -> bool:
        """Whether the next rollout may score, save or checkpoint the model (then it must be up to date)."""
        score, epoch_end = self.prepared.score_callback, self.epoch_end
        assert epoch_end is not None
        if score.epoch != epoch_end.checkpointed_epoch or score.epoch_steps is None:
            return True  # a checkpoint is due, or epochs end with episodes (any step may score)
        return self.model.num_timesteps + self.model.train_freq.frequency >= score._next_epoch_at  # type: ignore[union-attr]


def train_population(
    prepared_runs: Sequence[PreparedRun],
    names: Sequence[str] | None = None,
    echo: Callable[[str], None] | None = print,
    locks: Sequence[RunLock] | None = None,
    compiled: bool = False,
) -> list[RunResult]:
    """
    Train (or resume) runs as one population, each to the end of its budget.

    Each run's folder, lock, checkpoints, scores, TensorBoard events, best and final models are those of
    :func:`~sb3_kreg.runs.runner.train_run`. A member whose loss turns NaN or infinite stops alone, with
    :func:`~sb3_kreg.runs.runner.train_run`'s ``non_finite`` result and message (its last checkpoint stays); the
    others go on. Ctrl-C stops all of them (``interrupted``).

    :param prepared_runs: from :func:`~sb3_kreg.runs.preparation.prepare_run`; KRegDDPG or KRegTD3 models that can
        share a population (:func:`~sb3_kreg.population.members.shared_settings`)
    :param names: the runs' names in progress lines (default: their folders' names)
    :param echo: where progress lines go (``None``: nowhere)
    :param locks: the runs' locks, if the caller took them before :func:`~sb3_kreg.runs.preparation.prepare_run`
        read the checkpoints (released here); ``None``: taken here
    :param compiled: compile the population's update (:class:`~sb3_kreg.population.core.Population`)
    :return: one result per run, in order
    :raises RunBusyError: if another process trains one of the runs (none is started then)
    """
    say = echo or (lambda _line: None)
    members = [
        _Member(
            prepared,
            names[index] if names else prepared.run_dir.name,
            locks[index] if locks else RunLock(prepared.run_dir),
        )
        for index, prepared in enumerate(prepared_runs)
    ]
    locked: list[_Member] = []
    try:
        for member in members:
            member.prepared.run_dir.mkdir(parents=True, exist_ok=True)
            if not member.lock.held:
                member.lock.acquire()
            locked.append(member)
        for member in members:
            member.result, member.checkpoint = start_run(member.prepared, member.name, echo)
            if member.result is None:
                _setup_learn(member, echo)
        try:
            _train(members, say, compiled)
        except KeyboardInterrupt:
            for member in members:
                if member.result is None:
                    assert member.epoch_end is not None
                    last = member.epoch_end.last_checkpoint or member.checkpoint
                    member.result = stopped_run(member.prepared, last, member.name)
    finally:
        for member in locked:
            member.lock.release()
        for member in members:
            member.prepared.env.close()
    results = [member.result for member in members]
    assert all(result is not None for result in results)
    return results  # type: ignore[return-value]


def _setup_learn(member: _Member, echo: Callable[[str], None] | None) -> None:
    """What ``learn()`` does before its loop, with :func:`~sb3_kreg.runs.runner.train_run`'s callbacks."""
    prepared, model = member.prepared, member.model
    n_timesteps = prepared.spec.hyperparams["n_timesteps"]
    member.epoch_end = EpochEnd(
        prepared.score_callback, prepared.run_dir, n_timesteps, member.name, echo, member.checkpoint
    )
    member.total, member.callback = model._setup_learn(
        n_timesteps - model.num_timesteps,
        [prepared.score_callback, member.epoch_end],
        reset_num_timesteps=member.checkpoint is None,
        tb_log_name=prepared.spec.algo,
    )
    member.start = time.perf_counter()  # before the training clock starts: no process trains longer than it runs
    member.callback.on_training_start(locals(), globals())


def _train(members: list[_Member], say: Callable[[str], None], compiled: bool = False) -> None:
    population: Population | None = None
    while True:
        active = [member for member in members if member.result is None]
        for member in active:
            if member.model.num_timesteps >= member.total:
                _finish(member, population, len(members))
        active = [member for member in active if member.result is None]
        if not active:
            return
        # The members furthest behind move first (all of them, once level).
        step = min(member.model.num_timesteps for member in active)
        group = [member for member in active if member.model.num_timesteps == step]
        models = [member.model for member in group]
        if population is None or population.members != models:
            if population is not None:
                population.write_back()
            population = Population(models, compiled=compiled)
        for index, member in enumerate(group):
            if member.needs_write_back():
                population.write_back([index])
        continuing, update = population_step(population, [member.callback for member in group])  # type: ignore[misc]
        stopped = [member for member, go_on in zip(group, continuing, strict=True) if not go_on]
        if update is not None:
            _record(population, update)
            for index, error in sorted(population.non_finite, key=lambda item: item[0], reverse=True):
                member = group[index]
                population.remove(index)
                assert member.epoch_end is not None
                last = member.epoch_end.last_checkpoint or member.checkpoint
                member.result = stopped_run(member.prepared, last, member.name, error)
                say(member.result.message)
        for member in stopped:
            if member.result is None:
                member.total = member.model.num_timesteps  # a callback ended training, as learn() would
        if not population.members:
            population = None


def population_step(
    population: Population, callbacks: Sequence[BaseCallback]
) -> tuple[list[bool], PopulationUpdate | None]:
    """
    One step of ``learn()``'s loop for every member: its rollout, then one batched update of all members once
    past ``learning_starts``.

    Past ``learning_starts`` the members act together (:func:`~sb3_kreg.population.rollout.collect_population_rollouts`:
    one batched forward of the population's actors, each member's own noise, env and bookkeeping), so their
    models' actors are not read and need no copy after each update. Before (random actions), or where that
    loop does not apply, each member runs SB3's own ``collect_rollouts`` with its actor written back first.

    :param population: the members, level in their step counts
    :param callbacks: each member's callback (as ``_setup_learn`` returns it)
    :return: whether each member goes on (its callback did not stop it), and the update's losses (None if
        no update ran). Members with a non-finite loss are in ``population.non_finite``.
    """
    if can_act_batched(population):
        continuing = collect_population_rollouts(population, callbacks, log_interval=4)
    else:
        if not population.actors_written_back:
            population.write_back_actors()
        continuing = []
        for model, callback in zip(population.members, callbacks, strict=True):
            assert model.env is not None
            rollout = model.collect_rollouts(
                model.env,
                callback=callback,
                train_freq=model.train_freq,  # type: ignore[arg-type]
                replay_buffer=model.replay_buffer,  # type: ignore[arg-type]
                action_noise=model.action_noise,
                learning_starts=model.learning_starts,
                log_interval=4,
            )
            continuing.append(rollout.continue_training)
    first = population.members[0]
    population.non_finite = []
    if first.num_timesteps <= first.learning_starts or first.gradient_steps == 0:
        return continuing, None
    gradient_steps = first.gradient_steps if first.gradient_steps > 0 else first.train_freq.frequency  # type: ignore[union-attr]
    update = population.train(gradient_steps)
    for model in population.members:
        model._n_updates = population.n_updates
    return continuing, update


def _finish(member: _Member, population: Population | None, n_members: int) -> None:
    """Write the member's model back, end its training (last checkpoint) and write its final model; its
    ``done`` record names the ``n_members`` runs trained together (their time is the process's)."""
    model = member.model
    if population is not None and model in population.members:
        index = population.members.index(model)
        population.write_back([index])
        population.remove(index)
    assert member.callback is not None and member.epoch_end is not None
    member.callback.on_training_end()
    member.result = finish_run(member.prepared, member.epoch_end, member.name, member.start, n_members)
    if member.epoch_end.echo is not None:
        member.epoch_end.echo(member.result.message)


def _record(population: Population, update: PopulationUpdate) -> None:
    """Each member's training values, under the tags of :meth:`~sb3_kreg.common.kreg_base.KRegBase.train`."""
    coefs = population.kreg_coefs().tolist()
    lr = population.optimizers["actor"].param_groups[0]["lr"]
    for index, model in enumerate(population.members):
        logger = model.logger
        logger.record("train/learning_rate", lr)
        logger.record("train/n_updates", population.n_updates, exclude="tensorboard")
        logger.record("train/critic_loss", update.critic_loss[index])
        logger.record("train/kreg_coef", coefs[index])
        if update.actor_loss is not None:
            logger.record("train/actor_loss", update.actor_loss[index])
        if update.kreg_loss is not None and update.prior_distance is not None:
            kreg_loss, distance = update.kreg_loss[index], update.prior_distance[index]
            if kreg_loss is not None and distance is not None:
                logger.record("train/kreg_loss", kreg_loss)
                logger.record("train/prior_distance", distance)


def population_command(
    run_dirs: Sequence[Path],
    *,
    names: Sequence[str] | None = None,
    threads: int = 1,
    quiet: bool = False,
    compiled: bool = False,
) -> int:
    """``sb3-kreg train-population``: train planned run folders (same env and shapes) as one population.

    :param run_dirs: the run folders, each with its ``config.yml``.
    :param names: one name per run for the progress lines (default: the folders).
    :param threads: torch threads, >= 1.
    :param quiet: no progress lines.
    :param compiled: compile the population's update.
    :return: the exit status: the worst of the runs' (:mod:`sb3_kreg.runs.exit_codes`).
    :raises ConfigError: for bad options, a folder without a run config, or runs that cannot share a population.
    """
    import sys

    import torch as th

    from sb3_kreg.config import ConfigError, RunSpec
    from sb3_kreg.runs.exit_codes import EXIT_BUSY, result_exit_code
    from sb3_kreg.runs.preparation import prepare_run
    from sb3_kreg.runs.run_folder import CONFIG, check_run_folder
    from sb3_kreg.runs.run_lock import RunBusyError
    from sb3_kreg.runs.run_state import inspect_run

    if threads < 1:
        raise ConfigError(f"--threads: expected an int >= 1, got {threads}")
    if names is not None and len(names) != len(run_dirs):
        raise ConfigError(f"--names: expected {len(run_dirs)} names, got {len(names)}")
    specs = []
    for run_dir in run_dirs:
        if not (run_dir / CONFIG).is_file():
            raise ConfigError(f"run folder {str(run_dir)!r} has no {CONFIG} (plan it with sweep, or use train)")
        check_run_folder(run_dir)
        specs.append(RunSpec.from_file(run_dir / CONFIG))
    th.set_num_threads(threads)
    # Each folder is read once, under its lock (taken before the checkpoints are read, as for `train`).
    locks = [RunLock(run_dir) for run_dir in run_dirs]
    try:
        states = [
            inspect_run(run_dir, spec, lock=lock) for spec, run_dir, lock in zip(specs, run_dirs, locks, strict=True)
        ]
        prepared = [
            prepare_run(spec, run_dir, state=state)
            for spec, run_dir, state in zip(specs, run_dirs, states, strict=True)
        ]
        echo = None if quiet else (lambda line: print(line, flush=True))
        labels = list(names) if names else [str(run_dir) for run_dir in run_dirs]
        if echo is not None:
            echo(f"[population] {len(prepared)} runs of {specs[0].algo} on {specs[0].env}: {', '.join(labels)}")
        results = train_population(prepared, names=labels, echo=echo, locks=locks, compiled=compiled)
    except RunBusyError as error:
        print(f"sb3-kreg train-population: error: {error}", file=sys.stderr)
        return EXIT_BUSY
    except ValueError as error:  # the runs cannot share a population (a ConfigError is one too)
        raise ConfigError(str(error)) from None
    finally:
        for lock in locks:
            lock.release()
    for result in results:
        if result.status in ("interrupted", "non_finite"):
            print(result.message, file=sys.stderr)
    return max(result_exit_code(result.status) for result in results)
