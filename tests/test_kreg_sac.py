"""KRegSAC: stock SAC bitwise at λ = 0 (exact step), the pull to θᴷ, save/load, its prior checks."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC, TD3

from sb3_kreg import KRegSAC

NET = {"net_arch": [16, 16]}
TINY = {"policy_kwargs": NET, "learning_starts": 100, "batch_size": 32}


def _actor_vector(model):
    return th.cat([p.detach().flatten() for p in model.policy.actor.parameters()])


def _prior_vector(model):
    return th.cat([t.flatten() for t in model.kreg.prior_tensors])


@pytest.fixture(scope="module")
def sac_prior():
    return SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), seed=11)


def test_exact_kreg_coef_zero_mse_matches_stock_sac_exactly():
    stock = SAC("MlpPolicy", "Pendulum-v1", seed=7, **{**TINY, "policy_kwargs": dict(NET)}).learn(300)
    ours = KRegSAC("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, critic_loss="mse", step="exact", seed=7, **TINY)
    ours.learn(300)
    for (name, a), (_, b) in zip(stock.policy.state_dict().items(), ours.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    assert th.equal(stock.log_ent_coef, ours.log_ent_coef)


def test_huber_changes_training_from_stock_sac():
    stock = SAC("MlpPolicy", "Pendulum-v1", seed=7, **{**TINY, "policy_kwargs": dict(NET)}).learn(300)
    ours = KRegSAC("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, step="exact", seed=7, **TINY).learn(300)
    assert not th.equal(_actor_vector(stock), _actor_vector(ours))


@pytest.mark.parametrize("step", ["exact", "fast"])
def test_large_coef_pulls_sac_actor_to_prior_and_zero_does_not(sac_prior, step):
    distances = {}
    for coef in (0.0, 100.0):
        model = KRegSAC(
            "MlpPolicy", "Pendulum-v1", prior=sac_prior, kreg_coef=coef, learning_rate=1e-2, seed=0, step=step, **TINY
        )
        start = (_actor_vector(model) - _prior_vector(model)).norm().item()
        model.learn(500)
        end = (_actor_vector(model) - _prior_vector(model)).norm().item()
        distances[coef] = (start, end)
        # Logged before the last update of the window: equal up to that update's step.
        assert model.logger.name_to_value["train/prior_distance"] == pytest.approx(end, rel=0.2, abs=0.01 * start)
    start, end = distances[100.0]
    assert end < 0.1 * start
    start, end = distances[0.0]
    assert end > 0.5 * start


def test_the_log_std_head_is_regularized(sac_prior):
    model = KRegSAC("MlpPolicy", "Pendulum-v1", prior=sac_prior, seed=0, **TINY)
    assert "log_std.weight" in model.kreg.param_names and "mu.weight" in model.kreg.param_names
    assert model.kreg.param_names == [name for name, _ in model.actor.named_parameters()]


def test_save_load_continue_keeps_theta_k(tmp_path, sac_prior):
    model = KRegSAC("MlpPolicy", "Pendulum-v1", prior=sac_prior, kreg_coef=0.5, seed=0, **TINY).learn(150)
    model.save(tmp_path / "m.zip")
    loaded = KRegSAC.load(tmp_path / "m.zip", env=gym.make("Pendulum-v1"))
    assert th.equal(_prior_vector(loaded), _prior_vector(model))
    assert loaded.kreg_coef == 0.5 and loaded.prior_info == model.prior_info
    obs = np.zeros((3, 3), dtype=np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(100, reset_num_timesteps=False)
    assert "train/prior_distance" in loaded.logger.name_to_value
    # A stock SAC opens a KRegSAC zip.
    stock = SAC.load(tmp_path / "m.zip")
    assert np.array_equal(stock.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_sac_zip_is_a_weight_prior(tmp_path, sac_prior):
    sac_prior.save(tmp_path / "prior.zip")
    model = KRegSAC("MlpPolicy", "Pendulum-v1", prior=tmp_path / "prior.zip", seed=0, **TINY)
    assert th.equal(_prior_vector(model), _actor_vector(sac_prior))


def test_td3_prior_is_refused_by_sac_with_a_clear_message():
    td3 = TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), seed=0)
    with pytest.raises(ValueError, match=r"DDPG/TD3 actor .* SAC actor.*kreg_space='actions'"):
        KRegSAC("MlpPolicy", "Pendulum-v1", prior=td3, **TINY)


def test_sac_prior_is_refused_by_td3_with_a_clear_message(sac_prior):
    from sb3_kreg import KRegTD3

    with pytest.raises(ValueError, match=r"SAC actor .* DDPG/TD3 actor"):
        KRegTD3("MlpPolicy", "Pendulum-v1", prior=sac_prior, **TINY)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"critic_loss": "l1"}, "critic_loss must be one of"),
        ({"huber_delta": 0.0}, "huber_delta must be a float > 0"),
        ({"kreg_space": "logits"}, "kreg_space must be one of"),
        ({"kreg_coef": 0.3}, "needs a prior"),
        ({"target_update_interval": 0}, "target_update_interval must be an int >= 1"),
    ],
)
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises((ValueError, TypeError), match=message):
        KRegSAC("MlpPolicy", "Pendulum-v1", **kwargs)


def test_cli_trains_and_evaluates_kreg_sac(tmp_path):
    from _tiny import PENDULUM, write_tiny_hyperparams

    from sb3_kreg.cli import main
    from sb3_kreg.runs.models import detect_algo

    hyperparams = write_tiny_hyperparams(tmp_path, n_timesteps=400, noise_type=None, noise_std=None)
    text = hyperparams.read_text().replace("  noise_std: null\n", "").replace("  noise_type: null\n", "")
    hyperparams.write_text(text)
    run_dir = tmp_path / "run"
    args = ["train", "--algo", "kreg_sac", "--env", PENDULUM, "--hyperparams", str(hyperparams)]
    assert main([*args, "--run_dir", str(run_dir)]) == 0
    assert detect_algo(run_dir / "final_model.zip") == "kreg_sac"
    assert main(["evaluate", str(run_dir / "final_model.zip"), "--n_eval_episodes", "1", "--json"]) == 0
