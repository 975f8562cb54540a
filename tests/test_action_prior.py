"""The action-space regularizer: any prior policy, its pull on replay states, save/load, bad priors."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import TD3

from sb3_kreg import KRegDDPG, KRegSAC, KRegTD3
from sb3_kreg.common.action_prior import PerState, PriorActor, load_action_prior

TINY = {"learning_starts": 100, "batch_size": 32, "learning_rate": 3e-3}


@pytest.fixture(scope="module")
def big_prior():
    """A [64, 64] TD3 actor, nudged so that its actions are far from a fresh actor's."""
    model = TD3("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [64, 64]}, seed=3)
    with th.no_grad():
        model.actor.mu[-2].bias.fill_(1.5)
    return model


def _replay_gap(model, prior_fn):
    """sqrt(E‖π_θ(s) − πᴷ(s)‖²) over the model's whole replay buffer."""
    n = model.replay_buffer.size()
    obs = th.as_tensor(model.replay_buffer.observations[:n, 0], dtype=th.float32)
    with th.no_grad():
        actions = model.actor(obs, deterministic=True) if isinstance(model, KRegSAC) else model.actor(obs)
    return (actions - prior_fn(obs)).square().sum(dim=1).mean().sqrt().item()


def _controller(obs_batch):
    """A plain callable prior in the env's units: torque 1.5 against the angular velocity's sign."""
    return np.clip(-0.5 * obs_batch[:, 2:3], -2.0, 2.0) + 1.0


@pytest.mark.parametrize(
    ("algo", "step"),
    [(KRegDDPG, "exact"), (KRegDDPG, "fast"), (KRegTD3, "fast"), (KRegSAC, "exact"), (KRegSAC, "fast")],
)
def test_action_coef_pulls_a_small_actor_to_a_big_prior_and_zero_does_not(big_prior, algo, step):
    gaps = {}
    for coef in (0.0, 10.0):
        model = algo(
            "MlpPolicy",
            "Pendulum-v1",
            policy_kwargs={"net_arch": [32]},
            prior=big_prior,
            kreg_space="actions",
            kreg_coef=coef,
            step=step,
            seed=0,
            **TINY,
        )
        model.learn(500)
        gaps[coef] = _replay_gap(model, model.action_prior)
        logged = model.logger.name_to_value
        assert "train/prior_action_distance" in logged and "train/kreg_loss" in logged
        assert logged["train/kreg_loss"] == pytest.approx(coef * logged["train/prior_action_distance"] ** 2, rel=0.5)
    assert gaps[10.0] < 0.1, gaps
    assert gaps[0.0] > 3 * gaps[10.0], gaps


def test_a_callable_prior_pulls_the_actions_too():
    gaps = {}
    for coef in (0.0, 10.0):
        model = KRegTD3(
            "MlpPolicy",
            "Pendulum-v1",
            policy_kwargs={"net_arch": [32]},
            prior=_controller,
            kreg_space="actions",
            kreg_coef=coef,
            seed=0,
            **TINY,
        ).learn(500)
        gaps[coef] = _replay_gap(model, model.action_prior)
    assert gaps[10.0] < 0.1 and gaps[0.0] > 3 * gaps[10.0], gaps


def test_prior_actions_are_normalised_from_env_units():
    prior = load_action_prior(_controller, *_spaces())
    obs = th.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 8.0]])
    assert th.allclose(prior(obs), th.tensor([[0.5], [-0.5]]))  # torques 1 and -1 of the bounds ±2
    too_strong = load_action_prior(lambda obs_batch: np.full((len(obs_batch), 1), 5.0), *_spaces())
    assert th.equal(too_strong(obs), th.ones(2, 1))  # beyond the bounds: clipped to 1


def _spaces():
    env = gym.make("Pendulum-v1")
    return env.observation_space, env.action_space


@pytest.mark.parametrize("step", ["exact", "fast"])
def test_save_load_continue_with_a_network_action_prior(tmp_path, big_prior, step):
    model = KRegSAC(
        "MlpPolicy",
        "Pendulum-v1",
        policy_kwargs={"net_arch": [32]},
        prior=big_prior,
        kreg_space="actions",
        kreg_coef=1.0,
        step=step,
        seed=0,
        **TINY,
    ).learn(150)
    model.save(tmp_path / "m.zip")
    loaded = KRegSAC.load(tmp_path / "m.zip", env=gym.make("Pendulum-v1"))
    obs = th.as_tensor(np.stack([gym.make("Pendulum-v1").observation_space.sample() for _ in range(5)]))
    assert th.equal(loaded.action_prior(obs), model.action_prior(obs))
    assert loaded.kreg_space == "actions" and loaded.prior_info == model.prior_info
    loaded.learn(100, reset_num_timesteps=False)
    assert "train/prior_action_distance" in loaded.logger.name_to_value


def test_a_callable_prior_is_resupplied_on_load(tmp_path):
    model = KRegTD3(
        "MlpPolicy",
        "Pendulum-v1",
        policy_kwargs={"net_arch": [16]},
        prior=_controller,
        kreg_space="actions",
        seed=0,
        **TINY,
    ).learn(150)
    model.save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"'_controller'.*re-supply it, KRegTD3.load\(path, prior=...\)"):
        KRegTD3.load(tmp_path / "m.zip", env=gym.make("Pendulum-v1"))
    loaded = KRegTD3.load(tmp_path / "m.zip", env=gym.make("Pendulum-v1"), prior=_controller)
    loaded.learn(100, reset_num_timesteps=False)
    assert "train/prior_action_distance" in loaded.logger.name_to_value


def test_weight_space_model_refuses_a_prior_on_load(tmp_path):
    model = KRegTD3("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=0)
    model.save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match="kreg_space='weights'"):
        KRegTD3.load(tmp_path / "m.zip", prior=_controller)


@pytest.mark.parametrize(
    ("prior", "error", "message"),
    [
        (
            lambda obs: np.zeros((len(obs), 2)),
            ValueError,
            r"returned actions of shape \(2, 2\).*expected shape \(2, 1\)",
        ),
        (lambda obs: np.full((len(obs), 1), np.nan), ValueError, "non-finite action values"),
        (lambda obs: "left", TypeError, "returned a str of dtype <U4"),
        (lambda obs: [None] * len(obs), TypeError, "returned a list of dtype object"),
    ],
)
def test_bad_callable_priors_give_one_clear_error_naming_the_prior(prior, error, message):
    with pytest.raises(error, match=rf"Action prior '.*<lambda>'.*{message}|Action prior .*lambda.*{message}"):
        KRegTD3("MlpPolicy", "Pendulum-v1", prior=prior, kreg_space="actions")


def test_a_prior_of_other_spaces_is_refused():
    other = TD3("MlpPolicy", "MountainCarContinuous-v0", policy_kwargs={"net_arch": [8]})
    with pytest.raises(ValueError, match="Action prior 'TD3 model' was trained for observation space"):
        KRegTD3("MlpPolicy", "Pendulum-v1", prior=other, kreg_space="actions")


def test_prior_files_of_any_architecture_and_algorithm(tmp_path, big_prior):
    from stable_baselines3 import SAC

    big_prior.save(tmp_path / "td3.zip")
    sac = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [24, 24]}, seed=0)
    sac.save(tmp_path / "sac.zip")
    obs = th.as_tensor(np.stack([gym.make("Pendulum-v1").observation_space.sample() for _ in range(4)]))
    td3_prior = load_action_prior(tmp_path / "td3.zip", *_spaces())
    assert isinstance(td3_prior.network, PriorActor)
    assert th.allclose(td3_prior(obs), big_prior.actor(obs))
    sac_prior = load_action_prior(tmp_path / "sac.zip", *_spaces())
    assert th.allclose(sac_prior(obs), sac.actor(obs, deterministic=True), atol=1e-6)


def test_bipedal_heuristic_as_a_per_state_prior():
    from sb3_kreg.priors.demonstrations import BipedalHeuristic

    env = gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0")
    prior = load_action_prior(PerState(BipedalHeuristic()), env.observation_space, env.action_space)
    actions = prior(th.as_tensor(np.stack([env.observation_space.sample() for _ in range(3)])))
    assert actions.shape == (3, 4) and bool((actions.abs() <= 1).all())


class _PixelEnv(gym.Env):
    """Image observations (uint8 pixels), which an SB3 policy scales to [0, 1] before its network."""

    observation_space = gym.spaces.Box(0, 255, (3, 8, 8), dtype=np.uint8)
    action_space = gym.spaces.Box(-1, 1, (2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_a_prior_of_image_observations_acts_with_the_policys_own_scaling(tmp_path):
    from stable_baselines3 import DDPG

    from sb3_kreg.common.action_prior import load_action_prior

    env = _PixelEnv()
    prior = DDPG("MlpPolicy", env, policy_kwargs={"net_arch": [16]}, seed=0)
    env.observation_space.seed(0)
    pixels = th.as_tensor(np.stack([env.observation_space.sample() for _ in range(8)])).float()
    action_prior = load_action_prior(prior, env.observation_space, env.action_space)
    assert not action_prior.saveable  # SB3's predict, which divides by 255
    with th.no_grad():
        th.testing.assert_close(action_prior(pixels), prior.actor(pixels))
    path = tmp_path / "pixels.pth"
    th.save(prior.actor.state_dict(), path)
    with pytest.raises(ValueError, match="holds images, which an SB3 policy scales to"):
        load_action_prior(str(path), env.observation_space, env.action_space)


def test_an_sb3_actor_given_alone_is_a_network_prior_saved_with_the_model(tmp_path):
    from stable_baselines3 import TD3

    from sb3_kreg import KRegTD3

    source = TD3("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=0)
    model = KRegTD3(
        "MlpPolicy", "Pendulum-v1", prior=source.actor, kreg_space="actions", policy_kwargs={"net_arch": [8]}
    )
    assert model.action_prior.saveable
    model.save(tmp_path / "model.zip")
    loaded = KRegTD3.load(tmp_path / "model.zip")  # no prior passed: its weights were saved
    obs = th.as_tensor(np.stack([source.observation_space.sample() for _ in range(4)]))
    with th.no_grad():
        th.testing.assert_close(loaded.action_prior(obs), source.actor(obs))


def test_a_saved_image_network_prior_is_refused_on_load_saying_how_to_resupply_it(tmp_path, monkeypatch):
    """Such a model could be saved before networks of image observations were refused (they skip SB3's
    scaling); loading it names the problem and the way out, ``load(path, prior=...)``."""
    from stable_baselines3 import DDPG

    from sb3_kreg import KRegDDPG
    from sb3_kreg.common import action_prior as module

    env = _PixelEnv()
    source = DDPG("MlpPolicy", env, policy_kwargs={"net_arch": [16]}, seed=0)
    path = tmp_path / "pixels.pth"
    th.save(source.actor.state_dict(), path)
    real_fit = module.ActionPrior.fit
    with monkeypatch.context() as patch:  # as the model was saved before the refusal existed
        patch.setattr(module.ActionPrior, "fit", lambda self, space, prior_space=None: self)
        model = KRegDDPG("MlpPolicy", env, prior=str(path), kreg_space="actions", policy_kwargs={"net_arch": [16]})
        model.save(tmp_path / "old.zip")
    assert module.ActionPrior.fit is real_fit
    with pytest.raises(
        ValueError, match=r"saved action prior cannot be used .*holds images.*load\(path, prior=\.\.\.\)"
    ):
        KRegDDPG.load(tmp_path / "old.zip", env=env)
    loaded = KRegDDPG.load(tmp_path / "old.zip", env=env, prior=source)  # the way out
    assert not loaded.action_prior.saveable
