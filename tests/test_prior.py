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
    with pytest.raises(ValueError, match=r"refused \(weights-only load failed: Unsupported global") as error:
        load_prior(evil)
    assert not marker.exists()
    # torch's advice to load it with weights_only=False (which would run the payload) is not passed on
    assert "weights_only" not in str(error.value) and "Re-running" not in str(error.value)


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

    names = ("walker-original-mass", "walker-half-mass", "walker-original-mass-strong", "walker-heuristic-clone")
    assert set(names) <= set(shipped_priors())
    for name in names:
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


# Untrusted files: size caps ---------------------------------------------------------------------------------


def _zip_with_policy(source_zip, path, write_policy):
    """``source_zip`` with its ``policy.pth`` replaced by what ``write_policy(file)`` writes (deflated)."""
    with zipfile.ZipFile(source_zip) as src, zipfile.ZipFile(path, "w") as dst:
        for name in src.namelist():
            if name == "policy.pth":
                info = zipfile.ZipInfo(name)
                info.compress_type = zipfile.ZIP_DEFLATED
                with dst.open(info, "w") as file:
                    write_policy(file)
            else:
                dst.writestr(name, src.read(name))
    return path


def _deflated_zeros(n_bytes):
    def write(file):
        chunk = bytes(1 << 20)
        for _ in range(n_bytes >> 20):
            file.write(chunk)

    return write


def _set_directory_size(path, name, size):
    """Rewrite the uncompressed size the zip's central directory records for ``name``."""
    raw = bytearray(path.read_bytes())
    header = raw.find(b"PK\x01\x02")
    while header >= 0:
        name_length = int.from_bytes(raw[header + 28 : header + 30], "little")
        if raw[header + 46 : header + 46 + name_length] == name.encode():
            raw[header + 24 : header + 28] = size.to_bytes(4, "little")
            break
        header = raw.find(b"PK\x01\x02", header + 4)
    assert header >= 0, name
    path.write_bytes(bytes(raw))


def _opened_entries(monkeypatch):
    """Record every zip entry opened for reading (``ZipFile.read`` opens it too)."""
    opened = []
    real_open = zipfile.ZipFile.open

    def recording_open(self, name, mode="r", *args, **kwargs):
        if mode == "r":
            opened.append(name if isinstance(name, str) else name.filename)
        return real_open(self, name, mode, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", recording_open)
    return opened


def test_zip_bomb_is_refused_from_the_directory_before_inflating(source_zip, tmp_path, monkeypatch):
    import tracemalloc

    bomb = _zip_with_policy(source_zip, tmp_path / "bomb.zip", _deflated_zeros(64 << 20))
    assert bomb.stat().st_size < 1 << 20  # 64 MiB of zeros deflate to a few hundred KiB
    opened = _opened_entries(monkeypatch)
    tracemalloc.start()
    try:
        with pytest.raises(
            ValueError,
            match=r"Prior '.*bomb\.zip': entry 'policy\.pth' would inflate to 64 MiB, more than the 8 MiB allowed "
            r"for the policy of an actor of at most 1 MiB",
        ):
            load_prior(bomb, max_actor_bytes=1 << 20)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "policy.pth" not in opened
    assert peak < 4 << 20


def test_default_cap_refuses_a_gigabyte_entry(source_zip, tmp_path):
    path = _zip_with_policy(source_zip, tmp_path / "big.zip", _deflated_zeros(1 << 20))
    _set_directory_size(path, "policy.pth", 3 << 29)  # the directory claims 1.5 GiB
    with pytest.raises(
        ValueError,
        match=r"'policy\.pth' would inflate to 1\.5 GiB, more than the 128 MiB allowed for the policy of an actor "
        r"of at most 16 MiB",
    ):
        load_prior(path)


def test_directory_understating_an_entry_cannot_make_it_inflate(source_zip, tmp_path):
    import tracemalloc

    path = _zip_with_policy(source_zip, tmp_path / "liar.zip", _deflated_zeros(256 << 20))
    _set_directory_size(path, "policy.pth", 1024)
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"liar\.zip': entry 'policy\.pth' is damaged \(BadZipFile"):
            load_prior(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20


def test_pth_file_and_actor_are_capped(source_model, tmp_path):
    big = tmp_path / "big.pth"
    th.save({"mu.0.weight": th.zeros(600_000)}, big)
    with pytest.raises(
        ValueError, match=r"big\.pth' takes 2\.3 MiB, more than the 1\.0 MiB allowed for an actor of at most 1 KiB"
    ):
        load_prior(big, max_actor_bytes=1024)
    small = tmp_path / "small.pth"
    th.save(source_model.policy.actor.state_dict(), small)
    with pytest.raises(ValueError, match=r"the actor's tensors take more than 1 KiB \(at 'mu\.\d\.\w+'"):
        load_prior(small, max_actor_bytes=1024)
    assert load_prior(small).sha256 == load_prior(source_model).sha256


# Untrusted files: what a path may be ------------------------------------------------------------------------


def test_directory_and_fifo_are_named_not_missing(tmp_path, source_model):
    import os

    folder = tmp_path / "folder.zip"
    folder.mkdir()
    with pytest.raises(ValueError, match=r"folder\.zip' is a directory, not a \.zip/\.pth prior file"):
        load_prior(folder)
    fifo = tmp_path / "fifo.pth"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match=r"fifo\.pth' is a FIFO, not a \.zip/\.pth prior file"):
        load_prior(fifo)
    pth = tmp_path / "actor.pth"
    th.save(source_model.policy.actor.state_dict(), pth)
    (tmp_path / "actor.json").mkdir()
    with pytest.raises(ValueError, match=r"actor\.pth': its sidecar 'actor\.json' is a directory"):
        load_prior(pth)


def test_malformed_zip_data_is_named(source_zip, tmp_path):
    with zipfile.ZipFile(source_zip) as archive:
        data = json.loads(archive.read("data"))
    for label, value, message in (
        ("list", [data], r"its 'data' entry holds a JSON array, expected an object"),
        (
            "shape",
            {**data, "observation_space": {**data["observation_space"], "_shape": ["x"]}},
            r"data\.observation_space\._shape is \['x'\], expected a list of non-negative integers",
        ),
        ("space", {**data, "action_space": [1]}, r"data\.action_space is a JSON array, expected an object"),
    ):
        path = tmp_path / f"{label}.zip"
        with zipfile.ZipFile(source_zip) as src, zipfile.ZipFile(path, "w") as dst:
            for name in src.namelist():
                dst.writestr(name, json.dumps(value) if name == "data" else src.read(name))
        with pytest.raises(ValueError, match=rf"Prior '.*{label}\.zip': {message}"):
            load_prior(path)


def test_non_finite_and_non_float_tensors_in_memory_are_refused(source_model):
    state = dict(source_model.policy.actor.state_dict())
    with pytest.raises(ValueError, match=r"parameter 'mu\.2\.bias' has 1 non-finite value \(NaN or inf\) of 16"):
        load_prior({**state, "mu.2.bias": th.cat([th.zeros(15), th.tensor([float("nan")])])})
    with pytest.raises(ValueError, match=r"parameter 'mu\.0\.weight' has dtype torch\.int32"):
        load_prior({**state, "mu.0.weight": th.zeros(16, 3, dtype=th.int32)})


# Priors must fit the task, whatever their format -----------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A Pendulum prior written by ``export_prior``: ``<name>.pth`` and its sidecar ``<name>.json``."""
    from sb3_kreg.priors.export import export_prior

    model = KRegDDPG("MlpPolicy", "sb3_kreg/PendulumMass-v0", policy_kwargs=NET, kreg_coef=0.0, seed=1)
    weights, _ = export_prior(
        model,
        "pendulum",
        tmp_path_factory.mktemp("exported"),
        env_id="sb3_kreg/PendulumMass-v0",
        mass_scales=(1.0,),
        n_episodes=1,
        score="normalized_return",
        score_kwargs={"low": -1600, "high": -150},
    )
    return weights


def _pendulum_obs_times_100():
    env = gym.make("Pendulum-v1")
    space = env.observation_space
    scaled = gym.spaces.Box(space.low * 100, space.high * 100, dtype=space.dtype)
    return gym.wrappers.TransformObservation(env, lambda obs: obs * 100, scaled)


def test_exported_sidecar_records_spaces_and_bounds_are_checked(exported):
    from sb3_kreg.evaluation import evaluation_machine

    record = json.loads(exported.with_suffix(".json").read_text())
    assert record["evaluation"]["machine"] == evaluation_machine()  # where its scores can repeat
    assert set(evaluation_machine()) == {"cpu", "arch", "cpu_flags", "torch", "box2d"}
    assert record["action_space"] == {"kind": "Box", "shape": [1], "low": [-2.0], "high": [2.0]}
    assert record["observation_space"]["high"] == [1.0, 1.0, 8.0]
    KRegDDPG("MlpPolicy", "Pendulum-v1", prior=exported, policy_kwargs=NET)
    with pytest.raises(
        ValueError,
        match=r"Prior 'pendulum\.pth' was trained for action space Box\(shape=\(1,\), low=\[-2\.\], high=\[2\.\]\), "
        r"but the model's action space is Box\(shape=\(1,\), low=\[-1\.\], high=\[1\.\]\): the low bound differs "
        r"in 1 of 1 entries, first at index 0: -2\.0 in the prior, -1\.0 in the model",
    ):
        KRegDDPG(
            "MlpPolicy",
            gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0),
            prior=exported,
            policy_kwargs=NET,
        )
    with pytest.raises(
        ValueError,
        match=r"observation space .*: the low bound differs in 3 of 3 entries, first at index 0: -1\.0 in the prior, "
        r"-100\.0 in the model",
    ):
        KRegDDPG("MlpPolicy", _pendulum_obs_times_100(), prior=exported, policy_kwargs=NET)


def test_sidecar_with_shapes_but_no_spaces_is_refused(exported, tmp_path):
    shapes_only = tmp_path / "shapes-only.pth"
    shapes_only.write_bytes(exported.read_bytes())
    record = json.loads(exported.with_suffix(".json").read_text())
    del record["observation_space"], record["action_space"]
    shapes_only.with_suffix(".json").write_text(json.dumps(record))
    with pytest.raises(
        ValueError,
        match=r"its sidecar 'shapes-only\.json' records observation_shape \[3\] but no observation_space; a "
        r"sidecar records both",
    ):
        load_prior(shapes_only)


def test_sidecar_of_other_weights_is_refused(exported, tmp_path):
    other = tmp_path / "other.pth"
    th.save({k: v + 1 for k, v in th.load(exported, weights_only=True).items()}, other)
    other.with_suffix(".json").write_text(exported.with_suffix(".json").read_text())
    with pytest.raises(
        ValueError,
        match=r"other\.pth': its sidecar 'other\.json' records sha256 '[0-9a-f]{64}', but "
        r"the weights hash to '[0-9a-f]{64}': the sidecar belongs to other weights",
    ):
        load_prior(other)


def test_shipped_sidecars_record_the_walker_spaces():
    from sb3_kreg.common.prior_space import SpaceSummary

    env = gym.make("sb3_kreg/BipedalWalkerMass-v0")
    for name in ("walker-original-mass", "walker-half-mass", "walker-original-mass-strong", "walker-heuristic-clone"):
        prior = load_prior(name)
        for recorded, space in (
            (prior.observation_space, env.observation_space),
            (prior.action_space, env.action_space),
        ):
            assert recorded is not None and recorded.low is not None
            assert recorded.difference(SpaceSummary.of(space)) is None
        with pytest.raises(ValueError, match=r"action space .*: the low bound differs in 4 of 4 entries"):
            KRegDDPG(
                "MlpPolicy",
                gym.wrappers.RescaleAction(env, -0.5, 0.5),
                prior=name,
                policy_kwargs={"net_arch": [400, 300]},
            )


def test_values_beyond_the_actors_dtype_are_refused(source_model):
    state = {k: v.double() for k, v in source_model.policy.actor.state_dict().items()}
    state["mu.0.bias"] = th.full_like(state["mu.0.bias"], 1e300)
    prior = load_prior(state)
    with pytest.raises(ValueError, match=r"parameter 'mu\.0\.bias' has values beyond the range of the actor's dtype"):
        check_prior_fits(prior, source_model.policy.actor, source_model.observation_space, source_model.action_space)


def test_zip_directory_and_json_caps(source_zip, tmp_path, monkeypatch):
    from sb3_kreg.common import prior as prior_module
    from sb3_kreg.common import untrusted_file

    monkeypatch.setattr(untrusted_file, "MAX_ZIP_DIRECTORY_BYTES", 100)
    monkeypatch.setattr(zipfile, "ZipFile", None)  # the directory is refused before zipfile reads it
    with pytest.raises(ValueError, match=r"source\.zip': its zip directory takes \d+ bytes, more than the 100 bytes"):
        load_prior(source_zip)
    monkeypatch.undo()
    monkeypatch.setattr(prior_module, "MAX_JSON_BYTES", 1000)
    with pytest.raises(ValueError, match=r"entry 'data' would inflate to [\d.]+ KiB, more than the 1000 bytes allowed"):
        load_prior(source_zip)


def test_odd_paths_keep_the_contract(tmp_path):
    with pytest.raises(FileNotFoundError, match="~no-such-user-here"):
        load_prior("~no-such-user-here/prior.zip")
    with pytest.raises(ValueError, match="NUL"):
        load_prior(str(tmp_path / "a\0b.zip"))
    with pytest.raises(TypeError, match="got bytes"):
        load_prior(tmp_path.as_posix().encode())
