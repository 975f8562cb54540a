"""collect_results: a sweep's small result files copied into a results folder, checked first, written safely."""

from __future__ import annotations

import shutil

import pytest
import yaml
from _tiny import files_under

from sb3_kreg.config import ConfigError
from sb3_kreg.studies.collect import collect_results


def _sweep(tmp_path, trained):
    """A sweep folder around the tiny finished run: ``tiny-cpu/reference/seed-0`` with its models,
    checkpoints and TensorBoard events, and the sweep's own files."""
    root = tmp_path / "runs" / "tiny-cpu"
    run = root / "reference" / "seed-0"
    shutil.copytree(trained, run)
    (root / "sweep.yml").write_text(yaml.safe_dump({"experiment": "tiny", "reference": "reference"}))
    (root / "experiment.yml").write_text(yaml.safe_dump({"name": "tiny"}))
    return root, run


def _collected(tmp_path, trained, *more_arms):
    """The tiny sweep (reference/seed-0, and the same run in each of ``more_arms``) collected into a results
    folder: ``(results, the runs folder to restore into)``."""
    root, run = _sweep(tmp_path, trained)
    for arm in more_arms:
        shutil.copytree(run, root / arm / "seed-0")
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    return results, tmp_path / "new"


def _planned(run_dir, config=None):
    """A run folder as a sweep plans it: the marker and (from ``config``, a file) its config."""
    from sb3_kreg.runs.run_folder import write_run_marker

    run_dir.mkdir(parents=True)
    write_run_marker(run_dir)
    if config is not None:
        shutil.copy2(config, run_dir / "config.yml")
    return run_dir


def _snapshot(folder):
    return {path.relative_to(folder).as_posix(): path.read_bytes() for path in files_under(folder)}


def test_collect_copies_the_small_files_and_writes_training_csv(tmp_path, trained):
    root, run = _sweep(tmp_path, trained)
    assert (run / "final_model.zip").is_file() and (run / "tb").is_dir()  # what must not be copied is there
    results = tmp_path / "results" / "tiny-cpu"
    assert collect_results(root, results) == 1
    run_files = ["best.json", "config.yml", "done", "scores.csv", "training.csv"]
    assert sorted(_snapshot(results)) == sorted(
        ["experiment.yml", "sweep.yml", *(f"reference/seed-0/{name}" for name in run_files)]
    )
    for name in ("config.yml", "scores.csv", "best.json", "done"):
        assert (results / "reference" / "seed-0" / name).read_bytes() == (run / name).read_bytes()
    training = (results / "reference" / "seed-0" / "training.csv").read_text().splitlines()
    assert training[0] == "epoch,timesteps,q_estimate,critic_loss,prior_distance" and len(training) == 4


def test_collecting_twice_gives_the_same_results(tmp_path, trained):
    root, _ = _sweep(tmp_path, trained)
    results = tmp_path / "results" / "tiny-cpu"
    assert collect_results(root, results) == 1
    first = _snapshot(results)
    assert collect_results(root, results) == 1
    assert _snapshot(results) == first


def test_collect_finished_copies_only_the_finished_runs_and_the_others_configs(tmp_path, trained, capsys):
    """While a study trains, --finished commits its finished runs: of a run still training only the config
    that the sweep planned is copied (no partial scores, best or training log), and it is not counted."""
    from sb3_kreg.cli import main

    root, run = _sweep(tmp_path, trained)
    training = root / "reference" / "seed-1"
    shutil.copytree(run, training)
    (training / "done").unlink()
    results = tmp_path / "results" / "tiny-cpu"
    assert main(["collect", str(root), str(results), "--finished"]) == 0
    assert "collected 1 finished run folder into" in capsys.readouterr().out
    collected = sorted(_snapshot(results))
    assert [name for name in collected if name.startswith("reference/seed-1/")] == ["reference/seed-1/config.yml"]
    assert {"reference/seed-0/scores.csv", "reference/seed-0/training.csv", "sweep.yml"} <= set(collected)
    assert collect_results(root, results, echo=None) == 2  # without it: every run, partial ones too
    assert (results / "reference" / "seed-1" / "scores.csv").is_file()


def test_a_run_folder_and_a_run_without_events(tmp_path, trained, capsys):
    """One run folder collects into the results folder itself; a run with no TensorBoard events yet gets no
    training.csv but its other files, and still counts."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    shutil.rmtree(run / "tb")
    results = tmp_path / "results"
    assert collect_results(run, results) == 1
    assert sorted(_snapshot(results)) == ["best.json", "config.yml", "done", "scores.csv"]
    assert "no training.csv for" in capsys.readouterr().out
    notes: list[str] = []
    assert collect_results(run, results, echo=notes.append) == 1
    assert len(notes) == 1 and "holds no TensorBoard event file" in notes[0] and not capsys.readouterr().out


def test_a_corrupt_input_raises_one_error_and_leaves_the_results_as_they_were(tmp_path, trained):
    root, run = _sweep(tmp_path, trained)
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    before = _snapshot(results)
    (run / "done").write_text('{"changed": true}')  # a change that must not be written alone
    second = root / "kreg" / "seed-0"
    shutil.copytree(trained, second)
    lines = (second / "scores.csv").read_text().splitlines()
    (second / "scores.csv").write_text("\n".join([*lines[:-1], lines[-1].rsplit(",", 1)[0]]) + "\n")  # cut short
    with pytest.raises(ConfigError, match=r"kreg/seed-0/scores\.csv: line \d+ has \d+ fields"):
        collect_results(root, results)
    assert _snapshot(results) == before
    shutil.copy2(trained / "scores.csv", second / "scores.csv")
    (second / "config.yml").write_text("hyperparams: [unclosed\n")
    with pytest.raises(ConfigError, match=r"kreg/seed-0/config\.yml: invalid YAML"):
        collect_results(root, results)
    (second / "config.yml").write_text(yaml.safe_dump({"hyperparams": {"epoch_steps": "many"}}))
    with pytest.raises(ConfigError, match="hyperparams.epoch_steps is 'many', expected an integer >= 1"):
        collect_results(root, results)
    assert _snapshot(results) == before
    assert not list(results.rglob(".*"))  # no temporary file left behind


def test_bad_folders_are_refused(tmp_path, trained):
    root, _ = _sweep(tmp_path, trained)
    with pytest.raises(ConfigError, match="'.*nowhere' does not exist: expected a sweep, run or robustness folder"):
        collect_results(tmp_path / "nowhere", tmp_path / "results")
    empty = tmp_path / "empty"
    (empty / "figures").mkdir(parents=True)
    with pytest.raises(ConfigError, match="holds no result file"):
        collect_results(empty, tmp_path / "results")
    with pytest.raises(ConfigError, match="is .* or inside it"):
        collect_results(root, root / "results")
    results = tmp_path / "results"
    collect_results(root, results)
    before = _snapshot(root)
    (tmp_path / "x").write_text("")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        collect_results(root, tmp_path / "x")
    with pytest.raises(ConfigError, match="are the two arguments swapped"):
        collect_results(results, root)
    assert _snapshot(root) == before
    assert not (empty / "results").exists() and not (tmp_path / "nowhere").exists()


def test_a_write_that_fails_halfway_leaves_no_half_file(tmp_path, trained, monkeypatch):
    """The disk fills while the second changed file is written: that file keeps its old content whole, no
    temporary file stays, and the next collect completes the results."""
    import sb3_kreg.studies.collect as collect

    root, run = _sweep(tmp_path, trained)
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    before = _snapshot(results)
    for name in ("best.json", "done"):
        (run / name).write_text(f'{{"{name}": "changed"}}')
    calls = []
    write_bytes = collect._write_bytes

    def full_disk(content, file):
        calls.append(content)
        if len(calls) == 2:
            file.write(content[:3])
            raise OSError(28, "No space left on device")
        write_bytes(content, file)

    monkeypatch.setattr(collect, "_write_bytes", full_disk)
    with pytest.raises(OSError, match="No space left"):
        collect_results(root, results)
    after = _snapshot(results)
    assert after["reference/seed-0/best.json"] == (run / "best.json").read_bytes()  # the first: new, whole
    assert after["reference/seed-0/done"] == before["reference/seed-0/done"]  # the second: old, whole
    assert not list(results.rglob(".*"))
    monkeypatch.setattr(collect, "_write_bytes", write_bytes)
    collect_results(root, results)
    assert _snapshot(results)["reference/seed-0/done"] == (run / "done").read_bytes()


def test_restore_puts_the_finished_runs_back_and_nothing_else(tmp_path, trained):
    """A finished run comes back with its result files and a run marker; an unfinished one does not; a run
    folder already there is left as it was, so restoring twice changes nothing."""
    from sb3_kreg.runs.run_folder import is_run_folder
    from sb3_kreg.runs.run_state import inspect_run
    from sb3_kreg.studies.collect import restore_results

    root, _ = _sweep(tmp_path, trained)
    unfinished = root / "kreg" / "seed-0"
    shutil.copytree(trained, unfinished)
    (unfinished / "done").unlink()
    planned = root / "kreg" / "seed-1"  # planned by the sweep, not started: a config and nothing else
    planned.mkdir()
    shutil.copy2(trained / "config.yml", planned / "config.yml")
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    assert sorted(p.name for p in (results / "kreg" / "seed-1").iterdir()) == ["config.yml"]
    runs = tmp_path / "new" / "tiny-cpu"
    summary = restore_results(results, runs)
    restored = runs / "reference" / "seed-0"
    assert summary.restored == (restored,) and not summary.kept
    assert summary.unfinished == (runs / "kreg" / "seed-0", runs / "kreg" / "seed-1")
    run_files = [".sb3-kreg-run", *_snapshot(results / "reference" / "seed-0")]
    assert sorted(_snapshot(runs)) == sorted(
        ["experiment.yml", "sweep.yml", *(f"reference/seed-0/{n}" for n in run_files)]
    )
    for name in ("config.yml", "scores.csv", "best.json", "done", "training.csv"):
        assert (restored / name).read_bytes() == (results / "reference" / "seed-0" / name).read_bytes()
    assert is_run_folder(restored) and inspect_run(restored, read_config=True).finished
    before = _snapshot(runs)
    (restored / "scores.csv").write_text("epoch,timesteps\n")  # a folder already there is not overwritten
    summary = restore_results(results, runs)
    assert summary.kept == (restored,) and not summary.restored
    assert (restored / "scores.csv").read_text() == "epoch,timesteps\n"
    assert set(_snapshot(runs)) == set(before)


def test_restore_refuses_bad_folders_and_corrupt_results_before_writing(tmp_path, trained):
    from sb3_kreg.studies.collect import restore_results

    root, _ = _sweep(tmp_path, trained)
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    runs = tmp_path / "new"
    with pytest.raises(ConfigError, match="'.*nowhere' is not a folder: expected one written by collect"):
        restore_results(tmp_path / "nowhere", runs)
    with pytest.raises(ConfigError, match="are the two arguments swapped"):
        restore_results(root, results)
    with pytest.raises(ConfigError, match="is .* or inside it"):
        restore_results(results, results / "runs")
    (tmp_path / "x").write_text("")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        restore_results(results, tmp_path / "x")
    empty = tmp_path / "empty"
    (empty / "figures").mkdir(parents=True)
    with pytest.raises(ConfigError, match="holds no run"):
        restore_results(empty, runs)
    scores = results / "reference" / "seed-0" / "scores.csv"
    scores.write_text(scores.read_text().rsplit(",", 1)[0] + "\n")  # the last row cut short
    with pytest.raises(ConfigError, match=r"reference/seed-0/scores\.csv: line \d+ has \d+ fields"):
        restore_results(results, runs)
    (results / "reference" / "seed-0" / "config.yml").write_text("hyperparams: [unclosed\n")
    with pytest.raises(ConfigError, match=r"seed-0/config\.yml"):
        restore_results(results, runs)
    assert not runs.exists() and not (results / "runs").exists()


def test_restore_refuses_what_collect_never_writes_and_another_sweep(tmp_path, trained):
    """A symbolic link, one run's files alone, a done record that is not one, a sweep with a robustness step
    (it scores every run's model), and a runs folder of another sweep: each one error, nothing written."""
    from sb3_kreg.studies.collect import restore_results

    root, _ = _sweep(tmp_path, trained)
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    runs = tmp_path / "new"
    run = results / "reference" / "seed-0"

    secret = tmp_path / "secret.txt"
    secret.write_text("not a result")
    (run / "best.json").unlink()
    (run / "best.json").symlink_to(secret)
    with pytest.raises(ConfigError, match=r"best\.json is a symbolic link: expected only the files collect writes"):
        restore_results(results, runs)
    (run / "best.json").unlink()
    shutil.copy2(trained / "best.json", run / "best.json")

    with pytest.raises(ConfigError, match="holds one run's files, not a sweep's"):
        restore_results(run, runs)
    (run / "done").write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"done: expected a run's done record \(a JSON object\)"):
        restore_results(results, runs)
    shutil.copy2(trained / "done", run / "done")
    assert not runs.exists()

    sweep_file = results / "sweep.yml"
    sweep_file.write_text(yaml.safe_dump({"experiment": "tiny", "preset": "cpu", "robustness": {"mass_scales": [1.0]}}))
    with pytest.raises(ConfigError, match="a robustness step, which scores every run's model"):
        restore_results(results, runs)
    sweep_file.write_text(yaml.safe_dump({"experiment": "tiny", "preset": "cpu"}))
    runs.mkdir()
    (runs / "sweep.yml").write_text(yaml.safe_dump({"experiment": "other", "preset": "cpu"}))
    with pytest.raises(ConfigError, match="holds another sweep .*'other'.* than .*'tiny'"):
        restore_results(results, runs)
    assert sorted(path.name for path in runs.iterdir()) == ["sweep.yml"]


def test_restore_replaces_a_planned_run_folder_and_keeps_one_with_progress(tmp_path, trained):
    """On a new machine a sweep may have planned its run folders before the restore: those (a marker and a config,
    nothing else) are replaced by the finished runs; an unfinished folder with scores of its own is left to
    resume, and is reported so; a dangling link or a folder of the user's own where a run goes is an error."""
    from sb3_kreg.studies.collect import restore_results

    results, runs = _collected(tmp_path, trained, "kreg")
    planned = _planned(runs / "reference" / "seed-0", results / "reference" / "seed-0" / "config.yml")
    progress = _planned(runs / "kreg" / "seed-0", results / "kreg" / "seed-0" / "config.yml")
    (progress / "scores.csv").write_bytes((results / "kreg" / "seed-0" / "scores.csv").read_bytes())
    before = _snapshot(progress)
    summary = restore_results(results, runs)
    assert summary.restored == (planned,) and summary.resuming == (progress,) and not summary.kept
    assert (planned / "done").read_bytes() == (results / "reference" / "seed-0" / "done").read_bytes()
    assert _snapshot(progress) == before and not list(runs.rglob(".seed-*"))
    # A planned folder that a sweep is starting right now (it holds the lock) is left to it.
    from sb3_kreg.runs.run_lock import RunLock

    busy_runs = tmp_path / "busy"
    busy = _planned(busy_runs / "reference" / "seed-0")
    lock = RunLock(busy)
    lock.acquire()
    try:
        summary = restore_results(results, busy_runs)
    finally:
        lock.release()
    assert busy in summary.resuming and not (busy / "done").exists()

    other = tmp_path / "other"
    (other / "reference").mkdir(parents=True)
    (other / "reference" / "seed-0").symlink_to(tmp_path / "gone")
    with pytest.raises(ConfigError, match=r"seed-0 exists and is not a folder: expected a run folder or nothing"):
        restore_results(results, other)
    (other / "reference" / "seed-0").unlink()
    (other / "reference" / "seed-0").mkdir()
    (other / "reference" / "seed-0" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"runs folder .*other"):
        restore_results(results, other)
    assert (other / "reference" / "seed-0" / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in other.iterdir()) == ["reference"]  # nothing written before the error


def test_restore_reads_and_checks_every_file_before_writing(tmp_path, trained, monkeypatch):
    from pathlib import Path

    from sb3_kreg.studies.collect import restore_results

    root, _ = _sweep(tmp_path, trained)
    shutil.copytree(root / "reference" / "seed-0", root / "reference" / "seed-1")
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    runs = tmp_path / "new"
    late = results / "reference" / "seed-1"  # the second run: the first is checked and would be written first
    good = {name: (late / name).read_bytes() for name in ("best.json", "training.csv")}
    for name, content, message in [
        ("best.json", b"\x00garbage", r"seed-1/best\.json: cannot be read \(UnicodeDecodeError|best-epoch record"),
        ("best.json", b"[1]", r"seed-1/best\.json: expected a run's best-epoch record \(a JSON object\)"),
        ("training.csv", b"a,b\n1,2\n", r"seed-1/training\.csv: its header is \['a', 'b'\], expected a training log"),
        ("training.csv", b"epoch,timesteps,q_estimate\n1,10\n", r"training\.csv: line 2 has 2 cells, expected 3"),
        ("training.csv", b"epoch,timesteps\n1,ten\n", r"training\.csv: line 2, timesteps: expected a number or"),
        ("training.csv", b"epoch,timesteps\n\xff\n", r"seed-1/training\.csv: not UTF-8 text"),
    ]:
        (late / name).write_bytes(content)
        with pytest.raises(ConfigError, match=message):
            restore_results(results, runs)
        (late / name).write_bytes(good[name])
        assert not runs.exists()
    (late / "best.json").unlink()
    (late / "best.json").mkdir()
    with pytest.raises(ConfigError, match=r"seed-1/best\.json is not a regular file"):
        restore_results(results, runs)
    (late / "best.json").rmdir()
    (late / "best.json").write_bytes(good["best.json"])
    read_bytes = Path.read_bytes

    def unreadable(path):
        if path == late / "training.csv":
            raise PermissionError(13, "Permission denied")
        return read_bytes(path)

    monkeypatch.setattr(Path, "read_bytes", unreadable)
    with pytest.raises(ConfigError, match=r"seed-1/training\.csv cannot be read \(Permission denied\)"):
        restore_results(results, runs)
    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    assert not runs.exists()
    # No sweep.yml: not a sweep's results. A runs folder that holds the results folder: refused.
    sweep = (results / "sweep.yml").read_bytes()
    (results / "sweep.yml").unlink()
    with pytest.raises(ConfigError, match=r"has no sweep\.yml: expected the results of a sweep"):
        restore_results(results, runs)
    (results / "sweep.yml").write_bytes(sweep)
    with pytest.raises(ConfigError, match="is .* or inside it"):
        restore_results(results, tmp_path)
    assert not runs.exists() and not (tmp_path / "reference").exists()
    assert len(restore_results(results, runs).restored) == 2


def test_a_restored_run_keeps_its_training_csv_through_collect(tmp_path, trained):
    """A restored run has no TensorBoard events: a collect into another results folder keeps the training.csv
    it came with instead of dropping it."""
    from sb3_kreg.studies.collect import restore_results

    root, _ = _sweep(tmp_path, trained)
    results = tmp_path / "results" / "tiny-cpu"
    collect_results(root, results)
    runs = tmp_path / "new"
    restore_results(results, runs)
    fresh = tmp_path / "fresh"
    collect_results(runs, fresh)
    name = "reference/seed-0/training.csv"
    assert (fresh / name).read_bytes() == (results / name).read_bytes()


def test_restore_replaces_any_folder_with_nothing_of_its_own_and_keeps_one_planned_otherwise(tmp_path, trained):
    """A folder that holds only a lock file or a log (a sweep stopped while planning it) is replaced; one that a
    sweep planned with another config (the experiment changed since) is left to the sweep, and said so."""
    from sb3_kreg.studies.collect import restore_results

    results, runs = _collected(tmp_path, trained, "kreg")
    only_lock = runs / "reference" / "seed-0"
    only_lock.mkdir(parents=True)
    (only_lock / ".lock").write_text("")
    (only_lock / "train.log").write_text("[sweep] planned\n")
    changed = _planned(runs / "kreg" / "seed-0")
    config = yaml.safe_load((results / "kreg" / "seed-0" / "config.yml").read_text())
    config["hyperparams"]["learning_rate"] = 0.000123
    (changed / "config.yml").write_text(yaml.safe_dump(config))
    before = _snapshot(changed)
    summary = restore_results(results, runs)
    assert summary.restored == (only_lock,) and (only_lock / "done").is_file()
    assert not (only_lock / "train.log").exists()
    assert summary.other_config == (changed,) and _snapshot(changed) == before
    assert not summary.kept and not summary.resuming and not list(runs.rglob(".seed-*"))


def test_restore_leaves_a_run_whose_lock_is_taken_before_the_swap(tmp_path, trained, monkeypatch):
    """Between the check and the swap a sweep may start the planned run: the swap takes the run's lock first, so
    that run is left to it, whole."""
    import sb3_kreg.studies.collect as collect
    from sb3_kreg.runs.run_lock import RunLock

    results, runs = _collected(tmp_path, trained)
    planned = _planned(runs / "reference" / "seed-0")
    inspect = collect.inspect_run
    trainer = RunLock(planned)

    def then_a_sweep_starts_it(run_dir, **kwargs):
        state = inspect(run_dir, **kwargs)
        trainer.acquire()  # after the check, before the swap
        return state

    monkeypatch.setattr(collect, "inspect_run", then_a_sweep_starts_it)
    try:
        summary = collect.restore_results(results, runs)
    finally:
        trainer.release()
    assert summary.resuming == (planned,) and not summary.restored and not (planned / "done").exists()
    assert (planned / ".sb3-kreg-run").is_file() and not list(runs.rglob(".seed-*"))


def test_an_interrupted_swap_puts_the_planned_folder_back(tmp_path, trained, monkeypatch):
    import os

    import sb3_kreg.studies.collect as collect

    results, runs = _collected(tmp_path, trained)
    planned = _planned(runs / "reference" / "seed-0")
    (planned / "train.log").write_text("mine\n")
    rename = os.rename
    calls = []

    def interrupted(source, destination):
        calls.append(source)
        if len(calls) == 2:  # the finished run into place: Ctrl-C arrives first
            raise KeyboardInterrupt
        rename(source, destination)

    monkeypatch.setattr(collect.os, "rename", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect.restore_results(results, runs)
    monkeypatch.setattr(collect.os, "rename", rename)
    assert (planned / "train.log").read_text() == "mine\n" and not (planned / "done").exists()
    assert not list(runs.rglob(".seed-*"))
    assert collect.restore_results(results, runs).restored == (planned,)  # and the next restore completes


def test_restore_refuses_an_arm_that_is_a_file_before_writing(tmp_path, trained):
    from sb3_kreg.studies.collect import restore_results

    results, runs = _collected(tmp_path, trained, "kreg")
    runs.mkdir()
    (runs / "reference").write_text("not an arm")
    with pytest.raises(ConfigError, match=r"reference exists and is not a folder: expected an arm folder"):
        restore_results(results, runs)
    assert sorted(p.name for p in runs.iterdir()) == ["reference"]  # nothing else written
