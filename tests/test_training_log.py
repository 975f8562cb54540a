"""training.csv: a run's training scalars per epoch, from its TensorBoard events."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from sb3_kreg.runs.training_log import read_scalars, read_training_log, training_log_rows, write_training_csv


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
    columns = read_training_log(out.read_text(), str(out))  # the one reader reads what the writer wrote
    assert list(columns) == ["epoch", "timesteps", "q_estimate", "critic_loss", "prior_distance"]
    np.testing.assert_array_equal(columns["epoch"], [1, 2, 3])
    expected = [float(row["q_estimate"]) if row["q_estimate"] else np.nan for row in rows]
    np.testing.assert_array_equal(columns["q_estimate"], expected)
    assert np.isnan(columns["prior_distance"]).all()
    (tmp_path / "scores.csv").write_text((trained / "scores.csv").read_text())  # a run without its events
    with pytest.raises(FileNotFoundError, match="holds no TensorBoard event file"):
        write_training_csv(tmp_path, tmp_path / "x.csv", epoch_steps=200)
    assert not (tmp_path / "x.csv").exists()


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


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("epoch,timesteps,epoch\n1,10,1\n", r"its header names \['epoch'\] more than once"),
        ("epoch,timesteps\n1,10,5\n", r"line 2 has 3 cells, expected 2"),
        ("epoch,timesteps\n1,ten\n", r"line 2, timesteps: expected a number or nothing, got 'ten'"),
        ("step,timesteps\n1,10\n", r"its header is \['step', 'timesteps'\], expected a training log's"),
        ("", r"its header is \[\], expected a training log's"),
    ],
)
def test_a_bad_training_log_is_one_error_naming_where(text, message):
    with pytest.raises(ValueError, match=message):
        read_training_log(text, "training.csv")


def test_blank_lines_are_skipped():
    columns = read_training_log("epoch,timesteps,q_estimate\n1,10,\n\n2,20,3.5\n\n", "training.csv")
    np.testing.assert_array_equal(columns["epoch"], [1, 2])
    np.testing.assert_array_equal(columns["q_estimate"], [np.nan, 3.5])
