"""KRegTD3: the regularizer of KRegDDPG on TD3 (twin critics, delayed actor updates, target smoothing)."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from _tiny import PENDULUM, write_pendulum_prior, write_tiny_hyperparams
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from torch import nn

from sb3_kreg import KRegDDPG, KRegTD3
from sb3_kreg.cli import main
from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.config import ConfigError
from sb3_kreg.runs.models import detect_algo, load_model

NET = {"net_arch": [16, 16]}
TINY = {"policy_kwargs": NET, "learning_starts": 100, "batch_size": 32, "seed": 3}


def _noise():
    return NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))


def _actor_vector(model):
    return th.cat([p.detach().flatten() for p in model.actor.parameters()])


def _prior_vector(model):
    return th.cat([t.flatten() for t in model.kreg.prior_tensors])


@pytest.fixture(scope="module")
def prior_model():
    return TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), seed=11)


def test_is_td3_with_its_defaults_and_kregddpg_stays_a_ddpg():
    model = KRegTD3("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **TINY)
    assert isinstance(model, TD3) and isinstance(model, KRegBase) and not isinstance(model, DDPG)
    assert (model.policy_delay, model.target_policy_noise, model.target_noise_clip) == (2, 0.2, 0.5)
    assert len(model.critic.q_networks) == 2 and model._fast_step.networks is not None
    ddpg = KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **TINY)
    assert isinstance(ddpg, DDPG) and isinstance(ddpg, KRegBase)
    assert (ddpg.policy_delay, ddpg.target_noise_clip, len(ddpg.critic.q_networks)) == (1, 0.0, 1)


def test_the_callers_policy_kwargs_are_not_changed():
    """SB3's DDPG writes n_critics=1 into the policy_kwargs it is given; a dict then reused for a TD3 would
    silently give it one critic. Ours copy it."""
    policy_kwargs = {"net_arch": [16, 16]}
    KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, policy_kwargs=policy_kwargs)
    assert policy_kwargs == {"net_arch": [16, 16]}
    assert len(KRegTD3("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, policy_kwargs=policy_kwargs).critic.q_networks) == 2
    assert policy_kwargs == {"net_arch": [16, 16]}


def test_exact_with_kreg_coef_zero_and_mse_is_stock_td3_bitwise():
    stock = TD3("MlpPolicy", "Pendulum-v1", action_noise=_noise(), **{**TINY, "policy_kwargs": dict(NET)}).learn(400)
    ours = KRegTD3(
        "MlpPolicy", "Pendulum-v1", kreg_coef=0.0, critic_loss="mse", step="exact", action_noise=_noise(), **TINY
    ).learn(400)
    for (name, a), (_, b) in zip(stock.policy.state_dict().items(), ours.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name


def _copy_state(source, target):
    target.policy.load_state_dict(source.policy.state_dict())
    for name in ("actor", "critic"):
        getattr(target, name).optimizer.load_state_dict(copy.deepcopy(getattr(source, name).optimizer.state_dict()))
    target._choose_adam_kernels()
    target.replay_buffer = copy.deepcopy(source.replay_buffer)
    target._n_updates, target.num_timesteps = source._n_updates, source.num_timesteps
    target._current_progress_remaining = source._current_progress_remaining
    target.set_logger(configure(None, [""]))


def _make_target_critics_cross(model, batch_size):
    """Shift the second target critic's output so that each target critic is the lower one on part of a
    batch: the TD target's min over the twin critics then matters."""
    batch = model.replay_buffer.sample(256)
    with th.no_grad():
        next_actions = model.actor_target(batch.next_observations)
        q1, q2 = model.critic_target(batch.next_observations, next_actions)
        model.critic_target.q_networks[1][-1].bias += (q1 - q2).median()
        q1, q2 = model.critic_target(batch.next_observations, next_actions)
    lower = (q1 < q2).float().mean().item()
    assert 0.2 < lower < 0.8, lower


@pytest.mark.parametrize(
    ("policy_kwargs", "kernels"), [(NET, True), ({**NET, "activation_fn": nn.ELU}, False)], ids=["kernels", "autograd"]
)
@pytest.mark.parametrize(("critic_loss", "kreg_coef"), [("mse", 0.0), ("huber", 0.5)])
def test_fast_update_matches_exact_update_with_twin_critics_and_delay(
    prior_model, policy_kwargs, kernels, critic_loss, kreg_coef
):
    """Same state, batch and target noise: the fast step equals SB3's TD3 step up to rounding, over critic-only
    updates and actor updates, with target critics that each give the TD target's min on part of the batch."""
    prior = prior_model if policy_kwargs is NET else TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(policy_kwargs))
    kwargs = {"policy_kwargs": policy_kwargs, "critic_loss": critic_loss, "kreg_coef": kreg_coef, "prior": prior}
    tiny = {k: v for k, v in TINY.items() if k != "policy_kwargs"}
    reference = KRegTD3("MlpPolicy", "Pendulum-v1", step="exact", action_noise=_noise(), **kwargs, **tiny)
    fast = KRegTD3("MlpPolicy", "Pendulum-v1", **kwargs, **tiny)
    assert (fast._fast_step.networks is not None) == kernels
    reference.learn(150)
    _make_target_critics_cross(reference, tiny["batch_size"])
    _copy_state(reference, fast)
    for _ in range(4):  # policy_delay 2: two critic-only updates and two actor updates
        np_state, th_state = np.random.get_state(), th.get_rng_state()
        reference.train(1, tiny["batch_size"])
        np.random.set_state(np_state)  # the same batch
        th.set_rng_state(th_state)  # the same target policy noise
        fast.train(1, tiny["batch_size"])
        for (name, a), (_, b) in zip(
            reference.policy.state_dict().items(), fast.policy.state_dict().items(), strict=True
        ):
            th.testing.assert_close(b, a, rtol=1e-5, atol=1e-6, msg=lambda m, name=name: f"{name}: {m}")
        assert fast.logger.name_to_value["train/critic_loss"] == pytest.approx(
            reference.logger.name_to_value["train/critic_loss"], rel=1e-5
        )


def test_actor_and_regularizer_update_only_every_policy_delay_steps(prior_model):
    model = KRegTD3("MlpPolicy", "Pendulum-v1", prior=prior_model, kreg_coef=0.1, policy_delay=3, **TINY)
    model.learn(110)  # 10 updates after the warm-up
    model.set_logger(configure(None, [""]))
    actor, critic = _actor_vector(model).clone(), [p.clone() for p in model.critic.parameters()]
    targets = [p.clone() for p in (*model.actor_target.parameters(), *model.critic_target.parameters())]

    def targets_moved():
        now = (*model.actor_target.parameters(), *model.critic_target.parameters())
        return not all(th.equal(a, b) for a, b in zip(targets, now, strict=True))

    model._n_updates = 3  # the next two updates (4, 5) are critic-only, the third (6) moves the actor
    model.train(2, 32)
    assert th.equal(_actor_vector(model), actor) and not targets_moved()
    assert not all(th.equal(a, b) for a, b in zip(critic, model.critic.parameters(), strict=True))
    assert "train/kreg_loss" not in model.logger.name_to_value
    model.train(1, 32)
    assert not th.equal(_actor_vector(model), actor) and targets_moved()
    assert model.logger.name_to_value["train/kreg_loss"] > 0


def test_large_coef_pulls_the_actor_to_the_prior(prior_model):
    model = KRegTD3(
        "MlpPolicy", "Pendulum-v1", prior=prior_model, kreg_coef=100.0, learning_rate=1e-2, policy_delay=1, **TINY
    )
    start = (_actor_vector(model) - _prior_vector(model)).norm().item()
    model.learn(600)
    end = (_actor_vector(model) - _prior_vector(model)).norm().item()
    assert end < 0.1 * start
    # the logged distance is that before the last step
    assert model.logger.name_to_value["train/prior_distance"] == pytest.approx(end, abs=0.01 * start)


def test_priors_cross_the_family_and_save_load_keeps_everything(prior_model, tmp_path):
    """A TD3 policy is a prior for KRegDDPG and a DDPG one for KRegTD3 (same actor); a saved KRegTD3 loads
    with its TD3 settings and θᴷ, and its algorithm is detected from the zip alone."""
    ddpg_prior = DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), seed=5)  # SB3 writes into the dict
    assert KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, **TINY).kreg is not None
    model = KRegTD3("MlpPolicy", "Pendulum-v1", prior=ddpg_prior, kreg_coef=0.3, target_noise_clip=0.3, **TINY)
    model.learn(150)
    model.save(tmp_path / "td3.zip")
    loaded = KRegTD3.load(tmp_path / "td3.zip", env=gym.make("Pendulum-v1"))
    settings = ("kreg_coef", "policy_delay", "target_policy_noise", "target_noise_clip", "critic_loss")
    assert [getattr(loaded, key) for key in settings] == [0.3, 2, 0.2, 0.3, "huber"]
    assert th.equal(_prior_vector(loaded), _prior_vector(model))
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name  # actor, both critics and their targets
    obs = np.random.default_rng(0).uniform(-1, 1, size=(10, 3)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **TINY).save(tmp_path / "ddpg.zip")
    TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET)).save(tmp_path / "stock-td3.zip")
    ddpg_prior.save(tmp_path / "stock-ddpg.zip")
    detected = {name: detect_algo(tmp_path / f"{name}.zip") for name in ("td3", "ddpg", "stock-td3", "stock-ddpg")}
    assert detected == {"td3": "kreg_td3", "ddpg": "kreg_ddpg", "stock-td3": "td3", "stock-ddpg": "ddpg"}
    assert type(load_model(tmp_path / "td3.zip")) is KRegTD3
    # Two critics and DDPG's settings look like a TD3: the saved name tells them apart.
    twin = KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **{**TINY, "policy_kwargs": {**NET, "n_critics": 2}})
    twin.save(tmp_path / "twin-ddpg.zip")
    assert detect_algo(tmp_path / "twin-ddpg.zip") == "kreg_ddpg"
    assert type(load_model(tmp_path / "twin-ddpg.zip")) is KRegDDPG
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET)).save(tmp_path / "sac.zip")
    with pytest.raises(ConfigError, match="not a model of SB3's TD3 family"):
        detect_algo(tmp_path / "sac.zip")


def test_cli_trains_kreg_td3_with_a_prior(tmp_path):
    prior = write_pendulum_prior(tmp_path)
    hyperparams = write_tiny_hyperparams(tmp_path, n_timesteps=400)
    run_dir = tmp_path / "run"
    args = ["train", "--algo", "kreg_td3", "--env", PENDULUM, "--hyperparams", str(hyperparams)]
    assert main([*args, "--run_dir", str(run_dir), "--prior", str(prior), "--kreg_coef", "0.1", "--quiet"]) == 0
    assert yaml.safe_load((run_dir / "config.yml").read_text())["algo"] == "kreg_td3"
    model = load_model(run_dir / "final_model.zip")
    assert type(model) is KRegTD3 and model.kreg is not None and model.policy_delay == 2
    assert list((run_dir / "tb").glob("kreg_td3_1/events.out.tfevents.*"))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"critic_loss": "l1"}, "critic_loss must be one of .* got 'l1'"),
        ({"policy_delay": 0}, "policy_delay must be an int >= 1, got 0"),
        ({"policy_delay": 1.5}, "policy_delay must be an int >= 1, got 1.5"),
        ({"target_policy_noise": -0.1}, "target_policy_noise must be a float >= 0, got -0.1"),
        ({"target_noise_clip": float("nan")}, "target_noise_clip must be a float >= 0, got nan"),
    ],
)
def test_bad_td3_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        KRegTD3("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **TINY, **kwargs)


def test_coef_without_prior_is_an_error():
    with pytest.raises(ValueError, match="needs a prior"):
        KRegTD3("MlpPolicy", "Pendulum-v1", kreg_coef=0.1, **TINY)
