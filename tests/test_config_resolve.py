"""Config resolution without the command line (sb3_kreg.config.resolve): plain values in, a spec and run folder
(or a model's evaluation settings) out, as ``sb3-kreg train`` and ``evaluate`` resolve them."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_kreg.config import ConfigError
from sb3_kreg.config.resolve import (
    MAIN_JOB,
    command_line_overrides,
    eval_settings,
    resolve_train,
    short_hash,
    zoo_assignment,
)
from sb3_kreg.evaluation_defaults import DEFAULT_EVAL_SEED


def test_no_config_source_resolves_the_main_job(tmp_path):
    target = resolve_train(root=tmp_path)
    assert target.run_dir == tmp_path / "fig2-cpu" / "kreg-0.1" / "seed-0"
    assert target.main_job is not None and target.main_job.startswith("the main job")
    assert (target.spec.algo, target.spec.env, target.spec.seed) == (
        "kreg_ddpg",
        "sb3_kreg/BipedalWalkerHalfMass-v0",
        0,
    )
    assert target.spec.origin["experiment"] == MAIN_JOB["experiment"]
    assert target.spec.origin["arm"] == MAIN_JOB["arm"] and target.spec.origin["preset"] == MAIN_JOB["preset"]
    assert target.spec.hyperparams["kreg_coef"] == 0.1
    assert target.spec.prior_sha256 is not None


def test_overrides_are_the_top_layer_of_the_main_job(tmp_path):
    overrides = command_line_overrides(set_values=["gamma=0.9"], n_timesteps=10_000, kreg_coef=0.5)
    target = resolve_train(overrides, root=tmp_path, seed=3)
    assert target.run_dir == tmp_path / "fig2-cpu" / "kreg-0.1" / "seed-3"
    hp = target.spec.hyperparams
    assert (hp["gamma"], hp["n_timesteps"], hp["kreg_coef"], target.spec.seed) == (0.9, 10_000, 0.5, 3)


def test_command_line_overrides_merge_every_spelling():
    overrides = command_line_overrides(
        set_values=["env_kwargs=dict(mass_scale=2.0, hardcore=False)", "tau=0.5"],
        params=["tau:0.01", "gamma=0.9"],
        eval_freq=100,
        device="cpu",
        env_kwargs=["mass_scale=0.7"],
        mass_scale=0.5,
        prior="null",
    )
    assert overrides == {
        "env_kwargs": {"mass_scale": 0.5, "hardcore": False},
        "tau": 0.01,
        "gamma": 0.9,
        "epoch_steps": 100,
        "device": "cpu",
        "prior": None,
    }
    assert command_line_overrides() == {}
    assert (zoo_assignment("tau:0.01"), zoo_assignment("a=b:c"), zoo_assignment("gamma")) == (
        "tau=0.01",
        "a=b:c",
        "gamma",
    )


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"eval_freq": 0}, "--eval-freq: expected an int >= 1"),
        ({"tensorboard_log": "tb"}, "-tb/--tensorboard-log tb: sb3-kreg train writes the TensorBoard log"),
        ({"set_values": ["gamma"]}, "--set"),
    ],
)
def test_command_line_overrides_refuse_bad_values(options, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        command_line_overrides(**options)


def test_an_env_id_derives_its_folder_from_the_config_hash(tmp_path):
    target = resolve_train({"n_timesteps": 2000}, root=tmp_path, env="Pendulum-v1", algo="kreg_td3", seed=2)
    assert (target.spec.algo, target.spec.env, target.main_job) == ("kreg_td3", "Pendulum-v1", None)
    assert target.run_dir == tmp_path / "Pendulum-v1" / f"kreg_td3-{short_hash(target.spec)}" / "seed-2"
    other_seed = resolve_train({"n_timesteps": 2000}, root=tmp_path, env="Pendulum-v1", algo="kreg_td3", seed=5)
    assert short_hash(other_seed.spec) == short_hash(target.spec)  # the seeds of one config share a folder
    assert resolve_train(root=tmp_path, env="Pendulum-v1").spec.algo == "kreg_ddpg"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"arm": "kreg-0.1"}, "--arm and --preset need --experiment"),
        ({"algo": "kreg_td3"}, "--algo needs --env"),
        ({"experiment": "fig2"}, "--experiment fig2 needs --arm"),
        ({"experiment": "fig2", "arm": "kreg-0.1", "env": "Pendulum-v1"}, "--algo, --env and --hyperparams come from"),
        ({"hyperparams": "x.yml"}, "the main job .* cannot start: --algo, --env and --hyperparams come from"),
    ],
)
def test_conflicting_sources_are_refused(tmp_path, options, message):
    with pytest.raises(ConfigError, match=message):
        resolve_train(root=tmp_path, **options)


def test_a_stored_run_config_is_trained_again(tmp_path):
    first = resolve_train({"n_timesteps": 2000}, root=tmp_path, env="Pendulum-v1")
    first.run_dir.mkdir(parents=True)
    (first.run_dir / "config.yml").write_text(first.spec.to_yaml())
    again = resolve_train(run_dir=first.run_dir)
    assert again.spec.identity() == first.spec.identity() and again.run_dir == first.run_dir
    reseeded = resolve_train(run_dir=first.run_dir, seed=7)
    assert reseeded.spec.seed == 7 and reseeded.spec.hyperparams == first.spec.hyperparams


def test_eval_settings_take_the_run_config_under_the_options():
    run_config = {
        "algo": "kreg_ddpg",
        "env": "sb3_kreg/BipedalWalkerMass-v0",
        "hyperparams": {"env_kwargs": {"mass_scale": 0.5}, "eval_seed": 7},
        "gym_packages": [],
    }
    model = Path("run/final_model.zip")
    settings = eval_settings(run_config, model, env_kwargs={"hardcore": False})
    assert (settings.algo, settings.env, settings.score, settings.eval_seed) == (
        "kreg_ddpg",
        "sb3_kreg/BipedalWalkerMass-v0",
        "bipedal",
        7,
    )
    assert settings.env_kwargs == {"mass_scale": 0.5, "hardcore": False}
    other = eval_settings(
        run_config, model, env="Pendulum-v1", score="normalized_return", score_kwargs={"low": 0, "high": 1}, eval_seed=3
    )
    assert other.env_kwargs == {} and (other.score, other.eval_seed) == ("normalized_return", 3)
    assert eval_settings(None, model, env="Pendulum-v1", score="success").eval_seed == DEFAULT_EVAL_SEED
    with pytest.raises(ConfigError, match="--env is needed: 'run/final_model.zip' is not in a run folder"):
        eval_settings(None, model)
    with pytest.raises(ConfigError, match="--n_eval_episodes: expected an int >= 1, got 0"):
        eval_settings(run_config, model, n_eval_episodes=0)
    with pytest.raises(ConfigError, match="--score: "):
        eval_settings(run_config, model, score="no_such_score")


def test_another_runs_config_trains_into_a_derived_folder(tmp_path):
    first = resolve_train({"n_timesteps": 2000}, root=tmp_path, env="Pendulum-v1")
    config = tmp_path / "elsewhere.yml"
    config.write_text(first.spec.to_yaml())
    again = resolve_train(root=tmp_path, config=str(config), seed=4)
    assert (again.spec.env, again.spec.seed, again.spec.origin["config"]) == ("Pendulum-v1", 4, str(config))
    assert again.run_dir == tmp_path / "Pendulum-v1" / f"kreg_ddpg-{short_hash(again.spec)}" / "seed-4"
    assert short_hash(again.spec) == short_hash(first.spec)
