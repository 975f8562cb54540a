"""The sweep's local backends: up to ``jobs`` runs at a time, each its own ``python -m sb3_kreg train`` process
with one torch thread (``local``), or one population of runs per process (``population``:
:func:`population_groups`). A run's output goes to its ``train.log``, and its epoch lines are relayed to the
console. On Linux the runs die with the sweep (``PR_SET_PDEATHSIG``), so a killed sweep leaves no run behind.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import yaml

from sb3_kreg.common.keep_prior import KEEP_PRIOR_KEYS
from sb3_kreg.config import ConfigError, RunSpec
from sb3_kreg.runs.exit_codes import EXIT_BUSY, EXIT_INTERRUPTED
from sb3_kreg.runs.run_folder import TRAIN_LOG, is_finished
from sb3_kreg.runs.run_lock import RunLock

__all__ = [
    "DEFAULT_POPULATION_SIZE",
    "MEMBER_KEYS",
    "POPULATION_ALGOS",
    "SHARED_DEFAULTS",
    "LogRelay",
    "Outcome",
    "PlannedRun",
    "TimeLimit",
    "parse_duration",
    "population_groups",
    "report_outcome",
    "run_local",
]

Echo = Callable[[str], None]


class PlannedRun(Protocol):
    """What a backend needs of a run (a :class:`~sb3_kreg.studies.sweep.SweepRun`)."""

    @property
    def name(self) -> str:
        """``<arm>/seed-<seed>``."""

    @property
    def spec(self) -> RunSpec:
        """Its resolved config."""

    @property
    def run_dir(self) -> Path:
        """Its folder."""


Run = TypeVar("Run", bound=PlannedRun)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Ask Linux to SIGKILL this process when its parent dies (a killed sweep leaves no run behind)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG


def _train_argv(run: PlannedRun) -> list[str]:
    return ["train", "--run_dir", str(run.run_dir), "--threads", "1", "--name", run.name]


@dataclass
class Outcome:
    """How a run of the sweep ended.

    :param run: the run.
    :param exit_code: its exit status (``sb3-kreg train``'s; :data:`~sb3_kreg.runs.exit_codes.EXIT_BUSY`: skipped,
        another process trains it).
    :param stopped: stopped at the sweep's time limit (:class:`TimeLimit`): not finished, resumable, not failed.
    """

    run: PlannedRun
    exit_code: int
    stopped: bool = False


@dataclass(frozen=True)
class TimeLimit:
    """When a sweep must be done: no run is started that is expected to end after ``deadline`` (unless
    ``use_all_time``), and the runs still going at it are stopped as Ctrl-C stops them (each keeps its last
    checkpoint, and resumes from it).

    :param deadline: the end, in :func:`time.monotonic` seconds.
    :param expected_s: each run's expected training time in seconds, by run name (missing: not known, and the
        run is started whenever there is time left), made anew before each start (the runs this sweep finishes
        tell the times of the others).
    :param use_all_time: start runs expected to end after the deadline too, whenever time is left (they are
        stopped at it and resume on the next sweep), so that no core idles while the limit has time to give.
    """

    deadline: float
    expected_s: Callable[[], dict[str, float]]
    use_all_time: bool = False

    def allows(self, run: PlannedRun) -> bool:
        """Whether the run may start: it is expected to end before the deadline (with ``use_all_time``: the
        deadline has not passed).

        :param run: the run.
        """
        expected = 0.0 if self.use_all_time else self.expected_s().get(run.name, 0.0)
        return time.monotonic() + expected < self.deadline


def parse_duration(text: str) -> float:
    """Seconds from a duration such as ``2h50m``, ``170m``, ``90s`` or ``3600`` (seconds).

    :param text: the duration: a number of seconds, or hours, minutes and seconds in that order, each once.
    :raises ConfigError: naming the text, for anything else (zero, another unit or order, an endless number).
    """
    import math
    import re

    value = text.strip().lower()
    match = re.fullmatch(r"([0-9]+(?:\.[0-9]+)?)|(?:([0-9.]+)h)?(?:([0-9.]+)m)?(?:([0-9.]+)s)?", value, re.ASCII)
    seconds = math.nan
    if value and match is not None:
        plain, hours, minutes, secs = match.groups()
        with contextlib.suppress(ValueError):
            seconds = (
                float(plain)
                if plain
                else sum(float(number) * unit for number, unit in ((hours, 3600), (minutes, 60), (secs, 1)) if number)
            )
    if not (math.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"--time-limit: expected a duration > 0 such as 2h50m, 170m, 90s or 3600, got {text!r}")
    return seconds


def _tail(path: Path, lines: int = 3) -> str:
    with contextlib.suppress(OSError):
        text = path.read_text(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])
    return ""


class LogRelay:
    """Echo the progress lines (those starting with ``[``) that runs append to their ``train.log``."""

    def __init__(self, echo: Echo):
        self.echo = echo
        self.offsets: dict[Path, int] = {}

    def start(self, run: PlannedRun) -> Path:
        """Relay what a run appends to its log from now on.

        :param run: the run.
        :return: its ``train.log``.
        """
        path = run.run_dir / TRAIN_LOG
        self.offsets[path] = path.stat().st_size if path.exists() else 0
        return path

    def poll(self, run: PlannedRun) -> None:
        """Echo the run's complete progress lines written since the last poll.

        :param run: the run.
        """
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


def _population_argv(runs: Sequence[PlannedRun], compiled: bool = False) -> list[str]:
    names = [run.name for run in runs]
    argv = ["train-population", *(str(run.run_dir) for run in runs), "--names", *names, "--threads", "1"]
    return [*argv, "--compile"] if compiled else argv


def population_groups(runs: Sequence[Run], size: int) -> list[list[Run]]:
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
    groups: dict[str, list[list[Run]]] = {}
    for run in runs:
        hp = run.spec.hyperparams
        if (
            run.spec.algo not in POPULATION_ALGOS
            or hp.get("step") == "exact"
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


def run_local(
    runs: Sequence[PlannedRun],
    jobs: int,
    echo: Echo,
    population_size: int | None = None,
    compiled: bool = False,
    time_limit: TimeLimit | None = None,
) -> list[Outcome]:
    """Train the runs in local processes, ``jobs`` at a time: one run per process, or with ``population_size``
    one population of up to that many runs per process (whose log is its first run's ``train.log``). A run whose
    lock another process holds is skipped (:data:`~sb3_kreg.runs.exit_codes.EXIT_BUSY`). With a ``time_limit``,
    a run (a population: its first run) that it does not allow is not started, and the runs still going at its
    deadline are stopped (:attr:`Outcome.stopped`).

    :param runs: the runs, in the order to train them.
    :param jobs: processes at a time.
    :param echo: where progress lines go.
    :param population_size: the most runs in one population (``None``: one run per process).
    :param compiled: compile the populations' updates.
    :param time_limit: when to stop starting runs, and to stop them.
    :return: one outcome per run started or skipped, in the order they ended (none for a run not started).
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    pending = [[run] for run in runs] if population_size is None else population_groups(runs, population_size)
    active: dict[subprocess.Popen, tuple[list[PlannedRun], Any]] = {}
    outcomes: list[Outcome] = []
    not_started: list[PlannedRun] = []
    relay = LogRelay(echo)
    preexec = _die_with_parent if sys.platform.startswith("linux") else None
    try:
        while pending or active:
            if time_limit is not None and active and time.monotonic() >= time_limit.deadline:
                echo(f"[sweep] time limit reached: stopping {len(active)} run(s) (each keeps its last checkpoint)")
                outcomes.extend(_stop(active, relay, len(outcomes), len(runs), echo))
            while pending and len(active) < jobs:
                if time_limit is not None and not time_limit.allows(pending[0][0]):
                    # the time left only shrinks: a run that would not end before the limit now never will
                    not_started.extend(pending.pop(0))
                    continue
                group = []
                for run in pending.pop(0):
                    if RunLock(run.run_dir).held_elsewhere():  # another sweep or train has it: not started
                        outcomes.append(Outcome(run, EXIT_BUSY))
                        report_outcome(run, EXIT_BUSY, len(outcomes), len(runs), echo)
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
                    outcomes.append(Outcome(run, run_code))
                    report_outcome(run, run_code, len(outcomes), len(runs), echo)
    except KeyboardInterrupt:
        echo("[sweep] interrupted: stopping the runs (each keeps its last checkpoint)")
        _interrupt(active)
        raise
    if not_started:
        echo(
            f"[sweep] time limit: {len(not_started)} run(s) not started, expected to end after it: "
            + ", ".join(run.name for run in not_started)
        )
    return outcomes


def _interrupt(active: dict[subprocess.Popen, Any]) -> None:
    """Stop the processes as Ctrl-C does (SIGINT: each run checkpoints and exits), killing any still alive
    after 30 s."""
    for proc in active:
        with contextlib.suppress(OSError):
            proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 30
    for proc in active:
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _stop(
    active: dict[subprocess.Popen, tuple[list[PlannedRun], Any]],
    relay: LogRelay,
    n_done: int,
    n_total: int,
    echo: Echo,
) -> list[Outcome]:
    """Stop the runs still going at the time limit. A run that ends as stopped (interrupted, or killed after
    the grace: its checkpoints are written atomically) is marked :attr:`Outcome.stopped`; one that finished just
    then counts as finished, one that exited otherwise as failed.

    :param active: the processes and their runs.
    :param relay: the log relay.
    :param n_done: runs ended before these.
    :param n_total: runs to train.
    :param echo: where the lines go.
    """
    _interrupt(active)
    outcomes = []
    for proc, (group, log) in list(active.items()):
        relay.poll(group[0])
        log.close()
        for run in group:
            code = 0 if is_finished(run.run_dir) else proc.returncode
            stopped = code in _STOPPED
            outcomes.append(Outcome(run, EXIT_INTERRUPTED if stopped else code, stopped))
            if stopped:
                echo(f"[sweep] stopped {run.name} at the time limit; it resumes from its last checkpoint")
            else:
                report_outcome(run, code, n_done + len(outcomes), n_total, echo)
    active.clear()
    return outcomes


#: How a run stopped at the time limit ends: interrupted (its exit status, or the signal) or killed after the grace.
_STOPPED = (EXIT_INTERRUPTED, -signal.SIGINT, -signal.SIGKILL)


#: The algorithms a population trains (:mod:`sb3_kreg.population`).
POPULATION_ALGOS = ("kreg_ddpg", "kreg_td3")
#: Hyperparameters that members of one population may set each for itself (besides the seed).
MEMBER_KEYS = ("kreg_coef", "prior", "init_from_prior", "demonstrations", "demonstrator", "n_timesteps", "eval_seed")
#: Hyperparameters that group the same written out at these values as left out.
SHARED_DEFAULTS: dict[str, Any] = {"step": "fast", "precision": "float32", "kreg_space": "weights"}
_NO_DEFAULT = object()
#: Runs per population by default (benchmarks/bench_population.py: the best K for bf16 on a 2-core CPU).
DEFAULT_POPULATION_SIZE = 16


def report_outcome(run: PlannedRun, code: int, n_done: int, n_total: int, echo: Echo) -> None:
    """Say how a run ended: finished, skipped (busy) or failed (with its log's last lines).

    :param run: the run.
    :param code: its exit status.
    :param n_done: runs ended so far, this one included.
    :param n_total: runs to train.
    :param echo: where the line goes.
    """
    if code == 0:
        echo(f"[sweep] finished {run.name} ({n_done}/{n_total})")
    elif code == EXIT_BUSY:
        echo(f"[sweep] skipped {run.name}: another process is training it ({n_done}/{n_total})")
    else:
        echo(f"[sweep] FAILED {run.name} (exit {code}, {n_done}/{n_total}): {_tail(run.run_dir / TRAIN_LOG)}")
