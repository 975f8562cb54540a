"""A run folder read once: whose it is, its config, finished or started, its newest checkpoint, best model and
lock (:func:`inspect_run`), what ``train``, a resume, a sweep, a population and results collection decide from.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from sb3_kreg.config import ConfigError, RunSpec
from sb3_kreg.runs.checkpoints import Checkpoint, DamagedCheckpointError, latest_checkpoint
from sb3_kreg.runs.run_folder import BEST_MODEL, CONFIG, SCORES, check_run_folder, is_finished
from sb3_kreg.runs.run_lock import RunBusyError, RunLock

__all__ = ["RunFolderState", "check_same_spec", "inspect_run", "run_started"]


@dataclass(frozen=True)
class RunFolderState:
    """What a run folder held when :func:`inspect_run` read it.

    :param run_dir: the folder.
    :param exists: whether it exists.
    :param is_run: whether it holds a run of this package (its marker, or a ``config.yml`` this package wrote);
        a missing or empty folder holds none, and is free for one.
    :param problem: why it is neither a run's nor free (a folder of the user's own), ``""`` if it is one of them;
        a strict :func:`inspect_run` raises it instead.
    :param config: its ``config.yml`` (``None``: it has none).
    :param finished: whether it holds a finished run (its ``done`` marker).
    :param scored: whether it has a ``scores.csv``.
    :param latest: its newest complete checkpoint (``None``: none, or the newest is damaged; see
        :attr:`checkpoint`).
    :param damage: why its newest checkpoint is damaged, ``""`` if it is not.
    :param best_model: its ``best_model.zip`` (``None``: none yet).
    :param busy: whether a process holds its lock, other than through the lock :func:`inspect_run` was given
        (read without touching the lock: :meth:`~sb3_kreg.runs.run_lock.RunLock.locked_now`; ``None``: unknown).
    :param holder: the pid the lock's holder wrote when it is busy (``?``: unreadable), ``None`` otherwise.
    :param stored_spec: the config read from ``config.yml``, when :func:`inspect_run` read it (``read_config``,
        or to compare it with a spec), else ``None``.
    """

    run_dir: Path
    exists: bool
    is_run: bool
    problem: str = ""
    config: Path | None = None
    finished: bool = False
    scored: bool = False
    latest: Checkpoint | None = None
    damage: str = ""
    best_model: Path | None = None
    busy: bool | None = False
    holder: str | None = None
    stored_spec: RunSpec | None = None

    @property
    def checkpoint(self) -> Checkpoint | None:
        """The newest checkpoint, ``None`` if there is none (a damaged one is never taken for none).

        :raises DamagedCheckpointError: if the newest checkpoint is damaged, as
            :func:`~sb3_kreg.runs.checkpoints.latest_checkpoint` says.
        """
        if self.damage:
            raise DamagedCheckpointError(self.damage)
        return self.latest

    @property
    def started(self) -> bool:
        """Whether the folder has training to lose: it is finished, has a checkpoint (a damaged one too) or has
        scores. A folder with only the ``config.yml`` a sweep planned (or a first epoch cut short, which
        restarts from scratch) has not started."""
        return self.finished or self.scored or self.latest is not None or bool(self.damage)


def inspect_run(
    run_dir: Path,
    spec: RunSpec | None = None,
    *,
    replace_plan: bool = False,
    read_config: bool = False,
    lock: RunLock | None = None,
    probe_lock: bool = False,
    strict: bool = True,
) -> RunFolderState:
    """Read a run folder once, in this order: whose it is, its config (with ``read_config``), its lock (with
    ``lock`` or ``probe_lock``), whether it is finished, its newest checkpoint, scores and best model, and
    whether its config is ``spec`` (when given).

    :param run_dir: the run folder (may not exist).
    :param spec: the config to run in it: refused if a started folder (or, without ``replace_plan``, any
        folder) holds another one.
    :param replace_plan: accept another config in a folder that has not started, whose ``config.yml`` is only a
        plan (a sweep replaces it; ``train`` refuses it).
    :param read_config: read its ``config.yml`` (:attr:`RunFolderState.stored_spec`), which must exist.
    :param lock: take this lock (of ``run_dir``) before the checkpoints are read, unless the folder is missing or
        finished (a finished run never changes); the caller releases it, also when this raises.
    :param probe_lock: without ``lock``: refuse a folder whose lock another process holds (checked by taking and
        releasing it).
    :param strict: refuse a folder that is neither a run's nor free; ``False``: say why in
        :attr:`RunFolderState.problem`.
    :raises ConfigError: for a folder that holds no run (``strict``), no ``config.yml`` or a config that cannot
        be read (``read_config``), or another config than ``spec``.
    :raises RunBusyError: if another process holds the lock (``lock`` or ``probe_lock``), naming its pid when
        ``lock`` is given.
    """
    problem = ""
    try:
        is_run = check_run_folder(run_dir)
    except ConfigError as error:
        if strict:
            raise
        is_run, problem = False, str(error)
    config = run_dir / CONFIG
    stored = None
    if read_config:
        if not config.is_file():
            raise ConfigError(f"run folder {str(run_dir)!r} has no {CONFIG}: plan it with a sweep, or use train")
        stored = RunSpec.from_file(config)
    exists = run_dir.is_dir()
    finished = is_finished(run_dir)
    if exists and not finished:
        if lock is not None:
            lock.acquire()
        elif probe_lock and RunLock(run_dir).held_elsewhere():
            raise RunBusyError(f"run {str(run_dir)!r} is being trained by another process")
    latest, damage = None, ""
    try:
        latest = latest_checkpoint(run_dir)
    except DamagedCheckpointError as error:
        damage = str(error)
    busy: bool | None = False
    holder = None
    if exists and not (lock is not None and lock.held):
        folder_lock = RunLock(run_dir)
        busy = folder_lock.locked_now()
        holder = folder_lock.holder() if busy else None
    state = RunFolderState(
        run_dir,
        exists=run_dir.exists(),
        is_run=is_run,
        problem=problem,
        config=config if config.is_file() else None,
        finished=finished,
        scored=(run_dir / SCORES).is_file(),
        latest=latest,
        damage=damage,
        best_model=run_dir / BEST_MODEL if (run_dir / BEST_MODEL).is_file() else None,
        busy=busy,
        holder=holder,
        stored_spec=stored,
    )
    if spec is not None and not (replace_plan and not state.started):
        if stored is None and state.config is not None:
            stored = RunSpec.from_file(state.config)
            state = replace(state, stored_spec=stored)
        _refuse_other_spec(spec, stored, run_dir)
    return state


def _refuse_other_spec(spec: RunSpec, stored: RunSpec | None, run_dir: Path) -> None:
    """Refuse a folder whose stored config is not ``spec``, listing the differences."""
    if stored is not None and stored.identity() != spec.identity():
        raise ConfigError(
            f"run folder {str(run_dir)!r} holds a different config ({'; '.join(spec.differences(stored))}, "
            "given != stored): choose another run folder, or delete this one to start again"
        )


def check_same_spec(spec: RunSpec, run_dir: Path, replace_plan: bool = False) -> None:
    """Refuse a run folder that holds another config (the config check of :func:`inspect_run` alone).

    :param spec: the config to run.
    :param run_dir: the run folder.
    :param replace_plan: accept another config in a folder that has not started (:func:`run_started`), whose
        ``config.yml`` is only a plan (a sweep replaces it; ``train`` refuses it).
    :raises ConfigError: listing the differences.
    """
    inspect_run(run_dir, spec, replace_plan=replace_plan, strict=False)


def run_started(run_dir: Path) -> bool:
    """Whether a run folder has training to lose (:attr:`RunFolderState.started`).

    :param run_dir: the run folder.
    """
    return inspect_run(run_dir, strict=False).started
