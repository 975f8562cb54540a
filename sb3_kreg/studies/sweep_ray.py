"""The sweep's Ray backend: one Ray task per run (``num_cpus=1``), on the cluster at ``address`` or on a local
Ray instance; the results layout is that of the local backend. On a cluster, the sweep folder must be on
storage that every node sees.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Sequence
from pathlib import Path

from sb3_kreg.config import ConfigError
from sb3_kreg.registry import trusted_modules
from sb3_kreg.runs.exit_codes import EXIT_BUSY, EXIT_CONFIG
from sb3_kreg.runs.run_folder import TRAIN_LOG
from sb3_kreg.runs.run_lock import RunBusyError
from sb3_kreg.studies.sweep_local import Echo, LogRelay, Outcome, PlannedRun, report_outcome

__all__ = ["ray_train", "run_ray"]


def ray_train(run_dir: str, name: str, trust: Sequence[str] = ()) -> int:
    """The Ray task of a run: :func:`~sb3_kreg.runs.runner.train_folder` in the worker (what
    ``sb3-kreg train --run_dir <run_dir>`` does), with one torch thread and its output appended to the run's
    ``train.log``, as with the local backend.

    :param run_dir: the run folder (its ``config.yml`` is written by the sweep).
    :param name: the run's name in progress lines.
    :param trust: the modules the sweep's command line trusts (``--trust-module``; a worker does not inherit them).
    :return: the exit status.
    """
    import torch as th

    from sb3_kreg.registry import trust_modules
    from sb3_kreg.runs.runner import train_folder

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


def run_ray(runs: Sequence[PlannedRun], jobs: int, address: str | None, echo: Echo) -> list[Outcome]:
    """Train the runs as Ray tasks (:func:`ray_train`), their progress lines relayed from their logs.

    :param runs: the runs.
    :param jobs: the CPUs of a local Ray instance.
    :param address: the Ray cluster's address (``None``: start a local instance, shut down at the end).
    :param echo: where progress lines go.
    :return: one outcome per run, in the order they ended.
    :raises ConfigError: if Ray is not installed.
    """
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
    relay = LogRelay(echo)
    refs = {}
    for run in runs:
        relay.start(run)
        refs[task.remote(str(run.run_dir.resolve()), run.name, trusted_modules())] = run  # type: ignore[call-arg]
        echo(f"[sweep] submitted {run.name} to Ray")
    outcomes: list[Outcome] = []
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
                outcomes.append(Outcome(run, code))
                report_outcome(run, code, len(outcomes), len(runs), echo)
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
