"""Sweeps end to end on tiny budgets: local processes, a kill mid-way and its resume, Ray, figures, report."""

from __future__ import annotations

import fcntl
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path

import pytest
import torch as th
import yaml
from _tiny import PENDULUM, files_under, score_rows, sigkill_when, write_pendulum_prior, write_tiny_experiment

import sb3_kreg.common.prior as prior_module
from sb3_kreg.cli import main
from sb3_kreg.runs.checkpoints import latest_checkpoint
from sb3_kreg.runs.exit_codes import EXIT_INCOMPLETE
from sb3_kreg.runs.run_folder import is_finished
from sb3_kreg.runs.run_lock import RunLock

ROBUSTNESS = {
    "arms": ["reference", "kreg"],
    "env": "sb3_kreg/PendulumMass-v0",
    "mass_scales": [0.5, 1.0],
    "n_eval_episodes": 1,
}


def _digest(folder: Path) -> dict[str, tuple[str, int]]:
    return {
        str(path.relative_to(folder)): (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns)
        for path in files_under(folder)
    }


def test_sweep_local_then_plot_and_report(tmp_path, capsys):
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), robustness=ROBUSTNESS)
    root = tmp_path / "sweep"
    assert main(["sweep", str(experiment), "--root", str(root), "--jobs", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 runs, 0 already done, 2 to run" in out and "[reference/seed-0] epoch 3/3" in out
    for arm in ("reference", "kreg"):
        run_dir = root / arm / "seed-0"
        assert is_finished(run_dir) and len(score_rows(run_dir)) == 3
        assert (run_dir / "train.log").is_file() and (run_dir / "final_model.zip").is_file()
        config = yaml.safe_load((run_dir / "config.yml").read_text())
        assert config["origin"]["arm"] == arm and config["origin"]["preset"] == "cpu"
    assert yaml.safe_load((root / "kreg" / "seed-0" / "config.yml").read_text())["hyperparams"]["kreg_coef"] == 0.1
    record = yaml.safe_load((root / "sweep.yml").read_text())
    assert record["experiment"] == "tiny" and list(record["arms"]) == ["reference", "kreg"] and record["seeds"] == [0]
    assert record["arms"]["kreg"]["paper"] == {"figure": "Fig. 2c", "threshold": 0.9, "time_to_threshold": 148}
    assert "paper" not in record["arms"]["reference"] and "paper" not in config["hyperparams"]
    robustness = (root / "robustness.csv").read_text().splitlines()
    assert len(robustness) == 1 + 2 * 2 and robustness[1].startswith("reference (seed-0),")

    before = _digest(root)
    assert main(["sweep", str(experiment), "--root", str(root)]) == 0  # finished runs are skipped
    assert "2 already done, 0 to run" in capsys.readouterr().out
    after = _digest(root)
    assert {k: v for k, v in after.items() if not k.endswith(("sweep.yml", "experiment.yml", "robustness.csv"))} == {
        k: v for k, v in before.items() if not k.endswith(("sweep.yml", "experiment.yml", "robustness.csv"))
    }

    assert main(["sweep", str(experiment), "--root", str(root), "--list"]) == 0
    listing = capsys.readouterr().out
    assert "reference/seed-0" in listing and "done" in listing

    assert main(["plot", str(root)]) == 0
    assert (root / "figures" / "scores.png").stat().st_size > 0
    assert (root / "figures" / "robustness.png").stat().st_size > 0
    assert main(["report", str(root)]) == 0
    report = (root / "report.md").read_text()
    assert "| reference | 1 (1) | 3 |" in report and "| λ = 0.1 | 1 (1) | 3 |" in report
    assert "## Robustness" in report and "![scores](figures/scores.png)" in report
    row = next(line for line in report.split("## Beside the paper")[1].splitlines() if line.startswith("| λ = 0.1 |"))
    assert row.startswith("| λ = 0.1 | Fig. 2c | 148 (at 0.9) / ") and row.split(" | ")[2].endswith(" (at 0.3)")

    # --list tells a run being trained, a started one and a damaged one apart, with the epochs checkpointed
    # (a finished run's checkpoint has no replay buffer: one is put back to make it a started run).
    for arm in ("kreg", "reference"):
        (root / arm / "seed-0" / "done").unlink()
        checkpoint = latest_checkpoint(root / arm / "seed-0")
        assert checkpoint is not None
        checkpoint.replay_buffer.write_bytes(b"")
        if arm == "kreg":  # the finished reference run's training time estimates what the other needs
            assert main(["sweep", str(experiment), "--root", str(root), "--list", "--jobs", "2"]) == 0
            estimate = capsys.readouterr().out.splitlines()[-1]
            assert estimate.startswith("Estimate: the 1 finished run with a recorded time trained ")
            assert "the other 1 need about 0.0 run-hours, 0.0 h with 2 at a time" in estimate  # all epochs done
    lock = RunLock(root / "reference" / "seed-0")  # another open file: flock conflicts as with another process
    lock.acquire()
    try:
        with pytest.MonkeyPatch.context() as patch:  # --list never takes a lock: a train starting is not refused
            patch.setattr(RunLock, "acquire", lambda self: pytest.fail("--list took a run's lock"))
            assert main(["sweep", str(experiment), "--root", str(root), "--list"]) == 0
        lines = dict(line.split(maxsplit=1) for line in capsys.readouterr().out.splitlines() if "/seed-" in line)
        running = "running " if Path("/proc/locks").is_file() else "partial "  # unknown without the lock table
        assert lines["reference/seed-0"].startswith(running) and lines["reference/seed-0"].endswith("epoch 3/3")
        assert lines["kreg/seed-0"].startswith("partial ") and lines["kreg/seed-0"].endswith("epoch 3/3")
    finally:
        lock.release()
    checkpoint = latest_checkpoint(root / "kreg" / "seed-0")
    assert checkpoint is not None
    (checkpoint.path / "state.json").write_text("garbage")
    checkpoint = latest_checkpoint(root / "reference" / "seed-0")
    assert checkpoint is not None
    checkpoint.replay_buffer.unlink()
    assert main(["sweep", str(experiment), "--root", str(root), "--list"]) == 0
    out = capsys.readouterr().out
    assert "(2 damaged)" in out.splitlines()[0], out
    lines = dict(line.split(maxsplit=1) for line in out.splitlines() if "/seed-" in line)
    assert lines["kreg/seed-0"].startswith("damaged ") and "epoch-" in lines["kreg/seed-0"]
    assert "has no replay buffer" in lines["reference/seed-0"]
    (root / "kreg" / "seed-1").write_text("")
    assert main(["sweep", str(experiment), "--root", str(root), "--seeds", "0", "1", "--list"]) == 0
    out = capsys.readouterr().out
    assert "(1 pending, 3 damaged)" in out.splitlines()[0], out
    assert out.rstrip().endswith("kreg/seed-1' exists but is not a folder")


def test_sweep_killed_mid_way_resumes(tmp_path):
    # 6 epochs a run, so that the run in progress is still running when the sweep is killed
    hyperparams = {"env_kwargs": {"mass_scale": 0.5}, "n_timesteps": 1200}
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=3, hyperparams=hyperparams)
    root = tmp_path / "sweep"
    argv = [sys.executable, "-m", "sb3_kreg", "sweep", str(experiment), "--root", str(root), "--jobs", "1"]
    argv += ["--arms", "reference"]
    first, second = root / "reference" / "seed-0", root / "reference" / "seed-1"
    sigkill_when(argv, tmp_path / "sweep.log", lambda: is_finished(first) and latest_checkpoint(second) is not None)
    # The run in progress dies with the sweep: its lock is released.
    deadline = time.monotonic() + 30
    while True:
        with open(second / ".lock", "a+") as lock:
            try:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                assert time.monotonic() < deadline, "the killed sweep left its run behind"
                time.sleep(0.1)
    assert not is_finished(second) and not is_finished(root / "reference" / "seed-2")
    finished = _digest(first)
    # A partial run (a checkpoint, not done) refuses another config; nothing is written.
    original = experiment.read_text()
    data = yaml.safe_load(original)
    data["arms"]["reference"]["gamma"] = 0.9
    experiment.write_text(yaml.safe_dump(data, allow_unicode=True, sort_keys=False))
    before = _digest(root)
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference", "--seeds", "1", "2"]) == 2
    assert _digest(root) == before
    experiment.write_text(original)

    assert main(["sweep", str(experiment), "--root", str(root), "--jobs", "2", "--arms", "reference"]) == 0
    assert _digest(first) == finished  # untouched
    for seed in range(3):
        run_dir = root / "reference" / f"seed-{seed}"
        assert is_finished(run_dir)
        assert [int(row["epoch"]) for row in score_rows(run_dir)] == list(range(1, 7))
    assert "resuming after epoch" in (second / "train.log").read_text()


def test_second_sweep_skips_the_run_another_process_trains(tmp_path, capsys):
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), robustness=ROBUSTNESS)
    root = tmp_path / "sweep"
    busy = root / "reference" / "seed-0"
    busy.mkdir(parents=True)
    lock = RunLock(busy)  # as the process training it would
    lock.acquire()
    try:
        assert main(["sweep", str(experiment), "--root", str(root), "--jobs", "2"]) == EXIT_INCOMPLETE
    finally:
        lock.release()
    out = capsys.readouterr().out
    assert "[sweep] skipped reference/seed-0: another process is training it" in out and "FAILED" not in out
    assert "left to the process(es) training them: reference/seed-0" in out
    assert is_finished(root / "kreg" / "seed-0") and not (busy / "scores.csv").exists()
    assert not (root / "robustness.csv").exists()  # scored only once every run is done
    assert main(["sweep", str(experiment), "--root", str(root)]) == 0
    assert "1 already done, 1 to run" in capsys.readouterr().out
    assert is_finished(busy) and (root / "robustness.csv").is_file()


def test_a_second_sweep_does_not_validate_the_run_another_process_trains(tmp_path, capsys):
    """Planning validates one unfinished run per arm before anything is written, but never one that another
    process trains: that process may be replacing its checkpoint (here the newest one has no replay buffer,
    as a reader sees it while the older one is removed), and the sweep would fail on it instead of skipping it."""
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path))
    root = tmp_path / "sweep"
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference"]) == 0
    busy = root / "reference" / "seed-0"
    (busy / "done").unlink()  # a finished run's checkpoint has no replay buffer: mid-replacement as seen
    checkpoint = latest_checkpoint(busy)
    assert checkpoint is not None and not checkpoint.replay_buffer.exists()
    capsys.readouterr()
    lock = RunLock(busy)  # as the process training it would
    lock.acquire()
    try:
        sweep = ["sweep", str(experiment), "--root", str(root), "--seeds", "0", "1", "--arms", "reference"]
        assert main(sweep) == EXIT_INCOMPLETE
    finally:
        lock.release()
    captured = capsys.readouterr()
    assert "has no replay buffer" not in captured.out + captured.err
    assert "[sweep] skipped reference/seed-0: another process is training it" in captured.out
    assert is_finished(root / "reference" / "seed-1") and not is_finished(busy)


def test_sweep_bad_inputs_write_nothing(tmp_path, capsys, monkeypatch):
    root = tmp_path / "sweep"
    missing = write_tiny_experiment(tmp_path, tmp_path / "no-such-prior.zip")
    assert main(["sweep", str(missing), "--root", str(root)]) == 2
    err = capsys.readouterr().err
    assert "no-such-prior.zip' does not exist" in err and "arms: kreg" in err and err.count("\n") == 1
    bad = tmp_path / "bad.yml"
    bad.write_text(yaml.safe_dump({**yaml.safe_load(missing.read_text()), "seeds": 3}))
    assert main(["sweep", str(bad), "--root", str(root)]) == 2
    assert "unknown key 'seeds'" in capsys.readouterr().err
    assert main(["sweep", str(missing), "--root", str(root), "--preset", "gpu"]) == 2
    assert "unknown preset 'gpu'" in capsys.readouterr().err
    assert main(["sweep", "fig9", "--root", str(root)]) == 2
    assert "experiment 'fig9' not found" in capsys.readouterr().err
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", tmp_path / "no-priors")  # as if not installed
    assert main(["sweep", "fig2", "--root", str(root)]) == 2
    assert "walker-original-mass' is not installed" in capsys.readouterr().err
    assert not root.exists()


def test_sweep_refuses_a_changed_config(tmp_path, capsys):
    prior = write_pendulum_prior(tmp_path)
    experiment = write_tiny_experiment(tmp_path, prior)
    root = tmp_path / "sweep"
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference"]) == 0
    before = _digest(root)
    data = yaml.safe_load(experiment.read_text())
    data["arms"]["reference"]["gamma"] = 0.9
    experiment.write_text(yaml.safe_dump(data, allow_unicode=True, sort_keys=False))
    capsys.readouterr()
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference"]) == 2
    err = capsys.readouterr().err
    assert "holds a different config" in err and "gamma" in err
    assert _digest(root) == before


def _pendulum_actor(seed: int) -> dict[str, th.Tensor]:
    from sb3_kreg import KRegDDPG

    model = KRegDDPG("MlpPolicy", PENDULUM, policy_kwargs={"net_arch": [16]}, kreg_coef=0.0, seed=seed)
    return model.actor.state_dict()


def test_sweep_replans_runs_not_started_and_keeps_started_ones(tmp_path, capsys):
    from sb3_kreg import load_prior
    from sb3_kreg.config import load_experiment
    from sb3_kreg.studies.sweep import plan_sweep, write_sweep_files

    prior = write_pendulum_prior(tmp_path)
    experiment = write_tiny_experiment(tmp_path, prior, seeds=2)
    root = tmp_path / "sweep"
    loaded = load_experiment(experiment)
    write_sweep_files(loaded, "cpu", root, plan_sweep(loaded, None, root, ["kreg"]))  # planned, never started
    configs = [root / "kreg" / f"seed-{seed}" / "config.yml" for seed in (0, 1)]
    planned = {yaml.safe_load(config.read_text())["prior_sha256"] for config in configs}
    # A new θᴷ in the same file, as when a shipped prior is replaced before its arm runs.
    th.save(_pendulum_actor(seed=9), prior)
    new_hash = load_prior(prior).sha256
    assert planned != {new_hash}
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "kreg", "--seeds", "0"]) == 0
    assert is_finished(configs[0].parent)
    hashes = [yaml.safe_load(config.read_text())["prior_sha256"] for config in configs]
    assert hashes[0] == new_hash and hashes[1] in planned  # seed 1 is not in this sweep: left as planned
    # `train` on that stale plan refuses it, and says what to do.
    capsys.readouterr()
    assert main(["train", "--run_dir", str(configs[1].parent)]) == 2
    assert "has not started: its config.yml is a sweep's plan; rerun the sweep" in capsys.readouterr().err
    # A plan is not replaced while another process holds the run's lock (a first epoch in progress).
    seed_1 = plan_sweep(loaded, None, root, ["kreg"], [1])
    lock = RunLock(configs[1].parent)
    lock.acquire()
    try:
        write_sweep_files(loaded, "cpu", root, seed_1)
        assert yaml.safe_load(configs[1].read_text())["prior_sha256"] in planned
    finally:
        lock.release()
    write_sweep_files(loaded, "cpu", root, seed_1)
    assert yaml.safe_load(configs[1].read_text())["prior_sha256"] == new_hash
    # A finished run still refuses another prior, and nothing is written.
    th.save(_pendulum_actor(seed=3), prior)
    before = _digest(root)
    capsys.readouterr()
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "kreg", "--seeds", "0"]) == 2
    assert "prior has changed since this run started" in capsys.readouterr().err
    assert _digest(root) == before


def test_sweep_on_ray(tmp_path, capsys):
    ray = pytest.importorskip("ray")
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path))
    root = tmp_path / "sweep"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert main(["sweep", str(experiment), "--root", str(root), "--backend", "ray"]) == 0
    finally:
        ray.shutdown()
    assert "submitted reference/seed-0 to Ray" in capsys.readouterr().out
    for arm in ("reference", "kreg"):
        run_dir = root / arm / "seed-0"
        assert is_finished(run_dir) and len(score_rows(run_dir)) == 3
        assert (run_dir / "config.yml").is_file() and list((run_dir / "tb").glob("kreg_ddpg_1/events.*"))


def test_sweep_runs_seed_major(tmp_path, capsys):
    """Runs are ordered seed by seed, so a sweep stopped part-way has compared its arms at equal repetitions."""
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path))
    root = tmp_path / "sweep"
    assert main(["sweep", str(experiment), "--root", str(root), "--seeds", "0", "1", "--list"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines() if "/seed-" in line]
    assert listed == ["reference/seed-0", "kreg/seed-0", "reference/seed-1", "kreg/seed-1"]


def test_remaining_hours_scales_the_finished_runs_median_by_the_epochs_left():
    from types import SimpleNamespace

    from sb3_kreg.runs.checkpoints import Checkpoint
    from sb3_kreg.studies.sweep import RunState, remaining_hours

    def checkpoint(epoch):
        return Checkpoint(Path("c"), epoch, epoch * 10, 0, 3600.0)

    runs = [SimpleNamespace(n_epochs=10)] * 7
    states = [
        RunState("done", train_hours=1.0),
        RunState("done", train_hours=2.0),
        RunState("done", train_hours=6.0),  # on a busier machine: moves a mean (3 h), not the median (2 h)
        RunState("done"),  # no time of its own (a population member): not in the median, nothing left to do
        RunState("running", checkpoint(5)),  # half its epochs left: 0.5 × the 2 h median
        RunState("pending"),  # all of them: 2 h
        RunState("damaged", problem="garbled"),  # counted as not started: 2 h
    ]
    finished, per_run, left = remaining_hours(runs, states)
    assert finished == [1.0, 2.0, 6.0] and per_run == 2.0 and left == pytest.approx(5.0)
    assert remaining_hours(runs[:5], [RunState("done"), *states[4:]]) is None  # no finished run with a time


def test_a_sweep_restored_from_its_results_trains_only_the_unfinished_runs(tmp_path, capsys):
    """The run folders are lost (a new machine) and only the collected results are left: ``restore`` puts the
    finished runs back, the same sweep trains only the others, and collecting again changes no result file."""
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=2)
    root, results = tmp_path / "runs" / "tiny-cpu", tmp_path / "results" / "tiny-cpu"
    sweep = ["sweep", str(experiment), "--root", str(root), "--arms", "reference"]
    assert main([*sweep, "--seeds", "0"]) == 0
    assert main(["collect", str(root), str(results)]) == 0
    collected = _digest(results)
    shutil.rmtree(root)

    assert main(["restore", str(results), str(root)]) == 0
    assert "restored 1 finished run into" in capsys.readouterr().out
    assert is_finished(root / "reference" / "seed-0") and not (root / "reference" / "seed-0" / "tb").exists()
    assert main(sweep) == 0
    assert "1 already done, 1 to run" in capsys.readouterr().out
    assert is_finished(root / "reference" / "seed-1")
    assert main(["collect", str(root), str(results)]) == 0
    after = _digest(results)
    # the restored run's files, training.csv too (sweep.yml now records both seeds)
    assert {name: after[name] for name in collected if name != "sweep.yml"} == {
        name: digest for name, digest in collected.items() if name != "sweep.yml"
    }
    assert any(name.startswith("reference/seed-1/") for name in after)


@pytest.mark.parametrize(
    ("text", "seconds"), [("2h50m", 10200.0), ("170m", 10200.0), ("90s", 90.0), ("3600", 3600.0), ("1.5h", 5400.0)]
)
def test_parse_duration(text, seconds):
    from sb3_kreg.studies.sweep_local import parse_duration

    assert parse_duration(text) == seconds


@pytest.mark.parametrize(
    "text", ["", "-5", "2x", "1h1h", "h", "5m3", "m5", "2 hours", "0", "0s", "inf", "nan", "1e3", "50m2h", "\u0663"]
)
def test_a_bad_duration_is_one_clear_error(text):
    from sb3_kreg.config import ConfigError
    from sb3_kreg.studies.sweep_local import parse_duration

    with pytest.raises(ConfigError, match=f"--time-limit: expected a duration > 0 such as 2h50m.*got {text!r}"):
        parse_duration(text)


def test_a_time_limit_starts_no_run_that_would_not_end_before_it(tmp_path, capsys):
    """With the time of a finished run to go by, a limit shorter than a run starts nothing; nothing fails."""
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=3)
    root = tmp_path / "sweep"
    sweep = ["sweep", str(experiment), "--root", str(root), "--arms", "reference"]
    assert main([*sweep, "--seeds", "0"]) == 0
    capsys.readouterr()
    done = root / "reference" / "seed-0" / "done"
    record = json.loads(done.read_text())
    done.write_text(json.dumps({**record, "train_time_s": 60.0}))  # a tiny run can train in under the limit
    before = _digest(root)
    assert main([*sweep, "--time-limit", "30s"]) == EXIT_INCOMPLETE  # nothing failed, but runs are left
    out = capsys.readouterr().out
    assert "2 run(s) not started, expected to end after it: reference/seed-1, reference/seed-2" in out
    assert "2 run(s) left for a later sweep" in out and "FAILED" not in out and "all 3 runs done" not in out
    assert not (root / "reference" / "seed-1" / "scores.csv").exists()
    assert {name: digest for name, digest in _digest(root).items() if name.startswith("reference/seed-0/")} == {
        name: digest for name, digest in before.items() if name.startswith("reference/seed-0/")
    }
    # A later stage's own seeds have no finished run yet: the earlier stage's finished runs give the times.
    capsys.readouterr()
    assert main([*sweep, "--seeds", "1", "2", "--time-limit", "30s"]) == EXIT_INCOMPLETE
    out = capsys.readouterr().out
    assert "2 run(s) not started, expected to end after it: reference/seed-1, reference/seed-2" in out
    assert main([*sweep, "--time-limit", "soon"]) == 2
    assert "--time-limit: expected a duration > 0 such as 2h50m" in capsys.readouterr().err
    assert main([*sweep, "--backend", "ray", "--time-limit", "1h"]) == 2
    assert "not with Ray's" in capsys.readouterr().err


def test_use_all_time_starts_runs_a_time_limit_would_not(tmp_path, capsys):
    """With ``--use-all-time`` the runs expected to end after the limit start anyway (and, being short, finish);
    without a limit the option is one clear error."""
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=3)
    root = tmp_path / "sweep"
    sweep = ["sweep", str(experiment), "--root", str(root), "--arms", "reference"]
    assert main([*sweep, "--seeds", "0"]) == 0
    done = root / "reference" / "seed-0" / "done"
    done.write_text(json.dumps({**json.loads(done.read_text()), "train_time_s": 3600.0}))  # 1 h a run
    capsys.readouterr()
    assert main([*sweep, "--time-limit", "20m"]) == EXIT_INCOMPLETE  # expected to end after it: not started
    assert "2 run(s) not started" in capsys.readouterr().out
    assert not is_finished(root / "reference" / "seed-1")
    assert main([*sweep, "--time-limit", "20m", "--use-all-time"]) == 0
    out = capsys.readouterr().out
    assert "not started" not in out and "all 3 runs done" in out
    assert is_finished(root / "reference" / "seed-1") and is_finished(root / "reference" / "seed-2")
    assert main([*sweep, "--use-all-time"]) == 2
    assert "--use-all-time needs --time-limit" in capsys.readouterr().err


def test_a_time_limit_stops_the_runs_still_going_at_it(tmp_path, capsys):
    """A run that is still training at the limit is stopped as Ctrl-C stops it: not finished, not failed, its
    lock released, and the sweep ends soon after the limit."""
    hyperparams = {"env_kwargs": {"mass_scale": 0.5}, "n_timesteps": 200_000}  # far longer than the limit
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), hyperparams=hyperparams)
    root = tmp_path / "sweep"
    started = time.monotonic()
    sweep = ["sweep", str(experiment), "--root", str(root), "--arms", "reference", "--time-limit", "8s"]
    assert main(sweep) == EXIT_INCOMPLETE
    assert time.monotonic() - started < 8 + 40  # the limit, then at most 30 s for the run to stop
    out = capsys.readouterr().out
    assert "time limit reached: stopping 1 run(s)" in out
    assert "stopped reference/seed-0 at the time limit; it resumes from its last checkpoint" in out
    assert "FAILED" not in out and "1 run(s) left for a later sweep" in out
    run_dir = root / "reference" / "seed-0"
    assert not is_finished(run_dir) and not RunLock(run_dir).held_elsewhere()


def test_expected_seconds_go_by_the_arm_s_finished_runs_then_by_all():
    from types import SimpleNamespace

    from sb3_kreg.runs.checkpoints import Checkpoint
    from sb3_kreg.studies.sweep import RunState, expected_seconds

    def run(arm, seed):
        return SimpleNamespace(arm=arm, name=f"{arm}/seed-{seed}", n_epochs=10)

    runs = [run("a", 0), run("a", 1), run("b", 0), run("a", 2), run("b", 1), run("c", 0)]
    states = [
        RunState("done", train_hours=1.0),
        RunState("done", train_hours=3.0),
        RunState("done", train_hours=10.0),
        RunState("partial", Checkpoint(Path("c"), 5, 50, 0, 3600.0)),  # half of arm a's median (2 h) left
        RunState("pending"),  # arm b's own median: 10 h
        RunState("pending"),  # arm c has no finished run: the median of all three, 3 h
    ]
    assert expected_seconds(runs, states) == pytest.approx(
        {"a/seed-2": 3600.0, "b/seed-1": 36000.0, "c/seed-0": 10800.0}
    )
    assert expected_seconds(runs[3:], states[3:]) == {}  # no finished run to go by


def test_a_run_that_fails_at_the_time_limit_is_failed_not_stopped(tmp_path):
    """Stopping at the limit: a run that exits as interrupted is stopped; one that exits otherwise (a crash in
    its handler) is failed, with its log's tail; one that finished just then is finished."""
    import subprocess
    from types import SimpleNamespace

    from sb3_kreg.studies.sweep_local import LogRelay, _stop

    def child(name, code):
        run_dir = tmp_path / name
        run_dir.mkdir()
        (run_dir / "train.log").write_text(f"[{name}] last words\n")
        program = (
            "import signal, sys, time\n"
            f"signal.signal(signal.SIGINT, lambda *_: sys.exit({code}))\n"
            "print('ready', flush=True)\n"
            "time.sleep(60)\n"
        )
        proc = subprocess.Popen([sys.executable, "-c", program], stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
        return proc, ([SimpleNamespace(name=name, run_dir=run_dir)], open(run_dir / "train.log", "ab"))

    active = dict([child("stopped", 130), child("crashed", 1), child("finished", 0)])
    (tmp_path / "finished" / "done").write_text("{}")
    lines: list[str] = []
    outcomes = _stop(active, LogRelay(lines.append), 4, 7, lines.append)
    by_name = {outcome.run.name: (outcome.exit_code, outcome.stopped) for outcome in outcomes}
    assert by_name == {"stopped": (130, True), "crashed": (1, False), "finished": (0, False)}
    assert not active
    assert "[sweep] stopped stopped at the time limit; it resumes from its last checkpoint" in lines
    assert any(line.startswith("[sweep] FAILED crashed (exit 1, 6/7): [crashed] last words") for line in lines)
    assert "[sweep] finished finished (7/7)" in lines


def test_a_restored_run_gives_its_recorded_time_and_a_population_member_none(tmp_path):
    from sb3_kreg.studies.sweep import _finished_hours

    run = tmp_path / "run"
    run.mkdir()
    (run / "done").write_text(json.dumps({"epochs": 3, "train_time_s": 7200.0}))
    assert _finished_hours(run) == pytest.approx(2.0)  # no train.log: restored from its results
    (run / "train.log").write_text("[population] 4 runs\n")
    assert _finished_hours(run) is None  # an older population member, told by its log
    (run / "train.log").unlink()
    (run / "done").write_text(json.dumps({"epochs": 3, "train_time_s": 7200.0, "population": 4}))
    assert _finished_hours(run) is None
    (run / "done").write_text("{not json")
    assert _finished_hours(run) is None


@pytest.mark.parametrize(
    ("record", "message"),
    [
        ({"experiment": "tiny", "preset": "cpu", "seeds": ["x"]}, r"seeds: expected a list of ints >= 0, got \['x'\]"),
        ({"experiment": "tiny", "preset": "cpu", "seeds": 5}, r"seeds: expected a list of ints >= 0, got 5"),
        ({"experiment": "tiny", "preset": "cpu", "arms": 3}, r"arms: expected a mapping of key: value, got int 3"),
        ({"experiment": ["tiny"], "preset": "cpu"}, r"experiment: expected a non-empty string"),
        ([1, 2], r"expected a mapping of key: value, got list"),
    ],
)
def test_a_bad_sweep_record_is_one_clear_error(tmp_path, capsys, record, message):
    """A sweep.yml that a sweep cannot go on from (e.g. restored from a hand-edited results folder) is refused
    with the file and the bad value named, and is left as it was."""
    import re

    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path))
    root = tmp_path / "sweep"
    root.mkdir()
    (root / "sweep.yml").write_text(yaml.safe_dump(record))
    before = (root / "sweep.yml").read_bytes()
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference"]) == 2
    err = capsys.readouterr().err
    assert re.search(r"sweep\.yml'?: " + message, err) and "Traceback" not in err
    assert (root / "sweep.yml").read_bytes() == before and not (root / "reference").exists()


def test_a_time_limit_leaves_the_robustness_step_when_it_has_passed(tmp_path, capsys):
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), robustness=ROBUSTNESS)
    root = tmp_path / "sweep"
    sweep = ["sweep", str(experiment), "--root", str(root)]
    assert main([*sweep, "--jobs", "2"]) == 0
    (root / "robustness.csv").unlink()
    capsys.readouterr()
    assert main([*sweep, "--time-limit", "0.000001s"]) == EXIT_INCOMPLETE  # every run done, the limit already past
    assert "every run is done; the robustness step is left for a later sweep" in capsys.readouterr().out
    assert not (root / "robustness.csv").exists()
    assert main(sweep) == 0 and (root / "robustness.csv").is_file()


def test_a_time_limit_goes_by_the_runs_this_sweep_finishes(tmp_path, capsys, monkeypatch):
    """No finished run at the start, so the first run starts blind; once it has finished, its time tells whether
    the next one fits (here it is scaled up a millionfold: the next one does not)."""
    import sb3_kreg.studies.sweep as sweep_module

    real = sweep_module.expected_seconds
    monkeypatch.setattr(sweep_module, "expected_seconds", lambda *args: {k: v * 1e6 for k, v in real(*args).items()})
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=2)
    root = tmp_path / "sweep"
    sweep = ["sweep", str(experiment), "--root", str(root), "--arms", "reference", "--jobs", "1"]
    assert main([*sweep, "--time-limit", "1h"]) == EXIT_INCOMPLETE
    out = capsys.readouterr().out
    assert is_finished(root / "reference" / "seed-0") and not (root / "reference" / "seed-1" / "scores.csv").exists()
    assert "1 run(s) not started, expected to end after it: reference/seed-1" in out
