"""Literal parsing, command-line assignments and YAML errors (sb3_kreg.config.values)."""

from __future__ import annotations

import pytest

from sb3_kreg.config import ConfigError, load_yaml, parse_assignment, parse_literal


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


def test_invalid_yaml_names_line(tmp_path):
    path = tmp_path / "bad.yml"
    path.write_text("Pendulum-v1:\n  gamma: [0.9\n  tau: 1\n")
    with pytest.raises(ConfigError, match=r"bad.yml: invalid YAML at line \d+, column \d+"):
        load_yaml(path)


def test_the_config_package_keeps_the_names_of_the_config_module():
    import sb3_kreg.config as config

    names = [
        "PACKAGE_DIR",
        "HYPERPARAMS_DIR",
        "EXPERIMENTS_DIR",
        "ALGOS",
        "DEMONSTRATORS",
        "NOISE_TYPES",
        "ConfigError",
        "ALLOWED_CLASSES",
        "parse_literal",
        "parse_assignment",
        "load_yaml",
        "algo_class",
        "RESERVED_KEYS",
        "UNSUPPORTED_KEYS",
        "LinearSchedule",
        "RUN_KEYS",
        "RUN_DEFAULTS",
        "check_env_id",
        "SCORE_CALLBACK",
        "DEMONSTRATION_CALLBACK",
        "CALLBACK_KEYS",
        "flatten_callbacks",
        "check_hyperparams",
        "RunSpec",
        "resolve_hyperparams_path",
        "load_hyperparams",
        "make_spec",
        "model_kwargs",
        "Preset",
        "EXPERIMENT_KEYS",
        "ANALYSIS_METRICS",
        "ANALYSIS_KEYS",
        "ANALYSIS_TESTS",
        "PRESET_KEYS",
        "ARM_RESERVED_KEYS",
        "PAPER_KEYS",
        "ROBUSTNESS_KEYS",
        "SELECT_RULES",
        "Experiment",
        "resolve_experiment_path",
        "load_experiment",
    ]
    assert [name for name in names if not hasattr(config, name)] == []
    assert set(config.__all__) <= set(dir(config))
    assert (config.PACKAGE_DIR / "version.txt").is_file() and (config.HYPERPARAMS_DIR / "kreg_ddpg.yml").is_file()
    assert (config.EXPERIMENTS_DIR / "fig2.yml").is_file()
