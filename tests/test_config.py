"""Hyperparameter files, literal parsing, key and type validation, experiment files."""

from __future__ import annotations

import pytest
import yaml
from _tiny import PENDULUM, TINY, write_pendulum_prior, write_walker_priors

import sb3_kreg.common.prior as prior_module
from sb3_kreg.config import (
    EXPERIMENTS_DIR,
    HYPERPARAMS_DIR,
    ConfigError,
    LinearSchedule,
    RunSpec,
    check_hyperparams,
    load_experiment,
    load_hyperparams,
    load_yaml,
    make_spec,
    model_kwargs,
    parse_assignment,
    parse_literal,
)


@pytest.fixture
def shipped_walker_priors(tmp_path, monkeypatch):
    """Pretend the walker priors are shipped (they are trained by another issue)."""
    folder = write_walker_priors(tmp_path / "priors")
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", folder)
    return folder


# --- literals -----------------------------------------------------------------------------------------


def test_parse_literal_zoo_strings():
    assert parse_literal("dict(net_arch=[400, 300])") == {"net_arch": [400, 300]}
    assert parse_literal("dict(net_arch=dict(pi=[64], qf=[400, 300]), log_std_init=-2.5)") == {
        "net_arch": {"pi": [64], "qf": [400, 300]},
        "log_std_init": -2.5,
    }
    assert parse_literal("dict(activation_fn=th.nn.Tanh, optimizer_class=th.optim.AdamW)") == {
        "activation_fn": "nn.Tanh",
        "optimizer_class": "th.optim.AdamW",
    }
    assert parse_literal("(1, 'episode')") == [1, "episode"]
    assert parse_literal("{'a': None, 'b': True}") == {"a": None, "b": True}


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('echo hacked')",
        "dict(x=os.system)",
        "dict(x=open('f'))",
        "lambda: 0",
        "dict(**other)",
        "[1] * 3",
        "dict(x=nn.Module)",
    ],
)
def test_parse_literal_refuses_code(text):
    with pytest.raises(ConfigError, match="only literals"):
        parse_literal(text, "policy_kwargs")


def test_parse_literal_syntax_error_names_the_value():
    with pytest.raises(ConfigError, match=r"policy_kwargs: cannot parse 'dict\(net_arch=\[400, 300\)'"):
        parse_literal("dict(net_arch=[400, 300)", "policy_kwargs")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("kreg_coef=0.1", ("kreg_coef", 0.1)),
        ("learning_rate=1e-3", ("learning_rate", 1e-3)),
        ("buffer_size=1000", ("buffer_size", 1000)),
        ("init_from_prior=true", ("init_from_prior", True)),
        ("prior=null", ("prior", None)),
        ("policy_kwargs=dict(net_arch=[16])", ("policy_kwargs", {"net_arch": [16]})),
        ("train_freq=[1, episode]", ("train_freq", [1, "episode"])),
        ("score=normalized_return", ("score", "normalized_return")),
    ],
)
def test_parse_assignment(text, expected):
    assert parse_assignment(text) == expected


def test_parse_assignment_needs_a_key():
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_assignment("0.1")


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
        ("replay_buffer_class", "ReplayBuffer", r"replay_buffer_class: expected a class"),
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


def test_invalid_yaml_names_line(tmp_path):
    path = tmp_path / "bad.yml"
    path.write_text("Pendulum-v1:\n  gamma: [0.9\n  tau: 1\n")
    with pytest.raises(ConfigError, match=r"bad.yml: invalid YAML at line \d+, column \d+"):
        load_yaml(path)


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


@pytest.mark.parametrize(
    ("name", "runs_cpu", "runs_paper"), [("fig2", 35, 60), ("fig3", 15, 30), ("fig4", 10, 20), ("fig2-td3", 10, 20)]
)
def test_shipped_experiments_expand(name, runs_cpu, runs_paper, shipped_walker_priors):
    experiment = load_experiment(name)
    assert experiment.default_preset == "cpu"
    cpu, paper = experiment.runs("cpu"), experiment.runs("paper")
    assert (len(cpu), len(paper)) == (runs_cpu, runs_paper)
    for _arm, _seed, spec in cpu:
        hp = spec.hyperparams
        assert hp["gamma"] == 0.99 and hp["critic_loss"] == "huber"
        assert hp["buffer_size"] >= hp["n_timesteps"] + hp["demonstrations"]  # the cut buffer never fills
    for _arm, _seed, spec in paper:
        assert spec.hyperparams["n_timesteps"] == 1_000_000 and spec.hyperparams["n_eval_episodes"] == 10
    assert (EXPERIMENTS_DIR / f"{name}.yml").is_file()


def test_fig2_arms_are_the_paper_lambdas(shipped_walker_priors):
    experiment = load_experiment("fig2")
    coefs = {arm: experiment.spec(arm, 0).hyperparams["kreg_coef"] for arm in experiment.preset("paper").arms}
    assert coefs == {
        "reference": 0.0,
        "kreg-1": 1.0,
        "kreg-0.1": 0.1,
        "kreg-0.01": 0.01,
        "kreg-0.001": 0.001,
        "kreg-0.0001": 0.0001,
    }
    assert experiment.spec("reference", 0).hyperparams.get("prior") is None
    assert experiment.spec("kreg-0.1", 0).hyperparams["prior"] == "walker-original-mass"
    fine_tune = experiment.spec("fine-tune", 0).hyperparams
    assert fine_tune["init_from_prior"] is True and fine_tune["kreg_coef"] == 0.0
    # The paper's numbers stay out of the runs' hyperparameters.
    assert experiment.arm_paper("kreg-0.1") == {
        "figure": "Fig. 2c",
        "threshold": 0.9,
        "time_to_threshold": 148,
        "asymptotic_delta": 0.13,
        "min_asymptotic_delta": 0.29,
        "claim": "the best λ; average minimum score ≈ 0.95 around epoch 370",
    }
    assert "paper" not in experiment.spec("kreg-0.1", 0).hyperparams and experiment.arm_paper("fine-tune") == {}
    numbers = {arm: {k: v for k, v in experiment.arm_paper(arm).items() if k != "claim"} for arm in experiment.arms}
    assert numbers == {
        "reference": {"figure": "Fig. 2a", "threshold": 0.9, "time_to_threshold": "never"},
        "kreg-1": {"figure": "Fig. 2b", "asymptotic": 0.66},
        "kreg-0.1": {k: v for k, v in experiment.arm_paper("kreg-0.1").items() if k != "claim"},
        "kreg-0.01": {"figure": "Fig. 2d"},
        "kreg-0.001": {"figure": "Fig. 2e", "asymptotic_delta": 0.01},
        "kreg-0.0001": {"figure": "Fig. 2f", "asymptotic_delta": 0.01},
        "fine-tune": {},
    }
    fig3 = load_experiment("fig3")
    times = {arm: (fig3.arm_paper(arm)["threshold"], fig3.arm_paper(arm)["time_to_threshold"]) for arm in fig3.arms}
    assert times == {"reference": (0.8, "never"), "demonstrations": (0.8, 51), "kreg-0.1": (0.8, 340)}
    demo = fig3.spec("demonstrations", 0).hyperparams
    assert demo["demonstrations"] == 10_000 and demo["learning_starts"] == 0
    assert fig3.spec("kreg-0.1", 0).hyperparams["prior"] == "walker-half-mass"


def test_shipped_experiments_need_the_shipped_priors(tmp_path, monkeypatch):
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", tmp_path / "no-priors")
    with pytest.raises(ConfigError, match="walker-original-mass' is not installed"):
        load_experiment("fig2").runs("cpu")


def _experiment(tmp_path, data):
    path = tmp_path / "e.yml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"aarms": {}}, r"unknown key 'aarms'; did you mean 'arms'"),
        ({"arms": {"a": {"kreg_cof": 1.0}}}, r"arms: a: unknown key 'kreg_cof'; did you mean 'kreg_coef'"),
        ({"arms": {"a": {"gamma": "x"}}}, r"arms: a: gamma: expected float"),
        ({"presets": {"cpu": {"seeds": 0}}}, r"presets: cpu: seeds: expected a number of seeds >= 1"),
        ({"presets": {"cpu": {"arms": ["b"]}}}, r"presets: cpu: arms: unknown arm 'b'"),
        ({"reference": "ref"}, r"reference: unknown arm 'ref'"),
        ({"env": "Pendulum-v9"}, r"unknown env id 'Pendulum-v9'"),
        ({"arms": {"a": {"prior": "/nonexistent/prior.zip", "kreg_coef": 0.1}}}, r"prior file .* does not exist"),
        ({"arms": {"a": {"paper": {"asymptotc": 0.5}}}}, r"arms: a: paper: unknown key 'asymptotc'; did you mean"),
        ({"arms": {"a": {"paper": {"time_to_threshold": 0}}}}, r"paper: time_to_threshold: expected an epoch >= 1"),
        ({"arms": {"a": {"paper": {"time_to_threshold": True}}}}, r"time_to_threshold: expected an epoch >= 1 .*True"),
        ({"arms": {"a": {"paper": {"time_to_threshold": 148}}}}, r"paper: time_to_threshold needs the threshold"),
        ({"arms": {"a": {"paper": {"threshold": 9}}}}, r"paper: threshold: expected a number in \[0, 1\], got 9"),
        ({"arms": {"a": {"paper": {"asymptotic_delta": -2}}}}, r"asymptotic_delta: expected a number in \[-1, 1\]"),
        ({"arms": {"a": {"paper": {"figure": 2}}}}, r"paper: figure: expected a non-empty string, got int 2"),
        ({"arms": {"a": {"paper": {"asymptotic": 1.3}}}}, r"paper: asymptotic: expected a number in \[0, 1\], got 1.3"),
        ({"arms": {"a": {"paper": {"claim": 3}}}}, r"paper: claim: expected a non-empty string, got int 3"),
        ({"arms": {"a": {"paper": "Fig. 2"}}}, r"arms: a: paper: expected a mapping"),
    ],
)
def test_bad_experiment_files(tmp_path, change, message):
    base = {
        "env": PENDULUM,
        "hyperparams": TINY,
        "hyperparams_file": str(tmp_path / "h.yml"),
        "presets": {"cpu": {"seeds": 1}},
        "arms": {"a": {}},
    }
    (tmp_path / "h.yml").write_text(yaml.safe_dump({PENDULUM: {"n_timesteps": 200, "epoch_steps": 200}}))
    with pytest.raises(ConfigError, match=message):
        load_experiment(_experiment(tmp_path, {**base, **change})).runs()


def test_fig2_td3_differs_from_fig2_only_in_the_algorithm(shipped_walker_priors):
    fig2, td3 = load_experiment("fig2"), load_experiment("fig2-td3")
    for arm in ("reference", "kreg-0.1"):
        ddpg_spec, td3_spec = fig2.spec(arm, 2), td3.spec(arm, 2)
        assert (ddpg_spec.algo, td3_spec.algo) == ("kreg_ddpg", "kreg_td3")
        assert td3_spec.hyperparams == ddpg_spec.hyperparams and td3_spec.env == ddpg_spec.env


ANALYSIS = {
    "registered": "2026-12-16",
    "primary": "mean_score",
    "secondary": ["asymptotic", "min_asymptotic"],
    "comparisons": ["kreg"],
    "stages": [10, 20],
}


def test_preregistered_analysis_is_validated_and_recorded(tmp_path):
    from _tiny import write_tiny_experiment

    from sb3_kreg.config import load_experiment
    from sb3_kreg.sweep import plan_sweep, write_sweep_files

    prior = write_pendulum_prior(tmp_path)
    experiment = load_experiment(write_tiny_experiment(tmp_path, prior, analysis=ANALYSIS))
    assert experiment.analysis == {**ANALYSIS, "test": "permutation+welch", "alpha": 0.05}
    root = tmp_path / "sweep"
    write_sweep_files(experiment, "cpu", root, plan_sweep(experiment, "cpu", root))
    assert yaml.safe_load((root / "sweep.yml").read_text())["analysis"]["primary"] == "mean_score"
    bad = {
        "primary": ("mean_scor", "unknown metric 'mean_scor'; did you mean 'mean_score'?"),
        "comparisons": (["reference"], "is not an arm other than the reference"),
        "stages": ([20, 10], "expected increasing runs per arm"),
        "registered": ("yesterday", "expected a date YYYY-MM-DD"),
        "alpha": (0.9, "expected a number in (0, 0.5]"),
    }
    for key, (value, message) in bad.items():
        path = write_tiny_experiment(tmp_path, prior, analysis={**ANALYSIS, key: value})
        with pytest.raises(ConfigError, match="analysis") as info:
            load_experiment(path)
        assert message in str(info.value), str(info.value)
