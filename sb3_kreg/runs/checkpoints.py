"""A run's checkpoints: ``<run_dir>/checkpoints/epoch-<k>/`` with ``model.zip``, ``replay_buffer.pkl`` and
``state.json``, written atomically after each epoch (:func:`write_checkpoint`), the newest complete one read
back checked (:func:`latest_checkpoint`).

The model and replay buffer are written into ``checkpoints/.epoch-<k>.tmp-<pid>/`` (each file fsynced), which
is then renamed to ``checkpoints/epoch-<k>/`` (:func:`~sb3_kreg.common.atomic.atomic_write_folder`); only then
is the previous checkpoint deleted. A kill at any moment leaves the previous checkpoint or the new one,
complete. The replay buffer is deleted once the run is done (:func:`drop_replay_buffers`).
"""

from __future__ import annotations

import contextlib
import json
import shutil
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_kreg.common.atomic import atomic_write_folder, remove_folder, write_synced
from sb3_kreg.config import ConfigError
from sb3_kreg.runs.run_folder import CHECKPOINTS, as_epochs, as_machines

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = [
    "Checkpoint",
    "DamagedCheckpointError",
    "buffer_transitions",
    "clean_checkpoints",
    "drop_replay_buffers",
    "latest_checkpoint",
    "write_checkpoint",
]

# the files of a checkpoint folder
_CHECKPOINT_MODEL = "model.zip"
_REPLAY_BUFFER = "replay_buffer.pkl"
_CHECKPOINT_STATE = "state.json"


class DamagedCheckpointError(ConfigError):
    """A checkpoint of a run folder is damaged (a file missing, truncated or garbled); nothing was changed."""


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
    :param resumed_after: the epochs after which the run was resumed before it, in order (empty: it was not;
        ``None``: not known, for a checkpoint from before this was recorded).
    :param machines: the machine and releases of each process that trained the run up to it, in order
        (:func:`~sb3_kreg.evaluation.training_machine`; ``None`` for one not recorded); ``None``: none recorded,
        for a checkpoint from before they were.
    """

    path: Path
    epoch: int
    num_timesteps: int
    replay_buffer_size: int
    train_time_s: float | None = None
    resumed_after: tuple[int, ...] | None = ()
    machines: tuple[dict[str, str] | None, ...] | None = None

    @property
    def model(self) -> Path:
        """The model zip."""
        return self.path / _CHECKPOINT_MODEL

    @property
    def replay_buffer(self) -> Path:
        """The pickled replay buffer."""
        return self.path / _REPLAY_BUFFER


def _checkpoint_name(epoch: int) -> str:
    return f"epoch-{epoch:06d}"


def _read_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint in ``path``, checked for what a resume needs; raises ``ValueError`` saying what is wrong."""
    import zipfile

    state_file = path / _CHECKPOINT_STATE
    if not state_file.is_file():
        raise ValueError(f"it has no {_CHECKPOINT_STATE}")
    try:
        state = json.loads(state_file.read_text())
        if not isinstance(state, dict):
            raise TypeError(f"a JSON {type(state).__name__}, not an object")
        train_time, resumed = state.get("train_time_s"), state.get("resumed_after")
        resumed_after = None if resumed is None else as_epochs(resumed)
        if resumed is not None and resumed_after is None:
            raise TypeError(f"resumed_after is {resumed!r}, not a list of epochs")
        recorded = state.get("machines")
        machines = None if recorded is None else as_machines(recorded)
        if recorded is not None and machines is None:
            raise TypeError(f"machines is {recorded!r}, not a list of machine records")
        checkpoint = Checkpoint(
            path,
            int(state["epoch"]),
            int(state["num_timesteps"]),
            int(state["replay_buffer_size"]),
            None if train_time is None else float(train_time),
            resumed_after,
            machines,
        )
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"its {_CHECKPOINT_STATE} is unreadable ({type(error).__name__}: {error})") from None
    if not checkpoint.model.is_file() or checkpoint.model.stat().st_size == 0:
        raise ValueError(f"its {_CHECKPOINT_MODEL} is missing or empty")
    try:
        with zipfile.ZipFile(checkpoint.model) as archive:
            missing = {"data", "policy.pth"} - set(archive.namelist())
            damaged = archive.testzip()
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as error:
        raise ValueError(f"its {_CHECKPOINT_MODEL} is not a readable zip ({error})") from None
    if missing or damaged is not None:
        what = f"lacks {sorted(missing)}" if missing else f"has a damaged entry {damaged!r}"
        raise ValueError(f"its {_CHECKPOINT_MODEL} {what}")
    return checkpoint


def latest_checkpoint(run_dir: Path) -> Checkpoint | None:
    """The newest checkpoint of a run folder, ``None`` if there is none.

    Temporary folders of a checkpoint being written or removed (``.epoch-*``) are ignored, and a checkpoint
    removed while it is read (a training process replaced it) is looked for again. A damaged newest checkpoint
    is never taken for "no checkpoint" (which would start the run afresh and delete its training).

    :param run_dir: the run folder.
    :raises DamagedCheckpointError: if the newest checkpoint is damaged, naming it, what is wrong, and
        whether an earlier intact one is there to resume from.
    """
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return None
    problem = ""
    for _ in range(10):
        paths = sorted(path for path in folder.glob("epoch-*") if path.is_dir())
        if not paths:
            return None
        try:
            return _read_checkpoint(paths[-1])
        except ValueError as error:
            problem = str(error)
        if paths[-1].is_dir():
            break
        # Removed while we read it (a newer checkpoint replaced it, as training goes on): look again.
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


def buffer_transitions(buffer: Any) -> int:
    """Transitions in a replay buffer (SB3's ``size()`` counts rows, one transition per env each); 0 for none.

    :param buffer: a replay buffer, or ``None``.
    """
    return 0 if buffer is None else int(buffer.size()) * int(getattr(buffer, "n_envs", 1))


def write_checkpoint(
    model: BaseAlgorithm,
    run_dir: Path,
    epoch: int,
    train_time_s: float | None = None,
    resumed_after: tuple[int, ...] | None = (),
    machines: tuple[dict[str, str] | None, ...] | None = None,
) -> Checkpoint:
    """Write a checkpoint atomically (see the module docstring) and delete the older ones.

    :param model: the model, whose replay buffer is saved too.
    :param run_dir: the run folder.
    :param epoch: the last epoch scored.
    :param train_time_s: seconds of training so far, all processes together (``None``: unknown).
    :param resumed_after: the epochs after which the run was resumed so far (``None``: not known).
    :param machines: the machines of the processes that trained it so far (``None``: not recorded).
    :return: the new checkpoint.
    """
    folder = run_dir / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / _checkpoint_name(epoch)
    buffer = getattr(model, "replay_buffer", None)
    size = buffer_transitions(buffer)
    state: dict[str, Any] = {
        "epoch": epoch,
        "num_timesteps": int(model.num_timesteps),
        "replay_buffer_size": size,
        "saved_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if train_time_s is not None:
        state["train_time_s"] = round(train_time_s, 1)
    if resumed_after is not None:
        state["resumed_after"] = list(resumed_after)
    if machines is not None:
        state["machines"] = list(machines)

    def fill(tmp: Path) -> None:
        write_synced(tmp / _CHECKPOINT_MODEL, model.save)
        if buffer is not None:
            write_synced(tmp / _REPLAY_BUFFER, model.save_replay_buffer)  # type: ignore[attr-defined]
        write_synced(tmp / _CHECKPOINT_STATE, lambda file: file.write(json.dumps(state, indent=1).encode()))

    atomic_write_folder(final, fill)
    # Only now that the new checkpoint is complete do the older ones go.
    for old in folder.glob("epoch-*"):
        if old.name < final.name:
            remove_folder(old)
    return Checkpoint(final, epoch, int(model.num_timesteps), size, train_time_s, resumed_after, machines)


def clean_checkpoints(run_dir: Path, keep: Checkpoint | None) -> None:
    """Remove temporary checkpoint folders, and every checkpoint other than ``keep`` (entries of ``checkpoints/``
    whose names are not a checkpoint's stay).

    :param run_dir: the run folder.
    :param keep: the checkpoint to keep (``None``: remove them all).
    """
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        if not path.name.startswith(("epoch-", ".epoch-")):
            continue  # not a checkpoint: a run never wrote it
        if keep is None or path != keep.path:
            if path.is_dir() and path.name.startswith("."):
                shutil.rmtree(path, ignore_errors=True)  # a temporary or half-removed folder: nobody reads it
            elif path.is_dir():
                remove_folder(path)
            else:
                path.unlink(missing_ok=True)


def drop_replay_buffers(run_dir: Path) -> None:
    """Delete the checkpoints' replay buffers of a finished run (its checkpoint's model stays).

    :param run_dir: the run folder.
    """
    for buffer in (run_dir / CHECKPOINTS).glob(f"epoch-*/{_REPLAY_BUFFER}"):
        buffer.unlink(missing_ok=True)
