"""One run end to end on tiny budgets (sb3_kreg.runs.runner): the run folder it writes, the best model, seeds,
priors and demonstrations, and stopping (NaN, Ctrl-C, SIGKILL) and resuming without a missing or repeated epoch."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml
from _tiny import (
    PENDULUM,
    all_score_rows,
    ctrl_c_at,
    score_rows,
    sigkill_when,
    train_tiny,
    write_pendulum_prior,
    write_tiny_hyperparams,
)

from sb3_kreg.cli import main
from sb3_kreg.evaluation import training_machine
from sb3_kreg.runs import runner
from sb3_kreg.runs.checkpoints import latest_checkpoint
from sb3_kreg.runs.models import load_model
from sb3_kreg.runs.run_folder import read_machines, read_resumed_after


def test_train_writes_the_run_folder(trained):
    for name in ("config.yml", "scores.csv", "final_model.zip", "done"):
        assert (trained / name).is_file(), name
    assert list((trained / "tb").glob("kreg_ddpg_1/events.out.tfevents.*"))
    checkpoint = latest_checkpoint(trained)
    assert checkpoint is not None and checkpoint.epoch == 3 and checkpoint.num_timesteps == 600
    assert not checkpoint.replay_buffer.exists()  # dropped once the run is done
    # Epoch 0 is the initial policy, scored before the first step.
    assert [row["epoch"] for row in all_score_rows(trained)] == ["0", "1", "2", "3"]
    assert [row["timesteps"] for row in all_score_rows(trained)] == ["0", "200", "400", "600"]
    config = yaml.safe_load((trained / "config.yml").read_text())
    assert config["hyperparams"]["env_kwargs"] == {"mass_scale": 0.5}
    assert config["hyperparams"]["policy_kwargs"] == {"net_arch": [16]}
    done = json.loads((trained / "done").read_text())
    assert done["epochs"] == 3 and done["num_timesteps"] == 600 and done["replay_buffer_size"] == 600
    assert 0 < done["train_time_s"] <= done["wall_time_s"] + 0.1  # one process: its own time
    assert done["resumed_after"] == [] and read_resumed_after(trained) == ()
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


def test_same_seed_same_curve(tmp_path):
    for name in ("a", "b"):
        assert train_tiny(tmp_path, tmp_path / name, "--seed", "7", "--quiet") == 0
    curves = [[(r["score_mean"], r["score_min"], r["score_max"]) for r in score_rows(tmp_path / n)] for n in "ab"]
    assert curves[0] == curves[1]


def test_train_with_prior(tmp_path):
    prior = write_pendulum_prior(tmp_path)
    run_dir = tmp_path / "kreg"
    assert train_tiny(tmp_path, run_dir, "--prior", str(prior), "--kreg_coef", "0.1", "--quiet") == 0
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
    assert train_tiny(tmp_path, run_dir, "--quiet") == 3
    err = capsys.readouterr().err
    assert "NonFiniteError" in err and "critic loss is nan" in err and "epoch-000002" in err
    assert not (run_dir / "done").exists()
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None and checkpoint.epoch == 2
    load_model(checkpoint.model)
    monkeypatch.setattr(KRegDDPG, "train", original)
    assert main(["train", "--resume", "--run_dir", str(run_dir), "--quiet"]) == 0  # the fixed run resumes
    assert [row["epoch"] for row in all_score_rows(run_dir)] == ["0", "1", "2", "3"]


def test_interrupted_read_resumed_after_and_records_after_which_epochs(tmp_path, capsys, monkeypatch):
    from sb3_kreg import KRegDDPG

    original = KRegDDPG.train
    monkeypatch.setattr(KRegDDPG, "train", ctrl_c_at(250))
    run_dir = tmp_path / "run"
    assert train_tiny(tmp_path, run_dir, "--quiet") == 130
    assert "Resume with: sb3-kreg train --run_dir" in capsys.readouterr().err
    first = latest_checkpoint(run_dir)
    assert first is not None and first.epoch == 1 and first.resumed_after == ()
    here = training_machine()
    assert first.machines == (here,)
    assert {"cpu", "torch", "box2d", "numpy", "gymnasium", "stable_baselines3", "sb3_kreg"} <= set(here)
    # each later process records its own machine after the earlier ones'
    monkeypatch.setattr(runner, "training_machine", lambda: {"cpu": "second"})
    monkeypatch.setattr(KRegDDPG, "train", ctrl_c_at(450))  # resumed, then interrupted again
    assert main(["train", "--run_dir", str(run_dir), "--quiet"]) == 130
    resumed_from = latest_checkpoint(run_dir)
    assert resumed_from is not None and resumed_from.epoch == 2 and resumed_from.resumed_after == (1,)
    assert resumed_from.train_time_s is not None and resumed_from.train_time_s > 0
    assert resumed_from.machines == (here, {"cpu": "second"})
    monkeypatch.setattr(runner, "training_machine", lambda: {"cpu": "third"})
    monkeypatch.setattr(KRegDDPG, "train", original)
    assert main(["train", "--run_dir", str(run_dir)]) == 0
    assert "resuming after epoch 2 (step 400, replay buffer 400 transitions)" in capsys.readouterr().out
    assert [row["timesteps"] for row in all_score_rows(run_dir)] == ["0", "200", "400", "600"]
    # wall_time_s: the resuming process only; train_time_s: all processes (up to the checkpoint resumed)
    done = json.loads((run_dir / "done").read_text())
    assert done["train_time_s"] == pytest.approx(done["wall_time_s"] + resumed_from.train_time_s, abs=0.15)
    assert done["resumed_after"] == [1, 2] and read_resumed_after(run_dir) == (1, 2)
    assert done["machines"] == [here, {"cpu": "second"}, {"cpu": "third"}]


def test_a_run_resumed_from_a_checkpoint_without_machines_records_the_earlier_process_as_unknown(tmp_path, monkeypatch):
    from sb3_kreg import KRegDDPG

    original = KRegDDPG.train
    monkeypatch.setattr(KRegDDPG, "train", ctrl_c_at(250))
    run_dir = tmp_path / "run"
    assert train_tiny(tmp_path, run_dir, "--quiet") == 130
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None and checkpoint.machines == (training_machine(),)
    # as a checkpoint written before machines were recorded
    state = json.loads((checkpoint.path / "state.json").read_text())
    del state["machines"]
    (checkpoint.path / "state.json").write_text(json.dumps(state))
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None and checkpoint.machines is None
    monkeypatch.setattr(KRegDDPG, "train", original)
    assert main(["train", "--run_dir", str(run_dir), "--quiet"]) == 0
    assert json.loads((run_dir / "done").read_text())["machines"] == [None, training_machine()]
    assert read_machines(run_dir) == (None, training_machine())


def test_sigkill_mid_read_resumed_after_without_duplicate_or_missing_epochs(tmp_path):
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
    rows = all_score_rows(run_dir)
    assert [int(row["epoch"]) for row in rows] == list(range(0, 16))
    assert [int(row["timesteps"]) for row in rows] == list(range(0, 3001, 200))
    done = json.loads((run_dir / "done").read_text())
    assert done["num_timesteps"] == 3000 and done["replay_buffer_size"] == 3000  # the buffer was restored
