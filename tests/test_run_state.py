"""A run folder read once (sb3_kreg.runs.run_state.inspect_run): missing or empty, started with a checkpoint,
finished, a damaged checkpoint, a folder that is not a run's, a busy one, another config, and every committed
result folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from _tiny import PENDULUM, TINY

from sb3_kreg.config import ConfigError, make_spec
from sb3_kreg.runs.checkpoints import DamagedCheckpointError, latest_checkpoint
from sb3_kreg.runs.run_folder import BEST_MODEL, CHECKPOINTS, CONFIG, DONE, MARKER, SCORES, write_run_marker
from sb3_kreg.runs.run_lock import RunBusyError, RunLock
from sb3_kreg.runs.run_state import inspect_run

REPO = Path(__file__).resolve().parent.parent


def _spec(seed: int = 0, **overrides):
    return make_spec("kreg_ddpg", PENDULUM, seed, [("tiny", {**TINY, **overrides})])


def _checkpoint(run_dir: Path, epoch: int, model: bytes | None = None) -> Path:
    """A checkpoint folder as :func:`~sb3_kreg.runs.checkpoints.write_checkpoint` leaves it (a stand-in model zip)."""
    folder = run_dir / CHECKPOINTS / f"epoch-{epoch:06d}"
    folder.mkdir(parents=True)
    if model is None:
        with zipfile.ZipFile(folder / "model.zip", "w") as archive:
            archive.writestr("data", "{}")
            archive.writestr("policy.pth", b"weights")
    else:
        (folder / "model.zip").write_bytes(model)
    (folder / "replay_buffer.pkl").write_bytes(b"buffer")
    state = {"epoch": epoch, "num_timesteps": 200 * epoch, "replay_buffer_size": 200 * epoch, "train_time_s": 1.5}
    (folder / "state.json").write_text(json.dumps(state))
    return folder


def _started_run(run_dir: Path, epoch: int = 2) -> Path:
    run_dir.mkdir(parents=True)
    write_run_marker(run_dir)
    (run_dir / CONFIG).write_text(_spec().to_yaml())
    (run_dir / SCORES).write_text("epoch,timesteps,score_mean,score_min,score_max\n1,200,0.1,0.0,0.2\n")
    return _checkpoint(run_dir, epoch)


@pytest.mark.parametrize("made", [False, True], ids=["missing", "empty"])
def test_a_missing_or_empty_folder_is_free_and_not_started(tmp_path, made):
    run_dir = tmp_path / "run"
    if made:
        run_dir.mkdir()
    lock = RunLock(run_dir)
    state = inspect_run(run_dir, _spec(), lock=lock)
    assert (state.exists, state.is_run, state.problem) == (made, False, "")
    assert not state.started and not state.finished and state.checkpoint is None and state.config is None
    assert state.best_model is None and state.busy is False and state.holder is None
    assert lock.held is made  # a folder that exists is locked; a missing one has nothing to lock yet
    lock.release()


def test_a_started_run_gives_its_newest_checkpoint_and_config(tmp_path):
    run_dir = tmp_path / "run"
    _started_run(run_dir)
    newest = _checkpoint(run_dir, 3)
    (run_dir / BEST_MODEL).write_bytes(b"zip")
    state = inspect_run(run_dir, _spec(), read_config=True)
    assert state.is_run and state.started and not state.finished and state.scored
    assert state.checkpoint is not None and state.checkpoint.path == newest and state.checkpoint.epoch == 3
    assert state.checkpoint == latest_checkpoint(run_dir)
    assert state.config == run_dir / CONFIG and state.stored_spec is not None
    assert state.stored_spec.identity() == _spec().identity()
    assert state.best_model == run_dir / BEST_MODEL


def test_a_finished_run_is_not_locked(tmp_path):
    run_dir = tmp_path / "run"
    _started_run(run_dir)
    (run_dir / DONE).write_text("{}\n")
    lock = RunLock(run_dir)
    state = inspect_run(run_dir, lock=lock)
    assert state.finished and state.started and not lock.held  # a finished run never changes: nothing to lock


def test_a_damaged_checkpoint_is_training_to_lose_and_raises_when_it_is_asked_for(tmp_path):
    run_dir = tmp_path / "run"
    _started_run(run_dir, epoch=1)
    _checkpoint(run_dir, 2, model=b"not a zip")
    state = inspect_run(run_dir)  # the folder is read: the damage is kept, not raised
    assert state.started and state.latest is None and "is damaged" in state.damage
    with pytest.raises(DamagedCheckpointError) as raised:
        state.checkpoint  # noqa: B018 - the property raises
    with pytest.raises(DamagedCheckpointError) as direct:
        latest_checkpoint(run_dir)
    assert str(raised.value) == str(direct.value) and "epoch-000001" in str(raised.value)  # the intact one named


def test_a_folder_that_is_not_a_run_is_refused_untouched(tmp_path):
    run_dir = tmp_path / "mine"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("mine")
    lock = RunLock(run_dir)
    refused = r"is not empty and holds no sb3-kreg run \(no config.yml; it holds notes.txt\)"
    with pytest.raises(ConfigError, match=refused):
        inspect_run(run_dir, lock=lock)
    assert not lock.held and sorted(p.name for p in run_dir.iterdir()) == ["notes.txt"]
    state = inspect_run(run_dir, strict=False)
    assert not state.is_run and "holds no sb3-kreg run" in state.problem
    (run_dir / MARKER).write_text("garbled")
    with pytest.raises(ConfigError, match=r"\.sb3-kreg-run is not this package's marker|cannot be read"):
        inspect_run(run_dir)


def test_another_config_is_refused_unless_it_is_only_a_plan(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    write_run_marker(run_dir)
    (run_dir / CONFIG).write_text(_spec(seed=1).to_yaml())
    assert inspect_run(run_dir, _spec(), replace_plan=True).stored_spec is None  # a plan: not even read
    with pytest.raises(ConfigError, match=r"holds a different config \(seed: 0 != 1.*given != stored\)"):
        inspect_run(run_dir, _spec())
    (run_dir / SCORES).write_text("epoch,timesteps,score_mean,score_min,score_max\n1,200,0.1,0.0,0.2\n")
    with pytest.raises(ConfigError, match="holds a different config"):
        inspect_run(run_dir, _spec(), replace_plan=True)  # started: no longer a plan


def test_read_config_needs_a_config(tmp_path):
    with pytest.raises(ConfigError, match=r"has no config.yml: plan it with a sweep, or use train"):
        inspect_run(tmp_path, read_config=True)


HOLDER = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from sb3_kreg.runs.run_lock import RunLock
    lock = RunLock(Path(sys.argv[1]))
    lock.acquire()
    print("held", flush=True)
    sys.stdin.readline()
    """
)


def test_a_busy_folder_names_the_process_that_holds_it(tmp_path):
    run_dir = tmp_path / "run"
    _started_run(run_dir)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run_dir)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        state = inspect_run(run_dir)  # read without touching the lock
        if state.busy is not None:  # the kernel's lock table is readable (Linux)
            assert state.busy and state.holder == str(holder.pid)
        assert state.checkpoint is not None  # a busy run is still read, not taken for damaged
        lock = RunLock(run_dir)
        with pytest.raises(RunBusyError, match=rf"is being trained by another process \(pid {holder.pid}\)"):
            inspect_run(run_dir, lock=lock)
        assert not lock.held
        with pytest.raises(RunBusyError, match="is being trained by another process"):
            inspect_run(run_dir, probe_lock=True)
    finally:
        holder.kill()
        holder.wait(30)
    state = inspect_run(run_dir, lock=RunLock(run_dir))
    assert state.busy is False and state.holder is None


def test_every_committed_result_folder_is_read_as_a_run():
    """The run folders under ``results/`` were written by earlier versions (no marker): each is a run, finished
    when it has ``done``, started when it has scores, and its config.yml reads."""
    run_dirs = sorted(REPO.glob("results/*/*/seed-*"))
    if not run_dirs:
        pytest.skip("no committed results in this checkout")
    for run_dir in run_dirs:
        state = inspect_run(run_dir, read_config=True)
        assert state.is_run and state.config == run_dir / CONFIG, run_dir
        assert state.finished == (run_dir / DONE).is_file(), run_dir
        assert state.started == (state.finished or (run_dir / SCORES).is_file()), run_dir  # some are only planned
        assert state.stored_spec is not None and state.stored_spec.env, run_dir
