"""Epoch 0 (the initial policy's score) and the retention of the prior: recorded, kept apart from the paper's
metrics, counted by the best model, and reported."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _tiny import all_score_rows, train_tiny, write_pendulum_prior

from sb3_kreg.runs.scores import read_scores
from sb3_kreg.studies.metrics import read_score_csv
from sb3_kreg.studies.report import report_markdown
from sb3_kreg.studies.results import load_results
from sb3_kreg.studies.retention import RETENTION_HEADING, first_update_epoch, run_retention, starts_from_prior


@pytest.mark.parametrize(
    ("hyperparams", "algo", "epoch"),
    [
        ({"learning_starts": 10000, "epoch_steps": 5000}, "kreg_ddpg", 3),  # first update after step 10001
        ({"learning_starts": 10000, "epoch_steps": 5000, "critic_warmup_steps": 10000}, "kreg_ddpg", 5),
        ({"learning_starts": 9999, "epoch_steps": 5000}, "kreg_ddpg", 3),  # after step 10000: scored before it
        ({"learning_starts": 9998, "epoch_steps": 5000}, "kreg_ddpg", 2),
        ({"learning_starts": 9998, "epoch_steps": 5000}, "kreg_td3", 3),  # TD3's first actor update is the 2nd
        ({"learning_starts": 100, "epoch_steps": 200, "critic_warmup_steps": 3, "policy_delay": 2}, "kreg_td3", 1),
        ({"learning_starts": 100, "epoch_steps": 200, "train_freq": 4}, "kreg_ddpg", None),
        ({"learning_starts": 100}, "kreg_ddpg", None),
    ],
)
def test_first_update_epoch(hyperparams, algo, epoch):
    assert first_update_epoch(hyperparams, algo) == epoch


def test_run_retention_by_hand():
    curve = np.array([0.9, 0.9, 0.2, 0.5, 0.85, 0.7])  # epochs 1..6; the actor first moves before epoch 3
    retention = run_retention(0.9, curve, first_epoch=3)
    assert retention is not None
    assert retention.retention == pytest.approx(0.2 / 0.9)
    assert retention.epochs_below == 3  # 0.2, 0.5 and 0.7 < 0.72; 0.85 is not
    assert retention.mean_after == pytest.approx(np.mean([0.2, 0.5, 0.85, 0.7]))
    assert retention.n_epochs == 4
    assert run_retention(0.9, curve, first_epoch=7) is None  # no epoch after the first update yet
    assert run_retention(0.0, curve, first_epoch=3) is None  # a ratio to a zero score says nothing


def test_starts_from_prior():
    assert starts_from_prior({"prior": "p.pth", "init_from_prior": True})
    assert starts_from_prior({"prior": "p.pth", "residual": True})
    assert not starts_from_prior({"prior": "p.pth"})  # the paper's start: random weights
    assert not starts_from_prior({"prior": None, "init_from_prior": True})


def test_every_run_records_epoch_0_apart_from_its_epochs(trained):
    rows = all_score_rows(trained)
    assert [row["epoch"] for row in rows] == ["0", "1", "2", "3"]
    assert rows[0]["timesteps"] == "0"
    scores = read_scores(trained)
    assert len(scores) == 3 and scores.initial() is not None
    assert scores.initial()["score_mean"] == pytest.approx(float(rows[0]["score_mean"]))
    curves = read_score_csv(trained)
    assert curves.n_epochs == 3
    np.testing.assert_allclose(curves.mean, [float(row["score_mean"]) for row in rows[1:]])


def test_the_best_model_counts_epoch_0(tmp_path):
    """A run that never updates (learning_starts past its budget) scores its start every epoch: the best is
    epoch 0, the policy it started from, and best_model.zip is that policy."""
    prior = write_pendulum_prior(tmp_path)
    run_dir = tmp_path / "run"
    code = train_tiny(
        tmp_path, run_dir, "--prior", str(prior), "--set", "init_from_prior=true", "learning_starts=1000", "--quiet"
    )
    assert code == 0
    rows = all_score_rows(run_dir)
    assert len({row["score_mean"] for row in rows}) == 1  # the same deterministic policy every epoch
    best = json.loads((run_dir / "best.json").read_text())
    assert best["epoch"] == 0 and best["num_timesteps"] == 0
    assert (run_dir / "best_model.zip").is_file()


def test_report_prints_retention_for_runs_from_their_prior(tmp_path):
    prior = write_pendulum_prior(tmp_path)
    arms = tmp_path / "sweep"
    # A score scale on which the untrained prior scores above 0 (a ratio to it says something).
    scale = "score_kwargs={'low': -2500, 'high': -150}"
    for arm, extra in (("fine-tune", ["init_from_prior=true"]), ("scratch", [])):
        code = train_tiny(tmp_path, arms / arm / "seed-0", "--prior", str(prior), "--set", scale, *extra, "--quiet")
        assert code == 0
    results = load_results(arms)
    by_name = {arm.name: arm for arm in results.arms}
    assert set(by_name["fine-tune"].retention) == {"seed-0"}
    assert by_name["scratch"].retention == {}  # random weights: its epoch 0 is not the prior's score
    retention = by_name["fine-tune"].retention["seed-0"]
    rows = all_score_rows(arms / "fine-tune" / "seed-0")
    assert retention.prior_score == pytest.approx(float(rows[0]["score_mean"]))
    # learning_starts 100, epochs of 200 steps: the first update follows step 101, epoch 1 is scored after it
    assert retention.first_epoch == 1
    after = [float(row["score_mean"]) for row in rows[1:]]
    assert retention.retention == pytest.approx(min(after) / retention.prior_score)
    text = report_markdown(results)
    assert RETENTION_HEADING in text
    line = next(line for line in text.splitlines() if line.startswith("| fine-tune |") and "of 3" in line)
    assert f"{retention.retention:.3f}" in line
    kept = int(retention.retention >= 0.9)
    assert f"| {kept} of 1 |" in line and "runs keeping ≥ 0.9" in text  # the runs that keep their prior, counted
    assert f"- fine-tune: seed-0 {retention.retention:.3f}" in text  # and each run's retention
    # The figures: retention per arm that starts from its prior, and every arm's mean score on one panel.
    from sb3_kreg.cli import main

    assert main(["plot", str(arms)]) == 0
    for name in ("retention.png", "mean_scores.png"):
        assert (arms / "figures" / name).stat().st_size > 0


def test_the_mean_scores_figure_draws_every_arm_and_the_prior(tmp_path, monkeypatch):
    from _tiny import fake_sweep

    from sb3_kreg.studies.figures import _panel_title, plot_mean_scores

    root = tmp_path / "sweep"
    fake_sweep(
        root,
        {"reference": [[0.1, 0.2, 0.3]] * 3, "fine-tune": [[0.2, 0.5, 0.7], [0.3, 0.4, 0.8]]},
        learning_starts=0,
        prior_score={"fine-tune": 0.6},
    )
    results = load_results(root)
    assert any(arm.retention for arm in results.arms)
    from matplotlib.figure import Figure

    captured = {}
    save = Figure.savefig

    def keep(figure, *args, **kwargs):
        captured["axes"] = figure.axes
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    path = plot_mean_scores(results, tmp_path / "mean_scores.png")
    assert path.stat().st_size > 0
    (ax,) = captured["axes"]
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"reference (3 runs)", "fine-tune (2 runs)", "prior score (epoch 0)"}
    assert list(lines["fine-tune (2 runs)"].get_ydata()) == pytest.approx([0.25, 0.45, 0.75])
    assert list(lines["prior score (epoch 0)"].get_ydata()) == pytest.approx([0.6, 0.6])
    assert len(ax.collections) == 2  # a t band per arm of more than one run
    # Long panel titles wrap instead of running into the next panel's.
    title = _panel_title(3, "KRegTD3, warm-up + normalised pull (TD3+BC, λ = 0.1)", "5 runs")
    assert title.startswith("(d) KRegTD3") and "\n" in title and max(map(len, title.splitlines())) <= 52
    assert title.endswith("[5\u00a0runs]")  # the note is never split
