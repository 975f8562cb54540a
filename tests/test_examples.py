"""Every example runs end to end with its --tiny flag, so none can rot."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(script: str, out: Path) -> str:
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / script), "--tiny", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return result.stdout


def test_quickstart(tmp_path):
    out = _run("quickstart.py", tmp_path)
    rows = list(csv.DictReader((tmp_path / "scores.csv").open()))
    assert [row["epoch"] for row in rows] == ["0", "1", "2"]  # epoch 0: the initial policy
    assert all(0.0 <= float(row["score_mean"]) <= 1.0 for row in rows)
    assert (tmp_path / "quickstart.png").stat().st_size > 1000
    assert list((tmp_path / "tb").glob("*/events.out.tfevents.*"))
    assert "tensorboard --logdir" in out


def test_bring_your_own_prior(tmp_path):
    out = _run("bring_your_own_prior.py", tmp_path)
    assert out.count("prior_info {'source'") == 2
    assert (tmp_path / "td3_pendulum.zip").is_file() and (tmp_path / "cloned_controller.pth").is_file()


def test_swing_up_controller_balances():
    sys.path.insert(0, str(EXAMPLES))
    try:
        import gymnasium as gym
        from bring_your_own_prior import swing_up
    finally:
        sys.path.remove(str(EXAMPLES))
    env = gym.make("Pendulum-v1")
    returns = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        total = 0.0
        for _ in range(200):
            obs, reward, _, _, _ = env.step(swing_up(obs))
            total += float(reward)
        returns.append(total)
    assert sum(returns) / len(returns) > -400, returns


@pytest.mark.parametrize("script", ["own_env_sweep.py"])
def test_own_env_sweep(tmp_path, script):
    _run(script, tmp_path)
    report = (tmp_path / "sweep" / "report.md").read_text()
    for label in ("reference", "λ = 1", "λ = 0.1", "λ = 0.01"):
        assert f"| {label} |" in report
    assert (tmp_path / "sweep" / "figures" / "scores.png").is_file()


def test_goal_controller_prior(tmp_path):
    import json

    out = _run("goal_controller_prior.py", tmp_path)
    record = json.loads((tmp_path / "success.json").read_text())
    success = record["success"]
    assert set(success) == {"HER from scratch (λ = 0)", "HER + controller prior (λ = 1)"}
    assert all(0.0 <= value <= 1.0 for values in success.values() for value in values)
    assert success["HER + controller prior (λ = 1)"][0] >= 0.9  # the pull toward a solving controller
    assert "success" in out
