"""Sweeps: an experiment file expanded into runs (arms × seeds), run on this machine or on a Ray cluster.

Sweep folder layout (``<root>/``, default ``runs/<experiment>-<preset>``):

- ``sweep.yml``: experiment, preset, arms (with labels and the paper's numbers), seeds, threshold, reference
  arm, robustness settings.
- ``experiment.yml``: a copy of the experiment file.
- ``<arm>/seed-<k>/``: one run folder each (see :mod:`sb3_kreg.runs.run_folder`), with ``train.log``.
- ``robustness.csv``: Fig. 4's scores, when the experiment has a ``robustness`` section
  (:mod:`sb3_kreg.studies.robustness`).
- ``figures/`` and ``report.md``: from ``sb3-kreg plot`` and ``sb3-kreg report``.

Every run is validated before anything is written. A run whose folder has ``done`` is skipped, a run with a
checkpoint resumes, so a killed sweep is resumed by running the same command again. A run that another
process is training (it holds the run's lock) is skipped, so two sweeps of one folder share its runs.

Backends: ``local`` and ``population`` (:mod:`sb3_kreg.studies.sweep_local`: a process per run, or per population of
runs), ``ray`` (:mod:`sb3_kreg.studies.sweep_ray`: a Ray task per run, on this machine or a cluster).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.config import ConfigError, Experiment, RunSpec
from sb3_kreg.config.experiment import comparison_plan
from sb3_kreg.runs.checkpoints import Checkpoint
from sb3_kreg.runs.exit_codes import EXIT_BUSY, EXIT_FAILED, EXIT_INCOMPLETE
from sb3_kreg.runs.preparation import prepare_run
from sb3_kreg.runs.run_folder import (
    CONFIG,
    EXPERIMENT_COPY,
    SWEEP_FILE,
    TRAIN_LOG,
    is_finished,
    read_done,
    read_sweep_record,
    record_seconds,
    write_run_marker,
)
from sb3_kreg.runs.run_lock import RunBusyError, RunLock
from sb3_kreg.runs.run_state import RunFolderState, inspect_run
from sb3_kreg.studies.retention import first_update_epoch, starts_from_prior
from sb3_kreg.studies.robustness import sweep_robustness
from sb3_kreg.studies.sweep_local import DEFAULT_POPULATION_SIZE, TimeLimit, parse_duration, run_local
from sb3_kreg.studies.sweep_ray import run_ray

__all__ = ["SWEEP_STATES", "SweepRun", "plan_sweep", "run_sweep", "sweep_command", "write_sweep_files"]

#: The states ``sweep --list`` shows a run in (:meth:`SweepRun.describe`).
SWEEP_STATES = ("done", "running", "partial", "pending", "damaged")


Echo = Callable[[str], None]


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep.

    :param arm: the arm's name.
    :param seed: the seed.
    :param spec: its resolved config.
    :param run_dir: its folder, ``<root>/<arm>/seed-<seed>``.
    """

    arm: str
    seed: int
    spec: RunSpec
    run_dir: Path

    @property
    def name(self) -> str:
        """``<arm>/seed-<seed>``."""
        return f"{self.arm}/seed-{self.seed}"

    def status(self) -> str:
        """``done``, ``running`` (a process holds its lock), ``partial`` (has a checkpoint) or ``pending``.

        Whether it is running is read without taking its lock (:meth:`RunLock.locked_now`); where that cannot
        be read, a run being trained shows as ``partial`` or ``pending``.

        :raises DamagedCheckpointError: if its newest checkpoint is damaged.
        """
        state = inspect_run(self.run_dir, strict=False)
        if state.finished:
            return "done"
        if state.busy:
            return "running"
        return "partial" if state.checkpoint is not None else "pending"

    @property
    def n_epochs(self) -> int:
        """The run's epochs: its steps over ``epoch_steps`` (default: one epoch), rounded up."""
        hp = self.spec.hyperparams
        steps = int(hp["n_timesteps"])
        return -(-steps // int(hp.get("epoch_steps") or steps))

    def inspect(self) -> RunState:
        """The run's state for ``sweep --list``. A run that the sweep would refuse or could not resume (a
        damaged checkpoint, a folder that is not a run's, one that cannot be read) is ``damaged``, with why."""
        try:
            folder = inspect_run(self.run_dir)
            if folder.finished:
                return RunState("done", train_hours=_finished_hours(self.run_dir))
            checkpoint = folder.checkpoint
            status = "running" if folder.busy else "partial" if checkpoint is not None else "pending"
        except (ConfigError, OSError) as error:
            return RunState("damaged", problem=str(error))
        if status == "partial" and checkpoint is not None and not checkpoint.replay_buffer.is_file():
            problem = f"checkpoint {checkpoint.path} has no replay buffer: it cannot resume"
            return RunState("damaged", problem=problem)
        return RunState(status, checkpoint)

    def describe(self, state: RunState | None = None) -> str:
        """One line for ``sweep --list``: the state, the run's steps and λ, the epochs checkpointed of its epochs
        (unfinished runs), and for a damaged run why.

        :param state: its state (default: :meth:`inspect`).
        """
        state = self.inspect() if state is None else state
        hp = self.spec.hyperparams
        line = f"{state.status:<8} {hp['n_timesteps']} steps, kreg_coef {hp.get('kreg_coef')}"
        if state.checkpoint is not None:
            line += f", epoch {state.checkpoint.epoch}/{self.n_epochs}"
        return f"{line}: {state.problem}" if state.problem else line


@dataclass(frozen=True)
class RunState:
    """What ``sweep --list`` shows of a run.

    :param status: one of :data:`SWEEP_STATES`.
    :param checkpoint: an unfinished run's newest checkpoint (``None``: none, or the run is done or damaged).
    :param problem: why it is damaged (empty otherwise).
    :param train_hours: a finished run's training time in hours, as its ``done`` record has it (``None``: not
        recorded, or the run was trained in a population, whose members record the population's time).
    """

    status: str
    checkpoint: Checkpoint | None = None
    problem: str = ""
    train_hours: float | None = None


def _finished_hours(run_dir: Path) -> float | None:
    """A finished run's ``train_time_s`` in hours (``None``: unreadable, not recorded, or a population's)."""
    record = read_done(run_dir)
    if record is None:
        return None
    try:
        with open(run_dir / TRAIN_LOG, encoding="utf-8", errors="replace") as log:
            first_line = log.readline()
    except FileNotFoundError:  # a run restored from its results, or trained outside a sweep
        first_line = ""
    except OSError:
        return None
    # A population member records the population's time. Members finished before ``population`` was recorded are
    # told by their log's first line, which names the population; restored without their log, they would count
    # the population's time, which only makes the estimates cautious.
    if "population" in record or first_line.startswith("[population] "):
        return None
    seconds = record_seconds(record, "train_time_s")
    return None if seconds is None else seconds / 3600


def remaining_hours(runs: Sequence[SweepRun], states: Sequence[RunState]) -> tuple[list[float], float, float] | None:
    """The training hours of the finished runs, their median, and an estimate of the hours the unfinished ones
    need.

    A finished run's hours are its processes' wall time while training (resumes included). An unfinished run
    needs their median times the share of its epochs not yet checkpointed (a damaged run: all of them): the
    median, since a few runs trained on a busier machine would pull a mean up. ``None`` when no finished run
    records its own time.

    :param runs: the sweep's runs.
    :param states: their states (:meth:`SweepRun.inspect`), in the same order.
    """
    finished = [state.train_hours for state in states if state.status == "done" and state.train_hours is not None]
    if not finished:
        return None
    per_run = statistics.median(finished)
    left = 0.0
    for run, state in zip(runs, states, strict=True):
        if state.status != "done":
            left += per_run * _share_left(run, state)
    return finished, per_run, left


def _share_left(run: SweepRun, state: RunState) -> float:
    """The share of an unfinished run's epochs not yet checkpointed (a damaged run: all of them)."""
    done_epochs = state.checkpoint.epoch if state.checkpoint is not None else 0
    return max(0.0, 1 - done_epochs / run.n_epochs)


def expected_seconds(runs: Sequence[SweepRun], states: Sequence[RunState]) -> dict[str, float]:
    """Each unfinished run's expected training time in seconds, for a time limit: the median time of its arm's
    finished runs (an arm with none: of all finished runs), times the share of its epochs not yet checkpointed.
    Empty when no finished run records its own time.

    :param runs: the sweep's runs.
    :param states: their states (:meth:`SweepRun.inspect`), in the same order.
    """
    by_arm: dict[str, list[float]] = {}
    for run, state in zip(runs, states, strict=True):
        if state.status == "done" and state.train_hours is not None:
            by_arm.setdefault(run.arm, []).append(state.train_hours * 3600)
    if not by_arm:
        return {}
    overall = statistics.median([seconds for times in by_arm.values() for seconds in times])
    expected = {}
    for run, state in zip(runs, states, strict=True):
        if state.status != "done":
            per_run = statistics.median(by_arm[run.arm]) if run.arm in by_arm else overall
            expected[run.name] = per_run * _share_left(run, state)
    return expected


def _finished_elsewhere(experiment: Experiment, preset: str, root: Path, runs: Sequence[SweepRun]) -> list[SweepRun]:
    """The finished runs of the sweep folder's other seeds (an earlier stage's, recorded in ``sweep.yml``) of the
    same arms: their times tell a time limit how long this stage's runs take before any of them has finished."""
    record = read_sweep_record(root) or {}
    planned = {run.seed for run in runs}
    others = sorted(set(record.get("seeds") or []) - planned)
    if not others or not runs:
        return []
    arms = list(dict.fromkeys(run.arm for run in runs))
    try:
        candidates = plan_sweep(experiment, preset, root, arms, others, build=False)
    except ConfigError:  # an earlier stage that is not this one's any more (another config): no times from it
        return []
    return [run for run in candidates if is_finished(run.run_dir)]


def _check_retention_endpoints(experiment: Experiment, preset: str) -> None:
    """An analysis that compares arms on retention needs runs that start from their prior and whose first actor
    update the hyperparameters tell: checked before any run, not found at the first look."""
    if not experiment.analysis or experiment.reference is None:
        return
    where = f"{experiment.path}: analysis"
    for arm, against, endpoints in comparison_plan(
        experiment.analysis, where, list(experiment.arms), experiment.reference
    ):
        if "retention" not in endpoints:
            continue
        for name in (arm, against):
            spec = experiment.spec(name, 0, preset)
            if not starts_from_prior(spec.hyperparams):
                raise ConfigError(
                    f"{where}: comparisons: {arm!r} against {against!r} on retention, but the runs of {name!r} do "
                    "not start from their prior (init_from_prior, or residual, with a prior)"
                )
            if first_update_epoch(spec.hyperparams, spec.algo) is None:
                raise ConfigError(
                    f"{where}: comparisons: {arm!r} against {against!r} on retention, but the runs of {name!r} "
                    "do not train once per step with epoch_steps set, so their first actor update is not known"
                )


def plan_sweep(
    experiment: Experiment,
    preset: str | None,
    root: Path,
    arms: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    build: bool = True,
) -> list[SweepRun]:
    """Expand an experiment into its runs and validate every one of them; nothing is written.

    Each run's config is checked, the folder of a started run must hold the same config, and one model
    per arm is built (with its envs, prior and score, from the checkpoint of its first unfinished run that no
    other process trains, if it has one) to catch what only the constructor checks.

    :param experiment: the experiment.
    :param preset: the preset's name (``None``: the experiment's default).
    :param root: the sweep folder.
    :param arms: the arms to run (default: the preset's); any arm of the experiment may be named.
    :param seeds: the seeds (default: the preset's).
    :param build: whether to build one model per arm (``sweep --list`` does not: it shows a run it cannot
        resume as damaged, and trains nothing).
    :raises ConfigError: on the first problem.
    """
    chosen = experiment.preset(preset)
    arm_names = list(arms) if arms else list(chosen.arms)
    for arm in arm_names:
        if arm not in experiment.arms:
            experiment.spec(arm, 0, chosen.name)  # raises the unknown-arm error with a suggestion
    seed_list = list(seeds) if seeds else list(chosen.seeds)
    if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seed_list):
        raise ConfigError(f"seeds: expected ints >= 0, got {seed_list}")
    _check_retention_endpoints(experiment, chosen.name)
    # Seed-major order: a sweep stopped part-way has compared its arms at (nearly) equal repetitions.
    runs: list[tuple[SweepRun, RunFolderState]] = []
    for seed in seed_list:
        for arm in arm_names:
            spec = experiment.spec(arm, seed, chosen.name)
            run = SweepRun(arm, seed, spec, root / arm / f"seed-{seed}")
            # A folder of the user's own is never planned over (--list shows it as damaged).
            runs.append((run, inspect_run(run.run_dir, spec, replace_plan=True, strict=build)))
    for arm in arm_names if build else ():
        # Never a run another process trains: it skips that one, whose checkpoint may be mid-replacement.
        pending = [(run, state) for run, state in runs if run.arm == arm and not state.finished and not state.busy]
        if pending:
            run, state = pending[0]
            prepare_run(run.spec, run.run_dir, replace_plan=True, state=state).env.close()
    return [run for run, _ in runs]


def _arm_record(experiment: Experiment, arm: str) -> dict[str, Any]:
    """An arm's entry in ``sweep.yml``: its label, and the paper's numbers when the experiment has them."""
    paper = experiment.arm_paper(arm)
    return {"label": experiment.arm_label(arm), **({"paper": paper} if paper else {})}


def _sweep_record(experiment: Experiment, preset: str, runs: Sequence[SweepRun], root: Path) -> dict[str, Any]:
    previous = read_sweep_record(root) or {}
    if previous and (previous.get("experiment"), previous.get("preset")) != (experiment.name, preset):
        raise ConfigError(
            f"{root} holds the sweep {previous.get('experiment')!r} (preset {previous.get('preset')!r}), "
            f"not {experiment.name!r} (preset {preset!r}): choose another --root"
        )
    arms = list(dict.fromkeys([*(previous.get("arms") or {}), *(run.arm for run in runs)]))
    arms = [arm for arm in experiment.arms if arm in arms]
    seeds = sorted({*(previous.get("seeds") or []), *(run.seed for run in runs)})
    return {
        "experiment": experiment.name,
        "experiment_file": str(experiment.path),
        "description": experiment.description,
        "preset": preset,
        "threshold": experiment.threshold,
        "reference": experiment.reference,
        "arms": {arm: _arm_record(experiment, arm) for arm in arms},
        "seeds": seeds,
        "epoch_steps": runs[0].spec.hyperparams["epoch_steps"] if runs else None,
        "robustness": experiment.robustness_settings(preset),
        **({"analysis": experiment.analysis} if experiment.analysis else {}),
    }


def write_sweep_files(experiment: Experiment, preset: str, root: Path, runs: Sequence[SweepRun]) -> None:
    """Write ``sweep.yml``, ``experiment.yml`` and the ``config.yml`` of each run not started yet.

    A run that has not started (:func:`~sb3_kreg.runs.run_state.run_started`) gets the current config even if an
    earlier sweep planned another one (a changed experiment file or prior file), unless another process is
    training it right now.

    :param experiment: the experiment.
    :param preset: the preset's name.
    :param root: the sweep folder.
    :param runs: the planned runs (validated).
    """
    record = _sweep_record(experiment, preset, runs, root)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / EXPERIMENT_COPY, experiment.path.read_text())
    atomic_write_text(root / SWEEP_FILE, yaml.safe_dump(record, sort_keys=False, allow_unicode=True))
    for run in runs:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        _write_plan(run.run_dir, run.spec.to_yaml())


def _write_plan(run_dir: Path, text: str) -> None:
    """Write a run's planned ``config.yml`` if it has none, or replace it if the run has not started.

    Under the run's lock, as ``train`` writes it: a run another process is training (perhaps in its first
    epoch, before any checkpoint) keeps its config.

    :param run_dir: the run folder (exists).
    :param text: the config as YAML.
    """
    state = inspect_run(run_dir, strict=False)
    if state.config is not None and (state.started or state.config.read_text() == text):
        return
    lock = RunLock(run_dir)
    try:
        state = inspect_run(run_dir, lock=lock, strict=False)
        if state.config is None or not state.started:
            write_run_marker(run_dir)
            atomic_write_text(state.config or run_dir / CONFIG, text)
    except RunBusyError:
        return
    finally:
        lock.release()


def run_sweep(
    experiment: Experiment,
    preset: str | None,
    root: Path,
    jobs: int = 1,
    backend: str = "local",
    address: str | None = None,
    arms: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    echo: Echo = print,
    population_size: int = DEFAULT_POPULATION_SIZE,
    compiled: bool = False,
    time_limit_s: float | None = None,
    use_all_time: bool = False,
) -> int:
    """Validate, write the sweep folder, train every unfinished run, then score robustness if asked.

    :param experiment: the experiment.
    :param preset: the preset's name (``None``: the default).
    :param root: the sweep folder.
    :param jobs: runs at a time (local backend; the CPUs of a local Ray instance).
    :param backend: ``local``, ``ray`` or ``population`` (local processes, each training a population of runs).
    :param address: the Ray cluster's address (``None``: start a local instance).
    :param arms: the arms to run (default: the preset's).
    :param seeds: the seeds (default: the preset's).
    :param echo: where progress lines go.
    :param population_size: the most runs in one population (``population`` backend).
    :param compiled: compile the populations' updates (``population`` backend; see
        :class:`~sb3_kreg.population.Population`).
    :param time_limit_s: be done within this many seconds (local and population backends): start no run
        expected to end after it (:func:`expected_seconds`), and stop the runs still going at it, as Ctrl-C does
        (each keeps its last checkpoint); the robustness step starts only before it. ``None``: no limit.
    :param use_all_time: with ``time_limit_s``, start runs whenever time is left, also those expected to end
        after the limit (stopped at it, they resume on the next sweep).
    :return: 0 when every run finished (and the robustness step, if any, is done); 4
        (:data:`~sb3_kreg.runs.exit_codes.EXIT_INCOMPLETE`) when nothing failed but work is left for a later
        sweep: runs another process trains (a second sweep of the same folder shares the runs with the first: it
        skips those the first is training), runs the time limit did not start or stopped, or the robustness step;
        1 if a run failed.
    """
    if backend not in ("local", "ray", "population"):
        raise ConfigError(f"--backend: expected 'local', 'ray' or 'population', got {backend!r}")
    if isinstance(population_size, bool) or not isinstance(population_size, int) or population_size < 1:
        raise ConfigError(f"--population-size: expected an int >= 1, got {population_size!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs: expected an int >= 1, got {jobs!r}")
    if compiled and backend != "population":
        raise ConfigError(f"--compile needs --backend population, got --backend {backend}")
    if time_limit_s is not None:
        if isinstance(time_limit_s, bool) or not isinstance(time_limit_s, (int, float)) or not time_limit_s > 0:
            raise ConfigError(f"--time-limit: expected a duration > 0, got {time_limit_s!r} seconds")
        if backend == "ray":
            raise ConfigError("--time-limit works with the local and population backends, not with Ray's")
    elif use_all_time:
        raise ConfigError("--use-all-time needs --time-limit (the time to use)")
    start = time.monotonic()
    preset_name = experiment.preset(preset).name
    runs = plan_sweep(experiment, preset_name, root, arms, seeds)
    write_sweep_files(experiment, preset_name, root, runs)
    todo = [run for run in runs if not inspect_run(run.run_dir, strict=False).finished]
    echo(
        f"[sweep] {experiment.name} (preset {preset_name}): {len(runs)} runs, {len(runs) - len(todo)} already "
        f"done, {len(todo)} to run with the {backend} backend, {jobs} at a time; folder {root}"
    )
    limit = None
    if time_limit_s is not None:
        timed = [*runs, *_finished_elsewhere(experiment, preset_name, root, runs)]
        limit = TimeLimit(
            start + time_limit_s, lambda: expected_seconds(timed, [run.inspect() for run in timed]), use_all_time
        )
    if backend == "ray":
        outcomes = run_ray(todo, jobs, address, echo)
    else:
        size = population_size if backend == "population" else None
        outcomes = run_local(todo, jobs, echo, size, compiled, time_limit=limit)
    failed = [o for o in outcomes if o.exit_code not in (0, EXIT_BUSY) and not o.stopped]
    busy = [outcome.run.name for outcome in outcomes if outcome.exit_code == EXIT_BUSY]
    if failed:
        echo(f"[sweep] {len(failed)} run(s) failed; rerun the same command to retry them:")
        for outcome in failed:
            echo(f"  {outcome.run.name}: exit {outcome.exit_code}, log {outcome.run.run_dir / TRAIN_LOG}")
        return EXIT_FAILED
    if busy:
        echo(
            f"[sweep] {len(busy)} run(s) left to the process(es) training them: {', '.join(busy)}. Rerun the "
            "same command once they end for the rest (robustness, summary)"
        )
        return EXIT_INCOMPLETE
    left = [run.name for run in todo if limit is not None and not is_finished(run.run_dir)]
    if left:
        echo(f"[sweep] time limit: {len(left)} run(s) left for a later sweep; rerun the same command to go on")
        return EXIT_INCOMPLETE
    if experiment.robustness_settings(preset_name) is not None:
        if limit is not None and time.monotonic() >= limit.deadline:
            echo("[sweep] time limit: every run is done; the robustness step is left for a later sweep")
            return EXIT_INCOMPLETE
        sweep_robustness(root, echo=echo, jobs=jobs)  # started with time left, it is not stopped at the limit
    echo(f"[sweep] all {len(runs)} runs done. Next:")
    echo(f"  sb3-kreg plot {root}      # figures in {root / 'figures'}")
    echo(f"  sb3-kreg report {root}    # {root / 'report.md'}")
    echo(f"  tensorboard --logdir {root}")
    return 0


def sweep_command(
    experiment: str,
    *,
    preset: str | None = None,
    root: Path | None = None,
    jobs: int | None = None,
    backend: str = "local",
    population_size: int | None = None,
    compiled: bool = False,
    address: str | None = None,
    arms: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    list_only: bool = False,
    gym_packages: Sequence[str] = (),
    time_limit: str | None = None,
    use_all_time: bool = False,
) -> int:
    """``sb3-kreg sweep``: run an experiment file's runs (:func:`run_sweep`), or list them and their state.

    :param experiment: a shipped experiment's name or an experiment file.
    :param preset: the preset (default: the experiment's ``default_preset``).
    :param root: the sweep folder (default ``runs/<experiment>-<preset>``).
    :param jobs: runs at a time (default: the CPUs, at most the runs), >= 1.
    :param backend: ``local``, ``ray`` or ``population``.
    :param population_size: runs per population (``population`` backend only; default
        :data:`DEFAULT_POPULATION_SIZE`).
    :param compiled: compile each population's update (``population`` backend).
    :param address: a Ray cluster's address (default: a local Ray instance).
    :param arms: run only these arms.
    :param seeds: these seeds instead of the preset's.
    :param list_only: print the runs, their state and an estimate of the time left; run nothing.
    :param gym_packages: packages that register the experiment's envs.
    :param time_limit: be done within this duration (``2h50m``, ``170m``, ``90s``, ``3600``:
        :func:`~sb3_kreg.studies.sweep_local.parse_duration`); see :func:`run_sweep`.
    :param use_all_time: with ``time_limit``, also start runs expected to end after it; see :func:`run_sweep`.
    :return: the exit status (:mod:`sb3_kreg.runs.exit_codes`).
    """
    import collections

    from sb3_kreg.config import load_experiment
    from sb3_kreg.config.resolve import DEFAULT_ROOT

    time_limit_s = parse_duration(time_limit) if time_limit is not None else None
    loaded = load_experiment(experiment, gym_packages)
    preset = loaded.preset(preset).name
    root = root if root is not None else DEFAULT_ROOT / f"{loaded.name}-{preset}"
    if list_only:
        if jobs is not None and jobs < 1:  # what run_sweep checks when it runs them
            raise ConfigError(f"--jobs: expected an int >= 1, got {jobs!r}")
        runs = plan_sweep(loaded, preset, root, arms, seeds, build=False)
        states = [run.inspect() for run in runs]
        counts = collections.Counter(state.status for state in states)
        summary = ", ".join(f"{counts[status]} {status}" for status in SWEEP_STATES if counts[status])
        print(f"{loaded.name} (preset {preset}) in {root}: {len(runs)} runs ({summary})")
        for run, state in zip(runs, states, strict=True):
            print(f"  {run.name:<28} {run.describe(state)}")
        hours = remaining_hours(runs, states)
        if hours is not None and counts["done"] < len(runs):
            timed, per_run, left = hours
            at_once = jobs or os.cpu_count() or 1
            timed_runs = f"{len(timed)} finished run" + ("s" if len(timed) > 1 else "")
            print(
                f"Estimate: the {timed_runs} with a recorded time trained {min(timed):.1f}–{max(timed):.1f} h each "
                f"(median {per_run:.1f} h, wall time); at that median the other "
                f"{len(runs) - counts['done']} need about {left:.1f} run-hours, {left / at_once:.1f} h with "
                f"{at_once} at a time."
            )
        return 0
    if jobs is None:
        n_runs = len(arms or loaded.preset(preset).arms) * len(seeds or loaded.preset(preset).seeds)
        jobs = max(1, min(os.cpu_count() or 1, n_runs))
    if population_size is not None and backend != "population":
        raise ConfigError("--population-size needs --backend population")
    return run_sweep(
        loaded,
        preset,
        root,
        jobs=jobs,
        backend=backend,
        address=address,
        arms=arms,
        seeds=seeds,
        echo=lambda line: print(line, flush=True),
        population_size=population_size or DEFAULT_POPULATION_SIZE,
        compiled=compiled,
        time_limit_s=time_limit_s,
        use_all_time=use_all_time,
    )
