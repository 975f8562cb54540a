"""KRegDDPG and KRegTD3 as drop-ins for SB3's DDPG and TD3: construction, and zips in both directions."""

import io
import subprocess
import sys
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, TD3
from stable_baselines3.td3.policies import TD3Policy

from sb3_kreg import KRegDDPG, KRegTD3
from sb3_kreg.common.policies import MlpPolicy

NET = {"net_arch": [16, 16]}
TINY = {"policy_kwargs": NET, "learning_starts": 50, "batch_size": 32}
PAIRS = [(KRegDDPG, DDPG), (KRegTD3, TD3)]


def _obs(n: int = 8) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def _theta_k(model) -> list[th.Tensor]:
    return [t.clone() for t in model.kreg.prior_tensors]


@pytest.mark.parametrize("ours", [KRegDDPG, KRegTD3])
def test_sb3_docs_snippet_without_a_prior_is_lambda_zero_and_with_one_the_papers(ours):
    plain = ours("MlpPolicy", "Pendulum-v1", **TINY)
    assert plain.kreg_coef == 0.0 and plain.kreg is None and plain.critic_loss == "huber"
    plain.learn(60)
    regularized = ours("MlpPolicy", "Pendulum-v1", prior=plain, **TINY)
    assert regularized.kreg_coef == 0.1 and regularized.kreg is not None


@pytest.mark.parametrize(("ours", "stock"), PAIRS)
def test_stock_sb3_loads_our_zip_and_predicts_the_same(ours, stock, tmp_path):
    prior = stock("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=1)
    model = ours("MlpPolicy", "Pendulum-v1", prior=prior, seed=2, **TINY).learn(80)
    model.save(tmp_path / "kreg")  # SB3 adds .zip
    with zipfile.ZipFile(tmp_path / "kreg.zip") as archive:
        names = archive.namelist()
    assert "kreg_theta_k.pt" in names and not any(name.startswith("kreg") and name.endswith(".pth") for name in names)

    loaded = stock.load(tmp_path / "kreg.zip")
    assert type(loaded) is stock and loaded.policy_class is TD3Policy
    np.testing.assert_array_equal(loaded.predict(_obs(), deterministic=True)[0], model.predict(_obs(), True)[0])
    # What stock SB3 keeps of ours: plain attributes it never reads; it trains as stock DDPG/TD3.
    assert loaded.kreg_coef == 0.1 and loaded.prior_info == model.prior_info and not hasattr(loaded, "kreg")

    # And back: θᴷ, λ and our policy class come back from the same zip.
    again = ours.load(tmp_path / "kreg.zip")
    assert again.policy_class is MlpPolicy and again.kreg_coef == 0.1 and again.critic_loss == "huber"
    for saved, restored in zip(_theta_k(model), _theta_k(again), strict=True):
        th.testing.assert_close(saved, restored, rtol=0, atol=0)
    assert again.kreg.hash() == model.prior_info["sha256"]


def test_a_plain_sb3_install_without_this_package_loads_our_zip(tmp_path):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET), **TINY)
    model.save(tmp_path / "kreg.zip")
    expected = model.predict(_obs(), deterministic=True)[0]
    np.save(tmp_path / "expected.npy", expected)
    np.save(tmp_path / "obs.npy", _obs())
    script = f"""
import sys, importlib.abc
class NoSb3Kreg(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "sb3_kreg":
            raise ImportError("sb3_kreg is not installed here")
sys.meta_path.insert(0, NoSb3Kreg())
import gymnasium as gym
import numpy as np
from stable_baselines3 import DDPG
model = DDPG.load({str(tmp_path / "kreg.zip")!r})
action = model.predict(np.load({str(tmp_path / "obs.npy")!r}), deterministic=True)[0]
np.testing.assert_array_equal(action, np.load({str(tmp_path / "expected.npy")!r}))
assert "sb3_kreg" not in sys.modules
print("ok")
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("ok")


@pytest.mark.parametrize(("ours", "stock"), PAIRS)
def test_we_load_a_stock_zip_as_a_model_without_prior_keeping_its_mse(ours, stock, tmp_path):
    model = stock("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, learning_starts=50, batch_size=32, seed=3).learn(60)
    model.save(tmp_path / "stock.zip")
    loaded = ours.load(tmp_path / "stock.zip", env=gym.make("Pendulum-v1"))
    assert type(loaded) is ours and loaded.kreg is None and loaded.kreg_coef == 0.0
    assert loaded.critic_loss == "mse" and loaded.policy_class is MlpPolicy
    np.testing.assert_array_equal(loaded.predict(_obs(), deterministic=True)[0], model.predict(_obs(), True)[0])
    loaded.learn(60)  # it trains on

    huber = ours.load(tmp_path / "stock.zip", critic_loss="huber")
    assert huber.critic_loss == "huber"


def test_save_and_load_through_a_buffer_and_set_parameters_from_a_path(tmp_path):
    prior = DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=4)
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior, **TINY)
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    loaded = KRegDDPG.load(buffer)
    for saved, restored in zip(_theta_k(model), _theta_k(loaded), strict=True):
        th.testing.assert_close(saved, restored, rtol=0, atol=0)

    model.save(tmp_path / "m.zip")
    other = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET), **TINY)
    other.set_parameters(str(tmp_path / "m.zip"))
    for saved, restored in zip(_theta_k(model), _theta_k(other), strict=True):
        th.testing.assert_close(saved, restored, rtol=0, atol=0)


def test_a_zip_with_theta_k_as_a_kreg_pth_member_is_refused(tmp_path):
    prior = DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=5)
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior, **TINY)
    model.save(tmp_path / "new.zip")
    with zipfile.ZipFile(tmp_path / "new.zip") as new, zipfile.ZipFile(tmp_path / "other.zip", "w") as other:
        for name in new.namelist():
            if name != "kreg_theta_k.pt":
                other.writestr(name, new.read(name))
        entry = io.BytesIO()
        th.save(model.kreg.state_dict(), entry)
        other.writestr("kreg.pth", entry.getvalue())
    with pytest.raises(ValueError, match=r"other\.zip': member 'kreg\.pth' is not one sb3-kreg reads"):
        KRegDDPG.load(tmp_path / "other.zip")
