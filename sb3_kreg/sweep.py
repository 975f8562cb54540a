"""Sweeps: an experiment file expanded into runs (arms × seeds), run on this machine or on a Ray cluster.

Sweep folder layout (``<root>/``, default ``runs/<experiment>-<preset>``):

- ``sweep.yml``: experiment, preset, arms (with labels and the paper's numbers), seeds, threshold, reference
  arm, robustness settings.
- ``experiment.yml``: a copy of the experiment file.
- ``<arm>/seed-<k>/``: one run folder each (see :mod:`sb3_kreg.runner`), with ``train.log``.
- ``robustness.csv``: Fig. 4's scores, when the experiment has a ``robustness`` section.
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
import csv
import io
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.config import ConfigError, Experiment, RunSpec
from sb3_kreg.registry import trusted_modules
from sb3_kreg.runner import (
    CONFIG,
    EXIT_BUSY,
    FINAL_MODEL,
    SCORES,
    RunBusyError,
    RunLock,
    check_same_spec,
    is_finished,
    latest_checkpoint,
    prepare_run,
    read_run_config,
    run_started,
)
from sb3_kreg.safe_yaml import YamlError, load_yaml_file

__all__ = ["SWEEP_FILE", "SweepRun", "plan_sweep", "run_sweep", "sweep_robustness", "write_sweep_files"]

SWEEP_FILE = "sweep.yml"
ROBUSTNESS_CSV = "robustness.csv"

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
        """``done``, ``partial`` (has a checkpoint) or ``pending``."""
        if is_finished(self.run_dir):
            return "done"
        return "partial" if latest_checkpoint(self.run_dir) is not None else "pending"


def plan_sweep(
    experiment: Experiment,
    preset: str | None,
    root: Path,
    arms: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
) -> list[SweepRun]:
    """Expand an experiment into its runs and validate every one of them; nothing is written.

    Each run's config is checked, the folder of a started run must hold the same config, and one model
    per arm is built (with its envs, prior and score) to catch what only the constructor checks.

    :param experiment: the experiment.
    :param preset: the preset's name (``None``: the experiment's default).
    :param root: the sweep folder.
    :param arms: the arms to run (default: the preset's); any arm of the experiment may be named.
    :param seeds: the seeds (default: the preset's).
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
            check_same_spec(spec, run.run_dir, replace_plan=True)
            runs.append(run)
    for arm in arm_names:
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

    A run that has not started (:func:`~sb3_kreg.runner.run_started`) gets the current config even if an
    earlier sweep planned another one (a changed experiment file or prior file), unless another process is
    training it right now.

    :param experiment: the experiment.
    :param preset: the preset's name.
    :param root: the sweep folder.
    :param runs: the planned runs (validated).
    """
    record = _sweep_record(experiment, preset, runs, root)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "experiment.yml", experiment.path.read_text())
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
        path = run.run_dir / "train.log"
        self.offsets[path] = path.stat().st_size if path.exists() else 0
        return path

    def poll(self, run: SweepRun) -> None:
        path = run.run_dir / "train.log"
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


def _population_argv(runs: Sequence[SweepRun]) -> list[str]:
    names = [run.name for run in runs]
    return ["train-population", *(str(run.run_dir) for run in runs), "--names", *names, "--threads", "1"]


def population_groups(runs: Sequence[SweepRun], size: int) -> list[list[SweepRun]]:
    """Split runs into populations of at most ``size`` runs that can share a process.

    Runs share a population when they have the same algorithm (KRegDDPG or KRegTD3), env and hyperparameters
    except those a member keeps for itself (:data:`MEMBER_KEYS`; the seed too); any other run (``step: exact``,
    another algorithm) is a group of its own, trained by ``train``.

    :param runs: the runs, in the order to train them.
    :param size: the most runs in one population.
    :return: the groups, each in the runs' order.
    """
    groups: dict[str, list[list[SweepRun]]] = {}
    for run in runs:
        hp = run.spec.hyperparams
        if run.spec.algo not in POPULATION_ALGOS or hp.get("step") == "exact" or hp.get("exact"):
            key = f"alone:{run.name}"
        else:
            shared = {k: v for k, v in hp.items() if k not in MEMBER_KEYS}
            key = yaml.safe_dump([run.spec.algo, run.spec.env, shared], sort_keys=True)
        chunks = groups.setdefault(key, [[]])
        if len(chunks[-1]) >= size:
            chunks.append([])
        chunks[-1].append(run)
    return [chunk for chunks in groups.values() for chunk in chunks]


def _run_local(runs: Sequence[SweepRun], jobs: int, echo: Echo, population_size: int | None = None) -> list[_Outcome]:
    """Train the runs in local processes, ``jobs`` at a time: one run per process, or with ``population_size``
    one population of up to that many runs per process (whose log is its first run's ``train.log``)."""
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
                    if _busy(run.run_dir):  # another sweep or train has it: no process started for it
                        outcomes.append(_Outcome(run, EXIT_BUSY))
                        _report(run, EXIT_BUSY, len(outcomes), len(runs), echo)
                    else:
                        group.append(run)
                if not group:
                    continue
                log_path = relay.start(group[0])
                log = open(log_path, "ab")  # noqa: SIM115 - the run's output, closed when it ends
                argv = _train_argv(group[0]) if population_size is None else _population_argv(group)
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
#: Runs per population by default (benchmarks/bench_population.py: the best K for bf16 on a 2-core CPU).
DEFAULT_POPULATION_SIZE = 16


def _busy(run_dir: Path) -> bool:
    """Whether another process holds the run's lock right now (the lock is released at once if not)."""
    lock = RunLock(run_dir)
    try:
        lock.acquire()
    except RunBusyError:
        return True
    lock.release()
    return False


def _report(run: SweepRun, code: int, n_done: int, n_total: int, echo: Echo) -> None:
    if code == 0:
        echo(f"[sweep] finished {run.name} ({n_done}/{n_total})")
    elif code == EXIT_BUSY:
        echo(f"[sweep] skipped {run.name}: another process is training it ({n_done}/{n_total})")
    else:
        echo(f"[sweep] FAILED {run.name} (exit {code}, {n_done}/{n_total}): {_tail(run.run_dir / 'train.log')}")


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
    from sb3_kreg.runner import EXIT_BUSY, train_folder

    trust_modules(trust)
    th.set_num_threads(1)
    with (
        open(Path(run_dir) / "train.log", "a", buffering=1) as log,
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
            return 2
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
    :return: 0 when every run finished or is being trained by another process (a second sweep of the same
        folder shares the runs with the first: it skips those the first is training), 1 if a run failed.
    """
    if backend not in ("local", "ray", "population"):
        raise ConfigError(f"--backend: expected 'local', 'ray' or 'population', got {backend!r}")
    if isinstance(population_size, bool) or not isinstance(population_size, int) or population_size < 1:
        raise ConfigError(f"--population-size: expected an int >= 1, got {population_size!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs: expected an int >= 1, got {jobs!r}")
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
        outcomes = _run_local(todo, jobs, echo, population_size if backend == "population" else None)
    failed = [outcome for outcome in outcomes if outcome.exit_code not in (0, EXIT_BUSY)]
    busy = [outcome.run.name for outcome in outcomes if outcome.exit_code == EXIT_BUSY]
    if failed:
        echo(f"[sweep] {len(failed)} run(s) failed; rerun the same command to retry them:")
        for outcome in failed:
            echo(f"  {outcome.run.name}: exit {outcome.exit_code}, log {outcome.run.run_dir / 'train.log'}")
        return 1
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


# --- robustness (Fig. 4) ------------------------------------------------------------------------------


def _asymptotic_of(run_dir: Path, rule: str) -> float:
    from sb3_kreg.metrics import asymptotic_performance, read_score_csv

    curves = read_score_csv(run_dir / SCORES)
    return asymptotic_performance(curves.min if rule == "min_asymptotic" else curves.mean)


def write_robustness_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write robustness rows (``label, model, mass_scale, score_mean, score_min, score_max``) atomically.

    :param path: the CSV file.
    :param rows: one mapping per (model, mass scale).
    """
    buffer = io.StringIO()
    writer = csv.DictWriter(
        buffer, ["label", "model", "mass_scale", "score_mean", "score_min", "score_max"], lineterminator="\n"
    )
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    atomic_write_text(path, buffer.getvalue())


def _robustness_points(
    path: Path,
    algo: str | None,
    mass_scales: Sequence[float],
    n_eval_episodes: int,
    eval_seed: int,
    env_id: str,
    env_kwargs: dict[str, Any],
    score: str,
    score_kwargs: dict[str, Any],
) -> list[dict[str, Any]]:
    """One model's robustness curve as CSV fields (a worker of :func:`robustness_rows`), with one torch thread
    (:func:`~sb3_kreg.evaluation.one_torch_thread`, as sweeps train and evaluate)."""
    from sb3_kreg import evaluation
    from sb3_kreg.runner import load_model

    with evaluation.one_torch_thread():
        points = evaluation.robustness_curve(
            load_model(path, algo),
            mass_scales,
            n_episodes=n_eval_episodes,
            seed=eval_seed,
            env_id=env_id,
            env_kwargs=env_kwargs,
            score_fn=score,
            score_kwargs=score_kwargs,
        )
    return [point._asdict() for point in points]


def robustness_rows(
    models: Sequence[tuple[str, Path]],
    mass_scales: Sequence[float],
    n_eval_episodes: int,
    eval_seed: int,
    env_id: str,
    env_kwargs: dict[str, Any],
    score: str,
    score_kwargs: dict[str, Any],
    algo: str | None = None,
    echo: Echo | None = None,
    jobs: int = 1,
) -> list[dict[str, Any]]:
    """Score models across mass scales (:func:`sb3_kreg.evaluation.robustness_curve`), every model on the
    same episodes (seeds) at every scale.

    :param models: ``(label, model zip)`` pairs.
    :param mass_scales: the scales.
    :param n_eval_episodes: episodes per scale.
    :param eval_seed: seed of the first episode.
    :param env_id: an env id with a ``mass_scale`` kwarg.
    :param env_kwargs: its other kwargs.
    :param score: the score's name.
    :param score_kwargs: the score's kwargs.
    :param algo: the models' algorithm (default: detected per model).
    :param echo: where progress lines go.
    :param jobs: models scored at once, each in its own process (1: in this process). Every model is scored
        with one torch thread, so the rows are the same, in the same order, whatever the number.
    :return: the CSV rows, model by model in the order given.
    """
    if jobs < 1:
        raise ConfigError(f"jobs: expected an integer >= 1, got {jobs}")
    labels = [label for label, _ in models]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:  # the CSV groups rows by label: two models under one label would be merged into one policy
        clashes = "; ".join(
            f"{label!r}: " + ", ".join(str(p) for name, p in models if name == label) for label in repeated
        )
        raise ConfigError(f"robustness: every model needs its own label; repeated: {clashes}")
    settings = (mass_scales, n_eval_episodes, eval_seed, env_id, env_kwargs, score, score_kwargs)
    results: dict[int, list[dict[str, Any]]] = {}

    def done(index: int, points: list[dict[str, Any]]) -> None:
        results[index] = points
        if echo is not None:
            summary = ", ".join(f"{p['mass_scale']:g}: {p['score_mean']:.2f}" for p in points)
            echo(f"[robustness] {models[index][0]}: {summary}")

    if jobs == 1 or len(models) == 1:
        for index, (_, path) in enumerate(models):
            done(index, _robustness_points(path, algo, *settings))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked torch thread pools
        with ProcessPoolExecutor(max_workers=min(jobs, len(models)), mp_context=context) as pool:
            futures = {
                pool.submit(_robustness_points, path, algo, *settings): index for index, (_, path) in enumerate(models)
            }
            for future in as_completed(futures):
                index = futures[future]
                try:
                    points = future.result()
                except Exception as error:  # stop at once: the queued models are cancelled, nothing is written
                    pool.shutdown(wait=False, cancel_futures=True)
                    label, path = models[index]
                    kind = ConfigError if isinstance(error, ConfigError) else RuntimeError
                    raise kind(f"robustness of {label!r} ({path}) failed: {error}") from error
                done(index, points)
    return [
        {"label": label, "model": str(path), **point}
        for index, (label, path) in enumerate(models)
        for point in results[index]
    ]


def sweep_robustness(root: Path, echo: Echo | None = print, jobs: int = 1) -> Path | None:
    """Fig. 4 for a sweep: pick the best finished run of each robustness arm (``select: asymptotic`` or
    ``min_asymptotic``, as the paper hand-picks one good policy), or every finished run (``select: all``),
    and score its final model across mass scales; writes ``<root>/robustness.csv``.

    :param root: the sweep folder (with a ``robustness`` section in its ``sweep.yml``).
    :param echo: where progress lines go.
    :param jobs: models scored at once (see :func:`robustness_rows`).
    :return: the CSV, or ``None`` when the sweep has no robustness section or no finished run.
    """
    try:
        record = load_yaml_file(root / SWEEP_FILE) or {}
    except YamlError as error:
        raise ConfigError(str(error)) from None
    settings = record.get("robustness") if isinstance(record, dict) else None
    if not settings:
        return None
    rule = settings.get("select", "asymptotic")
    chosen = []
    for arm in settings["arms"]:
        finished = [path for path in sorted((root / arm).glob("seed-*")) if is_finished(path)]
        if not finished:
            if echo is not None:
                echo(f"[robustness] arm {arm!r} has no finished run yet: skipped")
            continue
        label = (record.get("arms") or {}).get(arm, {}).get("label", arm)
        if rule == "all":  # every finished run: the curve of the arm, not of one hand-picked policy
            chosen += [(f"{label} ({path.name})", path / FINAL_MODEL) for path in finished]
            continue
        best = max(finished, key=lambda path: _asymptotic_of(path, rule))
        chosen.append((f"{label} ({best.name})", best / FINAL_MODEL))
    if not chosen:
        return None
    first = read_run_config(chosen[0][1])
    if first is None:
        raise ConfigError(f"{chosen[0][1].parent} has no readable config.yml")
    hp = first["hyperparams"]
    env_kwargs = dict(settings.get("env_kwargs", hp.get("env_kwargs", {})))
    env_kwargs.pop("mass_scale", None)
    rows = robustness_rows(
        chosen,
        settings.get("mass_scales", [round(0.5 + 0.1 * i, 2) for i in range(11)]),
        settings.get("n_eval_episodes", 10),
        settings.get("eval_seed", hp.get("eval_seed", 1_000_000)),
        settings.get("env", first["env"]),
        env_kwargs,
        hp.get("score", "bipedal"),
        hp.get("score_kwargs", {}),
        echo=echo,
        jobs=jobs,
    )
    path = root / ROBUSTNESS_CSV
    write_robustness_csv(path, rows)
    if echo is not None:
        echo(f"[robustness] wrote {path}")
    return path
