import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_kreg import KRegDDPG, KRegTD3

NET = {"net_arch": [16, 16]}
TINY = {"policy_kwargs": NET, "learning_starts": 100, "batch_size": 32}


def _actor_vector(model):
    return th.cat([p.detach().flatten() for p in model.policy.actor.parameters()])


def _prior_vector(model):
    return th.cat([t.flatten() for t in model.kreg.prior_tensors])


@pytest.fixture(scope="module")
def prior_model():
    return DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=11)


def test_exact_kreg_coef_zero_mse_matches_stock_ddpg_exactly():
    kwargs = {**TINY, "seed": 7, "action_noise": NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))}
    stock = DDPG("MlpPolicy", "Pendulum-v1", **kwargs)
    stock.learn(400)
    kwargs["action_noise"] = NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))
    ours = KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, critic_loss="mse", step="exact", **kwargs)
    ours.learn(400)
    for (name, a), (_, b) in zip(stock.policy.state_dict().items(), ours.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name


def test_huber_changes_training_from_stock():
    stock = DDPG("MlpPolicy", "Pendulum-v1", seed=7, **TINY).learn(300)
    ours = KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, seed=7, **TINY).learn(300)
    assert not th.equal(_actor_vector(stock), _actor_vector(ours))


def test_large_coef_pulls_actor_to_prior_and_zero_does_not(prior_model):
    distances = {}
    for coef in (0.0, 100.0):
        model = KRegDDPG(
            "MlpPolicy", "Pendulum-v1", prior=prior_model, kreg_coef=coef, learning_rate=1e-2, seed=0, **TINY
        )
        start = (_actor_vector(model) - _prior_vector(model)).norm().item()
        model.learn(600)
        end = (_actor_vector(model) - _prior_vector(model)).norm().item()
        distances[coef] = (start, end)
        assert model.logger.name_to_value["train/prior_distance"] == pytest.approx(end, rel=0.2)
    start, end = distances[100.0]
    assert end < 0.1 * start
    start, end = distances[0.0]
    assert end > 0.9 * start


def test_init_from_prior_starts_at_theta_k(prior_model):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, init_from_prior=True, **TINY)
    assert th.equal(_actor_vector(model), _prior_vector(model))
    target = th.cat([p.flatten() for p in model.policy.actor_target.parameters()])
    assert th.equal(target, _prior_vector(model))
    fresh = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, **TINY)
    assert not th.equal(_actor_vector(fresh), _prior_vector(fresh))


def test_save_load_keeps_prior_settings_and_continues(prior_model, tmp_path):
    model = KRegDDPG(
        "MlpPolicy",
        "Pendulum-v1",
        prior=prior_model,
        kreg_coef=0.5,
        critic_loss="huber",
        huber_delta=2.0,
        seed=1,
        **TINY,
    )
    model.learn(200)
    model.save(tmp_path / "model.zip")
    loaded = KRegDDPG.load(tmp_path / "model.zip", env=gym.make("Pendulum-v1"))
    obs = np.random.default_rng(0).uniform(-1, 1, size=(20, 3)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert th.equal(_prior_vector(model), _prior_vector(loaded))
    assert (loaded.kreg_coef, loaded.critic_loss, loaded.huber_delta) == (0.5, "huber", 2.0)
    assert loaded.prior_info == model.prior_info and loaded.prior_info["sha256"] == loaded.kreg.hash()
    before = _actor_vector(loaded).clone()
    loaded.learn(150, reset_num_timesteps=False)
    assert not th.equal(before, _actor_vector(loaded))
    assert loaded.logger.name_to_value["train/kreg_coef"] == 0.5
    assert loaded.logger.name_to_value["train/kreg_loss"] > 0


def test_schedule_survives_save_load(prior_model, tmp_path):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, kreg_coef=lambda p: 0.1 + 0.1 * p, **TINY)
    model.learn(200)
    assert 0.1 <= model.logger.name_to_value["train/kreg_coef"] < 0.11
    model.save(tmp_path / "sched.zip")
    loaded = KRegDDPG.load(tmp_path / "sched.zip")
    assert loaded.kreg_coef_schedule(0.5) == pytest.approx(0.15)


def test_model_without_prior_saves_and_loads(tmp_path):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **TINY)
    model.save(tmp_path / "plain.zip")
    loaded = KRegDDPG.load(tmp_path / "plain.zip")
    assert loaded.kreg is None and loaded.prior_info is None


def test_tensorboard_has_the_kreg_keys(prior_model, tmp_path):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, tensorboard_log=str(tmp_path), **TINY)
    model.learn(600, log_interval=1)
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    events = EventAccumulator(str(run_dir))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    for key in ("train/actor_loss", "train/kreg_loss", "train/prior_distance", "train/kreg_coef", "train/critic_loss"):
        assert key in tags, key
    kreg = [e.value for e in events.Scalars("train/kreg_loss")]
    dist = [e.value for e in events.Scalars("train/prior_distance")]
    assert kreg[-1] == pytest.approx(0.1 * dist[-1] ** 2, rel=0.05)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"kreg_coef": -1.0}, ValueError, "-1.0"),
        ({"kreg_coef": float("nan")}, ValueError, "nan"),
        ({"kreg_coef": "0.1"}, TypeError, "'0.1'"),
        ({"kreg_coef": lambda p: -p}, ValueError, "-1"),
        ({"critic_loss": "l1"}, ValueError, "'l1'"),
        ({"huber_delta": 0.0}, ValueError, "huber_delta"),
        ({"init_from_prior": 1}, TypeError, "init_from_prior"),
    ],
)
def test_bad_arguments_are_named(prior_model, kwargs, error, match):
    with pytest.raises(error, match=match):
        KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, **TINY, **kwargs)


def test_coef_without_prior_is_an_error():
    with pytest.raises(ValueError, match="needs a prior"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.1, **TINY)
    with pytest.raises(ValueError, match="needs a prior"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, init_from_prior=True, **TINY)


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
def test_learns_pendulum(algo):
    """From a random start to a pendulum that swings up, on a small budget (DDPG and TD3 alike)."""
    env = Monitor(gym.make("Pendulum-v1"))
    model = algo(
        "MlpPolicy",
        env,
        kreg_coef=0.0,
        policy_kwargs={"net_arch": [64, 64]},
        learning_starts=400,
        gamma=0.98,
        seed=0,
        action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)),
    )
    eval_env = Monitor(gym.make("Pendulum-v1"))
    eval_env.reset(seed=0)  # the same start states on every run: an unseeded one is another test each time
    before, _ = evaluate_policy(model, eval_env, n_eval_episodes=10)
    model.learn(5000)
    after, _ = evaluate_policy(model, eval_env, n_eval_episodes=10)
    assert after > before + 500, (before, after)
    assert after > -500


def test_load_with_new_kreg_coef_takes_effect(prior_model, tmp_path):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior_model, kreg_coef=0.1, **TINY)
    model.save(tmp_path / "m.zip")
    loaded = KRegDDPG.load(tmp_path / "m.zip", env=gym.make("Pendulum-v1"), kreg_coef=0.0)
    assert loaded.kreg_coef_schedule(1.0) == 0.0
    loaded.learn(150)
    assert loaded.logger.name_to_value["train/kreg_coef"] == 0.0


def test_schedule_that_turns_on_later_needs_a_prior():
    with pytest.raises(ValueError, match="needs a prior"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=lambda p: 0.1 * (1 - p), **TINY)
