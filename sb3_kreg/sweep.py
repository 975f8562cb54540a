"""Sweeps: an experiment file expanded into runs (arms × seeds), run on this machine or on a Ray cluster.

Sweep folder layout (``<root>/``, default ``runs/<experiment>-<preset>``):

- ``sweep.yml``: experiment, preset, arms (with labels and the paper's numbers), seeds, threshold, reference
  arm, robustness settings.
- ``experiment.yml``: a copy of the experiment file.
- ``<arm>/seed-<k>/``: one run folder each (see :mod:`sb3_kreg.run_folder`), with ``train.log``.
- ``robustness.csv``: Fig. 4's scores, when the experiment has a ``robustness`` section
  (:mod:`sb3_kreg.robustness`; its functions are importable from here too).
- ``figures/`` and ``report.md``: from ``sb3-kreg plot`` and ``sb3-kreg report``.

Every run is validated before anything is written. A run whose folder has ``done`` is skipped, a run with a
checkpoint resumes, so a killed sweep is resumed by running the same command again. A run that another
process is training (it holds the run's lock) is skipped, so two sweeps of one folder share its runs.

Backends:

- ``local``: up to ``jobs`` runs at a time, each its own ``python -m sb3_kreg train`` process with one torch
  thread; its output goes to its ``train.log``, and its epoch lines are relayed to the console. On Linux the
  runs die with the sweep (``PR_SET_PDEATHSIG``), so a killed sweep leaves no run behind.
- ``ray``: one Ray task per run (``num_cpus=1``), on the cluster at ``address`` or on a local Ray instance;
  the results layout is the same. On a cluster, ``root`` must be on storage that every node sees.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.common.keep_prior import KEEP_PRIOR_KEYS
from sb3_kreg.config import ConfigError, Experiment, RunSpec
from sb3_kreg.exit_codes import EXIT_BUSY, EXIT_CONFIG, EXIT_FAILED
from sb3_kreg.preparation import check_same_spec, prepare_run
from sb3_kreg.registry import trusted_modules
from sb3_kreg.robustness import ROBUSTNESS_CSV as ROBUSTNESS_CSV
from sb3_kreg.robustness import robustness_rows as robustness_rows
from sb3_kreg.robustness import sweep_robustness
from sb3_kreg.robustness import write_robustness_csv as write_robustness_csv
from sb3_kreg.run_folder import (
    CONFIG,
    DONE,
    EXPERIMENT_COPY,
    SWEEP_FILE,
    TRAIN_LOG,
    Checkpoint,
    RunBusyError,
    RunLock,
    check_run_folder,
    is_finished,
    latest_checkpoint,
    run_started,
    write_run_marker,
)
from sb3_kreg.safe_yaml import YamlError, load_yaml_file

__all__ = ["SWEEP_FILE", "SWEEP_STATES", "SweepRun", "plan_sweep", "run_sweep", "sweep_command", "write_sweep_files"]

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
        if is_finished(self.run_dir):
            return "done"
        if self.run_dir.is_dir() and RunLock(self.run_dir).locked_now():
            return "running"
        return "partial" if latest_checkpoint(self.run_dir) is not None else "pending"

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
            check_run_folder(self.run_dir)
            if is_finished(self.run_dir):
                return RunState("done", train_hours=_finished_hours(self.run_dir))
            checkpoint = latest_checkpoint(self.run_dir)  # read once: status() would read it again
            running = self.run_dir.is_dir() and RunLock(self.run_dir).locked_now()
            status = "running" if running else "partial" if checkpoint is not None else "pending"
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
    try:
        record = json.loads((run_dir / DONE).read_text(encoding="utf-8"))
        with open(run_dir / TRAIN_LOG, encoding="utf-8", errors="replace") as log:
            first_line = log.readline()
    except (OSError, ValueError):
        return None
    # A population member records the population's time (runs finished before ``population`` was recorded
    # are told by their log's first line, which names the population).
    if not isinstance(record, dict) or "population" in record or first_line.startswith("[population] "):
        return None
    seconds = record.get("train_time_s")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds) or seconds < 0:
        return None
    return float(seconds) / 3600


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
            done_epochs = state.checkpoint.epoch if state.checkpoint is not None else 0
            left += per_run * max(0.0, 1 - done_epochs / run.n_epochs)
    return finished, per_run, left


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
    per arm is built (with its envs, prior and score, from its first unfinished run's checkpoint if it has
    one) to catch what only the constructor checks.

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
    # Seed-major order: a sweep stopped part-way has compared its arms at (nearly) equal repetitions.
    runs = []
    for seed in seed_list:
        for arm in arm_names:
            spec = experiment.spec(arm, seed, chosen.name)
            run = SweepRun(arm, seed, spec, root / arm / f"seed-{seed}")
            if build:  # a folder of the user's own is never planned over (--list shows it as damaged)
                check_run_folder(run.run_dir)
            check_same_spec(spec, run.run_dir, replace_plan=True)
            runs.append(run)
    for arm in arm_names if build else ():
        pending = [run for run in runs if run.arm == arm and not is_finished(run.run_dir)]
        if pending:
            prepared = prepare_run(pending[0].spec, pending[0].run_dir, replace_plan=True)
            prepared.env.close()
    return runs


def _arm_record(experiment: Experiment, arm: str) -> dict[str, Any]:
    """An arm's entry in ``sweep.yml``: its label, and the paper's numbers when the experiment has them."""
    paper = experiment.arm_paper(arm)
    return {"label": experiment.arm_label(arm), **({"paper": paper} if paper else {})}


def _sweep_record(experiment: Experiment, preset: str, runs: Sequence[SweepRun], root: Path) -> dict[str, Any]:
    previous: dict[str, Any] = {}
    sweep_file = root / SWEEP_FILE
    if sweep_file.is_file():
        with contextlib.suppress(YamlError):
            loaded = load_yaml_file(sweep_file)
            previous = loaded if isinstance(loaded, dict) else {}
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

    A run that has not started (:func:`~sb3_kreg.run_folder.run_started`) gets the current config even if an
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
    config = run_dir / CONFIG
    if config.is_file() and (run_started(run_dir) or config.read_text() == text):
        return
    lock = RunLock(run_dir)
    try:
        lock.acquire()
    except RunBusyError:
        return
    try:
        if not config.is_file() or not run_started(run_dir):
            write_run_marker(run_dir)
            atomic_write_text(config, text)
    finally:
        lock.release()


# --- backends -----------------------------------------------------------------------------------------


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Ask Linux to SIGKILL this process when its parent dies (a killed sweep leaves no run behind)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG


def _train_argv(run: SweepRun) -> list[str]:
    return ["train", "--run_dir", str(run.run_dir), "--threads", "1", "--name", run.name]


@dataclass
class _Outcome:
    run: SweepRun
    exit_code: int


def _tail(path: Path, lines: int = 3) -> str:
    with contextlib.suppress(OSError):
        text = path.read_text(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])
    return ""


class _LogRelay:
    """Echo the progress lines (those starting with ``[``) that runs append to their ``train.log``."""

    def __init__(self, echo: Echo):
        self.echo = echo
        self.offsets: dict[Path, int] = {}

    def start(self, run: SweepRun) -> Path:
        path = run.run_dir / TRAIN_LOG
        self.offsets[path] = path.stat().st_size if path.exists() else 0
        return path

    def poll(self, run: SweepRun) -> None:
        path = run.run_dir / TRAIN_LOG
        offset = self.offsets.get(path, 0)
        try:
            with open(path, "rb") as file:
                file.seek(offset)
                chunk = file.read()
        except OSError:
            return
        complete = chunk.rfind(b"\n") + 1
        for line in chunk[:complete].decode(errors="replace").splitlines():
            if line.startswith("["):
                self.echo(line)
        self.offsets[path] = offset + complete


def _population_argv(runs: Sequence[SweepRun], compiled: bool = False) -> list[str]:
    names = [run.name for run in runs]
    argv = ["train-population", *(str(run.run_dir) for run in runs), "--names", *names, "--threads", "1"]
    return [*argv, "--compile"] if compiled else argv


def population_groups(runs: Sequence[SweepRun], size: int) -> list[list[SweepRun]]:
    """Split runs into populations of at most ``size`` runs that can share a process.

    Runs share a population when they have the same algorithm (KRegDDPG or KRegTD3), env and hyperparameters
    except those a member keeps for itself (:data:`MEMBER_KEYS`; the seed too); any other run (``step: exact``,
    another algorithm, an action-space prior: ``kreg_space="actions"``, an optimizer other than plain Adam, a
    policy other than ``MlpPolicy``, a replay buffer other than SB3's plain one, e.g. ``HerReplayBuffer``, one of
    the keep-the-prior options, e.g. ``prior_steps``) is a group of its own, trained by ``train``.

    :param runs: the runs, in the order to train them.
    :param size: the most runs in one population.
    :return: the groups, each in the runs' order.
    """
    groups: dict[str, list[list[SweepRun]]] = {}
    for run in runs:
        hp = run.spec.hyperparams
        if (
            run.spec.algo not in POPULATION_ALGOS
            or hp.get("step") == "exact"
            or hp.get("exact")
            or hp.get("kreg_space", "weights") != "weights"
            or not _plain_adam(hp.get("policy_kwargs"))
            or hp.get("policy", "MlpPolicy") != "MlpPolicy"
            or hp.get("replay_buffer_class") not in (None, "ReplayBuffer")
            or hp.get("optimize_memory_usage")
            or any(hp.get(key) not in (None, 0, False) for key in KEEP_PRIOR_KEYS)
        ):
            key = f"alone:{run.name}"
        else:
            # A key written out at its default groups as the key left out (`step: fast`, `precision: float32`).
            shared = {k: v for k, v in hp.items() if k not in MEMBER_KEYS and SHARED_DEFAULTS.get(k, _NO_DEFAULT) != v}
            key = yaml.safe_dump([run.spec.algo, run.spec.env, shared], sort_keys=True)
        chunks = groups.setdefault(key, [[]])
        if len(chunks[-1]) >= size:
            chunks.append([])
        chunks[-1].append(run)
    return [chunk for chunks in groups.values() for chunk in chunks]


def _plain_adam(policy_kwargs: object) -> bool:
    """Whether ``policy_kwargs`` leave the optimizer the plain Adam a population implements."""
    if not isinstance(policy_kwargs, dict):
        return True
    optimizer_class = policy_kwargs.get("optimizer_class")
    name = str(getattr(optimizer_class, "__name__", optimizer_class)).split(".")[-1]
    if optimizer_class is not None and name != "Adam":
        return False
    options = policy_kwargs.get("optimizer_kwargs") or {}
    return not any(options.get(key) for key in ("amsgrad", "maximize", "weight_decay", "decoupled_weight_decay"))


def _run_local(
    runs: Sequence[SweepRun], jobs: int, echo: Echo, population_size: int | None = None, compiled: bool = False
) -> list[_Outcome]:
    """Train the runs in local processes, ``jobs`` at a time: one run per process, or with ``population_size``
    one population of up to that many runs per process (whose log is its first run's ``train.log``), its
    update compiled with ``compiled``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    pending = [[run] for run in runs] if population_size is None else population_groups(runs, population_size)
    active: dict[subprocess.Popen, tuple[list[SweepRun], Any]] = {}
    outcomes: list[_Outcome] = []
    relay = _LogRelay(echo)
    preexec = _die_with_parent if sys.platform.startswith("linux") else None
    try:
        while pending or active:
            while pending and len(active) < jobs:
                group = []
                for run in pending.pop(0):
                    if RunLock(run.run_dir).held_elsewhere():  # another sweep or train has it: not started
                        outcomes.append(_Outcome(run, EXIT_BUSY))
                        _report(run, EXIT_BUSY, len(outcomes), len(runs), echo)
                    else:
                        group.append(run)
                if not group:
                    continue
                log_path = relay.start(group[0])
                log = open(log_path, "ab")  # noqa: SIM115 - the run's output, closed when it ends
                argv = _train_argv(group[0]) if population_size is None else _population_argv(group, compiled)
                proc = subprocess.Popen(
                    [sys.executable, "-m", "sb3_kreg", *argv],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=env,
                    preexec_fn=preexec,  # the sweep starts runs from its only thread
                )
                active[proc] = (group, log)
                names = ", ".join(run.name for run in group)
                what = f"a population of {len(group)}: {names}" if population_size is not None else names
                echo(f"[sweep] started {what} (log: {log_path})")
            time.sleep(0.2)
            for proc in list(active):
                group, log = active[proc]
                relay.poll(group[0])
                code = proc.poll()
                if code is None:
                    continue
                relay.poll(group[0])
                log.close()
                del active[proc]
                for run in group:
                    # A population's exit status is its worst member's: each run is judged by its own folder.
                    run_code = code if len(group) == 1 else (0 if is_finished(run.run_dir) else code or 1)
                    outcomes.append(_Outcome(run, run_code))
                    _report(run, run_code, len(outcomes), len(runs), echo)
    except KeyboardInterrupt:
        echo("[sweep] interrupted: stopping the runs (each keeps its last checkpoint)")
        for proc in active:
            with contextlib.suppress(OSError):
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 30
        for proc in active:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
        raise
    return outcomes


#: The algorithms a population trains (:mod:`sb3_kreg.population`).
POPULATION_ALGOS = ("kreg_ddpg", "kreg_td3")
#: Hyperparameters that members of one population may set each for itself (besides the seed).
MEMBER_KEYS = ("kreg_coef", "prior", "init_from_prior", "demonstrations", "demonstrator", "n_timesteps", "eval_seed")
#: Hyperparameters that group the same written out at these values as left out.
SHARED_DEFAULTS: dict[str, Any] = {"step": "fast", "exact": False, "precision": "float32", "kreg_space": "weights"}
_NO_DEFAULT = object()
#: Runs per population by default (benchmarks/bench_population.py: the best K for bf16 on a 2-core CPU).
DEFAULT_POPULATION_SIZE = 16


def _report(run: SweepRun, code: int, n_done: int, n_total: int, echo: Echo) -> None:
    if code == 0:
        echo(f"[sweep] finished {run.name} ({n_done}/{n_total})")
    elif code == EXIT_BUSY:
        echo(f"[sweep] skipped {run.name}: another process is training it ({n_done}/{n_total})")
    else:
        echo(f"[sweep] FAILED {run.name} (exit {code}, {n_done}/{n_total}): {_tail(run.run_dir / TRAIN_LOG)}")


def ray_train(run_dir: str, name: str, trust: Sequence[str] = ()) -> int:
    """The Ray task of a run: :func:`~sb3_kreg.runner.train_folder` in the worker (what
    ``sb3-kreg train --run_dir <run_dir>`` does), with one torch thread and its output appended to the run's
    ``train.log``, as with the local backend.

    :param run_dir: the run folder (its ``config.yml`` is written by the sweep).
    :param name: the run's name in progress lines.
    :param trust: the modules the sweep's command line trusts (``--trust-module``; a worker does not inherit them).
    :return: the exit status.
    """
    import torch as th

    from sb3_kreg.registry import trust_modules
    from sb3_kreg.runner import train_folder

    trust_modules(trust)
    th.set_num_threads(1)
    with (
        open(Path(run_dir) / TRAIN_LOG, "a", buffering=1) as log,
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        try:
            result = train_folder(Path(run_dir), name=name, echo=lambda line: print(line, flush=True))
        except RunBusyError as error:
            print(f"sb3-kreg train: error: {error}", file=sys.stderr)
            return EXIT_BUSY
        except ConfigError as error:
            print(f"sb3-kreg train: error: {error}", file=sys.stderr)
            return EXIT_CONFIG
        print(result.message or f"[{name}] {result.status}", file=sys.stderr if result.exit_code else sys.stdout)
        return result.exit_code


def _run_ray(runs: Sequence[SweepRun], jobs: int, address: str | None, echo: Echo) -> list[_Outcome]:
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'ray[default]>=2.9' (or sb3-kreg[ray])") from None
    started = False
    if not ray.is_initialized():
        if address is None:
            ray.init(num_cpus=jobs, include_dashboard=False)
        else:
            ray.init(address=address)
        started = True
    task = ray.remote(num_cpus=1, max_retries=0)(ray_train)
    relay = _LogRelay(echo)
    refs = {}
    for run in runs:
        relay.start(run)
        refs[task.remote(str(run.run_dir.resolve()), run.name, trusted_modules())] = run  # type: ignore[call-arg]
        echo(f"[sweep] submitted {run.name} to Ray")
    outcomes: list[_Outcome] = []
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            for run in refs.values():
                relay.poll(run)  # the logs are readable here when root is on shared storage
            for ref in ready:
                run = refs.pop(ref)
                relay.poll(run)
                try:
                    code = int(ray.get(ref))
                except Exception as error:  # a task that died (worker killed, node lost)
                    echo(f"[sweep] {run.name}: Ray task failed: {type(error).__name__}: {error}")
                    code = 1
                outcomes.append(_Outcome(run, code))
                _report(run, code, len(outcomes), len(runs), echo)
    except KeyboardInterrupt:
        echo("[sweep] interrupted: cancelling the Ray tasks (each run keeps its last checkpoint)")
        for ref in refs:
            with contextlib.suppress(Exception):
                ray.cancel(ref)
        raise
    finally:
        if started:
            ray.shutdown()
    return outcomes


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
    :return: 0 when every run finished or is being trained by another process (a second sweep of the same
        folder shares the runs with the first: it skips those the first is training), 1 if a run failed.
    """
    if backend not in ("local", "ray", "population"):
        raise ConfigError(f"--backend: expected 'local', 'ray' or 'population', got {backend!r}")
    if isinstance(population_size, bool) or not isinstance(population_size, int) or population_size < 1:
        raise ConfigError(f"--population-size: expected an int >= 1, got {population_size!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs: expected an int >= 1, got {jobs!r}")
    if compiled and backend != "population":
        raise ConfigError(f"--compile needs --backend population, got --backend {backend}")
    preset_name = experiment.preset(preset).name
    runs = plan_sweep(experiment, preset_name, root, arms, seeds)
    write_sweep_files(experiment, preset_name, root, runs)
    todo = [run for run in runs if not is_finished(run.run_dir)]
    echo(
        f"[sweep] {experiment.name} (preset {preset_name}): {len(runs)} runs, {len(runs) - len(todo)} already "
        f"done, {len(todo)} to run with the {backend} backend, {jobs} at a time; folder {root}"
    )
    if backend == "ray":
        outcomes = _run_ray(todo, jobs, address, echo)
    else:
        outcomes = _run_local(todo, jobs, echo, population_size if backend == "population" else None, compiled)
    failed = [outcome for outcome in outcomes if outcome.exit_code not in (0, EXIT_BUSY)]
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
        return 0
    if experiment.robustness_settings(preset_name) is not None:
        sweep_robustness(root, echo=echo, jobs=jobs)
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
    :return: the exit status (:mod:`sb3_kreg.exit_codes`).
    """
    import collections

    from sb3_kreg.config import load_experiment
    from sb3_kreg.config.resolve import DEFAULT_ROOT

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
    )
