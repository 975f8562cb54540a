"""``sb3-kreg zoo``: rl-zoo3's train, enjoy and Optuna tuning with kreg_ddpg and kreg_td3 (tiny Pendulum budgets)."""

import contextlib
import importlib.util
import io
import sys
from pathlib import Path

import pytest
import yaml
from stable_baselines3 import DDPG
from stable_baselines3.common.utils import LinearSchedule

from sb3_kreg import KRegDDPG
from sb3_kreg.cli import main
from sb3_kreg.config import CALLBACK_KEYS, HYPERPARAMS_DIR, RUN_KEYS

needs_zoo = pytest.mark.skipif(
    importlib.util.find_spec("rl_zoo3") is None or importlib.util.find_spec("optuna") is None,
    reason="rl-zoo3 and optuna are not installed (pip install -e '.[zoo]')",
)

NET = "policy_kwargs:dict(net_arch=[16])"
#: Keys rl-zoo3 reads from a hyperparameter entry itself (the rest go to the constructor).
ZOO_OWN_KEYS = {"n_timesteps", "policy", "n_envs", "normalize", "env_kwargs", "noise_type", "noise_std"}


@pytest.fixture(scope="module")
def prior(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("prior") / "prior.zip"
    DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=0).save(path)
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, prior) -> Path:
    """A zoo log folder: ``sb3-kreg zoo train`` with a prior and λ = lin_0.1, 300 steps."""
    if importlib.util.find_spec("rl_zoo3") is None:
        pytest.skip("rl-zoo3 is not installed (pip install -e '.[zoo]')")
    logs = tmp_path_factory.mktemp("zoo") / "logs"
    args = ["-n", "300", "-f", str(logs), "--eval-freq", "-1", "--seed", "0", "-params", "learning_starts:100"]
    args += ["batch_size:32", NET, f"prior:'{prior}'", "kreg_coef:'lin_0.1'"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["zoo", "train", "--algo", "kreg_ddpg", "--env", "Pendulum-v1", *args]) == 0
    return logs


@needs_zoo
def test_zoo_train_writes_the_zoos_log_layout(trained):
    """``trained`` ran ``sb3-kreg zoo train`` through the command's own entry point (what the console script calls)."""
    run = trained / "kreg_ddpg" / "Pendulum-v1_1"
    for name in ("Pendulum-v1.zip", "0.monitor.csv", "Pendulum-v1/config.yml", "Pendulum-v1/args.yml"):
        assert (run / name).is_file(), name
    config = dict(yaml.load((run / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert config["kreg_coef"] == "lin_0.1" and config["critic_loss"] == "huber"
    assert not set(config) & {"epoch_steps", "score", "n_eval_episodes"}
    assert config["callback"] == [
        {
            "sb3_kreg.callbacks.ScoreCallback": {
                "epoch_steps": 1000,
                "n_eval_episodes": 5,
                "score": "normalized_return",
                "score_kwargs": {"low": -1600, "high": -150},
            }
        }
    ]

    model = KRegDDPG.load(run / "Pendulum-v1.zip")
    assert model.kreg is not None and model.num_timesteps == 300
    assert isinstance(model.kreg_coef, LinearSchedule)
    assert model.kreg_coef(1.0) == pytest.approx(0.1) and model.kreg_coef(0.5) == pytest.approx(0.05)


@needs_zoo
def test_zoo_enjoy_plays_the_trained_model(trained, capsys):
    args = ["--algo", "kreg_ddpg", "--env", "Pendulum-v1", "-f", str(trained), "--no-render", "-n", "250"]
    assert main(["zoo", "enjoy", *args]) == 0
    out = capsys.readouterr().out
    assert f"Loading {trained}/kreg_ddpg/Pendulum-v1_1/Pendulum-v1.zip" in out
    assert "Episode Length 200" in out and "1 Episodes" in out


@needs_zoo
def test_optimize_two_trials_tunes_lambda_and_reports_it(tmp_path, prior, capsys):
    args = ["--algo", "kreg_ddpg", "--env", "Pendulum-v1", "-n", "300", "-f", str(tmp_path), "--seed", "0"]
    args += ["-optimize", "--n-trials", "2", "--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots"]
    args += ["-params", "learning_starts:100", NET, f"prior:'{prior}'"]
    assert main(["zoo", "train", *args]) == 0
    out = capsys.readouterr().out
    assert "Number of finished trials:  2" in out and "    kreg_coef: " in out
    (report,) = (tmp_path / "kreg_ddpg").glob("report_Pendulum-v1_2-trials-300-*.csv")
    import pandas as pd

    trials = pd.read_csv(report)
    assert len(trials) == 2 and set(trials["state"]) == {"COMPLETE"}
    assert "params_kreg_coef" in trials and not [c for c in trials if "net_arch" in c or "activation" in c]
    assert trials["params_kreg_coef"].between(1e-4, 1.0).all()


@needs_zoo
def test_sampler_samples_lambda_log_uniform_and_never_the_architecture():
    import optuna

    from sb3_kreg.zoo import KREG_COEF_RANGE, convert_kreg_params, sample_kreg_params

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    lambdas = []
    for _ in range(30):
        trial = study.ask()
        hyperparams = sample_kreg_params(trial, 2, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        assert "policy_kwargs" not in hyperparams and "net_arch" not in trial.params
        assert hyperparams["gradient_steps"] == hyperparams["train_freq"]
        assert hyperparams["action_noise"]._sigma.shape == (2,)
        assert convert_kreg_params(trial.params)["kreg_coef"] == hyperparams["kreg_coef"]
        lambdas.append(hyperparams["kreg_coef"])
        study.tell(trial, 0.0)
    low, high = KREG_COEF_RANGE
    assert min(lambdas) >= low and max(lambdas) <= high
    # log-uniform: about as many draws below 1e-2 (two decades) as above
    assert 8 <= sum(value < 1e-2 for value in lambdas) <= 22


@needs_zoo
def test_register_adds_our_algorithms_and_kreg_coef_schedules_once():
    from rl_zoo3 import hyperparams_opt, utils
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_kreg.zoo import register, sample_kreg_params

    register()
    preprocess = ExperimentManager._preprocess_schedules
    register()
    assert ExperimentManager._preprocess_schedules is preprocess
    assert utils.ALGOS["kreg_td3"].__name__ == "KRegTD3"
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["kreg_ddpg"] is sample_kreg_params
    hyperparams = ExperimentManager._preprocess_schedules({"kreg_coef": "lin_0.2", "learning_rate": "lin_1e-3"})
    assert isinstance(hyperparams["kreg_coef"], LinearSchedule)
    assert [hyperparams["kreg_coef"](p) for p in (1.0, 0.25, 0.0)] == pytest.approx([0.2, 0.05, 0.0])
    assert hyperparams["learning_rate"](0.5) == pytest.approx(5e-4)
    assert ExperimentManager._preprocess_schedules({"kreg_coef": 0.3})["kreg_coef"] == 0.3


def test_zoo_train_reads_our_shipped_file_as_it_is():
    from sb3_kreg.zoo import _conf_args

    # The keys our loader reads from a file are rl-zoo3's own; ours are flat keys of its callback entries.
    flat = {key for keys in CALLBACK_KEYS.values() for key in keys.values()}
    assert set(RUN_KEYS) - flat == ZOO_OWN_KEYS | {"callback"}
    args = ["--algo", "kreg_td3", "--env", "Pendulum-v1"]
    assert _conf_args(args) == [*args, "--conf-file", str(HYPERPARAMS_DIR / "kreg_td3.yml")]
    assert _conf_args([*args, "-conf", "mine.yml"]) == [*args, "-conf", "mine.yml"]
    assert _conf_args(["--algo", "ddpg", "--env", "Pendulum-v1"]) == ["--algo", "ddpg", "--env", "Pendulum-v1"]


def test_without_rl_zoo3_the_command_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.delitem(sys.modules, "rl_zoo3.exp_manager", raising=False)
    monkeypatch.setitem(sys.modules, "rl_zoo3", None)  # what an install without it does on import
    assert main(["zoo", "train", "--algo", "kreg_ddpg"]) == 2
    assert 'rl-zoo3 is not installed: pip install "sb3-kreg[zoo]"' in capsys.readouterr().err


@needs_zoo
def test_unknown_script_and_no_script(capsys):
    assert main(["zoo", "trian"]) == 2
    assert "unknown rl-zoo3 script 'trian'" in capsys.readouterr().err
    assert main(["zoo"]) == 2
    assert "usage: sb3-kreg zoo SCRIPT" in capsys.readouterr().out


def test_version(capsys):
    from sb3_kreg import __version__

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"sb3-kreg {__version__}"
    assert __version__ == (Path(__file__).parents[1] / "sb3_kreg" / "version.txt").read_text().strip()
