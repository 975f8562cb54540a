"""Opening a model zip runs nothing in it: stock SB3 and KReg zips open for prediction without unpickling, and
the commands that open a model a user names do so by default (``--trust-pickle`` is SB3's full load)."""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common import save_util

from sb3_kreg import KRegDDPG, KRegSAC, KRegTD3
from sb3_kreg.cli import main
from sb3_kreg.config import ConfigError
from sb3_kreg.runs.models import load_model

NET = {"net_arch": [16]}
TINY = {"learning_starts": 100, "buffer_size": 500, "batch_size": 32, "seed": 0}
OBS = np.random.default_rng(0).uniform(-1, 1, size=(8, 3)).astype(np.float32)
EVAL = ["--env", "Pendulum-v1", "--score", "normalized_return", "--score_kwargs", "low=-1600", "high=-150"]


def _rewrite(source: Path, target: Path, members: dict[str, bytes | None]) -> Path:
    """A copy of a zip with some members replaced (None: left out)."""
    replaced = dict(members)
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as new:
        for info in old.infolist():
            raw = replaced.pop(info.filename) if info.filename in replaced else old.read(info.filename)
            if raw is not None:
                new.writestr(info.filename, raw)
        for name, raw in replaced.items():
            if raw is not None:
                new.writestr(name, raw)
    return target


def _data(path: Path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


class _Touch:
    """Unpickled, it creates a file: a stand-in for any code a downloaded zip may run."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return exec, (f"import pathlib; pathlib.Path({self.path!r}).touch()",)


def _hostile(source: Path, target: Path, marker: Path) -> Path:
    """``source`` with a ``:serialized:`` entry in its data that creates ``marker`` when unpickled."""
    data = _data(source)
    payload = base64.b64encode(pickle.dumps(_Touch(marker))).decode()
    data["lr_schedule"] = {":type:": "<class 'stable_baselines3.common.utils.FloatSchedule'>", ":serialized:": payload}
    return _rewrite(source, target, {"data": json.dumps(data).encode()})


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    """Zips written by stock SB3 (trained a few hundred steps) and by the KReg classes (θᴷ, an action prior,
    an activation function, which pickles ``policy_kwargs``)."""
    folder = tmp_path_factory.mktemp("zips")
    paths = {}
    for cls in (DDPG, TD3, SAC):
        model = cls("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), **TINY)
        model.learn(200)
        paths[cls.__name__.lower()] = folder / f"{cls.__name__.lower()}.zip"
        model.save(paths[cls.__name__.lower()])
    kreg = {
        "kreg_ddpg_prior": KRegDDPG(
            "MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), prior=str(paths["ddpg"]), **TINY
        ),
        "kreg_td3_prior": KRegTD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), prior=str(paths["td3"]), **TINY),
        "kreg_sac_actions": KRegSAC(
            "MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), prior=str(paths["ddpg"]), kreg_space="actions", **TINY
        ),
        "kreg_ddpg_tanh": KRegDDPG(
            "MlpPolicy", "Pendulum-v1", policy_kwargs={**NET, "activation_fn": th.nn.Tanh}, kreg_coef=0.0, **TINY
        ),
    }
    for name, model in kreg.items():
        model.learn(150)
        paths[name] = folder / f"{name}.zip"
        model.save(paths[name])
    return paths


CASES = [
    ("ddpg", DDPG, "ddpg"),
    ("td3", TD3, "td3"),
    ("sac", SAC, None),
    ("sac", KRegSAC, "kreg_sac"),
    ("ddpg", KRegDDPG, "kreg_ddpg"),
    ("kreg_ddpg_prior", KRegDDPG, "kreg_ddpg"),
    ("kreg_td3_prior", KRegTD3, "kreg_td3"),
    ("kreg_sac_actions", KRegSAC, "kreg_sac"),
    ("kreg_ddpg_tanh", KRegDDPG, "kreg_ddpg"),
]


@pytest.fixture
def no_unpickling(monkeypatch):
    """Any unpickling outside torch's weights-only loader fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    for module, name in ((cloudpickle, "loads"), (pickle, "loads"), (save_util, "json_to_data")):
        monkeypatch.setattr(module, name, refuse)


@pytest.mark.parametrize(("name", "cls", "algo"), CASES, ids=[f"{name}-{cls.__name__}" for name, cls, _ in CASES])
def test_stock_and_kreg_zips_open_without_unpickling(zips, name, cls, algo, monkeypatch, no_unpickling):
    from sb3_kreg.runs.safe_load import load_model_safely

    env = gym.make("Pendulum-v1")
    opened = load_model_safely(zips[name], cls)  # spaces from the zip's readable Box fields
    on_env = load_model_safely(zips[name], cls, env.observation_space, env.action_space)
    if algo is not None:
        assert type(load_model(zips[name], algo)) is cls
    monkeypatch.undo()  # SB3's full load, to compare with
    reference = cls.load(zips[name], device="cpu")
    assert type(opened) is cls and opened.env is None and opened.num_timesteps == reference.num_timesteps
    assert opened.observation_space == reference.observation_space and opened.action_space == reference.action_space
    for model in (opened, on_env):
        assert np.array_equal(model.predict(OBS, deterministic=True)[0], reference.predict(OBS, deterministic=True)[0])
        for (key, mine), (_, theirs) in zip(
            model.policy.state_dict().items(), reference.policy.state_dict().items(), strict=True
        ):
            assert th.equal(mine, theirs), key
    if isinstance(reference, (KRegDDPG, KRegTD3, KRegSAC)):
        assert opened.kreg_space == reference.kreg_space and opened.kreg_coef == reference.kreg_coef
        assert opened.prior_info == reference.prior_info and opened.critic_loss == reference.critic_loss
        assert (opened.kreg is None) == (reference.kreg is None)
        if reference.kreg is not None:
            for key, tensor in reference.kreg.prior_state_dict().items():
                assert th.equal(opened.kreg.prior_state_dict()[key], tensor), key
        assert (opened.action_prior is None) == (reference.action_prior is None)
        if reference.action_prior is not None:
            obs = th.as_tensor(OBS)
            assert th.equal(opened.action_prior(obs), reference.action_prior(obs))
    if "tanh" in name:
        assert isinstance(opened.policy.actor.mu[1], th.nn.Tanh)


def test_a_dict_observation_model_opens_on_the_env_spaces(tmp_path, no_unpickling):
    """A goal env's Dict space has no readable fields to rebuild it from: it comes from the env."""
    from stable_baselines3.common.envs import BitFlippingEnv

    from sb3_kreg.runs.safe_load import load_model_safely

    env = BitFlippingEnv(n_bits=4, continuous=True, max_steps=4)
    model = KRegDDPG("MultiInputPolicy", env, policy_kwargs=dict(NET), kreg_coef=0.0, buffer_size=100)
    model.save(tmp_path / "goal.zip")
    with pytest.raises(ValueError, match=r"data\.observation_space is a Dict whose readable fields .*--env"):
        load_model_safely(tmp_path / "goal.zip", KRegDDPG)
    opened = load_model_safely(tmp_path / "goal.zip", KRegDDPG, env.observation_space, env.action_space)
    obs = env.reset(seed=0)[0]
    assert np.array_equal(opened.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_what_cannot_be_rebuilt_without_unpickling_is_one_error_naming_it(zips, tmp_path):
    from sb3_kreg.runs.safe_load import load_model_safely

    data = _data(zips["kreg_ddpg_tanh"])
    custom = dict(data, policy_kwargs={**data["policy_kwargs"], "features_extractor_class": "<class 'evil.X'>"})
    path = _rewrite(zips["kreg_ddpg_tanh"], tmp_path / "custom.zip", {"data": json.dumps(custom).encode()})
    with pytest.raises(ValueError, match=r"data\.policy_kwargs\.features_extractor_class is \"<class 'evil\.X'>\""):
        load_model_safely(path, KRegDDPG)
    huge = dict(data, policy_kwargs={**data["policy_kwargs"], "net_arch": [1 << 20, 1 << 20]})
    path = _rewrite(zips["kreg_ddpg_tanh"], tmp_path / "huge.zip", {"data": json.dumps(huge).encode()})
    with pytest.raises(ValueError, match=r"net_arch \[1048576, 1048576\].* would take \d+ MiB, more than the 128 MiB"):
        load_model_safely(path, KRegDDPG)  # refused before the networks are built
    foreign = dict(data, policy_class={**data["policy_class"], "__module__": "evil.policies"})
    path = _rewrite(zips["kreg_ddpg_tanh"], tmp_path / "foreign.zip", {"data": json.dumps(foreign).encode()})
    with pytest.raises(ValueError, match=r"data\.policy_class is a class of module 'evil\.policies'.*--trust-pickle"):
        load_model_safely(path, KRegDDPG)
    with pytest.raises(ValueError, match=r"policy of 'stable_baselines3\.sac\.policies', not one of KRegDDPG"):
        load_model_safely(zips["sac"], KRegDDPG)
    with pytest.raises(ConfigError, match=r"looks like a stock SAC, which opens as a KRegSAC .*--algo kreg_sac"):
        load_model(zips["sac"])
    other = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    with pytest.raises(ValueError, match=r"observation space of shape \(3,\), but the env's has shape \(2,\)"):
        load_model_safely(zips["ddpg"], DDPG, other, gym.make("Pendulum-v1").action_space)
    wider = gym.spaces.Box(-3.0, 3.0, (1,), np.float32)
    with pytest.raises(ValueError, match=r"action space with low bound \[-2\.\], but the env's is \[-3\.\]"):
        load_model_safely(zips["ddpg"], DDPG, gym.make("Pendulum-v1").observation_space, wider)
    with pytest.raises(ConfigError, match=r"env=\.\.\.\) attaches an env for training.*safe=False"):
        load_model(zips["ddpg"], env=gym.make("Pendulum-v1"))
    with pytest.raises(
        ConfigError, match=r"could not be loaded as a DDPG model \(it has no policy\.pth: it is not an SB3 model zip\)"
    ):
        load_model(_rewrite(zips["ddpg"], tmp_path / "no-policy.zip", {"policy.pth": None}), "ddpg")


def test_evaluate_and_export_prior_run_nothing_from_the_zip(zips, tmp_path, capsys):
    marker = tmp_path / "ran"
    hostile = _hostile(zips["ddpg"], tmp_path / "hostile.zip", marker)
    assert main(["evaluate", str(hostile), *EVAL, "--n_eval_episodes", "1"]) == 0
    assert "score" in capsys.readouterr().out
    assert (
        main(["export-prior", str(hostile), *EVAL, "--n_eval_episodes", "1", "--name", "p", "--output", str(tmp_path)])
        == 0
    )
    assert (tmp_path / "p.pth").is_file() and not marker.exists()
    reference = DDPG.load(zips["ddpg"], device="cpu").actor.state_dict()
    exported = th.load(tmp_path / "p.pth", weights_only=True)
    assert exported.keys() == reference.keys() and all(th.equal(exported[key], reference[key]) for key in reference)
    mass = ["--env", "sb3_kreg/PendulumMass-v0", *EVAL[2:]]
    args = ["robustness", str(hostile), *mass, "--mass_scales", "1.0", "--n_eval_episodes", "1"]
    assert main([*args, "--output", str(tmp_path / "robustness")]) == 0
    assert (tmp_path / "robustness" / "robustness.csv").is_file() and not marker.exists()


def test_trust_pickle_is_sb3s_load_and_runs_what_the_zip_holds(zips, tmp_path, capsys):
    """The old behaviour, behind the flag: the same zip's pickle runs (which shows the test's payload is real)."""
    marker = tmp_path / "ran"
    hostile = _hostile(zips["ddpg"], tmp_path / "hostile.zip", marker)
    assert main(["evaluate", str(hostile), *EVAL, "--n_eval_episodes", "1", "--trust-pickle"]) == 0
    assert marker.exists()
    assert load_model(zips["kreg_ddpg_prior"], safe=False).replay_buffer.buffer_size == 500  # the saved one
    assert load_model(zips["kreg_ddpg_prior"]).replay_buffer.buffer_size == 1  # for prediction
    for command in ("evaluate", "export-prior", "robustness"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "--trust-pickle" in (text := " ".join(capsys.readouterr().out.split())) and "run any code" in text


def test_a_file_like_opens_and_is_rewound(zips, no_unpickling):
    from sb3_kreg.runs.safe_load import load_model_safely

    buffer = io.BytesIO(zips["kreg_ddpg_prior"].read_bytes())
    assert load_model_safely(buffer, KRegDDPG).kreg is not None and buffer.tell() == 0
