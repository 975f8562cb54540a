"""Key and type validation of hyperparameters, run specs and hyperparameter files (sb3_kreg.config.hyperparams,
sb3_kreg.config.spec)."""

from __future__ import annotations

import pytest
import yaml
from _tiny import PENDULUM, TINY, write_pendulum_prior

import sb3_kreg.common.prior as prior_module
from sb3_kreg.config import (
    HYPERPARAMS_DIR,
    ConfigError,
    LinearSchedule,
    RunSpec,
    check_hyperparams,
    load_hyperparams,
    load_yaml,
    make_spec,
    model_kwargs,
    parse_literal,
)

# --- keys and types -----------------------------------------------------------------------------------


def test_unknown_key_suggests_the_closest():
    with pytest.raises(ConfigError, match=r"unknown key 'kreg_cof'; did you mean 'kreg_coef'\?"):
        check_hyperparams("kreg_ddpg", {**TINY, "kreg_cof": 0.1}, PENDULUM)
    with pytest.raises(ConfigError, match=r"unknown key 'n_timestep'; did you mean 'n_timesteps'\?"):
        check_hyperparams("kreg_ddpg", {"n_timestep": 100}, PENDULUM)


def test_ddpg_has_no_regularizer_keys():
    stock = {key: value for key, value in TINY.items() if key != "critic_loss"}
    with pytest.raises(ConfigError, match=r"unknown key 'kreg_coef'.*DDPG.*argument of algo 'kreg_ddpg'"):
        check_hyperparams("ddpg", stock, PENDULUM)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("gamma", "high", r"gamma: expected float, got str 'high'"),
        ("learning_rate", "1e-3", r"YAML reads 1e-3 as a string"),
        ("buffer_size", 1.5, r"buffer_size: expected int, got float 1.5"),
        ("init_from_prior", "yes", r"init_from_prior: expected bool"),
        ("policy_kwargs", [400, 300], r"policy_kwargs: expected a mapping or null"),
        (
            "replay_buffer_class",
            "my_module:MyBuffer",
            r"replay_buffer_class: expected one of \['DictReplayBuffer', 'HerReplayBuffer', 'ReplayBuffer'\] or null, "
            r"got str 'my_module:MyBuffer'",
        ),
        ("n_timesteps", -5, r"n_timesteps: expected an int >= 1"),
        ("noise_type", "gaussian", r"noise_type: expected one of \['normal', 'ornstein-uhlenbeck'\]"),
        ("train_freq", [1, 2, 3], r"train_freq: expected int or a list \[int, str\]"),
        ("env_kwargs", "mass_scale=0.5", r"env_kwargs: expected a mapping"),
    ],
)
def test_wrong_type_names_key_and_expectation(key, value, message):
    with pytest.raises(ConfigError, match=message):
        check_hyperparams("kreg_ddpg", {**TINY, key: value}, PENDULUM)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("seed", 3, "set per run"),
        ("env", "Pendulum-v1", "is the env id"),
        ("tensorboard_log", "tb", "set by the runner"),
        ("action_noise", None, "noise_type and noise_std"),
        ("frame_stack", 4, "not supported"),
        ("callback", "x", "unknown callback 'x'"),
        ("normalize", True, "only normalize: false"),
        ("n_envs", 0, "expected an int >= 1"),
    ],
)
def test_reserved_and_unsupported_keys(key, value, message):
    with pytest.raises(ConfigError, match=message):
        check_hyperparams("kreg_ddpg", {**TINY, key: value}, PENDULUM)


def test_cross_key_checks():
    with pytest.raises(ConfigError, match="not a multiple of epoch_steps"):
        check_hyperparams("kreg_ddpg", {**TINY, "n_timesteps": 650}, PENDULUM)
    without_score = {k: v for k, v in TINY.items() if k != "score"}
    with pytest.raises(ConfigError, match="score is missing"):
        check_hyperparams("kreg_ddpg", without_score, PENDULUM)
    with pytest.raises(ConfigError, match="unknown policy 'MlpPolicyy'; did you mean 'MlpPolicy'"):
        check_hyperparams("kreg_ddpg", {**TINY, "policy": "MlpPolicyy"}, PENDULUM)
    with pytest.raises(ConfigError, match="need a demonstrator"):
        check_hyperparams("kreg_ddpg", {**TINY, "demonstrations": 10}, PENDULUM)
    with pytest.raises(ConfigError, match="exceed buffer_size"):
        check_hyperparams("kreg_ddpg", {**TINY, "demonstrations": 10**6, "demonstrator": "bipedal_heuristic"}, PENDULUM)
    with pytest.raises(ConfigError, match="unknown score"):
        check_hyperparams("kreg_ddpg", {**TINY, "score": "nope"}, PENDULUM)


def test_missing_prior_file_and_shipped_name(tmp_path, monkeypatch):
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", tmp_path / "no-priors")
    with pytest.raises(ConfigError, match=r"prior file '.*missing.zip' does not exist"):
        check_hyperparams("kreg_ddpg", {**TINY, "prior": str(tmp_path / "missing.zip")}, PENDULUM)
    with pytest.raises(ConfigError, match=r"shipped prior 'walker-original-mass' is not installed"):
        check_hyperparams("kreg_ddpg", {**TINY, "prior": "walker-original-mass"}, PENDULUM)


def test_normalized_values_and_model_kwargs(tmp_path):
    prior = write_pendulum_prior(tmp_path)
    hp = check_hyperparams(
        "kreg_ddpg",
        {
            **TINY,
            "n_timesteps": 2e3,
            "train_freq": "(1, 'episode')",
            "learning_rate": "lin_1e-3",
            "prior": str(prior),
            "policy_kwargs": "dict(net_arch=[16], activation_fn=nn.Tanh)",
        },
        PENDULUM,
    )
    assert hp["n_timesteps"] == 2000 and isinstance(hp["n_timesteps"], int)
    assert hp["train_freq"] == [1, "episode"]
    assert hp["policy_kwargs"] == {"net_arch": [16], "activation_fn": "nn.Tanh"}
    assert hp["epoch_steps"] == 200 and hp["eval_seed"] == 1_000_000  # defaults filled in
    yaml.safe_dump(hp)  # plain data
    spec = make_spec("kreg_ddpg", PENDULUM, 0, [("test", hp)])
    kwargs = model_kwargs(spec, n_actions=1)
    import torch.nn as nn
    from stable_baselines3.common.noise import NormalActionNoise

    assert kwargs["train_freq"] == (1, "episode")
    assert kwargs["learning_rate"] == LinearSchedule(1e-3) and kwargs["learning_rate"](0.5) == 5e-4
    assert kwargs["policy_kwargs"]["activation_fn"] is nn.Tanh
    assert isinstance(kwargs["action_noise"], NormalActionNoise)
    assert not {"n_timesteps", "epoch_steps", "score", "noise_type", "env_kwargs"} & set(kwargs)
    assert spec.prior_sha256 is not None and len(spec.prior_sha256) == 64


def test_run_spec_round_trip(tmp_path):
    spec = make_spec("kreg_ddpg", PENDULUM, 3, [("a", TINY), ("b", {"env_kwargs": {"mass_scale": 0.5}})], {"x": 1})
    path = tmp_path / "config.yml"
    path.write_text(spec.to_yaml())
    loaded = RunSpec.from_file(path)
    assert loaded.identity() == spec.identity() and loaded.origin == {"x": 1}
    other = make_spec("kreg_ddpg", PENDULUM, 3, [("a", {**TINY, "gamma": 0.9})])
    assert any(diff.startswith("gamma:") for diff in spec.differences(other))


def test_unknown_env_id_suggests():
    with pytest.raises(ConfigError, match=r"unknown env id 'sb3_kreg/PendulumMas-v0'; did you mean"):
        make_spec("kreg_ddpg", "sb3_kreg/PendulumMas-v0", 0, [("x", TINY)])


def test_hyperparams_file_without_the_env(tmp_path):
    path = tmp_path / "h.yml"
    path.write_text(yaml.safe_dump({"Pendulum-v1": TINY}))
    with pytest.raises(ConfigError, match=r"no entry for env id 'Pendulum-v0'.*did you mean 'Pendulum-v1'"):
        load_hyperparams(path, "Pendulum-v0")


# --- shipped files ------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["kreg_ddpg", "ddpg"])
def test_shipped_hyperparams_validate(algo, shipped_walker_priors):
    data = load_yaml(HYPERPARAMS_DIR / f"{algo}.yml")
    for env_id in data:
        spec = make_spec(algo, env_id, 0, [(env_id, load_hyperparams(HYPERPARAMS_DIR / f"{algo}.yml", env_id))])
        assert spec.hyperparams["n_timesteps"] > 0
    walker = load_hyperparams(HYPERPARAMS_DIR / f"{algo}.yml", "sb3_kreg/BipedalWalkerHalfMass-v0")
    # rl-zoo3's DDPG entry for BipedalWalker-v3, with the paper's gamma
    assert walker["gamma"] == 0.99 and walker["buffer_size"] == 200_000 and walker["learning_starts"] == 10_000
    assert walker["noise_type"] == "normal" and walker["noise_std"] == 0.1 and walker["learning_rate"] == 1e-3
    assert parse_literal(walker["policy_kwargs"]) == {"net_arch": [400, 300]}


def test_top_level_hyperparams_folder_is_the_shipped_one():
    from pathlib import Path

    top = Path(__file__).resolve().parent.parent / "hyperparams"
    assert (top / "kreg_ddpg.yml").read_text() == (HYPERPARAMS_DIR / "kreg_ddpg.yml").read_text()
