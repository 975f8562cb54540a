"""The run folder (sb3_kreg.runs.run_folder): atomic writes, checkpoints, the best model, one checked reader of
scores.csv for every reader, and the lock across processes."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _tiny import PENDULUM, train_tiny

import sb3_kreg
from sb3_kreg.cli import main
from sb3_kreg.common.atomic import atomic_write, atomic_write_folder, atomic_write_text, write_synced
from sb3_kreg.runs import checkpoints as checkpoint_module
from sb3_kreg.runs.checkpoints import latest_checkpoint, write_checkpoint
from sb3_kreg.runs.models import load_model
from sb3_kreg.runs.run_folder import (
    BEST,
    BEST_MODEL,
    BEST_PENDING,
    BEST_PENDING_MODEL,
    read_machines,
    read_resumed_after,
    run_seed,
    seed_folders,
)
from sb3_kreg.runs.run_lock import RunBusyError, RunLock
from sb3_kreg.runs.scores import ScoresError, promote_best, read_scores, truncate_scores

HEADER = "epoch,timesteps,score_mean,score_min,score_max\n"


# --- atomic writes ------------------------------------------------------------------------------------


def test_atomic_write_replaces_the_file_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "state.json"
    atomic_write_text(path, "old\n")
    atomic_write(path, lambda file: file.write(b"new\n"))
    assert path.read_text() == "new\n" and sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()], ids=["os-error", "ctrl-c"])
def test_atomic_write_failing_mid_write_keeps_the_old_content(tmp_path, error):
    path = tmp_path / "best.json"
    atomic_write_text(path, "old\n")

    def half_then_fail(file):
        file.write(b"half a fi")
        raise error

    with pytest.raises(type(error)):
        atomic_write(path, half_then_fail)
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.json"]  # no temporary file left
    with pytest.raises(type(error)):
        atomic_write(tmp_path / "new.json", half_then_fail)
    assert not (tmp_path / "new.json").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["best.json"]


def test_atomic_folder_write_failing_mid_write_keeps_the_old_folder(tmp_path):
    target = tmp_path / "epoch-000001"
    atomic_write_folder(target, lambda folder: write_synced(folder / "model.zip", lambda file: file.write(b"old")))

    def fail(folder: Path) -> None:
        write_synced(folder / "model.zip", lambda file: file.write(b"new"))
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write_folder(target, fail)
    assert (target / "model.zip").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch-000001"]
    atomic_write_folder(target, lambda folder: write_synced(folder / "model.zip", lambda file: file.write(b"new")))
    assert (target / "model.zip").read_bytes() == b"new" and len(list(tmp_path.iterdir())) == 1


# --- checkpoints and the best model -------------------------------------------------------------------


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    assert train_tiny(tmp_path, run_dir, "--quiet", "--n_timesteps", "200") == 0
    model = load_model(run_dir / "final_model.zip", env=None)
    model.replay_buffer = None  # type: ignore[assignment]
    good = latest_checkpoint(run_dir)
    assert good is not None

    def failing_save(path, *args, **kwargs):
        path.write(b"half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(model, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        write_checkpoint(model, run_dir, epoch=2)
    (run_dir / "checkpoints" / ".epoch-000009.tmp-12345").mkdir()  # a killed writer's leftovers
    assert latest_checkpoint(run_dir) == good
    load_model(good.model)
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [".epoch-000009.tmp-12345", "epoch-000001"]


def test_best_candidate_after_the_checkpoint_is_dropped_on_resume(tmp_path):
    (tmp_path / BEST).write_text(json.dumps({"epoch": 2, "score_mean": 0.5, "score_min": 0.1}))
    (tmp_path / BEST_MODEL).write_text("epoch 2 model")
    (tmp_path / BEST_PENDING).write_text(json.dumps({"epoch": 4, "score_mean": 0.9, "score_min": 0.2}))
    (tmp_path / BEST_PENDING_MODEL).write_text("epoch 4 model")
    promote_best(tmp_path, checkpoint_epoch=3)  # epoch 4 is trained again after the resume
    assert json.loads((tmp_path / BEST).read_text())["epoch"] == 2
    assert (tmp_path / BEST_MODEL).read_text() == "epoch 2 model"
    assert not (tmp_path / BEST_PENDING).exists() and not (tmp_path / BEST_PENDING_MODEL).exists()
    (tmp_path / BEST_PENDING).write_text(json.dumps({"epoch": 3, "score_mean": 0.9, "score_min": 0.2}))
    (tmp_path / BEST_PENDING_MODEL).write_text("epoch 3 model")
    promote_best(tmp_path, checkpoint_epoch=3)
    assert json.loads((tmp_path / BEST).read_text())["epoch"] == 3
    assert (tmp_path / BEST_MODEL).read_text() == "epoch 3 model"


# --- scores.csv ---------------------------------------------------------------------------------------


def test_read_scores_of_a_run(tmp_path):
    assert len(read_scores(tmp_path)) == 0 and read_scores(tmp_path).last() == {}  # no file: no epoch yet
    (tmp_path / "scores.csv").write_text(HEADER + "1,10,0.5,0.1,0.9\n2,20,0.6,0.2,1.0\n")
    scores = read_scores(tmp_path)
    assert scores == read_scores(tmp_path / "scores.csv") and len(scores) == 2 and scores.last_epoch == 2
    assert scores.last() == {"epoch": 2.0, "timesteps": 20.0, "score_mean": 0.6, "score_min": 0.2, "score_max": 1.0}
    assert list(scores.column("score_min")) == [0.1, 0.2]
    with pytest.raises(ScoresError, match="has no column 'return_mean'"):
        scores.column("return_mean")
    truncate_scores(tmp_path, 1)  # rows after the checkpoint's epoch go, the others stay as written
    assert (tmp_path / "scores.csv").read_text() == HEADER + "1,10,0.5,0.1,0.9\n"


DAMAGED = {
    "cut-short": (HEADER + "1,10,0.5,0.1,0.9\n2,20,0.6", "line 3 has 3 fields, the header 5: the file is cut short"),
    "garbled": (HEADER + "1,10,0.5,0.1,0.9\n2,20,0.6,zz,1.0\n", "line 3: score_min is 'zz', expected a number"),
    "not-scores": ("name,value\nx,1\n", "is not a scores CSV: its header is ['name', 'value']"),
    "binary": (b"\xff\xfe\x00epoch", "is not a scores CSV: it is not UTF-8 text"),
}


def _damage(path: Path, content: str | bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)


@pytest.mark.parametrize("kind", sorted(DAMAGED))
def test_a_damaged_scores_csv_is_the_same_clear_error_for_every_reader(tmp_path, capsys, kind):
    from stable_baselines3 import DDPG

    from sb3_kreg.callbacks import ScoreCallback
    from sb3_kreg.runs.training_log import write_training_csv
    from sb3_kreg.studies.metrics import read_score_csv
    from sb3_kreg.studies.results import load_results

    content, expected = DAMAGED[kind]
    run_dir = tmp_path / "sweep" / "arm" / "seed-0"
    scores = run_dir / "scores.csv"
    _damage(scores, content)
    (run_dir / "tb").mkdir()
    (run_dir / "tb" / "events.out.tfevents.1").write_bytes(b"")
    before = scores.read_bytes()
    readers = {
        "read_scores": lambda: read_scores(run_dir),
        "read_score_csv": lambda: read_score_csv(scores),
        "load_results": lambda: load_results(tmp_path / "sweep"),
        "truncate_scores (resume)": lambda: truncate_scores(run_dir, 1),
        "write_training_csv": lambda: write_training_csv(run_dir, tmp_path / "training.csv", epoch_steps=10),
    }
    for name, read in readers.items():
        with pytest.raises(ScoresError) as info:
            read()
        assert str(scores) in str(info.value) and expected in str(info.value), (name, str(info.value))
    model = DDPG("MlpPolicy", PENDULUM, learning_starts=10, seed=0)
    callback = ScoreCallback(run_dir=str(run_dir), epoch_steps=10, n_eval_episodes=1, score="normalized_return",
                             score_kwargs={"low": -1600, "high": -150})  # fmt: skip
    with pytest.raises(ScoresError) as info:
        model.learn(10, callback=callback)
    assert expected in str(info.value)
    assert main(["report", str(tmp_path / "sweep")]) == 2  # one line, exit 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and "Traceback" not in err
    assert scores.read_bytes() == before and not (tmp_path / "training.csv").exists()


# --- the lock -----------------------------------------------------------------------------------------

HOLDER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from sb3_kreg.runs.run_lock import RunLock
    lock = RunLock(Path(sys.argv[1]))
    lock.acquire()
    print("held", flush=True)
    sys.stdin.readline()  # until the test says so
    lock.release()
    print("released", flush=True)
    sys.stdin.readline()
    """
)


def _holder(run_dir: Path) -> subprocess.Popen:
    """Another process that takes the run's lock (it prints ``held``), releases it on a line of input (it
    prints ``released``), and ends on the next."""
    package_root = str(Path(sb3_kreg.__file__).parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    return subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run_dir)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )


def test_the_lock_is_busy_across_processes(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    holder = _holder(run_dir)
    try:
        assert holder.stdout is not None and holder.stdin is not None
        assert holder.stdout.readline().strip() == "held"
        lock = RunLock(run_dir)
        with pytest.raises(RunBusyError, match=rf"is being trained by another process \(pid {holder.pid}\)"):
            lock.acquire()
        assert lock.held_elsewhere() and not lock.held
        holder.stdin.write("\n")
        holder.stdin.flush()
        assert holder.stdout.readline().strip() == "released"
        assert not lock.held_elsewhere()  # released by the holder while it still runs
        lock.acquire()
        assert lock.held and (run_dir / ".lock").read_text() == str(os.getpid())
        lock.release()
        assert not lock.held
        holder.stdin.write("\n")
        holder.stdin.flush()
        assert holder.wait(30) == 0
    finally:
        if holder.poll() is None:
            holder.kill()


def test_a_killed_holder_releases_the_lock(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    holder = _holder(run_dir)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        assert RunLock(run_dir).held_elsewhere()
        holder.kill()
        holder.wait(30)
        assert not RunLock(run_dir).held_elsewhere()
    finally:
        if holder.poll() is None:
            holder.kill()


# --- where names live --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "module",
    [
        "runs.runner",
        "runs.run_folder",
        "runs.checkpoints",
        "runs.scores",
        "runs.run_lock",
        "runs.run_state",
        "studies.sweep",
        "studies.sweep_local",
        "studies.sweep_ray",
    ],
)
def test_a_module_exports_only_what_it_defines(module):
    """No re-exports: every name in a module's ``__all__`` is defined there (the runner re-exported the run
    folder's, the models' and the preparation's names before)."""
    import importlib

    loaded = importlib.import_module(f"sb3_kreg.{module}")
    for name in loaded.__all__:
        value = getattr(loaded, name)
        home = getattr(value, "__module__", loaded.__name__) if callable(value) else loaded.__name__
        assert home == loaded.__name__, f"{module}.{name} is defined in {home}"
        if not callable(value):  # a constant: assigned in this module's own source
            assert re.search(rf"\n{name}(: [^=]+)? = ", Path(loaded.__file__).read_text()), name


def test_remove_folder_never_leaves_a_half_deleted_checkpoint(tmp_path, monkeypatch):
    """A folder is renamed to a hidden name before it is deleted: a kill during the deletion leaves no
    ``epoch-*`` folder with files missing (which a reader would call damaged)."""
    import shutil

    from sb3_kreg.common.atomic import remove_folder

    folder = tmp_path / "checkpoints" / "epoch-000001"
    folder.mkdir(parents=True)
    (folder / "model.zip").write_bytes(b"x")
    (folder / "state.json").write_text("{}")

    def killed_midway(path, ignore_errors=False):
        (Path(path) / "model.zip").unlink()
        raise KeyboardInterrupt  # the process dies with the folder half deleted

    monkeypatch.setattr(shutil, "rmtree", killed_midway)
    with pytest.raises(KeyboardInterrupt):
        remove_folder(folder)
    assert not folder.exists()
    assert list((tmp_path / "checkpoints").glob("epoch-*")) == []
    remove_folder(tmp_path / "no-such-folder")  # nothing to do


def test_latest_checkpoint_looks_again_when_the_newest_is_replaced_while_read(tmp_path, monkeypatch):
    """A reader that lists the checkpoints while training replaces the newest one finds the new one instead of
    calling the removed one damaged."""
    checkpoints = tmp_path / "checkpoints"
    for epoch in (1, 2):
        path = checkpoints / f"epoch-{epoch:06d}"
        path.mkdir(parents=True)
    read = checkpoint_module._read_checkpoint
    calls = []

    def racing(path):
        calls.append(path.name)
        if path.name == "epoch-000002" and len(calls) == 1:
            path.rename(checkpoints / ".epoch-000002.trash-1")  # training replaced it meanwhile
            (checkpoints / "epoch-000003").mkdir()
            raise ValueError("its model.zip is missing or empty")
        return checkpoint_module.Checkpoint(path, int(path.name.split("-")[1]), 0, 0, None)

    monkeypatch.setattr(checkpoint_module, "_read_checkpoint", racing)
    assert checkpoint_module.latest_checkpoint(tmp_path).epoch == 3
    assert calls == ["epoch-000002", "epoch-000003"]
    monkeypatch.setattr(checkpoint_module, "_read_checkpoint", read)


def test_run_seed_reads_the_names_seed_folders_lists_and_refuses_others(tmp_path):
    for name in ("seed-0", "seed-12", "seed-03", "seed-old", "seed-"):
        (tmp_path / name).mkdir()
    assert [run_seed(p.name) for p in seed_folders(tmp_path)] == [0, 12]
    for name in ("seed-03", "seed-old", "seed-", "run"):
        with pytest.raises(ValueError, match=f"'{name}' is not a sweep run folder's name"):
            run_seed(name)


@pytest.mark.parametrize(
    ("done", "expected"),
    [
        ({"resumed_after": []}, ()),
        ({"resumed_after": [3, 7], "wall_time_s": 10.0, "train_time_s": 50.0}, (3, 7)),
        ({"resumed_after": None, "wall_time_s": 10.0, "train_time_s": 50.0}, (None,)),  # from an older checkpoint
        ({"wall_time_s": 100.0, "train_time_s": 99.5}, ()),  # older record: one process trained it
        ({"wall_time_s": 100.0, "train_time_s": 250.0}, (None,)),  # older record: earlier processes trained it
        ({"wall_time_s": 100.0, "train_time_s": None}, (None,)),  # resumed from a checkpoint without times
        ({"wall_time_s": 100.0}, None),  # from before training times were recorded: not known
        ({"wall_time_s": "100", "train_time_s": 250.0}, None),
        ({"wall_time_s": 10**400, "train_time_s": 250.0}, None),  # too large for a float
        ({"wall_time_s": -5.0, "train_time_s": 250.0}, None),
        ({"resumed_after": [True], "wall_time_s": 1.0, "train_time_s": 9.0}, None),  # garbled: not known
        ({"resumed_after": [5, 3]}, None),
        ({"resumed_after": [0]}, None),  # no checkpoint precedes epoch 1
        ({"resumed_after": "3"}, None),
        ([1, 2], None),
    ],
)
def test_read_resumed_after_reads_the_done_record_and_tells_older_resumed_runs_by_their_times(tmp_path, done, expected):
    (tmp_path / "done").write_text(json.dumps(done))
    assert read_resumed_after(tmp_path) == expected


@pytest.mark.parametrize(
    ("done", "expected"),
    [
        ({"machines": [{"cpu": "A", "torch": "2.13.0"}, None]}, ({"cpu": "A", "torch": "2.13.0"}, None)),
        ({"machines": [None]}, (None,)),
        ({"wall_time_s": 1.0}, None),  # finished before machines were recorded
        ({"machines": []}, None),  # a run is trained by at least one process
        ({"machines": [{"cpu": 1}]}, None),
        ({"machines": [["cpu", "A"]]}, None),
        ({"machines": {"cpu": "A"}}, None),
        ([1, 2], None),
    ],
)
def test_read_machines_reads_the_done_record_and_drops_garbled_ones(tmp_path, done, expected):
    (tmp_path / "done").write_text(json.dumps(done))
    assert read_machines(tmp_path) == expected


def test_read_resumed_after_of_an_unfinished_or_garbled_run_is_unknown(tmp_path):
    assert read_resumed_after(tmp_path) is None
    (tmp_path / "done").write_text("{not json")
    assert read_resumed_after(tmp_path) is None
