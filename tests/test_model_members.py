"""A model zip's members are untrusted input on load: a member of the wrong kind, type or shape is one error
naming it (never torch's advice to turn the weights-only loader off), and what a member may inflate to is
capped before and while it is read, so a small zip cannot make a load take gigabytes."""

from __future__ import annotations

import io
import json
import re
import struct
import tracemalloc
import zipfile
from pathlib import Path

import pytest
import torch as th

from sb3_kreg import KRegDDPG, KRegSAC
from sb3_kreg.cli import main

NET = {"net_arch": [16]}
EVAL = ["--env", "Pendulum-v1", "--score", "normalized_return", "--score_kwargs", "low=-1600", "high=-150"]
_MiB = 1 << 20


def _rewrite(source: Path, target: Path, members: dict[str, bytes]) -> Path:
    """A copy of a zip with some members replaced or added."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as new:
        for info in old.infolist():
            new.writestr(info.filename, members.pop(info.filename, None) or old.read(info.filename))
        for name, raw in members.items():
            new.writestr(name, raw)
    return target


def _saved(value: object) -> bytes:
    buffer = io.BytesIO()
    th.save(value, buffer)
    return buffer.getvalue()


class _NotATensor:
    """An object ``torch.save`` pickles by reference: the weights-only loader refuses it."""


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A KRegDDPG with θᴷ and a KRegSAC with an action-space prior network, saved."""
    folder = tmp_path_factory.mktemp("saved")
    prior = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), kreg_coef=0.0, seed=1)
    prior.save(folder / "prior.zip")
    KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), prior=str(folder / "prior.zip"), seed=2).save(
        folder / "theta.zip"
    )
    KRegSAC(
        "MlpPolicy", "Pendulum-v1", policy_kwargs=dict(NET), prior=str(folder / "prior.zip"), kreg_space="actions"
    ).save(folder / "actions.zip")
    return folder


def _theta_k(folder: Path) -> dict[str, th.Tensor]:
    with zipfile.ZipFile(folder / "theta.zip") as archive:
        return th.load(io.BytesIO(archive.read("kreg_theta_k.pt")), weights_only=True)


def _action_prior(folder: Path) -> dict:
    with zipfile.ZipFile(folder / "actions.zip") as archive:
        return th.load(io.BytesIO(archive.read("kreg_action_prior.pt")), weights_only=True)


def _bad_zip(saved: Path, tmp_path: Path, case: str) -> tuple[Path, str, type]:
    """A saved zip with one member made bad: the zip, the error expected and the class that loads it."""
    theta_k, action_prior = _theta_k(saved), _action_prior(saved)
    with zipfile.ZipFile(saved / "theta.zip") as archive:
        data = json.loads(archive.read("data"))
    cases: dict[str, tuple[str, dict[str, bytes], str]] = {
        "theta-pickle": ("theta.zip", {"kreg_theta_k.pt": _saved(_NotATensor())},
                         r"kreg_theta_k\.pt is not a plain tensor file and was refused"),
        "theta-shape": ("theta.zip", {"kreg_theta_k.pt": _saved({**theta_k, "mu.0.weight": th.zeros(32, 3)})},
                        r"kreg_theta_k\.pt: parameter 'mu\.0\.weight' has shape \(32, 3\), expected .* \(16, 3\)"),
        "theta-list": ("theta.zip", {"kreg_theta_k.pt": _saved(list(theta_k.values()))},
                       r"kreg_theta_k\.pt holds a list, expected θᴷ"),
        "theta-ints": ("theta.zip", {"kreg_theta_k.pt": _saved({k: v.int() for k, v in theta_k.items()})},
                       r"kreg_theta_k\.pt: parameter 'mu\.0\.weight' has dtype torch\.int32"),
        "theta-missing": ("theta.zip", {"kreg_theta_k.pt": _saved({"mu.0.weight": theta_k["mu.0.weight"]})},
                          r"kreg_theta_k\.pt has no tensor for the actor's parameter 'mu\.0\.bias'"),
        "prior-pickle": ("actions.zip", {"kreg_action_prior.pt": _saved({"spec": _NotATensor()})},
                         r"kreg_action_prior\.pt is not a plain tensor file and was refused"),
        "prior-list": ("actions.zip", {"kreg_action_prior.pt": _saved([1, 2])},
                       r"kreg_action_prior\.pt holds a list, expected a mapping with 'spec'"),
        "prior-state": ("actions.zip", {"kreg_action_prior.pt": _saved({**action_prior, "state": [th.zeros(2)]})},
                        r"kreg_action_prior\.pt holds a list, expected a mapping with 'spec' and a state dict"),
        "data-list": ("theta.zip", {"data": b"[1, 2]"}, r"its 'data' entry holds a JSON array, expected an object"),
        "data-kreg-space": ("theta.zip", {"data": json.dumps({**data, "kreg_space": 5}).encode()},
                            r"data\.kreg_space is 5, expected one of \('weights'"),
    }  # fmt: skip
    source, members, message = cases[case]
    cls = KRegSAC if source == "actions.zip" else KRegDDPG
    return _rewrite(saved / source, tmp_path / f"{case}.zip", members), message, cls


CASES = [
    "theta-pickle",
    "theta-shape",
    "theta-list",
    "theta-ints",
    "theta-missing",
    "prior-pickle",
    "prior-list",
    "prior-state",
    "data-list",
    "data-kreg-space",
]


@pytest.mark.parametrize("case", CASES)
def test_a_bad_member_is_one_error_naming_it(saved, tmp_path, case):
    path, message, cls = _bad_zip(saved, tmp_path, case)
    with pytest.raises(ValueError, match=message) as error:
        cls.load(path)
    assert "weights_only" not in str(error.value) and "Re-running" not in str(error.value)


@pytest.mark.parametrize("case", ["theta-pickle", "theta-shape", "data-list"])
@pytest.mark.parametrize("trust", [[], ["--trust-pickle"]], ids=["safe", "trusted"])
def test_evaluate_of_a_bad_member_is_one_line(saved, tmp_path, capsys, case, trust):
    path, message, _ = _bad_zip(saved, tmp_path, case)
    assert main(["evaluate", str(path), *EVAL, "--algo", "kreg_ddpg", "--n_eval_episodes", "1", *trust]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "weights_only" not in err, err
    assert err.startswith("sb3-kreg evaluate: error: ") and re.search(message, err), err


def _inflating(source: Path, target: Path, name: str, n_bytes: int, lie: bool = False) -> Path:
    """``source`` with member ``name`` replaced by ``n_bytes`` of zeros, deflated (a few hundred KiB); with ``lie``,
    the zip directory says it inflates to 1 KiB."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as new:
        for info in old.infolist():
            if info.filename != name:
                new.writestr(info.filename, old.read(info.filename))
        with new.open(name, "w") as entry:
            chunk = bytes(_MiB)
            for _ in range(n_bytes // _MiB):
                entry.write(chunk)
    if lie:
        raw = bytearray(target.read_bytes())
        encoded = name.encode()
        for signature, size_at, name_at in ((b"PK\x01\x02", 24, 46), (b"PK\x03\x04", 22, 30)):
            start = 0
            while (start := raw.find(signature, start)) >= 0:
                if raw[start + name_at : start + name_at + len(encoded)] == encoded:
                    raw[start + size_at : start + size_at + 4] = struct.pack("<L", 1024)
                start += 4
        target.write_bytes(bytes(raw))
    assert target.stat().st_size < 2 * _MiB
    return target


@pytest.mark.parametrize(
    ("member", "lie", "message"),
    [
        ("kreg_theta_k.pt", False, r"entry 'kreg_theta_k\.pt' would inflate to 200 MiB, more than the 17 MiB allowed"),
        ("data", False, r"entry 'data' would inflate to 200 MiB, more than the 16 MiB allowed"),
        ("kreg_theta_k.pt", True, r"entry 'kreg_theta_k\.pt' is damaged"),
        ("policy.pth", True, r"entry 'policy\.pth' is damaged"),
    ],
    ids=["theta-k", "data", "theta-k-lying-header", "policy-lying-header"],
)
def test_a_member_that_inflates_is_refused_in_bounded_memory(saved, tmp_path, member, lie, message):
    path = _inflating(saved / "theta.zip", tmp_path / "bomb.zip", member, 200 * _MiB, lie=lie)
    tracemalloc.start()
    try:
        with pytest.raises(Exception) as error:  # its type is checked once the memory is
            KRegDDPG.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 48 * _MiB, f"the load took {peak / _MiB:.0f} MiB before it failed ({error.value!r:.200})"
    assert error.type is ValueError and re.search(message, str(error.value)), error.value


def test_evaluate_of_an_inflating_member_is_one_line(saved, tmp_path, capsys):
    path = _inflating(saved / "theta.zip", tmp_path / "bomb.zip", "kreg_theta_k.pt", 200 * _MiB)
    for trust in ([], ["--trust-pickle"]):
        assert main(["evaluate", str(path), *EVAL, "--algo", "kreg_ddpg", "--n_eval_episodes", "1", *trust]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "would inflate to 200 MiB, more than the 17 MiB allowed" in err, err


def test_max_actor_bytes_is_taken_on_load_and_checked(saved):
    """As for ``prior=``: ``load(path, max_actor_bytes=...)`` sets the caps for a larger actor."""
    assert KRegDDPG.load(saved / "theta.zip", max_actor_bytes=64 << 20).kreg is not None
    with pytest.raises(ValueError, match=r"max_actor_bytes must be a positive int, got 0"):
        KRegDDPG.load(saved / "theta.zip", max_actor_bytes=0)
