"""The shipped experiment priors-from-anywhere: it expands as planned, lists, and every arm trains (tiny budget)."""

from __future__ import annotations

from pathlib import Path

import yaml
from _tiny import score_rows

from sb3_kreg.cli import main
from sb3_kreg.config import EXPERIMENTS_DIR, load_experiment

NAME = "priors-from-anywhere"
ARMS = ["reference", "demonstrations", "kreg-weights-clone", "kreg-actions-heuristic", "kreg-actions-clone"]


def test_the_study_expands_as_registered():
    experiment = load_experiment(NAME)
    runs = experiment.runs("cpu")
    assert len(runs) == 20 and experiment.env == "sb3_kreg/BipedalWalkerOriginalMass-v0"
    assert experiment.algo == "kreg_ddpg" and experiment.threshold == 0.35
    for _arm, _seed, spec in runs:
        hp = spec.hyperparams
        assert hp["n_timesteps"] == 120_000 and hp["epoch_steps"] == 5000 and hp["n_eval_episodes"] == 10
        assert hp["buffer_size"] >= hp["n_timesteps"] + hp["demonstrations"]
        assert hp["policy_kwargs"] == {"net_arch": [400, 300]} and hp["gamma"] == 0.99
    settings = {
        arm: {key: experiment.spec(arm, 0).hyperparams.get(key) for key in ("prior", "kreg_space", "kreg_coef")}
        for arm in ARMS
    }
    assert settings == {
        "reference": {"prior": None, "kreg_space": None, "kreg_coef": 0.0},
        "demonstrations": {"prior": None, "kreg_space": None, "kreg_coef": 0.0},
        "kreg-weights-clone": {"prior": "walker-heuristic-clone", "kreg_space": None, "kreg_coef": 0.1},
        "kreg-actions-heuristic": {"prior": "bipedal-heuristic", "kreg_space": "actions", "kreg_coef": 1.0},
        "kreg-actions-clone": {"prior": "walker-heuristic-clone", "kreg_space": "actions", "kreg_coef": 1.0},
    }
    demonstrations = experiment.spec("demonstrations", 0).hyperparams
    assert demonstrations["demonstrations"] == 10_000 and demonstrations["learning_starts"] == 0
    analysis = experiment.analysis
    assert analysis is not None and analysis["registered"] == "2026-12-16"
    assert analysis["primary"] == "mean_score" and analysis["secondary"] == ["initial", "asymptotic"]
    assert analysis["comparisons"] == ["demonstrations", "kreg-weights-clone", "kreg-actions-heuristic"]
    assert "kreg-actions-clone" not in experiment.preset("cpu").arms  # exploratory


def test_the_study_lists(tmp_path, capsys):
    assert main(["sweep", NAME, "--root", str(tmp_path / "root"), "--list"]) == 0
    out = capsys.readouterr().out
    assert all(f"{arm}/seed-{seed}" in out for arm in ARMS[:4] for seed in range(5)), out


def test_every_arm_trains_at_a_tiny_budget(tmp_path):
    """The shipped arms with the budget cut: 400 steps, short episodes, 200 demonstration steps."""
    data = yaml.safe_load((EXPERIMENTS_DIR / f"{NAME}.yml").read_text())
    data["presets"]["tiny"] = {
        "seeds": 1,
        "arms": ARMS,
        "hyperparams": {
            "n_timesteps": 400,
            "epoch_steps": 200,
            "n_eval_episodes": 1,
            "learning_starts": 100,
            "batch_size": 32,
            "buffer_size": 1000,
            "env_kwargs": {"max_episode_steps": 100},
        },
    }
    data["arms"]["demonstrations"]["demonstrations"] = 200
    path = tmp_path / f"{NAME}.yml"
    path.write_text(yaml.safe_dump(data, allow_unicode=True, sort_keys=False))
    root = tmp_path / "root"
    assert main(["sweep", str(path), "--preset", "tiny", "--root", str(root), "--jobs", "2"]) == 0
    for arm in ARMS:
        run = Path(root, arm, "seed-0")
        assert (run / "done").is_file(), (run / "train.log").read_text()
        assert [row["timesteps"] for row in score_rows(run)] == ["200", "400"]
    log = (root / "demonstrations" / "seed-0" / "train.log").read_text()
    assert "replay buffer filled with 200 demonstration steps" in log
