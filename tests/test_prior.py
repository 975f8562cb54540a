import base64
import io
import json
import pickle
import zipfile

import gymnasium as gym
import pytest
import torch as th
from stable_baselines3 import DDPG, TD3

from sb3_kreg import KRegDDPG, load_prior
from sb3_kreg.common.prior import check_prior_fits

NET = {"net_arch": [16, 16]}


@pytest.fixture(scope="module")
def source_model():
    return DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=3)


@pytest.fixture(scope="module")
def source_zip(source_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("prior") / "source.zip"
    source_model.save(path)
    return path


def _theta(model):
    return {k: v.clone() for k, v in model.policy.actor.state_dict().items()}


def test_every_source_kind_gives_the_same_theta_k(source_model, source_zip, tmp_path):
    expected = _theta(source_model)
    pth = tmp_path / "actor.pth"
    th.save(source_model.policy.actor.state_dict(), pth)
    sources = [
        str(source_zip),
        source_zip,
        source_model,
        source_model.policy,
        source_model.policy.actor,
        source_model.policy.actor.state_dict(),
        source_model.policy.state_dict(),
        pth,
    ]
    hashes = set()
    for source in sources:
        prior = load_prior(source)
        assert set(prior.actor_state) == set(expected), source
        for name, tensor in expected.items():
            assert th.equal(prior.actor_state[name], tensor), (source, name)
        hashes.add(prior.sha256)
    assert len(hashes) == 1
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=source_zip, policy_kwargs=NET)
    for name, tensor in model.kreg.prior_state_dict().items():
        assert th.equal(tensor, expected[name])


def test_td3_zip_and_kreg_zip_are_priors(tmp_path):
    td3 = TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=0)
    td3.save(tmp_path / "td3.zip")
    kreg = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=tmp_path / "td3.zip", policy_kwargs=NET)
    kreg.save(tmp_path / "kreg.zip")
    assert load_prior(tmp_path / "td3.zip").sha256 == load_prior(td3).sha256
    assert load_prior(tmp_path / "kreg.zip").sha256 == load_prior(kreg).sha256


def test_other_architecture_names_first_mismatching_parameter(source_zip):
    with pytest.raises(ValueError, match=r"'mu\.0\.weight' has shape \(16, 3\) in the prior but \(32, 3\)"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", prior=source_zip, policy_kwargs={"net_arch": [32, 16]})


def test_deeper_actor_names_first_mismatch(source_zip):
    with pytest.raises(ValueError, match=r"'mu\.4\.weight' has shape \(1, 16\) in the prior but \(16, 16\)"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", prior=source_zip, policy_kwargs={"net_arch": [16, 16, 16]})


def test_missing_and_extra_parameters_are_named(source_model):
    state = dict(source_model.policy.actor.state_dict())
    del state["mu.2.bias"]
    with pytest.raises(ValueError, match=r"no parameter 'mu\.2\.bias' \(actor shape \(16,\)\)"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", prior=state, policy_kwargs=NET)
    state = dict(source_model.policy.actor.state_dict(), **{"mu.9.weight": th.ones(2, 2)})
    with pytest.raises(ValueError, match=r"'mu\.9\.weight' \(shape \(2, 2\)\) that the actor lacks"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", prior=state, policy_kwargs=NET)


def test_other_spaces_name_both_spaces(source_zip, source_model):
    env = gym.make("MountainCarContinuous-v0")
    for prior in (source_zip, source_model):
        with pytest.raises(
            ValueError, match=r"observation space Box\(shape=\(3,\).*model's observation space is Box\(shape=\(2,\)"
        ):
            KRegDDPG("MlpPolicy", env, prior=prior, policy_kwargs=NET)


def test_same_shapes_other_action_bounds_is_refused(source_zip):
    env = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0)
    with pytest.raises(ValueError, match="action space"):
        KRegDDPG("MlpPolicy", env, prior=source_zip, policy_kwargs=NET)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.zip"):
        load_prior(tmp_path / "nope.zip")


def test_zip_that_is_not_sb3_and_truncated_zip(source_zip, tmp_path):
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(ValueError, match="not an SB3 model"):
        load_prior(other)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(source_zip.read_bytes()[: source_zip.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated.zip"):
        load_prior(truncated)


class _Payload:
    """Unpickling this writes a marker file: the proof that code ran."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_untrusted_zip_runs_no_code_and_still_loads_weights(source_zip, source_model, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(source_zip) as src, zipfile.ZipFile(evil, "w") as dst:
        for name in src.namelist():
            raw = src.read(name)
            if name == "data":
                data = json.loads(raw)
                payload = base64.b64encode(pickle.dumps(_Payload(str(marker)))).decode()
                data["policy_class"][":serialized:"] = payload
                data["observation_space"][":serialized:"] = payload
                raw = json.dumps(data).encode()
            dst.writestr(name, raw)
    # sanity: the payload does run code when unpickled
    pickle.loads(base64.b64decode(json.loads(zipfile.ZipFile(evil).read("data"))["policy_class"][":serialized:"]))
    assert marker.exists()
    marker.unlink()
    prior = load_prior(evil)
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", prior=evil, policy_kwargs=NET)
    assert not marker.exists()
    assert prior.sha256 == load_prior(source_model).sha256
    assert model.prior_info["sha256"] == prior.sha256


def test_policy_pth_with_objects_is_refused(source_zip, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil_pth.zip"
    buffer = io.BytesIO()
    th.save({"actor.mu.0.weight": _Payload(str(marker))}, buffer)
    with zipfile.ZipFile(source_zip) as src, zipfile.ZipFile(evil, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, buffer.getvalue() if name == "policy.pth" else src.read(name))
    with pytest.raises(ValueError, match="refused"):
        load_prior(evil)
    assert not marker.exists()


def test_policy_pth_with_non_tensor_values_is_refused(tmp_path):
    path = tmp_path / "numbers.pth"
    th.save({"mu.0.weight": th.ones(2), "mu.0.bias": 3}, path)
    with pytest.raises(ValueError, match="'mu.0.bias' is a int, not a tensor"):
        load_prior(path)


def test_wrong_source_type():
    with pytest.raises(TypeError, match="prior must be"):
        load_prior(42)


def test_check_prior_fits_casts_dtype(source_model):
    prior = load_prior({k: v.double() for k, v in source_model.policy.actor.state_dict().items()})
    fitted = check_prior_fits(
        prior, source_model.policy.actor, source_model.observation_space, source_model.action_space
    )
    assert all(t.dtype == th.float32 for t in fitted.values())


def test_shipped_priors_load_by_name_and_fit_the_walker():
    from sb3_kreg import shipped_priors

    assert {"walker-original-mass", "walker-half-mass"} <= set(shipped_priors())
    for name in ("walker-original-mass", "walker-half-mass"):
        prior = load_prior(name)
        record = json.loads((prior_module_dir() / f"{name}.json").read_text())
        assert prior.sha256 == record["sha256"]
        model = KRegDDPG(
            "MlpPolicy", "sb3_kreg/BipedalWalkerHalfMass-v0", prior=name, policy_kwargs={"net_arch": [400, 300]}
        )
        assert model.prior_info["sha256"] == record["sha256"]


def prior_module_dir():
    from sb3_kreg.common.prior import SHIPPED_PRIORS_DIR

    return SHIPPED_PRIORS_DIR
