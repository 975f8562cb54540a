"""Experiment files: the shipped ones, bad ones, pre-registered analyses (sb3_kreg.config.experiment)."""

from __future__ import annotations

import pytest
import yaml
from _tiny import PENDULUM, TINY, write_pendulum_prior

import sb3_kreg.common.prior as prior_module
from sb3_kreg.config import EXPERIMENTS_DIR, ConfigError, load_experiment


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
    from sb3_kreg.studies.sweep import plan_sweep, write_sweep_files

    prior = write_pendulum_prior(tmp_path)
    experiment = load_experiment(write_tiny_experiment(tmp_path, prior, analysis=ANALYSIS))
    assert experiment.analysis == {**ANALYSIS, "test": "permutation+welch", "alpha": 0.05, "order": "fixed"}
    root = tmp_path / "sweep"
    write_sweep_files(experiment, "cpu", root, plan_sweep(experiment, "cpu", root))
    assert yaml.safe_load((root / "sweep.yml").read_text())["analysis"]["primary"] == "mean_score"
    bad = {
        "primary": ("mean_scor", "unknown metric 'mean_scor'; did you mean 'mean_score'?"),
        "comparisons": (["reference"], "is not an arm other than the reference"),
        "stages": ([20, 10], "expected increasing runs per arm"),
        "registered": ("yesterday", "expected a date YYYY-MM-DD"),
        "alpha": (0.9, "expected a number in (0, 0.5]"),
        "order": ("adaptive", "order: expected one of ['fixed'], got 'adaptive'"),
        "secondary": ("asymptotic", "secondary: expected a list of metrics in testing order"),
    }
    for key, (value, message) in bad.items():
        path = write_tiny_experiment(tmp_path, prior, analysis={**ANALYSIS, key: value})
        with pytest.raises(ConfigError, match="analysis") as info:
            load_experiment(path)
        assert message in str(info.value), str(info.value)


def test_a_retention_endpoint_needs_arms_that_start_from_their_prior(tmp_path):
    """Checked when the sweep is planned, before any run, not found at the first look."""
    from _tiny import write_tiny_experiment

    from sb3_kreg.config import load_experiment
    from sb3_kreg.studies.sweep import plan_sweep

    prior = write_pendulum_prior(tmp_path)
    retention = {"registered": "2026-12-24", "comparisons": [{"arm": "kreg", "primary": "retention"}]}
    experiment = load_experiment(write_tiny_experiment(tmp_path, prior, analysis=retention))
    with pytest.raises(ConfigError, match="on retention, but the runs of 'kreg' do not start from their prior"):
        plan_sweep(experiment, "cpu", tmp_path / "sweep", build=False)
    assert not (tmp_path / "sweep").exists()


def test_the_keep_prior_confirmatory_study_is_the_screens_pick_and_its_controls():
    """keep-prior: the second screen's td3-bc arm at 150k steps, beside KRegTD3 fine-tuning and learning from
    scratch, 10 seeds each, and the registered comparisons (retention against fine-tune, the mean score against
    the reference)."""
    import yaml

    from sb3_kreg.config.experiment import comparison_plan

    experiment = load_experiment("keep-prior")
    runs = experiment.runs("cpu")
    assert len(runs) == 30 and {spec.algo for _, _, spec in runs} == {"kreg_td3"}
    assert {spec.hyperparams["n_timesteps"] for _, _, spec in runs} == {150_000}
    screen = yaml.safe_load((EXPERIMENTS_DIR / "keep-prior-critic-screen.yml").read_text())["arms"]["td3-bc"]
    picked = experiment.spec("td3-bc", 0).hyperparams
    assert {key: picked[key] for key in screen if key not in ("label", "algo", "n_timesteps")} == {
        key: value for key, value in screen.items() if key not in ("label", "algo", "n_timesteps")
    }
    reference = experiment.spec("reference", 0).hyperparams
    assert reference["prior"] is None and not reference.get("init_from_prior") and reference["kreg_coef"] == 0.0
    plan = comparison_plan(experiment.analysis, "analysis", list(experiment.arms), experiment.reference)
    assert plan == [("td3-bc", "fine-tune", ("retention",)), ("td3-bc", "reference", ("mean_score",))]
