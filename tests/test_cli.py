"""The sb3-kreg command: train's messages, exit statuses and dry run, bad configs and hyperparameter files,
the main job's default, and evaluate, robustness, plot and report end to end on a tiny run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from _tiny import PENDULUM, files_under, score_rows, train_tiny, write_tiny_hyperparams, write_walker_priors

import sb3_kreg.common.prior as prior_module
from sb3_kreg.cli import main
from sb3_kreg.runs.checkpoints import latest_checkpoint
from sb3_kreg.runs.exit_codes import EXIT_BUSY
from sb3_kreg.runs.run_lock import RunLock


def test_train_progress_and_rerun(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert train_tiny(tmp_path, run_dir, "--n_timesteps", "400") == 0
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
        assert train_tiny(tmp_path, run_dir) == EXIT_BUSY
    finally:
        lock.release()
    assert f"is being trained by another process (pid {os.getpid()})" in capsys.readouterr().err
    assert not (run_dir / "scores.csv").exists() and latest_checkpoint(run_dir) is None
    assert train_tiny(tmp_path, run_dir, "--quiet") == 0  # once the lock is free


def test_dry_run_writes_nothing(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert train_tiny(tmp_path, run_dir, "--dry_run", "--kreg_coef", "0") == 0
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
        (
            ["--env", PENDULUM, "--hyperparams", str(tmp_path)],
            f"hyperparameter file {str(tmp_path)!r} is not a regular",
        ),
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


def test_exit_statuses():
    from sb3_kreg.runs import exit_codes
    from sb3_kreg.runs.runner import RunResult

    codes = exit_codes
    statuses = (
        codes.EXIT_FAILED,
        codes.EXIT_CONFIG,
        codes.EXIT_NON_FINITE,
        codes.EXIT_IO,
        codes.EXIT_BUSY,
        codes.EXIT_INTERRUPTED,
    )
    assert statuses == (1, 2, 3, 74, 75, 130)
    codes = {status: RunResult(status, Path("run"), 0, 0).exit_code for status in ("finished", "interrupted")}
    assert codes == {"finished": 0, "interrupted": 130}
    with pytest.raises(ValueError, match="status: expected one of .* got 'exploded'"):
        exit_codes.result_exit_code("exploded")


def test_a_reader_that_goes_away_ends_the_command_quietly():
    # As `sb3-kreg sweep fig2 --list | head -1`: the reader's end is closed before the command writes.
    process = subprocess.Popen(
        [sys.executable, "-m", "sb3_kreg", "sweep", "fig2", "--list", "--root", "/nonexistent/fig2-cpu"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert process.stdout is not None and process.stderr is not None
    process.stdout.close()
    assert process.wait(timeout=300) == 141
    assert process.stderr.read().decode() == ""
