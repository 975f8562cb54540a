"""Fuzzing the prior loader: damaged and hostile prior files end in a clear error or in a valid prior.

A tiny real prior (a KRegDDPG actor on Pendulum, ``net_arch=[8]``) is saved as an SB3 zip and as a ``.pth``
with its sidecar ``.json``, then mutated a few hundred times with a fixed seed: byte flips, truncations,
inserted bytes, zip entries rewritten with damaged or hostile contents. Every outcome must be either a prior
of dense, finite floating-point tensors or a ``ValueError`` / ``TypeError`` / ``FileNotFoundError``.
"""

from __future__ import annotations

import io
import json
import random
import zipfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest
import torch as th

from sb3_kreg import KRegDDPG, load_prior
from sb3_kreg.common.prior import check_prior_fits
from sb3_kreg.common.regularizer import tensor_hash

SEED = 20261216
N_RANDOM = 360  # random byte-level mutations, on top of the hand-made hostile cases
CONTRACT = (ValueError, TypeError, FileNotFoundError)
FLOATS = (th.float16, th.float32, th.float64)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny model, its SB3 zip, its actor as ``.pth`` and a sidecar recording its spaces."""
    folder = tmp_path_factory.mktemp("fuzz-source")
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, kreg_coef=0.0, seed=0)
    model.save(folder / "tiny.zip")
    state = {key: value.detach().clone() for key, value in model.actor.state_dict().items()}
    buffer = io.BytesIO()
    th.save(state, buffer)
    obs, act = model.observation_space, model.action_space
    sidecar = {
        "name": "tiny",
        "sha256": tensor_hash(state),
        "observation_shape": list(obs.shape),
        "action_shape": list(act.shape),
        "observation_space": {
            "kind": "Box",
            "shape": list(obs.shape),
            "low": obs.low.tolist(),
            "high": obs.high.tolist(),
        },
        "action_space": {"kind": "Box", "shape": list(act.shape), "low": act.low.tolist(), "high": act.high.tolist()},
    }
    return {
        "model": model,
        "zip": (folder / "tiny.zip").read_bytes(),
        "pth": buffer.getvalue(),
        "json": json.dumps(sidecar, indent=1).encode(),
        "state": state,
    }


# Byte-level mutations -------------------------------------------------------------------------------------


def _flip(rng: random.Random, raw: bytes) -> bytes:
    data = bytearray(raw)
    for _ in range(rng.randint(1, 8)):
        data[rng.randrange(len(data))] ^= rng.randint(1, 255)
    return bytes(data)


def _truncate(rng: random.Random, raw: bytes) -> bytes:
    return raw[: rng.randrange(len(raw))]


def _insert(rng: random.Random, raw: bytes) -> bytes:
    at = rng.randrange(len(raw) + 1)
    return raw[:at] + rng.randbytes(rng.randint(1, 16)) + raw[at:]


BYTE_MUTATIONS = (_flip, _truncate, _insert)


def _rewrite_zip(raw: bytes, entries: dict[str, bytes | None], compression: int = zipfile.ZIP_STORED) -> bytes:
    """The zip ``raw`` with some entries replaced (None: removed)."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(raw)) as src, zipfile.ZipFile(out, "w", compression) as dst:
        for name in src.namelist():
            content = entries.get(name, src.read(name))
            if content is not None:
                dst.writestr(name, content)
    return out.getvalue()


def _saved(obj: object) -> bytes:
    buffer = io.BytesIO()
    th.save(obj, buffer)
    return buffer.getvalue()


# Hand-made hostile contents -------------------------------------------------------------------------------


def _hostile_states(state: dict[str, th.Tensor]) -> list[tuple[str, object]]:
    """State dicts (or other objects) a prior must refuse or load safely."""
    first = next(iter(state))
    huge = th.zeros(1).expand(1 << 20, 1 << 18)  # 2**38 elements (1 TiB of float32) on a 4-byte storage
    return [
        ("sparse tensor", {**state, first: state[first].to_sparse()}),
        ("int tensor", {**state, first: state[first].to(th.int64)}),
        ("bool tensor", {**state, first: state[first] > 0}),
        ("complex tensor", {**state, first: state[first].to(th.complex64)}),
        ("NaN", {**state, first: th.full_like(state[first], float("nan"))}),
        ("inf", {**state, first: th.full_like(state[first], float("inf"))}),
        ("stride-0 view of 1 TiB", {**state, first: huge}),
        ("nested dict", {first: dict(state)}),
        ("list", list(state.values())),
        ("tensor", state[first]),
        ("int keys", dict(enumerate(state.values()))),
        ("empty dict", {}),
        ("number values", dict.fromkeys(state, 1.0)),
        ("other shapes", {key: th.zeros(3, 3) for key in state}),
        ("float64", {key: value.double() for key, value in state.items()}),
    ]


def _hostile_data(data: bytes) -> list[tuple[str, bytes]]:
    """``data`` entries of an SB3 zip that are damaged or hostile."""
    parsed = json.loads(data)
    cases: list[tuple[str, object]] = [
        ("data a list", [parsed]),
        ("data a string", "data"),
        ("observation_space a list", {**parsed, "observation_space": [1, 2]}),
        ("_shape strings", {**parsed, "observation_space": {**parsed["observation_space"], "_shape": ["x"]}}),
        ("_shape nested", {**parsed, "observation_space": {**parsed["observation_space"], "_shape": [[3]]}}),
        ("_shape float", {**parsed, "action_space": {**parsed["action_space"], "_shape": [1.5]}}),
        ("_shape huge", {**parsed, "action_space": {**parsed["action_space"], "_shape": [10**40]}}),
        ("_shape a string", {**parsed, "action_space": {**parsed["action_space"], "_shape": "1"}}),
        ("low garbage", {**parsed, "action_space": {**parsed["action_space"], "low": "[a b]", "high": 3}}),
        (":type: not a string", {**parsed, "action_space": {**parsed["action_space"], ":type:": [1]}}),
    ]
    out = [(name, json.dumps(value).encode()) for name, value in cases]
    out += [("data deeply nested", b"[" * 100_000 + b"]" * 100_000), ("data not UTF-8", b"\xff\xfe{")]
    return out


def _hostile_sidecars(sidecar: bytes) -> list[tuple[str, bytes]]:
    """Sidecars of a ``.pth`` prior that are damaged or hostile."""
    parsed = json.loads(sidecar)
    obs = parsed["observation_space"]
    cases: list[tuple[str, object]] = [
        ("sidecar a list", [parsed]),
        ("sidecar null", None),
        ("observation_shape strings", {**parsed, "observation_shape": ["x"]}),
        ("observation_shape bools", {**parsed, "observation_shape": [True]}),
        ("observation_shape a number", {**parsed, "observation_shape": 3}),
        ("space a list", {**parsed, "observation_space": [obs]}),
        ("space kind a number", {**parsed, "observation_space": {**obs, "kind": 5}}),
        ("space shape strings", {**parsed, "observation_space": {**obs, "shape": ["3"]}}),
        ("space low too short", {**parsed, "observation_space": {**obs, "low": obs["low"][:1]}}),
        ("space low strings", {**parsed, "observation_space": {**obs, "low": ["a"] * len(obs["low"])}}),
        ("space low huge ints", {**parsed, "observation_space": {**obs, "low": [10**400] * len(obs["low"])}}),
        ("space high missing", {**parsed, "observation_space": {k: v for k, v in obs.items() if k != "high"}}),
        ("shape disagrees", {**parsed, "observation_shape": [4]}),
        ("sha256 of other weights", {**parsed, "sha256": "0" * 64}),
        ("sha256 a list", {**parsed, "sha256": [1]}),
    ]
    out = [(name, json.dumps(value).encode()) for name, value in cases]
    out += [("sidecar deeply nested", b"[" * 100_000 + b"]" * 100_000), ("sidecar not UTF-8", b"\xff\xfe{")]
    return out


# The cases --------------------------------------------------------------------------------------------------

Case = tuple[str, str, bytes, bytes | None]  # label, suffix, prior bytes, sidecar bytes (for .pth)


def _cases(tiny: dict) -> list[Case]:
    rng = random.Random(SEED)
    zip_raw, pth_raw, sidecar = tiny["zip"], tiny["pth"], tiny["json"]
    with zipfile.ZipFile(io.BytesIO(zip_raw)) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    cases: list[Case] = []
    for label, state in _hostile_states(tiny["state"]):
        saved = _saved(state)
        cases.append((f"pth: {label}", ".pth", saved, None))
        policy = _saved({f"actor.{key}": value for key, value in state.items()} if isinstance(state, dict) else state)
        cases.append((f"zip policy.pth: {label}", ".zip", _rewrite_zip(zip_raw, {"policy.pth": policy}), None))
    for label, data in _hostile_data(entries["data"]):
        cases.append((f"zip: {label}", ".zip", _rewrite_zip(zip_raw, {"data": data}), None))
    for label, meta in _hostile_sidecars(sidecar):
        cases.append((f"pth: {label}", ".pth", pth_raw, meta))
    cases.append(("zip without policy.pth", ".zip", _rewrite_zip(zip_raw, {"policy.pth": None}), None))
    cases.append(("zip deflated", ".zip", _rewrite_zip(zip_raw, {}, zipfile.ZIP_DEFLATED), None))
    cases.append(("zip bzip2", ".zip", _rewrite_zip(zip_raw, {}, zipfile.ZIP_BZIP2), None))
    cases.append(("zip lzma", ".zip", _rewrite_zip(zip_raw, {}, zipfile.ZIP_LZMA), None))
    cases.append(("empty .zip", ".zip", b"", None))
    cases.append(("empty .pth", ".pth", b"", None))
    cases.append(("zip as .pth", ".pth", zip_raw, None))
    cases.append(("pth as .zip", ".zip", pth_raw, None))
    for i in range(N_RANDOM):
        mutate: Callable[[random.Random, bytes], bytes] = rng.choice(BYTE_MUTATIONS)
        target = rng.choice(("zip", "zip", "zip entry", "zip entry", "pth", "pth", "sidecar"))
        if target == "zip":
            cases.append((f"random {i}: zip {mutate.__name__}", ".zip", mutate(rng, zip_raw), None))
        elif target == "zip entry":
            name = rng.choice(["policy.pth", "policy.pth", "data", *entries])
            rewritten = _rewrite_zip(zip_raw, {name: mutate(rng, entries[name])})
            cases.append((f"random {i}: zip entry {name} {mutate.__name__}", ".zip", rewritten, None))
        elif target == "pth":
            cases.append((f"random {i}: pth {mutate.__name__}", ".pth", mutate(rng, pth_raw), sidecar))
        else:
            cases.append((f"random {i}: sidecar {mutate.__name__}", ".pth", pth_raw, mutate(rng, sidecar)))
    return cases


def _outcome(path: Path, model: KRegDDPG) -> str:
    """What loading (and fitting) the prior at ``path`` gives: 'loaded', 'loaded, refused by the model', an
    error type in the contract, or 'BAD: ...' for anything else."""
    try:
        prior = load_prior(path)
    except CONTRACT as error:
        return type(error).__name__
    except Exception as error:
        return f"BAD: {type(error).__name__}"
    for name, tensor in prior.actor_state.items():
        if tensor.layout != th.strided or tensor.dtype not in FLOATS or not bool(th.isfinite(tensor).all()):
            return f"BAD: loaded an invalid tensor {name!r} ({tensor.layout}, {tensor.dtype})"
    try:
        check_prior_fits(prior, model.actor, model.observation_space, model.action_space)
    except CONTRACT:
        return "loaded, refused by the model"
    except Exception as error:
        return f"BAD: fitting raised {type(error).__name__}"
    return "loaded"


def test_damaged_and_hostile_priors_keep_the_contract(tiny, tmp_path):
    cases = _cases(tiny)
    assert len(cases) >= 400
    tally: Counter[str] = Counter()
    bad: list[str] = []
    for i, (label, suffix, raw, sidecar) in enumerate(cases):
        path = tmp_path / f"case-{i}{suffix}"
        path.write_bytes(raw)
        if sidecar is not None:
            path.with_suffix(".json").write_bytes(sidecar)
        outcome = _outcome(path, tiny["model"])
        tally[outcome] += 1
        if outcome.startswith("BAD"):
            bad.append(f"{label}: {outcome}")
    print("\nprior fuzz tally:", dict(sorted(tally.items())))
    assert not bad, f"{len(bad)} of {len(cases)} outside the contract:\n" + "\n".join(bad)
    # The unmutated priors still load, and the hand-made hostile ones are not all refused for one reason.
    assert tally["loaded"] >= 3
    assert tally["ValueError"] >= 100


def test_hostile_tensors_are_refused_naming_the_parameter(tiny, tmp_path):
    refused = {
        "sparse tensor": "sparse_coo tensor",
        "int tensor": "dtype torch.int64",
        "bool tensor": "dtype torch.bool",
        "complex tensor": "dtype torch.complex64",
        "NaN": "non-finite",
        "inf": "non-finite",
        "stride-0 view of 1 TiB": "more than 16 MiB",
    }
    first = next(iter(tiny["state"]))
    for label, state in _hostile_states(tiny["state"]):
        if label not in refused:
            continue
        path = tmp_path / f"{label.replace(' ', '-')}.pth"
        path.write_bytes(_saved(state))
        with pytest.raises(ValueError, match=refused[label]) as error:
            load_prior(path)
        assert path.name in str(error.value) and repr(first) in str(error.value), error.value
