"""Envs of other packages: ``--gym_packages`` imports the package that registers them, a run records it, and
a config may name one only when the command line trusts it (importing a package runs its code)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import yaml
from _tiny import TINY

from sb3_kreg.cli import main
from sb3_kreg.config import ConfigError, RunSpec, load_experiment, make_spec
from sb3_kreg.registry import TRUST_ENV

EXIT_CONFIG = 2


class Package:
    """A package on ``sys.path`` (and ``PYTHONPATH``) that registers ``<name>/PendulumMass-v0`` on import and
    leaves a marker file, so that a test sees whether it was imported."""

    def __init__(self, folder: Path) -> None:
        self.name = f"kreg_pkg_{uuid.uuid4().hex[:10]}"
        self.env = f"{self.name}/PendulumMass-v0"
        self.marker = folder / f"{self.name}.imported"
        (folder / f"{self.name}.py").write_text(
            "import pathlib\n"
            "import gymnasium as gym\n"
            f"pathlib.Path({str(self.marker)!r}).touch()\n"
            f"gym.register(id={self.env!r}, entry_point='sb3_kreg.envs.mass:PendulumMassEnv', "
            "kwargs={'mass_scale': 1.0}, max_episode_steps=200)\n"
        )

    @property
    def imported(self) -> bool:
        return self.marker.exists()


@pytest.fixture
def package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Package:
    folder = tmp_path / "site"
    folder.mkdir()
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv(TRUST_ENV, "")  # trust_modules() writes here; monkeypatch restores it
    return Package(folder)


def _hyperparams(folder: Path, env: str) -> Path:
    path = folder / "tiny.yml"
    path.write_text(yaml.safe_dump({env: {**TINY, "n_timesteps": 400}}))
    return path


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``sb3-kreg`` in a fresh interpreter: nothing imported or trusted beforehand."""
    env = {key: value for key, value in os.environ.items() if key != TRUST_ENV}
    return subprocess.run(
        [sys.executable, "-m", "sb3_kreg", *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_a_config_naming_an_untrusted_package_is_refused_without_importing_it(package: Package) -> None:
    with pytest.raises(ConfigError, match=rf"\[{package.name!r}\].*--gym_packages {package.name}"):
        make_spec("kreg_ddpg", package.env, 0, [], gym_packages=[package.name])
    assert not package.imported and package.name not in sys.modules


@pytest.mark.parametrize(
    ("value", "shown"),
    [("os; rm -rf /", "'os; rm -rf /'"), ("../evil", "'../evil'"), ("", "''"), (3, "3"), ("pkg:attr", "'pkg:attr'")],
)
def test_bad_package_names_are_one_error_naming_them(value: object, shown: str) -> None:
    with pytest.raises(ConfigError, match=rf"gym_packages: expected a Python module name.*got {re.escape(shown)}"):
        make_spec("kreg_ddpg", "Pendulum-v1", 0, [], gym_packages=[value])  # type: ignore[list-item]


def test_a_string_is_not_a_list_of_packages(tmp_path: Path) -> None:
    config = tmp_path / "config.yml"
    stored = {"algo": "kreg_ddpg", "env": "Pendulum-v1", "seed": 0, "hyperparams": {}, "gym_packages": "abc"}
    config.write_text(yaml.safe_dump(stored))
    with pytest.raises(ConfigError, match=r"config.yml: gym_packages: expected a list of Python module names, got str"):
        RunSpec.from_file(config)


def test_a_missing_package_is_one_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--env", "Pendulum-v1", "--gym_packages", "no_such_kreg_package", "--dry_run"]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "--gym_packages: cannot import 'no_such_kreg_package' (ModuleNotFoundError" in err
    assert err.count("error:") == 1


@pytest.mark.parametrize("command", [["train", "--dry_run"], ["clone-prior", "bipedal-heuristic", "--name", "x"]])
def test_an_unknown_env_id_points_to_gym_packages(
    package: Package, capsys: pytest.CaptureFixture[str], command: list[str]
) -> None:
    assert main([*command, "--env", package.env]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert f"unknown env id {package.env!r}" in err and "--gym_packages PACKAGE" in err
    assert not package.imported


def test_identity_of_a_run_without_packages_is_unchanged(package: Package) -> None:
    plain = make_spec("kreg_ddpg", "Pendulum-v1", 0, [("test", TINY)])
    assert "gym_packages" not in plain.identity() and "gym_packages" not in plain.to_dict()
    from sb3_kreg.registry import trust_modules

    trust_modules([package.name])
    with_package = make_spec("kreg_ddpg", "Pendulum-v1", 0, [("test", TINY)], gym_packages=[package.name, package.name])
    assert with_package.gym_packages == (package.name,)
    assert with_package.identity()["gym_packages"] == [package.name]
    assert with_package.differences(plain) == [f"gym_packages: [{package.name!r}] != '(unset)'"]
    assert plain.differences(with_package) == [f"gym_packages: '(unset)' != [{package.name!r}]"]


def test_train_records_the_package_and_every_later_command_needs_it_named(package: Package, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    hyperparams = _hyperparams(tmp_path, package.env)
    train = ["train", "--env", package.env, "--hyperparams", str(hyperparams), "--run_dir", str(run_dir), "--quiet"]
    assert main([*train, "--gym_packages", package.name]) == 0
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert config["gym_packages"] == [package.name]
    assert config["env"] == package.env
    # a header, epoch 0 (the initial policy) and two epochs
    assert len((run_dir / "scores.csv").read_text().splitlines()) == 1 + 1 + 2

    package.marker.unlink()
    for command in (
        ["train", "--run_dir", str(run_dir)],
        ["evaluate", str(run_dir / "final_model.zip"), "--n_eval_episodes", "1"],
        ["export-prior", str(run_dir / "final_model.zip"), "--name", "p", "--output", str(tmp_path / "out")],
    ):
        refused = _cli(*command)
        assert refused.returncode == EXIT_CONFIG, refused.stderr
        assert "would be imported to register envs" in refused.stderr
        assert f"pass --gym_packages {package.name}" in refused.stderr
        assert not package.imported, command
    assert not (tmp_path / "out").exists()

    resumed = _cli("train", "--run_dir", str(run_dir), "--gym_packages", package.name)
    assert resumed.returncode == 0, resumed.stderr
    assert "already finished" in resumed.stdout
    evaluated = _cli(
        "evaluate", str(run_dir / "final_model.zip"), "--n_eval_episodes", "1", "--json", "--gym_packages", package.name
    )
    assert evaluated.returncode == 0, evaluated.stderr
    assert f'"env": "{package.env}"' in evaluated.stdout


def test_robustness_workers_register_the_env_again(package: Package, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    hyperparams = _hyperparams(tmp_path, package.env)
    common = ["--hyperparams", str(hyperparams), "--quiet", "--gym_packages", package.name, "-n", "200"]
    assert main(["train", "--env", package.env, "--run_dir", str(run_dir), *common]) == 0
    assert main(["train", "--env", package.env, "--run_dir", str(tmp_path / "run2"), "--seed", "1", *common]) == 0
    done = _cli(
        "robustness",
        str(run_dir / "final_model.zip"),
        str(tmp_path / "run2" / "final_model.zip"),
        "--labels",
        "a",
        "b",
        "--mass_scales",
        "0.5",
        "1.0",
        "--n_eval_episodes",
        "1",
        "--jobs",
        "2",
        "--output",
        str(tmp_path / "robustness"),
        "--gym_packages",
        package.name,
    )
    assert done.returncode == 0, done.stderr
    rows = (tmp_path / "robustness" / "robustness.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2


@pytest.mark.parametrize("backend", ["local", "population"])
def test_a_sweep_records_the_package_and_its_runs_train_in_child_processes(
    package: Package, tmp_path: Path, backend: str
) -> None:
    hyperparams = _hyperparams(tmp_path, package.env)
    experiment = tmp_path / "pkg.yml"
    experiment.write_text(
        yaml.safe_dump(
            {
                "name": "pkg",
                "env": package.env,
                "gym_packages": [package.name],
                "hyperparams_file": str(hyperparams),
                "hyperparams": {"n_timesteps": 200},
                "presets": {"cpu": {"seeds": 2}},
                "arms": {"reference": {"kreg_coef": 0.0}},
            }
        )
    )
    refused = _cli("sweep", str(experiment), "--list")
    assert refused.returncode == EXIT_CONFIG and f"pass --gym_packages {package.name}" in refused.stderr
    assert not package.imported

    from sb3_kreg.registry import trust_modules

    trust_modules([package.name])
    assert load_experiment(experiment).gym_packages == (package.name,)
    root = tmp_path / "sweep"
    sweep = ["sweep", str(experiment), "--root", str(root), "--jobs", "1", "--backend", backend]
    done = _cli(*sweep, "--gym_packages", package.name)
    assert done.returncode == 0, done.stdout + done.stderr
    if backend == "population":
        assert "started a population of 2" in done.stdout
    for seed in (0, 1):
        config = yaml.safe_load((root / "reference" / f"seed-{seed}" / "config.yml").read_text())
        assert config["gym_packages"] == [package.name]
        assert (root / "reference" / f"seed-{seed}" / "done").exists()


def test_the_identity_does_not_depend_on_the_order_packages_are_named_in(package: Package) -> None:
    from sb3_kreg.registry import trust_modules

    trust_modules([package.name, "json"])
    layers = [("test", TINY)]
    one = make_spec("kreg_ddpg", "Pendulum-v1", 0, layers, gym_packages=[package.name, "json"])
    other = make_spec("kreg_ddpg", "Pendulum-v1", 0, layers, gym_packages=["json", package.name])
    assert one.identity() == other.identity() and one.differences(other) == []
    assert one.to_dict()["gym_packages"] == [package.name, "json"]  # recorded, and imported, as named
    assert other.to_dict()["gym_packages"] == ["json", package.name]


def test_an_untrusted_package_in_a_planned_run_is_not_blamed_on_the_plan(package: Package, tmp_path: Path) -> None:
    """A run folder with only its config.yml (a sweep's plan, or a run cut before its first epoch)."""
    run_dir = tmp_path / "run"
    hyperparams = _hyperparams(tmp_path, package.env)
    train = ["train", "--env", package.env, "--hyperparams", str(hyperparams), "--run_dir", str(run_dir)]
    assert main([*train, "--gym_packages", package.name, "--quiet", "-n", "200"]) == 0
    for path in run_dir.iterdir():  # keep only the config: a run that has not started
        if path.name != "config.yml":
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    refused = _cli("train", "--run_dir", str(run_dir), "--dry_run")
    assert refused.returncode == EXIT_CONFIG
    assert f"pass --gym_packages {package.name}" in refused.stderr and "sweep's plan" not in refused.stderr


GOAL_PACKAGE = """
import numpy as np
import gymnasium as gym

gym.register(id={env!r}, entry_point="stable_baselines3.common.envs:BitFlippingEnv",
             kwargs={{"n_bits": 4, "continuous": True, "max_steps": 4}})


class FlipTheBits:
    def __call__(self, obs):
        return np.where(obs["observation"] != obs["desired_goal"], 1.0, -1.0).astype(np.float32)
"""


def test_a_goal_env_and_its_controller_from_ones_own_package_train_through_the_cli(tmp_path, monkeypatch):
    """What a robotics user runs: their package registers a goal env and holds a scripted controller; the
    controller is cloned into a prior file, and a HER run with the action-space pull toward the controller
    trains and is evaluated, all through ``sb3-kreg``."""
    folder = tmp_path / "site"
    folder.mkdir()
    name = f"kreg_goal_{uuid.uuid4().hex[:8]}"
    env = f"{name}/BitFlipping-v0"
    (folder / f"{name}.py").write_text(GOAL_PACKAGE.format(env=env))
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv(TRUST_ENV, "")
    hyperparams = tmp_path / "goal.yml"
    hyperparams.write_text(
        yaml.safe_dump(
            {
                env: {
                    "policy": "MultiInputPolicy",
                    "n_timesteps": 400,
                    "learning_starts": 50,
                    "batch_size": 32,
                    "buffer_size": 1000,
                    "learning_rate": 0.01,
                    "policy_kwargs": "dict(net_arch=[16, 16])",
                    "replay_buffer_class": "HerReplayBuffer",
                    "replay_buffer_kwargs": "dict(n_sampled_goal=2, goal_selection_strategy='future')",
                    "epoch_steps": 200,
                    "n_eval_episodes": 20,
                    "score": "success",
                    "kreg_space": "actions",
                    "kreg_coef": 1.0,
                    "prior": f"{name}:FlipTheBits",
                }
            }
        )
    )
    trust = ["--gym_packages", name, "--trust-module", name]
    clone = ["clone-prior", f"{name}:FlipTheBits", "--env", env, "--name", "flip", "--output", str(tmp_path)]
    settings = ["--n_states", "500", "--epochs", "5", "--net_arch", "16", "16", "--score", "success"]
    assert main([*clone, *settings, *trust]) == 0
    record = json.loads((tmp_path / "flip.json").read_text())
    assert record["env"] == env and record["n_states"] == 500 and set(record["scores"]) >= {"score_mean"}

    run_dir = tmp_path / "run"
    train = ["train", "--env", env, "--hyperparams", str(hyperparams), "--run_dir", str(run_dir), "--quiet", *trust]
    assert main(train) == 0
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert config["gym_packages"] == [name] and config["hyperparams"]["prior"] == f"{name}:FlipTheBits"
    rows = (run_dir / "scores.csv").read_text().splitlines()
    final_success = float(rows[-1].split(",")[2])
    assert final_success >= 0.8, rows  # pulled toward a controller that solves the task
    evaluated = _cli("evaluate", str(run_dir / "final_model.zip"), "--n_eval_episodes", "5", "--json", *trust)
    assert evaluated.returncode == 0, evaluated.stderr
    assert json.loads(evaluated.stdout)["env"] == env
