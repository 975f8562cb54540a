"""A config names a controller as the action-space prior: validation, training, kill and resume, loading."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import pytest
import yaml
from _tiny import PENDULUM, TINY, score_rows, sigkill_when, write_tiny_hyperparams

from sb3_kreg import KRegDDPG
from sb3_kreg.cli import main
from sb3_kreg.config import ConfigError, make_spec
from sb3_kreg.registry import TRUST_ENV, controller_name, make_controller
from sb3_kreg.runs.checkpoints import latest_checkpoint
from sb3_kreg.runs.models import load_model

WALKER = "sb3_kreg/BipedalWalkerOriginalMass-v0"
#: The tiny walker: a 16-unit network, epochs of 200 steps, one evaluation episode.
TINY_WALKER = {
    **{key: value for key, value in TINY.items() if key not in ("score", "score_kwargs")},
    "prior": "bipedal-heuristic",
    "kreg_space": "actions",
    "kreg_coef": 1.0,
    "n_eval_episodes": 1,
}


def _walker_hyperparams(folder: Path, **overrides: object) -> Path:
    path = folder / "walker.yml"
    path.write_text(yaml.safe_dump({WALKER: {**TINY_WALKER, **overrides}}))
    return path


@pytest.mark.parametrize("spelling", ["bipedal-heuristic", "bipedal_heuristic"])
def test_a_registered_controller_is_a_prior_in_the_action_space(spelling):
    spec = make_spec("kreg_ddpg", WALKER, 0, [("test", {**TINY_WALKER, "prior": spelling})])
    assert spec.hyperparams["prior"] == "bipedal-heuristic"  # one spelling, one run
    assert spec.prior_sha256 is None  # code, not weights


def test_a_controller_prior_needs_the_action_space():
    with pytest.raises(ConfigError, match=r"prior: 'bipedal-heuristic' is a controller, a prior for kreg_space: act"):
        make_spec("kreg_ddpg", WALKER, 0, [("test", {**TINY_WALKER, "kreg_space": "weights"})])
    with pytest.raises(ConfigError, match="is a controller"):  # the default space is the weights'
        make_spec("kreg_td3", WALKER, 0, [("test", {k: v for k, v in TINY_WALKER.items() if k != "kreg_space"})])


def test_an_untrusted_controller_module_is_refused_before_it_is_imported(monkeypatch):
    monkeypatch.delenv(TRUST_ENV, raising=False)
    name = "no_such_module_of_anyone:controller"
    with pytest.raises(ConfigError, match=r"prior: controller 'no_such_module_of_anyone:controller' names module .* "
                       r"not trusted.*--trust-module no_such_module_of_anyone"):  # fmt: skip
        make_spec("kreg_ddpg", WALKER, 0, [("test", {**TINY_WALKER, "prior": name})])
    with pytest.raises(ValueError, match="not trusted"):
        KRegDDPG("MlpPolicy", WALKER, prior="os:system", kreg_space="actions")


def test_controller_names():
    assert controller_name("bipedal_heuristic") == controller_name("bipedal-heuristic") == "bipedal-heuristic"
    assert controller_name("pkg.sub:Attr") == "pkg.sub:Attr"
    for other in ("walker-half-mass", "runs/a/final_model.zip", "prior.pth", r"C:\priors\x.pth", None, 3):
        assert controller_name(other) is None
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        make_controller("pid")


def test_a_trusted_module_controller_trains_pendulum_from_the_command_line(tmp_path, monkeypatch):
    monkeypatch.setenv(TRUST_ENV, "")
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    hyperparams = write_tiny_hyperparams(tmp_path, prior="_pendulum_controller:pendulum_pd", kreg_space="actions",
                                         kreg_coef=1.0)  # fmt: skip
    run_dir = tmp_path / "run"
    argv = ["train", "--env", PENDULUM, "--hyperparams", str(hyperparams), "--run_dir", str(run_dir), "--quiet"]
    assert main(argv) == 2  # not trusted
    assert main([*argv, "--trust-module", "_pendulum_controller"]) == 0
    model = load_model(run_dir / "final_model.zip")  # re-supplied from the run's config.yml
    assert model.action_prior is not None and model.action_prior.source == "_pendulum_controller:pendulum_pd"


def test_walker_with_the_heuristic_as_prior_killed_and_resumed(tmp_path, capsys):
    """Trains the walker with ``prior: bipedal-heuristic`` through the CLI, SIGKILLs it after its first
    checkpoint and resumes it: the resumed model gets the controller again from the run's config."""
    run_dir = tmp_path / "run"
    hyperparams = _walker_hyperparams(tmp_path, n_timesteps=800)
    argv = [sys.executable, "-m", "sb3_kreg", "train", "--env", WALKER, "--hyperparams", str(hyperparams),
            "--run_dir", str(run_dir)]  # fmt: skip

    def ready() -> bool:
        checkpoint = latest_checkpoint(run_dir)
        return checkpoint is not None and checkpoint.epoch >= 1

    sigkill_when(argv, tmp_path / "log.txt", ready)
    assert not (run_dir / "done").exists()
    assert main(["train", "--run_dir", str(run_dir)]) == 0
    assert "resuming after epoch" in capsys.readouterr().out
    assert [int(row["timesteps"]) for row in score_rows(run_dir)] == [200, 400, 600, 800]
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert config["hyperparams"]["prior"] == "bipedal-heuristic" and config["prior_sha256"] is None

    model = load_model(run_dir / "final_model.zip")
    assert model.kreg_space == "actions" and model.action_prior is not None
    assert model.prior_info == {"source": "bipedal-heuristic", "sha256": "", "kind": "callable"}
    final = run_dir / "final_model.zip"
    with pytest.raises(ValueError, match=r"re-supply it, KRegDDPG.load\(path, prior='bipedal-heuristic'\)"):
        KRegDDPG.load(final)
    again = KRegDDPG.load(final, prior="bipedal-heuristic")
    assert again.action_prior is not None and again.action_prior.source == "bipedal-heuristic"
    # and it trains on
    again.set_env(gym.make(WALKER))
    again.learn(100, reset_num_timesteps=False)
    assert again.num_timesteps == 900
