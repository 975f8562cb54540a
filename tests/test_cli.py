"""The sb3-kreg command end to end on tiny budgets: train, resume after SIGKILL, evaluate, robustness,
plot, report, bad configs, the main job's default."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from _tiny import (
    PENDULUM,
    files_under,
    score_rows,
    sigkill_when,
    write_pendulum_prior,
    write_tiny_hyperparams,
    write_walker_priors,
)

import sb3_kreg.common.prior as prior_module
from sb3_kreg.cli import main
from sb3_kreg.plotting import robustness_markdown
from sb3_kreg.runner import EXIT_BUSY, RunLock, latest_checkpoint, load_model, write_checkpoint
from sb3_kreg.training_log import TRAINING_COLUMNS, read_scalars, training_log_rows, write_training_csv


def _train(tmp_path: Path, run_dir: Path, *extra: str) -> int:
    hyperparams = str(write_tiny_hyperparams(tmp_path))
    return main(["train", "--env", PENDULUM, "--hyperparams", hyperparams, "--run_dir", str(run_dir), *extra])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One finished tiny run, shared by the read-only tests."""
    tmp_path = tmp_path_factory.mktemp("trained")
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--mass_scale", "0.5", "--quiet") == 0
    return run_dir


def test_train_writes_the_run_folder(trained):
    for name in ("config.yml", "scores.csv", "final_model.zip", "done"):
        assert (trained / name).is_file(), name
    assert list((trained / "tb").glob("kreg_ddpg_1/events.out.tfevents.*"))
    checkpoint = latest_checkpoint(trained)
    assert checkpoint is not None and checkpoint.epoch == 3 and checkpoint.num_timesteps == 600
    assert not checkpoint.replay_buffer.exists()  # dropped once the run is done
    assert [row["epoch"] for row in score_rows(trained)] == ["1", "2", "3"]
    assert [row["timesteps"] for row in score_rows(trained)] == ["200", "400", "600"]
    config = yaml.safe_load((trained / "config.yml").read_text())
    assert config["hyperparams"]["env_kwargs"] == {"mass_scale": 0.5}
    assert config["hyperparams"]["policy_kwargs"] == {"net_arch": [16]}
    done = json.loads((trained / "done").read_text())
    assert done["epochs"] == 3 and done["num_timesteps"] == 600 and done["replay_buffer_size"] == 600
    assert 0 < done["train_time_s"] <= done["wall_time_s"] + 0.1  # one process: its own time
    assert checkpoint.train_time_s == pytest.approx(done["train_time_s"], abs=0.2)


def test_train_keeps_the_best_model(trained, capsys):
    rows = score_rows(trained)
    best_row = max(rows, key=lambda row: (float(row["score_mean"]), float(row["score_min"])))
    best = json.loads((trained / "best.json").read_text())
    assert best["epoch"] == int(best_row["epoch"]) and best["score_mean"] == float(best_row["score_mean"])
    model = load_model(trained / "best_model.zip")
    assert model.num_timesteps == best["num_timesteps"] == int(best_row["timesteps"])
    # the kept model is the very policy that was scored (not one gradient step later)
    assert main(["evaluate", str(trained / "best_model.zip"), "--n_eval_episodes", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["score_mean"] == pytest.approx(best["score_mean"], abs=1e-9)


def test_train_progress_and_rerun(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--n_timesteps", "400") == 0
    out = capsys.readouterr().out
    assert "epoch 1/2 | 200/400 steps" in out and "steps/s" in out and "ETA" in out and "score" in out
    assert f"tensorboard --logdir {run_dir / 'tb'}" in out
    before = {path: path.stat().st_mtime_ns for path in files_under(run_dir)}
    assert main(["train", "--run_dir", str(run_dir)]) == 0  # the stored config; already finished
    assert "already finished" in capsys.readouterr().out
    assert {path: path.stat().st_mtime_ns for path in files_under(run_dir)} == before
    assert main(["train", "--run_dir", str(run_dir), "--set", "gamma=0.5"]) == 2  # not the stored config
    assert "holds a different config (gamma: 0.5 != (unset), given != stored)" in capsys.readouterr().err
    assert {path: path.stat().st_mtime_ns for path in files_under(run_dir)} == before


def test_train_refuses_a_run_another_process_trains(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    lock = RunLock(run_dir)  # as the process training it holds it
    lock.acquire()
    try:
        assert _train(tmp_path, run_dir) == EXIT_BUSY
    finally:
        lock.release()
    assert f"is being trained by another process (pid {os.getpid()})" in capsys.readouterr().err
    assert not (run_dir / "scores.csv").exists() and latest_checkpoint(run_dir) is None
    assert _train(tmp_path, run_dir, "--quiet") == 0  # once the lock is free


def test_same_seed_same_curve(tmp_path):
    for name in ("a", "b"):
        assert _train(tmp_path, tmp_path / name, "--seed", "7", "--quiet") == 0
    curves = [[(r["score_mean"], r["score_min"], r["score_max"]) for r in score_rows(tmp_path / n)] for n in "ab"]
    assert curves[0] == curves[1]


def test_train_with_prior(tmp_path):
    prior = write_pendulum_prior(tmp_path)
    run_dir = tmp_path / "kreg"
    assert _train(tmp_path, run_dir, "--prior", str(prior), "--kreg_coef", "0.1", "--quiet") == 0
    model = load_model(run_dir / "final_model.zip")
    assert type(model).__name__ == "KRegDDPG" and model.kreg_coef == 0.1 and model.kreg is not None
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert config["prior_sha256"] == model.prior_info["sha256"]


def test_train_demonstrations_on_a_short_walker(tmp_path, capsys):
    """The paper's learning-from-demonstration arm: the heuristic walker fills the buffer before learning."""
    run_dir = tmp_path / "demo"
    code = main(
        [
            "train",
            "--algo",
            "ddpg",
            "--env",
            "sb3_kreg/BipedalWalkerHalfMass-v0",
            "--run_dir",
            str(run_dir),
            "--env_kwargs",
            "max_episode_steps=100",
            "--set",
            "n_timesteps=200",
            "epoch_steps=100",
            "policy_kwargs=dict(net_arch=[16])",
            "learning_starts=0",
            "buffer_size=1000",
            "batch_size=32",
            "demonstrations=300",
            "n_eval_episodes=1",
        ]
    )
    assert code == 0
    assert "replay buffer filled with 300 demonstration steps" in capsys.readouterr().out
    assert json.loads((run_dir / "done").read_text())["replay_buffer_size"] == 500


def test_dry_run_writes_nothing(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--dry_run", "--kreg_coef", "0") == 0
    out = capsys.readouterr().out
    assert "algo: kreg_ddpg" in out and "nothing written" in out
    assert not run_dir.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "kreg_cof=0.1"], "unknown key 'kreg_cof'; did you mean 'kreg_coef'?"),
        (["--set", "gamma=high"], "gamma: expected float, got str 'high'"),
        (["--prior", "missing/prior.zip", "--kreg_coef", "0.1"], "prior file 'missing/prior.zip' does not exist"),
        (["--kreg_coef", "0.1"], "needs a prior"),
        (["--set", "critic_loss=l1"], "critic_loss must be one of"),
        (["--mass_scale", "-1"], "mass_scale must be a finite number > 0"),
    ],
)
def test_bad_config_one_error_nothing_written(tmp_path, capsys, args, message):
    root = tmp_path / "runs"
    code = main(
        ["train", "--env", PENDULUM, "--hyperparams", str(write_tiny_hyperparams(tmp_path)), "--root", str(root), *args]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not root.exists()


def test_bad_hyperparams_files(tmp_path, capsys):
    root = tmp_path / "runs"
    bad_yaml = tmp_path / "bad.yml"
    bad_yaml.write_text(f"{PENDULUM}:\n  gamma: [0.9\n")
    unknown = write_tiny_hyperparams(tmp_path, tau_=0.1)
    cases = [
        (["--env", PENDULUM, "--hyperparams", str(bad_yaml)], "invalid YAML at line"),
        (["--env", PENDULUM, "--hyperparams", str(unknown)], "unknown key 'tau_'; did you mean 'tau'?"),
        (["--env", "sb3_kreg/PendulumMas-v0"], "unknown env id 'sb3_kreg/PendulumMas-v0'; did you mean"),
        (["--env", PENDULUM, "--hyperparams", str(tmp_path / "nope.yml")], "does not exist"),
        (["--env", "CartPole-v1"], "no entry for env id 'CartPole-v1'"),
    ]
    for args, message in cases:
        assert main(["train", "--root", str(root), *args]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (args, err)
    assert not root.exists()


def test_main_job_without_shipped_prior(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", tmp_path / "no-priors")
    monkeypatch.chdir(tmp_path)
    assert main(["train"]) == 2
    err = capsys.readouterr().err
    assert "the main job" in err and "'walker-original-mass' is not installed" in err
    assert list(tmp_path.iterdir()) == []


def test_main_job_runs_on_shipped_defaults(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", write_walker_priors(tmp_path / "priors"))
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--dry_run"]) == 0
    config = yaml.safe_load(capsys.readouterr().out)
    assert config["env"] == "sb3_kreg/BipedalWalkerHalfMass-v0" and config["algo"] == "kreg_ddpg"
    hp = config["hyperparams"]
    assert hp["kreg_coef"] == 0.1 and hp["prior"] == "walker-original-mass" and hp["n_timesteps"] == 120_000
    assert config["origin"]["experiment"] == "fig2" and config["origin"]["arm"] == "kreg-0.1"
    assert not (tmp_path / "runs").exists()
    # the same job on a budget of one short epoch (no learning: learning_starts is 10k)
    code = main(
        [
            "train",
            "--n_timesteps",
            "100",
            "--set",
            "epoch_steps=100",
            "n_eval_episodes=1",
            "eval_env_kwargs={mass_scale: 0.5, max_episode_steps: 50}",
        ]
    )
    assert code == 0
    run_dir = tmp_path / "runs" / "fig2-cpu" / "kreg-0.1" / "seed-0"
    assert (run_dir / "done").is_file() and len(score_rows(run_dir)) == 1


def test_non_finite_stops_and_keeps_the_checkpoint(tmp_path, capsys, monkeypatch):
    from sb3_kreg import KRegDDPG
    from sb3_kreg.common.errors import NonFiniteError

    original = KRegDDPG.train

    def diverging(self, gradient_steps, batch_size=100):
        if self.num_timesteps > 450:
            raise NonFiniteError("critic loss", float("nan"), self._n_updates, self.num_timesteps)
        return original(self, gradient_steps, batch_size)

    monkeypatch.setattr(KRegDDPG, "train", diverging)
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--quiet") == 3
    err = capsys.readouterr().err
    assert "NonFiniteError" in err and "critic loss is nan" in err and "epoch-000002" in err
    assert not (run_dir / "done").exists()
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None and checkpoint.epoch == 2
    load_model(checkpoint.model)
    monkeypatch.setattr(KRegDDPG, "train", original)
    assert main(["train", "--resume", "--run_dir", str(run_dir), "--quiet"]) == 0  # the fixed run resumes
    assert [row["epoch"] for row in score_rows(run_dir)] == ["1", "2", "3"]


def test_interrupted_run_resumes(tmp_path, capsys, monkeypatch):
    from sb3_kreg import KRegDDPG

    original = KRegDDPG.train

    def interrupted(self, gradient_steps, batch_size=100):
        if self.num_timesteps == 250:
            raise KeyboardInterrupt
        return original(self, gradient_steps, batch_size)

    monkeypatch.setattr(KRegDDPG, "train", interrupted)
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--quiet") == 130
    assert "Resume with: sb3-kreg train --run_dir" in capsys.readouterr().err
    monkeypatch.setattr(KRegDDPG, "train", original)
    resumed_from = latest_checkpoint(run_dir)
    assert resumed_from is not None and resumed_from.train_time_s is not None and resumed_from.train_time_s > 0
    assert main(["train", "--run_dir", str(run_dir)]) == 0
    assert "resuming after epoch 1 (step 200, replay buffer 200 transitions)" in capsys.readouterr().out
    assert [row["timesteps"] for row in score_rows(run_dir)] == ["200", "400", "600"]
    # wall_time_s: the resuming process only; train_time_s: both processes (up to the checkpoint resumed)
    done = json.loads((run_dir / "done").read_text())
    assert done["train_time_s"] == pytest.approx(done["wall_time_s"] + resumed_from.train_time_s, abs=0.15)


def test_sigkill_mid_run_resumes_without_duplicate_or_missing_epochs(tmp_path):
    run_dir = tmp_path / "run"
    hyperparams = write_tiny_hyperparams(tmp_path, n_timesteps=3000)
    argv = ["train", "--env", PENDULUM, "--hyperparams", str(hyperparams), "--run_dir", str(run_dir)]

    def ready() -> bool:
        checkpoint = latest_checkpoint(run_dir)
        return checkpoint is not None and checkpoint.epoch >= 3

    sigkill_when([sys.executable, "-m", "sb3_kreg", *argv], tmp_path / "log.txt", ready)
    assert not (run_dir / "done").exists()
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None
    rows = score_rows(run_dir)
    if len(rows) == checkpoint.epoch:  # simulate a kill between an epoch's row and its checkpoint
        extra = rows[-1] | {"epoch": str(checkpoint.epoch + 1), "timesteps": "999999"}
        with open(run_dir / "scores.csv", "a") as file:
            file.write(",".join(extra.values()) + "\n")
    result = subprocess.run(
        [sys.executable, "-m", "sb3_kreg", "train", "--run_dir", str(run_dir)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"resuming after epoch {checkpoint.epoch}" in result.stdout
    assert f"replay buffer {checkpoint.num_timesteps} transitions" in result.stdout
    rows = score_rows(run_dir)
    assert [int(row["epoch"]) for row in rows] == list(range(1, 16))
    assert [int(row["timesteps"]) for row in rows] == list(range(200, 3001, 200))
    done = json.loads((run_dir / "done").read_text())
    assert done["num_timesteps"] == 3000 and done["replay_buffer_size"] == 3000  # the buffer was restored


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--quiet", "--n_timesteps", "200") == 0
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


def test_evaluate_robustness_plot_report(trained, tmp_path, capsys):
    assert main(["evaluate", str(trained / "final_model.zip"), "--n_eval_episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert 0 <= result["score_mean"] <= 1 and result["env_kwargs"] == {"mass_scale": 0.5}
    assert main(["evaluate", str(trained / "final_model.zip"), "--n_eval_episodes", "1", "--mass_scale", "1"]) == 0
    assert "score" in capsys.readouterr().out

    out = tmp_path / "fig4"
    model = str(trained / "final_model.zip")
    code = main(
        [
            "robustness",
            model,
            "--mass_scales",
            "0.5",
            "1.0",
            "--n_eval_episodes",
            "1",
            "--output",
            str(out),
            "--labels",
            "tiny",
        ]
    )
    assert code == 0
    rows = (out / "robustness.csv").read_text().splitlines()
    assert rows[0] == "label,model,mass_scale,score_mean,score_min,score_max" and len(rows) == 3
    assert (out / "robustness.png").stat().st_size > 0

    assert main(["plot", str(trained), "--output", str(tmp_path / "figures")]) == 0
    assert (tmp_path / "figures" / "scores.png").stat().st_size > 0
    assert main(["report", str(trained), "--output", str(tmp_path / "report.md")]) == 0
    assert "| arm | runs (done) |" in (tmp_path / "report.md").read_text()
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "nope.zip")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_python_dash_m_help():
    result = subprocess.run([sys.executable, "-m", "sb3_kreg", "--help"], capture_output=True, text=True)
    assert result.returncode == 0
    for command in ("train", "evaluate", "robustness", "sweep", "plot", "report"):
        assert command in result.stdout


def test_export_prior_writes_weights_and_provenance(trained, tmp_path, capsys, monkeypatch):
    from sb3_kreg import KRegDDPG, load_prior

    out = tmp_path / "priors"
    args = ["export-prior", str(trained / "best_model.zip"), "--name", "tiny-prior", "--output", str(out)]
    assert main([*args, "--n_eval_episodes", "2", "--mass_scales", "0.5", "1.0", "--train_command", "sb3-kreg x"]) == 0
    assert "mass_scale 0.5: score" in capsys.readouterr().out
    record = json.loads((out / "tiny-prior.json").read_text())
    prior = load_prior(out / "tiny-prior.pth")
    best = load_model(trained / "best_model.zip")
    assert prior.sha256 == record["sha256"] == load_prior(best).sha256
    assert record["selection"]["epoch"] == json.loads((trained / "best.json").read_text())["epoch"]
    assert record["train_command"] == "sb3-kreg x" and record["run_config"]["env"] == PENDULUM
    assert set(record["scores_by_mass_scale"]) == {"0.5", "1.0"} and record["net_arch"] == [16]
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", out)
    model = KRegDDPG("MlpPolicy", PENDULUM, prior="tiny-prior", policy_kwargs={"net_arch": [16]})
    assert model.prior_info["sha256"] == record["sha256"]
    assert main([*args[:2], "--name", "../bad", "--output", str(out)]) == 2
    # A model picked some other way records that rule instead of the run's best epoch.
    picked = ["export-prior", str(trained / "best_model.zip"), "--name", "tiny-picked", "--output", str(out)]
    assert main([*picked, "--n_eval_episodes", "1", "--selection", "best of 3 over 30 episodes"]) == 0
    assert json.loads((out / "tiny-picked.json").read_text())["selection"] == {"rule": "best of 3 over 30 episodes"}


def test_best_candidate_after_the_checkpoint_is_dropped_on_resume(tmp_path):
    from sb3_kreg.runner import BEST, BEST_MODEL, BEST_PENDING, BEST_PENDING_MODEL, promote_best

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


def _fake_sweep(root, arms, paper=None, learning_starts=None):
    """A sweep folder with hand-written score curves: ``arms`` maps arm -> list of per-run mean curves;
    ``paper`` maps arm -> the paper's numbers recorded for it; ``learning_starts``: steps before learning
    starts, recorded in each run's ``config.yml`` (epochs of 10 steps; none: no ``config.yml``)."""
    root.mkdir()
    record = {
        "experiment": "fake",
        "threshold": 0.9,
        "reference": "reference",
        "epoch_steps": 10,
        "arms": {a: {"label": a, **({"paper": paper[a]} if paper and a in paper else {})} for a in arms},
    }
    (root / "sweep.yml").write_text(yaml.safe_dump(record))
    for arm, runs in arms.items():
        for seed, curve in enumerate(runs):
            run = root / arm / f"seed-{seed}"
            run.mkdir(parents=True)
            rows = [f"{i + 1},{(i + 1) * 10},{v},{max(v - 0.1, 0)},{min(v + 0.1, 1)}" for i, v in enumerate(curve)]
            (run / "scores.csv").write_text("epoch,timesteps,score_mean,score_min,score_max\n" + "\n".join(rows) + "\n")
            (run / "done").write_text("")
            if learning_starts is not None:
                hyperparams = {"learning_starts": learning_starts, "epoch_steps": 10}
                (run / "config.yml").write_text(yaml.safe_dump({"hyperparams": hyperparams}))


def test_report_differences_and_threshold(tmp_path, capsys):
    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1], [0.1, 0.2, 0.1, 0.2]]
    rising = [[0.3, 0.6, 0.7, 0.7], [0.4, 0.6, 0.8, 0.7], [0.3, 0.7, 0.7, 0.8]]
    _fake_sweep(root, {"reference": flat, "kreg": rising, "same": flat})
    assert main(["report", str(root), "--threshold", "0.5"]) == 0
    text = (root / "report.md").read_text()
    table, primary = text.split("## Per run")[0].split("## Primary endpoint")
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if "|" in line}
    kreg = [cell.strip() for cell in rows["kreg"].split("|")[1:-1]]
    assert kreg[3] == "2" and kreg[4] == "3/3"  # time to the 0.5 threshold, from --threshold
    # initial: first epoch only, 0.3, 0.4, 0.3; t interval 0.3333 ± t_(0.975, 2) × 0.0577 / √3 = ± 4.303 × 0.0333
    assert kreg[5] == "0.333 [0.190, 0.477]" and kreg[6].startswith("+0.200 [+0.069, +0.331] p 0.1")

    def interval_and_p(cell):
        interval, p_values = cell.split("[")[1].split("] p ")
        low, high = (float(x) for x in interval.split(","))
        p_value, holm = p_values.split(", Holm ")
        return low, high, float(p_value), float(holm)

    # The family: 2 arms × 4 metrics = 8 tests; kreg's 4 at p 0.1, same's 4 at p 1: Holm 8 × 0.1 = 0.8.
    assert "family of 8 Δ tests" in table
    for column in (6, 8, 10, 12):  # initial, mean score, asymptotic and min.: better than the reference at 95 %
        low, high, p_value, holm = interval_and_p(kreg[column])
        # every kreg run above every reference run: 2 of the 20 splits of 3 + 3 runs are as extreme
        assert 0 < low < high and p_value == 0.1 and holm == 0.8
    same = [cell.strip() for cell in rows["same"].split("|")[1:-1]]
    assert same[3] == "never" and all(same[column].startswith("+0.000 [") for column in (6, 8, 10))
    low, high, p_value, holm = interval_and_p(same[8])
    assert low <= 0 <= high and p_value == 1.0 and holm == 1.0
    # The primary endpoint, the asymptotic Δ (0.7, 0.7, 0.8 against 0.1, 0.1, 0.2): its own family of 2 tests,
    # Welch's interval 0.6 ± t_(0.975, 4) × 0.0471 and p (t = 12.7), and the runs per arm this Δ needs, from the spread:
    # 7.849 × (0.0577² + 0.0577²) / 0.6² + 0.960 = 1.10: the least, 2.
    assert "Family: the 2 primary tests below" in primary
    assert "| kreg | 3 / 3 | +0.600 | [+0.469, +0.731] | 0.0002 | 0.10 | 0.20 | 2 |" in primary
    assert "| same | 3 / 3 | +0.000 | [-0.131, +0.131] | 1.00 | 1.00 | 1.00 | — |" in primary
    reference = [cell.strip() for cell in rows["reference"].split("|")[1:-1]]
    assert reference[6] == reference[8] == reference[10] == reference[12] == ""  # no difference to itself
    per_run = (root / "report.md").read_text().split("## Per run")[1]
    assert "| kreg | seed-1 | 4 | 2 | 0.400 | 0.625 | 0.700 | 0.600 | 3 (0.800) |" in per_run  # rising[1]
    assert main(["report", str(root)]) == 0 and "| kreg | 3 (3) | 4 | never |" in capsys.readouterr().out
    assert main(["report", str(root), "--threshold", "2"]) == 2
    assert "--threshold: expected a score in [0, 1], got 2.0" in capsys.readouterr().err
    (root / "kreg" / "seed-2" / "done").unlink()  # a run still training
    assert main(["report", str(root)]) == 0 and "| kreg | 3 (2) | 4 |" in capsys.readouterr().out
    assert main(["report", str(root), "--finished"]) == 0 and "| kreg | 2 (2) | 4 |" in capsys.readouterr().out
    # One run per arm: values without intervals; the arm cut to the epochs the reference has.
    single = tmp_path / "single"
    _fake_sweep(single, {"reference": [[0.1, 0.1, 0.1, 0.1]], "kreg": [[0.5, 0.5, 0.5, 0.5, 0.9, 0.9]]})
    assert main(["report", str(single)]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| kreg |"))
    cells = [cell.strip() for cell in row.split("|")[1:-1]]
    assert cells[7] == "0.633" and cells[8] == "+0.400" and "[" not in row and " p " not in row  # 4 common epochs


def test_compare_arms_directly(tmp_path):
    from sb3_kreg.plotting import compare_arms_markdown, load_results

    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1], [0.1, 0.2, 0.1, 0.2]]
    rising = [[0.3, 0.6, 0.7, 0.7], [0.4, 0.6, 0.8, 0.7], [0.3, 0.7, 0.7, 0.8]]
    _fake_sweep(root, {"reference": flat, "kreg": rising, "same": flat})
    text = compare_arms_markdown(load_results(root), "kreg", "same")
    assert text.startswith("# fake: kreg against same\n") and "3 runs against 3, 4 epochs" in text
    # asymptotic 0.7, 0.7, 0.8 against 0.1, 0.1, 0.2: 0.6 ± t_(0.975, 4) × 0.0471; permutation p 2/20 on
    # each of the 4 metrics, Holm 4 × 0.1
    assert "| asymptotic | +0.600 | [+0.469, +0.731] | 0.0002 (" in text
    assert text.count("| 0.10 (0.40) |") == 4
    assert "| initial (epochs 1) | +0.200 | [+0.069, +0.331] |" in text
    reverse = compare_arms_markdown(load_results(root), "same", "kreg")
    assert "| asymptotic | -0.600 | [-0.731, -0.469] |" in reverse
    with pytest.raises(ValueError, match="'nope' is not an arm of"):
        compare_arms_markdown(load_results(root), "kreg", "nope")


def _script(name):
    """A module of ``scripts/`` loaded from its file."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parent.parent / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compare_and_interval_width_scripts(tmp_path, capsys):
    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1], [0.1, 0.2, 0.1, 0.2]]
    rising = [[0.3, 0.6, 0.7, 0.7], [0.4, 0.6, 0.8, 0.7], [0.3, 0.7, 0.7, 0.8]]
    _fake_sweep(root, {"reference": flat, "kreg": rising, "same": flat})
    out = tmp_path / "compare.md"
    assert _script("compare_arms").main([str(root), "kreg", "reference", "--output", str(out)]) == 0
    assert "| asymptotic | +0.600 | [+0.469, +0.731] |" in out.read_text() == capsys.readouterr().out
    text = _script("interval_widths").interval_widths([root])
    rows = [line for line in text.splitlines() if line.startswith(f"| {root.name} |")]
    assert len(rows) == 8  # 2 arms × 4 metrics
    # with 3 runs per arm Welch's interval is wider than the percentile bootstrap's on every cell
    assert all(float(row.split(" | ")[5]) > 1 for row in rows)
    assert "8 Δ cells" in text


def test_report_initial_leaves_out_the_epochs_before_learning_starts(tmp_path):
    from sb3_kreg.plotting import load_results

    start, tail = [0.1, 0.1], [0.5] * 6  # the untrained policy's 2 epochs, the same in every arm
    arms = {
        "reference": [[*start, 0.2, 0.3, *tail], [*start, 0.3, 0.2, *tail]],
        "kreg": [[*start, 0.6, 0.7, *tail], [*start, 0.7, 0.6, *tail]],
    }
    root = tmp_path / "sweep"
    _fake_sweep(root, arms, learning_starts=20)  # 20 steps: 2 epochs of 10 score the untrained policy
    assert load_results(root).initial_skip == 2
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "epochs 3–4 of 10; the first 2 score the untrained policy" in text  # a quarter of the 8 after them
    assert "| kreg | seed-0 | 10 | never | 0.650 |" in text and "| reference | seed-1 | 10 | never | 0.250 |" in text
    row = next(line for line in text.splitlines() if line.startswith("| kreg | 2 (2) |"))
    assert "| 0.650 [0.650, 0.650] | +0.400 [+0.400, +0.400] p 0.33" in row
    # Counting them, the first quarter would be epochs 1-3: (0.1 + 0.1 + 0.6) / 3 = 0.267.
    unskipped = tmp_path / "unskipped"
    _fake_sweep(unskipped, arms, learning_starts=5)  # learning starts within the first epoch: none left out
    assert load_results(unskipped).initial_skip == 0
    assert main(["report", str(unskipped)]) == 0
    text = (unskipped / "report.md").read_text()
    assert "| kreg | seed-0 | 10 | never | 0.267 |" in text and "epochs 3–4" not in text


def test_report_puts_the_papers_numbers_beside_ours(tmp_path):
    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1]]
    rising = [[0.3, 0.9, 0.9, 0.9], [0.4, 0.9, 1.0, 0.7]]
    paper = {
        "reference": {"figure": "Fig. 2a", "threshold": 0.9, "time_to_threshold": "never"},
        "kreg": {
            "figure": "Fig. 2c",
            "threshold": 0.9,
            "time_to_threshold": 148,
            "asymptotic_delta": 0.13,
            "min_asymptotic_delta": 0.29,
            "claim": "the best λ",
        },
        "still": {"figure": "Fig. 2e", "asymptotic_delta": 0.01, "claim": "like the reference | a pipe"},
    }
    _fake_sweep(root, {"reference": flat, "kreg": rising, "other": flat, "still": flat}, paper)
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    section = text.split("## Beside the paper")[1].split("## Per run")[0]
    assert "ours are the epochs of 10 steps above" in section
    assert "| like the reference \\| a pipe |" in section  # a | in a claim does not end the cell
    section, needed = section.split("Runs per arm")

    def table(text):
        lines = [line.split(" | ") for line in text.splitlines() if line.startswith("| ")]
        return {cells[0][2:]: [cell.strip(" |") for cell in cells[1:]] for cells in lines}

    rows = table(section)
    assert rows["reference"] == ["Fig. 2a", "never / never", "— / 0.100 [0.100, 0.100]", "", "", ""]
    figure, ttt, asym, d_asym, d_min, claim = rows["kreg"]
    assert (figure, ttt, claim) == ("Fig. 2c", "148 / 2", "the best λ")  # same threshold: no "(at …)"
    assert asym == "— / 0.800 [-0.471, 2.071]"  # the paper states no absolute asymptotic for it; 0.8 ± 12.706 × 0.1
    # p 0.33: with 2 + 2 runs the observed split and its mirror are 2 of 6; Holm over 3 arms × 4 metrics: 1.
    # Welch: the reference has no spread, so df = 1 and 0.7 ± 12.706 × 0.1.
    cell = "{} / +0.700 [-0.571, +1.971] p 0.33, Holm 1.00"
    assert (d_asym, d_min) == (cell.format("+0.13"), cell.format("+0.29"))
    assert rows["other"][:3] == ["not in the paper", "— / never", "— / 0.100 [0.100, 0.100]"]
    # The runs per arm each of the paper's Δ would need, from the spread of ours:
    # 7.849 × (0.1414² + 0²) / 0.13² + 0.960 = 10.25 and 7.849 × 0.02 / 0.29² + 0.960 = 2.83.
    needed_rows = [line for line in needed.splitlines() if line.startswith("| kreg |") or line.startswith("| still")]
    assert needed_rows == [
        "| kreg | asymptotic | +0.13 | 0.141 / 0.000 | 11 |",
        "| kreg | min. asymptotic | +0.29 | 0.141 / 0.000 | 3 |",
        "| still | asymptotic | +0.01 | 0.000 / 0.000 | — (no spread yet) |",
    ]
    # Another threshold than the paper's: both times say which threshold they are at.
    assert main(["report", str(root), "--threshold", "0.5"]) == 0
    section = (root / "report.md").read_text().split("## Beside the paper")[1]
    assert "| kreg | Fig. 2c | 148 (at 0.9) / 2 (at 0.5) |" in section
    # An arm without runs yet, and a reference without runs yet.
    empty = tmp_path / "empty"
    _fake_sweep(empty, {"reference": flat, "kreg": []}, paper)
    assert main(["report", str(empty)]) == 0
    assert "| kreg | Fig. 2c | 148 / no runs | — / no runs | +0.13 / no runs |" in (empty / "report.md").read_text()
    no_reference = tmp_path / "no-reference"
    _fake_sweep(no_reference, {"reference": [], "kreg": rising}, paper)
    assert main(["report", str(no_reference)]) == 0
    rows = table((no_reference / "report.md").read_text().split("## Beside the paper")[1].split("## Per run")[0])
    assert rows["reference"][:4] == ["Fig. 2a", "never / no runs", "— / no runs", ""]
    assert rows["kreg"][3:5] == ["+0.13 / no reference runs", "+0.29 / no reference runs"]
    # Without the paper's numbers there is no such section.
    bare = tmp_path / "bare"
    _fake_sweep(bare, {"reference": flat, "kreg": rising})
    assert main(["report", str(bare)]) == 0 and "Beside the paper" not in (bare / "report.md").read_text()


def _sweep_of_copies(root: Path, trained: Path, arm: str, label: str, seeds: int) -> list[str]:
    """A sweep folder whose ``arm`` holds copies of the trained run as ``seed-0 … seed-<seeds-1>``."""
    (root / "sweep.yml").parent.mkdir(parents=True, exist_ok=True)
    (root / "sweep.yml").write_text(yaml.safe_dump({"arms": {arm: {"label": label}}}))
    models = []
    for seed in range(seeds):
        run = root / arm / f"seed-{seed}"
        run.mkdir(parents=True)
        for name in ("config.yml", "final_model.zip"):
            (run / name).write_bytes((trained / name).read_bytes())
        models.append(str(run / "final_model.zip"))
    return models


def test_robustness_jobs_give_the_same_rows_and_a_table(trained, tmp_path, capsys, monkeypatch):
    """``--jobs 2`` scores the models in two processes: the same rows in the same order as in one process,
    which evaluates with one torch thread and restores the caller's count. Runs are labelled as the sweep
    labels them, so the runs of an arm are averaged."""
    import sb3_kreg.evaluation as evaluation

    models = _sweep_of_copies(tmp_path / "sweep", trained, "kreg-0.1", "λ = 0.1", 2)
    args = ["robustness", *models, "--mass_scales", "0.5", "1.0", "--n_eval_episodes", "1"]
    seen_threads = []
    curve = evaluation.robustness_curve

    def counting_curve(*curve_args, **kwargs):
        seen_threads.append(th.get_num_threads())
        return curve(*curve_args, **kwargs)

    monkeypatch.setattr(evaluation, "robustness_curve", counting_curve)
    threads = th.get_num_threads()
    th.set_num_threads(2)
    try:
        assert main([*args, "--output", str(tmp_path / "one")]) == 0
        assert th.get_num_threads() == 2 and seen_threads == [1, 1]
    finally:
        th.set_num_threads(threads)
    assert main([*args, "--output", str(tmp_path / "two"), "--jobs", "2"]) == 0
    one = (tmp_path / "one" / "robustness.csv").read_text()
    assert (tmp_path / "two" / "robustness.csv").read_text() == one
    assert [line.split(",")[0] for line in one.splitlines()[1:]] == ["λ = 0.1 (seed-0)"] * 2 + ["λ = 0.1 (seed-1)"] * 2
    table = (tmp_path / "two" / "robustness.md").read_text()
    assert table.startswith("## Robustness") and "| mass scale | λ = 0.1 (2) |" in table and "| 1 |" in table

    capsys.readouterr()
    assert main([*args, "--output", str(tmp_path / "none"), "--jobs", "0"]) == 2
    assert "--jobs: expected an integer >= 1, got 0" in capsys.readouterr().err
    assert main(["robustness", models[0], models[0], "--output", str(tmp_path / "none")]) == 2
    assert "every model needs its own label; repeated: 'λ = 0.1 (seed-0)'" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_robustness_worker_failure_names_the_model_and_writes_nothing(trained, tmp_path, capsys):
    models = _sweep_of_copies(tmp_path / "sweep", trained, "reference", "reference", 2)
    Path(models[1]).write_bytes(b"not a zip")
    args = ["robustness", *models, "--mass_scales", "0.5", "--n_eval_episodes", "1", "--jobs", "2"]
    assert main([*args, "--output", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert "robustness of 'reference (seed-1)'" in error and "could not be loaded as a KRegDDPG model" in error
    assert not (tmp_path / "out").exists()


def test_robustness_table_compares_arms_over_mass_scales(tmp_path):
    """Each policy's mean over the mass scales, averaged per arm with a CI, and Δ to the reference."""
    rows = ["label,model,mass_scale,score_mean,score_min,score_max"]
    for label, (low_mass, high_mass) in {
        "λ = 0.1 (seed-0)": (0.8, 0.4),
        "λ = 0.1 (seed-1)": (0.6, 0.2),
        "reference (seed-0)": (0.7, 0.1),
        "reference (seed-1)": (0.3, 0.1),
    }.items():
        rows += [f"{label},m.zip,0.5,{low_mass},0,1", f"{label},m.zip,1.5,{high_mass},0,1"]
    path = tmp_path / "robustness.csv"
    path.write_text("\n".join(rows) + "\n")
    lines = robustness_markdown(path)
    assert lines[0] == "## Robustness (score by mass scale: mean [min, max])"
    # p: 4 of the 6 splits of the 4 policies' means (0.6, 0.4 | 0.4, 0.2) differ by 0.2 or more
    # t intervals of 2 policies: 0.5 ± t_(0.975, 1) × 0.1; Welch: 0.2 ± t_(0.975, 2) × 0.1414 = ± 4.303 × 0.1414
    assert "| λ = 0.1 | 2 | 0.500 [-0.771, 1.771] | +0.200 [-0.408, +0.808] p 0.67 |" in lines
    assert "| reference | 2 | 0.300 [-0.971, 1.571] |  |" in lines
    # A folder of that CSV alone (as results/fig4-cpu): report and plot regenerate its table and figure.
    assert main(["report", str(tmp_path)]) == 0
    assert "| λ = 0.1 | 2 | 0.500 [-0.771, 1.771] |" in (tmp_path / "report.md").read_text()
    assert main(["plot", str(tmp_path)]) == 0
    assert [figure.name for figure in (tmp_path / "figures").iterdir()] == ["robustness.png"]


def test_robustness_of_several_runs_is_grouped_by_arm(tmp_path, capsys):
    """``select: all`` writes one series per run; report and plot average them per arm (lowest-highest)."""
    root = tmp_path / "sweep"
    _fake_sweep(root, {"reference": [[0.1, 0.1]], "kreg": [[0.5, 0.5]]})
    rows = ["label,model,mass_scale,score_mean,score_min,score_max"]
    for seed, (low_mass, high_mass) in enumerate([(0.8, 0.4), (0.6, 0.2)]):
        label = f"λ = 0.1 (seed-{seed})"
        rows += [f"{label},m.zip,0.5,{low_mass},0.1,0.9", f"{label},m.zip,1.5,{high_mass},0,1"]
    rows += ["reference (seed-3),m.zip,0.5,0.7,0.5,0.9", "reference (seed-3),m.zip,1.5,0.1,0.0,0.2"]
    (root / "robustness.csv").write_text("\n".join(rows) + "\n")
    assert main(["report", str(root)]) == 0
    table = capsys.readouterr().out.split("## Robustness")[1]
    assert "| mass scale | λ = 0.1 (2) | reference (seed-3) |" in table
    assert "| 0.5 | 0.70 [0.60, 0.80] | 0.70 [0.50, 0.90] |" in table  # mean of 2 policies; 1 policy's episodes
    assert "| 1.5 | 0.30 [0.20, 0.40] | 0.10 [0.00, 0.20] |" in table
    assert main(["plot", str(root)]) == 0 and (root / "figures" / "robustness.png").stat().st_size > 0


def test_training_log_from_the_runs_events(trained, tmp_path):
    """training.csv: per epoch, the mean of the run's TensorBoard points within it (the value estimate
    negated from the actor loss), one row per scores.csv row."""
    points = read_scalars(trained, ("train/actor_loss", "train/critic_loss", "train/prior_distance"))
    assert points["train/actor_loss"] and points["train/critic_loss"]
    out = write_training_csv(trained, tmp_path / "training.csv", epoch_steps=200)
    with open(out, newline="") as file:
        rows = list(csv.DictReader(file))
    assert [int(row["epoch"]) for row in rows] == [1, 2, 3] and rows[-1]["timesteps"] == "600"
    for row in rows:
        epoch = int(row["epoch"])
        window = [v for step, v in points["train/actor_loss"].items() if (epoch - 1) * 200 < step <= epoch * 200]
        if window:
            assert float(row["q_estimate"]) == pytest.approx(-np.mean(window), rel=1e-5)
        else:
            assert row["q_estimate"] == ""
    assert any(row["q_estimate"] for row in rows) and all(row["prior_distance"] == "" for row in rows)  # no prior
    (tmp_path / "scores.csv").write_text((trained / "scores.csv").read_text())  # a run without its events
    with pytest.raises(FileNotFoundError, match="holds no TensorBoard event file"):
        write_training_csv(tmp_path, tmp_path / "x.csv", epoch_steps=200)
    assert not (tmp_path / "x.csv").exists()


def test_report_and_plot_value_estimates(tmp_path, capsys):
    root = tmp_path / "sweep"
    curves = {"reference": [[0.1, 0.1, 0.1, 0.1]] * 3, "kreg": [[0.3, 0.9, 0.9, 0.9], [0.3, 0.9, 0.2, 0.1]]}
    _fake_sweep(root, curves)
    for arm, seed, values in (
        ("reference", 0, ",,20,30"),
        ("reference", 1, ",,20"),  # collected before its last epoch: too short for these 4 epochs
        ("kreg", 0, ",5,30,12"),
        ("kreg", 1, ",50,400,900"),
    ):
        rows = [f"{i + 1},{(i + 1) * 10},{v},," for i, v in enumerate(values.split(","))]
        (root / arm / f"seed-{seed}" / "training.csv").write_text("\n".join([",".join(TRAINING_COLUMNS), *rows]) + "\n")
    assert main(["plot", str(root)]) == 0 and (root / "figures" / "value_estimates.png").stat().st_size > 0
    assert main(["report", str(root)]) == 0
    per_run = (root / "report.md").read_text().split("## Per run")[1]
    assert per_run.count("value estimate (max)") == 1
    assert "| reference | seed-0 | 4 | never | 0.100 | 0.100 | 0.100 | 0.000 | 1 (0.100) | 30 (30) |" in per_run
    assert "| reference | seed-1 | 4 | never | 0.100 | 0.100 | 0.100 | 0.000 | 1 (0.100) | — |" in per_run
    assert "| reference | seed-2 | 4 | never | 0.100 | 0.100 | 0.100 | 0.000 | 1 (0.100) | — |" in per_run  # no file
    assert "| kreg | seed-0 | 4 | 2 | 0.300 | 0.750 | 0.900 | 0.800 | 2 (0.900) | 12 (30) |" in per_run
    assert "| kreg | seed-1 | 4 | 2 | 0.300 | 0.375 | 0.100 | 0.000 | 2 (0.900) | 900 (900) |" in per_run
    # Without training.csv: no column, no figure.
    bare = tmp_path / "bare"
    _fake_sweep(bare, {"reference": [[0.1, 0.1]]})
    assert main(["plot", str(bare)]) == 0 and not (bare / "figures" / "value_estimates.png").exists()
    assert main(["report", str(bare)]) == 0 and "value estimate" not in (bare / "report.md").read_text()


def test_training_log_drops_the_points_a_resumed_run_replaced(tmp_path):
    """A run resumed from its epoch-1 checkpoint: the first process had logged past it (steps 140, 170);
    those points belong to a trajectory the run did not keep, so epoch 2 holds only the second process's.
    A point at an epoch's last step (100) belongs to that epoch."""
    from torch.utils.tensorboard import SummaryWriter

    folder = tmp_path / "tb" / "kreg_ddpg_1"
    for walltime, points in ((1000.0, {40: 1.0, 100: 3.0, 140: 5.0, 170: 5.0}), (2000.0, {130: 2.0, 200: 4.0})):
        writer = SummaryWriter(str(folder), filename_suffix=f".{int(walltime)}")
        for step, value in points.items():
            writer.add_scalar("train/actor_loss", value, step, walltime=walltime + step)
        writer.close()
    assert len(list(folder.glob("events.out.tfevents.*"))) == 2
    rows = training_log_rows(tmp_path, n_epochs=3, epoch_steps=100)
    assert [row["q_estimate"] for row in rows] == ["-2", "-3", ""]  # means of (1, 3), then (2, 4); none in 3
    assert read_scalars(tmp_path, ("train/actor_loss",))["train/actor_loss"] == {
        40: 1.0,
        100: 3.0,
        130: 2.0,
        140: 5.0,
        170: 5.0,
        200: 4.0,
    }  # without epoch_steps every point is kept
