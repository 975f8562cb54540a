"""Run folders are never destroyed by a command that did not say so; configs cannot run code or exhaust
memory; values that cannot train are refused before anything is written (exit 2, one line)."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import yaml
from _tiny import PENDULUM, TINY, files_under, score_rows, write_tiny_experiment, write_tiny_hyperparams

import sb3_kreg.runs.runner as runner_module
from sb3_kreg.cli import main
from sb3_kreg.config import ConfigError, load_yaml, parse_assignment
from sb3_kreg.config.safe_yaml import MAX_DEPTH, YamlError, load_yaml_text
from sb3_kreg.registry import TRUST_ENV
from sb3_kreg.runs.checkpoints import latest_checkpoint, write_checkpoint
from sb3_kreg.runs.exit_codes import EXIT_BUSY
from sb3_kreg.runs.models import load_model
from sb3_kreg.runs.run_lock import RunLock


def _train(tmp_path: Path, run_dir: Path, *extra: str, **overrides: Any) -> int:
    hyperparams = str(write_tiny_hyperparams(tmp_path, **overrides))
    return main(["train", "--env", PENDULUM, "--hyperparams", hyperparams, "--run_dir", str(run_dir), *extra])


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` (but the lock) with a hash of its content."""
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in files_under(folder)
        if path.name != ".lock"
    }


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(autouse=True)
def _no_trusted_modules(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TRUST_ENV, raising=False)


# --- data loss ----------------------------------------------------------------------------------------


def test_train_refuses_a_folder_of_user_files_and_touches_nothing(tmp_path, capsys):
    run_dir = tmp_path / "mine"
    for name, text in {
        "notes.txt": "my notes",
        "scores.csv": "epoch,score_mean\n1,0.9\n",
        "tb/events.out.tfevents.1": "events",
        "checkpoints/epoch-000001/state.json": "{}",
        "final_model.zip": "not ours",
        "best.json": "{}",
    }.items():
        (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
        (run_dir / name).write_text(text)
    before = _snapshot(run_dir)
    assert _train(tmp_path, run_dir, "--quiet") == 2
    line = _one_error_line(capsys)
    assert str(run_dir) in line and "holds no sb3-kreg run" in line and "notes.txt" in line
    assert _snapshot(run_dir) == before
    assert not (run_dir / ".lock").exists()


def test_train_accepts_an_empty_existing_folder(tmp_path):
    run_dir = tmp_path / "empty"
    run_dir.mkdir()
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200) == 0
    assert (run_dir / "done").is_file()


@pytest.fixture(scope="module")
def resumable(tmp_path_factory):
    """A run folder with scores and a complete checkpoint after its last epoch, and no ``done``: resumable."""
    tmp_path = tmp_path_factory.mktemp("resumable")
    run_dir = tmp_path / "run"
    hyperparams = str(write_tiny_hyperparams(tmp_path))
    assert main(["train", "--env", PENDULUM, "--hyperparams", hyperparams, "--run_dir", str(run_dir), "--quiet"]) == 0
    env = gym.make(PENDULUM)
    model = load_model(run_dir / "final_model.zip", env=env, safe=False)  # our own file: trusted, for training
    model.replay_buffer.add(  # type: ignore[union-attr]
        *[env.observation_space.sample()[None]] * 2, env.action_space.sample()[None], [0.0], [False], [{}]
    )
    write_checkpoint(model, run_dir, epoch=3)
    (run_dir / "done").unlink()
    return run_dir


@pytest.fixture
def run_copy(resumable, tmp_path):
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(resumable, copy)
    (copy / ".lock").unlink(missing_ok=True)
    return copy


def _checkpoint_dir(run_dir: Path) -> Path:
    return next((run_dir / "checkpoints").glob("epoch-*"))


def test_intact_checkpoint_resumes(run_copy):
    assert latest_checkpoint(run_copy) is not None
    assert main(["train", "--run_dir", str(run_copy), "--quiet"]) == 0
    assert (run_copy / "done").is_file()


@pytest.mark.parametrize(
    ("damage", "expected"),
    [
        (lambda cp: (cp / "state.json").write_text("{garbled"), "its state.json is unreadable"),
        (lambda cp: (cp / "state.json").write_text("[1, 2]"), "its state.json is unreadable"),
        (lambda cp: (cp / "state.json").unlink(), "it has no state.json"),
        (
            lambda cp: (cp / "state.json").write_text(
                json.dumps(json.loads((cp / "state.json").read_text()) | {"resumed_after": "1"})
            ),
            "resumed_after is '1', not a list of epochs",
        ),
        (
            lambda cp: (cp / "state.json").write_text(
                json.dumps(json.loads((cp / "state.json").read_text()) | {"machines": [{"cpu": 3}]})
            ),
            "machines is [{'cpu': 3}], not a list of machine records",
        ),
        (lambda cp: (cp / "model.zip").write_bytes(b""), "model.zip is missing or empty"),
        (
            lambda cp: (cp / "model.zip").write_bytes((cp / "model.zip").read_bytes()[:300]),
            "model.zip is not a readable zip",
        ),
        (
            lambda cp: (cp / "replay_buffer.pkl").write_bytes((cp / "replay_buffer.pkl").read_bytes()[:200]),
            "replay buffer replay_buffer.pkl is damaged",
        ),
    ],
    ids=[
        "garbled-state",
        "state-not-an-object",
        "missing-state",
        "bad-resumes",
        "bad-machines",
        "empty-model",
        "truncated-model",
        "truncated-buffer",
    ],
)
def test_damaged_checkpoint_is_reported_and_nothing_changes(run_copy, capsys, damage, expected):
    damage(_checkpoint_dir(run_copy))
    before = _snapshot(run_copy)
    assert main(["train", "--run_dir", str(run_copy), "--quiet"]) == 2
    line = _one_error_line(capsys)
    assert expected in line and str(_checkpoint_dir(run_copy)) in line and "nothing was changed" in line
    assert _snapshot(run_copy) == before  # scores, model, buffer: all kept


def test_damaged_newest_checkpoint_names_the_intact_earlier_one(run_copy, capsys):
    newest = _checkpoint_dir(run_copy)
    earlier = newest.with_name("epoch-000002")
    import shutil

    shutil.copytree(newest, earlier)
    (newest / "state.json").write_text("")
    assert main(["train", "--run_dir", str(run_copy), "--quiet", "--dry_run"]) == 2
    line = _one_error_line(capsys)
    assert f"the earlier checkpoint {earlier} (epoch 3) is intact" in line


def test_busy_run_is_busy_even_while_its_checkpoint_changes(run_copy, capsys):
    """The lock is taken before the checkpoints are read: a damaged (half-replaced) checkpoint of a run
    another process holds reads as busy (exit 75), not as damaged."""
    (_checkpoint_dir(run_copy) / "state.json").unlink()
    other = RunLock(run_copy)  # another open file: flock conflicts as with another process
    other.acquire()
    try:
        assert main(["train", "--run_dir", str(run_copy), "--quiet"]) == EXIT_BUSY
        assert "being trained by another process" in capsys.readouterr().err
        assert main(["train", "--run_dir", str(run_copy), "--dry_run"]) == EXIT_BUSY
    finally:
        other.release()


def test_unstarted_folder_takes_the_corrected_config(tmp_path, capsys):
    """A run that failed before its first checkpoint or score has not started: the corrected command runs."""
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200) == 0
    for name in ("done", "scores.csv", "final_model.zip", "best_model.zip", "best.json"):
        (run_dir / name).unlink(missing_ok=True)
    import shutil

    shutil.rmtree(run_dir / "checkpoints")
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200, learning_rate=5.0e-4) == 0
    assert yaml.safe_load((run_dir / "config.yml").read_text())["hyperparams"]["learning_rate"] == 5.0e-4
    # A started run still refuses another config.
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200, learning_rate=1.0e-4) == 2
    assert "holds a different config" in capsys.readouterr().err


# --- code and resources from untrusted files ----------------------------------------------------------

HOSTILE = {
    "popen": {"score": "subprocess:Popen", "score_kwargs": {"args": "touch {marker}", "shell": True}},
    "system": {"score": "os:system", "score_kwargs": {"command": "touch {marker}"}},
    "demonstrator": {"demonstrations": 100, "demonstrator": "os:getcwd"},
}


def _hostile(name: str, marker: Path) -> dict[str, Any]:
    entry = yaml.safe_load(yaml.safe_dump(HOSTILE[name]).replace("{marker}", str(marker)))
    return entry


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_config_cannot_import_and_call_other_modules(tmp_path, capsys, name):
    marker = tmp_path / "pwned"
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--dry_run", **_hostile(name, marker)) == 2
    line = _one_error_line(capsys)
    assert "not trusted" in line and "--trust-module" in line
    assert not marker.exists() and not run_dir.exists()


def test_sweep_list_cannot_run_code_from_an_experiment_file(tmp_path, capsys):
    from _tiny import write_pendulum_prior

    marker = tmp_path / "pwned"
    prior = write_pendulum_prior(tmp_path)
    experiment = write_tiny_experiment(tmp_path, prior)
    data = yaml.safe_load(experiment.read_text())
    data["hyperparams"].update(_hostile("popen", marker))
    experiment.write_text(yaml.safe_dump(data, allow_unicode=True))
    assert main(["sweep", str(experiment), "--root", str(tmp_path / "sweep"), "--list"]) == 2
    assert "not trusted" in capsys.readouterr().err
    assert not marker.exists() and not (tmp_path / "sweep").exists()


def test_trusted_module_is_imported_when_named_on_the_command_line(tmp_path, monkeypatch, capsys):
    module = tmp_path / "my_scores.py"
    module.write_text(
        "def half(summary):\n    return {'score': 0.5}\n"  # a user's own score function
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--dry_run", score="my_scores:half", score_kwargs={}) == 2
    assert "--trust-module my_scores" in capsys.readouterr().err
    trusted = ("--dry_run", "--trust-module", "my_scores")
    assert _train(tmp_path, run_dir, *trusted, score="my_scores:half", score_kwargs={}) == 0
    assert os.environ[TRUST_ENV] == "my_scores"  # handed to the processes a sweep starts
    assert main(["train", "--run_dir", str(run_dir), "--trust-module", "not a module"]) == 2


def test_yaml_bombs_and_binary_files_are_one_error(tmp_path):
    binary = tmp_path / "binary.yml"
    binary.write_bytes(bytes(range(256)) * 4)
    deep = tmp_path / "deep.yml"
    deep.write_text("policy_kwargs: " + "[" * 5000 + "]" * 5000 + "\n")
    bomb = tmp_path / "bomb.yml"
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i, name in enumerate("bcdefghi"):
        previous = "abcdefghi"[i]
        lines.append(f"{name}: &{name} [" + ",".join([f"*{previous}"] * 9) + "]")
    lines.append("policy_kwargs: *i")
    bomb.write_text("\n".join(lines) + "\n")
    duplicate = tmp_path / "duplicate.yml"
    duplicate.write_text("gamma: 0.99\nbatch_size: 32\ngamma: 0.5\n")
    expected = {
        binary: "not a UTF-8 text file",
        deep: f"nested deeper than {MAX_DEPTH} levels",
        bomb: "aliases expand to more than",
        duplicate: "duplicate key 'gamma' at line 3 (first at line 1)",
    }
    for path, message in expected.items():
        with pytest.raises(ConfigError) as info:
            load_yaml(path)
        assert message in str(info.value) and str(path) in str(info.value), str(info.value)
    with pytest.raises(ConfigError, match="cannot read"):
        load_yaml(tmp_path)  # a folder
    fifo = tmp_path / "fifo.yml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_yaml(fifo)  # refused without opening it (reading a FIFO would block)
    flow = "{" + ", ".join(lines[:-1]) + ", x: *i}"  # the same bomb in one --set value
    with pytest.raises(ConfigError, match="aliases expand"):
        parse_assignment("policy_kwargs=" + flow)


def test_merge_keys_are_not_duplicates():
    text = "base: &base {gamma: 0.9, tau: 0.01}\nentry:\n  <<: *base\n  gamma: 0.99\n"
    assert load_yaml_text(text, "t")["entry"] == {"gamma": 0.99, "tau": 0.01}
    with pytest.raises(YamlError, match="duplicate key 'gamma'"):
        load_yaml_text("entry:\n  <<: {tau: 1}\n  gamma: 1\n  gamma: 2\n", "t")


def test_hostile_hyperparams_file_through_the_cli(tmp_path, capsys):
    file = tmp_path / "bad.yml"
    file.write_text(f"{PENDULUM}:\n  n_timesteps: 200\n  n_timesteps: 400\n")
    run_dir = tmp_path / "run"
    args = ["train", "--env", PENDULUM, "--hyperparams", str(file), "--run_dir", str(run_dir), "--dry_run"]
    assert main(args) == 2
    assert "duplicate key 'n_timesteps'" in _one_error_line(capsys)
    file.write_bytes(b"\xff\xfe\x00binary")
    assert main(args) == 2
    assert "not a UTF-8 text file" in _one_error_line(capsys)
    assert not run_dir.exists()


# --- values that cannot train -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"batch_size": 0}, "batch_size"),
        ({"train_freq": 0}, "train_freq"),
        ({"eval_seed": -1}, "eval_seed"),
        ({"buffer_size": -5}, "buffer_size"),
        ({"gamma": 1.5}, "gamma"),
        ({"gamma": -0.1}, "gamma"),
        ({"tau": 0.0}, "tau"),
        ({"tau": 1.5}, "tau"),
        ({"gradient_steps": -2}, "gradient_steps"),
        ({"gradient_steps": 0}, "gradient_steps"),
        ({"learning_starts": -1}, "learning_starts"),
        ({"huber_delta": float("inf")}, "huber_delta"),
        ({"policy_kwargs": "dict(net_arch=[0])"}, "net_arch"),
        ({"policy_kwargs": "dict(net_arch=[16, -4])"}, "net_arch"),
        ({"policy_kwargs": "dict(net_arch=dict(pi=[16], qf=[0]))"}, "net_arch"),
        ({"buffer_size": 10**12}, "buffer_size"),
    ],
    ids=lambda value: str(value) if not isinstance(value, dict) else "-".join(f"{k}={v}" for k, v in value.items()),
)
def test_values_that_cannot_train_are_refused_before_writing(tmp_path, capsys, overrides, key):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--dry_run", **overrides) == 2
    line = _one_error_line(capsys)
    assert key in line, line
    assert _train(tmp_path, run_dir, "--quiet", **overrides) == 2
    capsys.readouterr()
    assert not run_dir.exists()


def test_walker_mass_the_physics_engine_cannot_hold_is_refused_before_writing(tmp_path, capsys):
    walker = "sb3_kreg/BipedalWalkerMass-v0"
    file = tmp_path / "walker.yml"
    file.write_text(yaml.safe_dump({walker: {**TINY, "score": "bipedal", "score_kwargs": {}}}))
    run_dir = tmp_path / "run"
    args = ["train", "--env", walker, "--hyperparams", str(file), "--run_dir", str(run_dir), "--mass_scale", "1e39"]
    assert main([*args, "--dry_run"]) == 2
    line = _one_error_line(capsys)
    assert "mass_scale" in line and "fails when it runs" in line
    assert not run_dir.exists()


def test_buffer_memory_error_says_how_much(tmp_path, capsys, monkeypatch):
    import sb3_kreg.runs.preparation as preparation

    monkeypatch.setattr(preparation, "_available_memory", lambda: 2**30)  # 1 GiB, whatever this machine has
    assert _train(tmp_path, tmp_path / "run", "--dry_run", buffer_size=10**8) == 2
    line = _one_error_line(capsys)
    assert "GiB of memory" in line and "1.0 GiB is available" in line and "lower buffer_size" in line
    assert _train(tmp_path, tmp_path / "run", "--dry_run", buffer_size=10**12) == 2  # past any sane size
    assert "buffer_size: expected an int in [1, 100_000_000]" in _one_error_line(capsys)


class _NaNReward(gym.Wrapper):
    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, float("nan"), terminated, truncated, info


def _nan_env(nan_reward: bool = False) -> gym.Env:
    env = gym.make("Pendulum-v1")
    return _NaNReward(env) if nan_reward else env


def test_evaluation_env_returning_nan_stops_the_run(tmp_path, capsys):
    env_id = "tests/NaNEvalPendulum-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=_nan_env, max_episode_steps=200)
    file = tmp_path / "nan.yml"
    file.write_text(yaml.safe_dump({env_id: {**TINY, "eval_env_kwargs": {"nan_reward": True}}}))
    run_dir = tmp_path / "run"
    assert main(["train", "--env", env_id, "--hyperparams", str(file), "--run_dir", str(run_dir), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "could not be scored" in err and "non-finite reward" in err and "learning_rate" not in err
    assert not (run_dir / "done").exists() and not (run_dir / "scores.csv").exists()


@pytest.mark.parametrize(
    ("code", "advice"), [(errno.ENOSPC, "free disk space"), (errno.EROFS, "read-only"), (errno.EACCES, "may not")]
)
def test_disk_full_or_read_only_is_one_line(tmp_path, capsys, monkeypatch, code, advice):
    def fail(path: Any, text: str) -> None:
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(runner_module, "atomic_write_text", fail)
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200) == 74
    line = _one_error_line(capsys)
    assert advice in line and "config.yml" in line


def test_prior_free_config_passing_dry_run_trains_its_first_epoch(tmp_path):
    """What --dry_run accepts trains: the check builds and runs the env and the evaluation env."""
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--dry_run", n_timesteps=200) == 0
    assert not run_dir.exists()
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200) == 0
    assert [row["epoch"] for row in score_rows(run_dir)] == ["1"]


def test_checkpoint_model_without_its_policy_is_damaged(run_copy):
    """A checkpoint's model.zip with its members is accepted; one without 'policy.pth' is damaged."""
    model = _checkpoint_dir(run_copy) / "model.zip"
    with zipfile.ZipFile(model) as archive:
        members = {name: archive.read(name) for name in archive.namelist() if name != "policy.pth"}
    with zipfile.ZipFile(model, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    with pytest.raises(ConfigError, match=r"model.zip lacks \['policy.pth'\]"):
        latest_checkpoint(run_copy)


def test_prior_that_is_a_folder_or_fifo_is_named_not_missing(tmp_path, capsys):
    folder = tmp_path / "prior.zip"
    folder.mkdir()
    fifo = tmp_path / "prior.pth"
    os.mkfifo(fifo)
    for path, kind in ((folder, "is a directory"), (fifo, "is not a regular file")):
        assert _train(tmp_path, tmp_path / "run", "--dry_run", "--prior", str(path)) == 2
        line = _one_error_line(capsys)
        assert kind in line and "does not exist" not in line


# --- callbacks a config names -------------------------------------------------------------------------

CHECKPOINT = "stable_baselines3.common.callbacks.CheckpointCallback"


def test_a_trusted_callback_entry_must_name_a_callback_class_before_it_is_called(tmp_path, capsys, monkeypatch):
    """A trusted module's entry that is a function or another class is refused without calling it, dry run too."""
    ran = tmp_path / "ran"
    (tmp_path / "my_factories.py").write_text(
        "from stable_baselines3.common.callbacks import BaseCallback\n"
        "class Quiet(BaseCallback):\n"
        "    def _on_step(self):\n"
        "        return True\n"
        "def make(path):\n"
        "    open(path, 'w').write('called')\n"
        "    return Quiet()\n"
        "class NotACallback:\n"
        "    def __init__(self, path):\n"
        "        open(path, 'w').write('called')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    run_dir = tmp_path / "run"
    trust = ("--trust-module", "my_factories")
    for name in ("my_factories.make", "my_factories.NotACallback"):
        callback = [{name: {"path": str(ran)}}]
        assert _train(tmp_path, run_dir, "--dry_run", *trust, callback=callback) == 2
        line = _one_error_line(capsys)
        assert name in line and "not a subclass of SB3's BaseCallback" in line, line
        assert not ran.exists() and not run_dir.exists()
    callback = [{"my_factories.Quiet": {"verbose": 0}}]
    assert _train(tmp_path, run_dir, "--dry_run", *trust, callback=callback) == 0  # a callback class is fine
    assert _train(tmp_path, run_dir, "--dry_run", *trust, callback=[{"my_factories.Quiet": {"path": "x"}}]) == 2
    assert "unexpected keyword argument 'path'" in _one_error_line(capsys)


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({CHECKPOINT: {"save_freq": 0, "save_path": "saves"}}, "save_freq: expected an int in [1, "),
        ({CHECKPOINT: {"save_freq": "ten", "save_path": "saves"}}, "save_freq: expected int, got str 'ten'"),
        ({CHECKPOINT: {"save_freq": 100}}, "missing argument(s) ['save_path']"),
        ({CHECKPOINT: {"save_freq": 100, "save_path": "saves", "every": 3}}, "every: unknown argument"),
        ({CHECKPOINT: {"save_freq": 100, "save_path": "{outside}"}}, "is outside the run folder"),
        ({CHECKPOINT: {"save_freq": 100, "save_path": "../outside"}}, "is outside the run folder"),
        ({CHECKPOINT: {"save_freq": 100, "save_path": "checkpoints/epoch-999999"}}, "the run's own 'checkpoints'"),
        ({CHECKPOINT: {"save_freq": 100, "save_path": "scores.csv"}}, "the run's own 'scores.csv'"),
        ({CHECKPOINT: {"save_freq": 100, "save_path": "saves", "name_prefix": "../../x"}}, "not a plain file name"),
        ({"stable_baselines3.common.callbacks.LogEveryNTimesteps": {"n_steps": 0}}, "n_steps: expected an int"),
        ({"stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes": {"max_episodes": -1}}, "max_episodes"),
        ({"stable_baselines3.common.callbacks.ProgressBarCallback": {"x": 1}}, "takes no arguments"),
    ],
    ids=lambda value: str(value)[:40] if isinstance(value, str) else None,
)
def test_registered_callback_arguments_are_checked_by_dry_run(tmp_path, capsys, entry, message):
    """Arguments that would write outside the run folder, over its own files, or crash once it exists."""
    outside = tmp_path / "outside"
    entry = yaml.safe_load(yaml.safe_dump(entry).replace("'{outside}'", str(outside)))
    run_dir = tmp_path / "run"
    for mode in ("--dry_run", "--quiet"):
        assert _train(tmp_path, run_dir, mode, n_timesteps=200, callback=[entry]) == 2
        line = _one_error_line(capsys)
        assert message in line, line
        assert not run_dir.exists() and not outside.exists()


# --- numeric ranges and devices -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"device": "float16"}, "device: expected a torch device, one of 'auto', 'cpu', 'cuda'"),
        ({"device": "meta"}, "device: expected one of"),
        ({"device": "cuda:99"}, "device: 'cuda:99'"),
        ({"n_eval_episodes": 10**12}, "n_eval_episodes: expected an int in [1, 1000], got 1000000000000"),
        ({"learning_rate": 2**63}, "learning_rate: expected a float in (0, 1], got 9.223372036854776e+18"),
        ({"learning_rate": "lin_5.0"}, "learning_rate: the schedule's start: expected a float in (0, 1]"),
        ({"n_timesteps": 10**12, "epoch_steps": 200}, "n_timesteps: expected an int in [1, 1_000_000_000]"),
        ({"kreg_coef": 1e30}, "kreg_coef: expected a float in [0, 10_000]"),
        ({"noise_std": 1e9}, "noise_std: expected a float in [0, 10]"),
        ({"gradient_steps": 10**9}, "gradient_steps: expected an int in [1, 1000], or -1"),
        ({"batch_size": 10**9}, "batch_size: expected an int in [1, 100_000]"),
        ({"policy_kwargs": "dict(net_arch=[1000000])"}, "net_arch: layer size: expected an int in [1, 8192]"),
        ({"eval_env_kwargs": {"max_episode_steps": 10**12}}, "max_episode_steps: expected an int in [1, 1_000_000]"),
        ({"gamma": 10**400}, "gamma: expected float, got an int too large for a float"),
    ],
    ids=lambda value: "-".join(f"{k}={str(v)[:12]}" for k, v in value.items()) if isinstance(value, dict) else None,
)
def test_values_outside_their_sane_range_are_refused_by_dry_run(tmp_path, capsys, overrides, message):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--dry_run", **overrides) == 2
    line = _one_error_line(capsys)
    assert message in line, line
    assert not run_dir.exists()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"noise_std": -(10**400)}, "noise_std: expected a float >= 0 or a list of them"),
        ({"policy": "MultiInputPolicy"}, "policy: MultiInputPolicy takes Dict observations"),
        ({"demonstrations": 50, "demonstrator": "bipedal_heuristic"}, "demonstrator 'bipedal_heuristic' cannot act"),
        ({"n_envs": 2, "train_freq": [1, "episode"]}, "train_freq: train_freq [1, 'episode'] counts episodes"),
    ],
    ids=["huge-negative-noise", "multi-input-on-box", "walker-demonstrator-on-pendulum", "episodes-with-two-envs"],
)
def test_what_the_config_fuzzer_found_is_refused_before_writing(tmp_path, capsys, overrides, message):
    """Configs that passed --dry_run and then failed (with a traceback, or after the folder existed)."""
    run_dir = tmp_path / "run"
    for mode in ("--dry_run", "--quiet"):
        assert _train(tmp_path, run_dir, mode, **overrides) == 2
        assert message in _one_error_line(capsys)
        assert not run_dir.exists()


def test_numbers_too_long_to_read_are_one_error(tmp_path, capsys):
    digits = "1" * 5000  # more than Python converts from text
    file = tmp_path / "long.yml"
    file.write_text(write_tiny_hyperparams(tmp_path).read_text().replace("batch_size: 32", f"batch_size: {digits}"))
    run_dir = tmp_path / "run"
    args = ["train", "--env", PENDULUM, "--run_dir", str(run_dir), "--dry_run"]
    assert main([*args, "--hyperparams", str(file)]) == 2
    assert "a value YAML cannot read (ValueError: Exceeds the limit" in _one_error_line(capsys)
    assert main([*args, "--hyperparams", str(write_tiny_hyperparams(tmp_path)), "--set", f"gamma={digits}"]) == 2
    assert "--set gamma: cannot read" in _one_error_line(capsys)
    assert not run_dir.exists()


def test_a_seed_beyond_numpys_is_refused(tmp_path, capsys):
    assert _train(tmp_path, tmp_path / "run", "--dry_run", "--seed", str(2**32)) == 2
    assert "seed: expected an int in [0, 4_294_967_295], got 4294967296" in _one_error_line(capsys)


def test_every_numeric_key_has_a_documented_range():
    """Each int or float hyperparameter of every algorithm, and of the runner, has its range in the table,
    and the reliability page lists every key of the table."""
    import typing

    from sb3_kreg.config import ALGOS, NUMERIC_RANGES, RESERVED_KEYS, RUN_KEYS, algo_class
    from sb3_kreg.config.values import constructor_hints as _constructor_hints

    def numeric(hint: Any) -> bool:
        return hint in (int, float) or any(numeric(arg) for arg in typing.get_args(hint))

    missing = set()
    for algo in ALGOS:
        for key, hint in _constructor_hints(algo_class(algo)).items():
            if key not in RESERVED_KEYS and numeric(hint) and key not in NUMERIC_RANGES:
                missing.add(f"{algo}: {key}")
    runner_numbers = ("n_timesteps", "n_envs", "noise_std", "epoch_steps", "n_eval_episodes", "eval_seed")
    missing |= {key for key in (*runner_numbers, "demonstrations") if key not in NUMERIC_RANGES or key not in RUN_KEYS}
    assert not missing, f"numeric keys without a range in NUMERIC_RANGES: {sorted(missing)}"
    page = (Path(__file__).resolve().parent.parent / "docs" / "reliability.md").read_text()
    assert [key for key in NUMERIC_RANGES if f"`{key}`" not in page] == []


# --- whose folder -------------------------------------------------------------------------------------


def _user_folder_with_a_run_like_config(tmp_path: Path) -> Path:
    """A folder of the user's own whose config.yml happens to use a run's keys, with TensorBoard logs beside it."""
    folder = tmp_path / "my-project"
    config = {"algo": "kreg_ddpg", "env": PENDULUM, "seed": 0, "hyperparams": {**TINY, "n_timesteps": 200}}
    files = {
        "config.yml": yaml.safe_dump(config),
        "tb/run-1/events.out.tfevents.1": "my events",
        "tb/notes.md": "my notes",
        "notes.txt": "mine",
    }
    for name, text in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)
    return folder


def test_a_user_folder_whose_config_uses_the_run_keys_is_not_a_run(tmp_path, capsys):
    folder = _user_folder_with_a_run_like_config(tmp_path)
    before = _snapshot(folder)
    hyperparams = str(write_tiny_hyperparams(tmp_path))
    commands = [
        ["train", "--run_dir", str(folder), "--quiet"],
        ["train", "--run_dir", str(folder), "--quiet", "--env", PENDULUM, "--hyperparams", hyperparams],
        ["train", "--run_dir", str(folder), "--dry_run"],
        ["train-population", str(folder), "--quiet"],
    ]
    for command in commands:
        assert main(command) == 2, command
        line = _one_error_line(capsys)
        assert "holds a config.yml that is not an sb3-kreg run's (it has no sb3_kreg_version" in line, line
        assert "nothing in it was touched" in line
        assert _snapshot(folder) == before
    assert not (folder / ".lock").exists() and not (folder / ".sb3-kreg-run").exists()


def test_a_sweep_does_not_plan_over_a_user_folder(tmp_path, capsys):
    from _tiny import write_pendulum_prior

    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path))
    root = tmp_path / "sweep"
    folder = _user_folder_with_a_run_like_config(tmp_path)
    (root / "reference").mkdir(parents=True)
    folder.rename(root / "reference" / "seed-0")
    before = _snapshot(root)
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference"]) == 2
    assert "holds a config.yml that is not an sb3-kreg run's" in capsys.readouterr().err
    assert _snapshot(root) == before
    assert main(["sweep", str(experiment), "--root", str(root), "--arms", "reference", "--list"]) == 0
    listed = [line for line in capsys.readouterr().out.splitlines() if "reference/seed-0" in line]
    assert listed and "damaged" in listed[0] and "not an sb3-kreg run's" in listed[0], listed
    assert _snapshot(root) == before


def test_a_run_folder_written_before_the_marker_still_resumes(run_copy, tmp_path):
    """A started run without the marker (its config.yml carries sb3_kreg_version) resumes, and is marked then."""
    (run_copy / ".sb3-kreg-run").unlink(missing_ok=True)
    assert main(["train", "--run_dir", str(run_copy), "--quiet", "--dry_run"]) == 0
    assert not (run_copy / ".sb3-kreg-run").exists()  # a dry run writes nothing
    assert main(["train", "--run_dir", str(run_copy), "--quiet"]) == 0
    assert (run_copy / "done").is_file() and (run_copy / ".sb3-kreg-run").is_file()
    # A planned run from before the marker: only the config.yml a sweep wrote.
    planned = tmp_path / "planned"
    planned.mkdir()
    (planned / "config.yml").write_text((run_copy / "config.yml").read_text())
    assert main(["train", "--run_dir", str(planned), "--quiet"]) == 0
    assert (planned / "done").is_file()


def test_a_fresh_start_deletes_only_what_a_run_wrote(tmp_path):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200) == 0
    assert json_marker(run_dir)["format"] == 1
    for name in ("done", "scores.csv", "final_model.zip", "best_model.zip", "best.json"):
        (run_dir / name).unlink(missing_ok=True)
    import shutil

    shutil.rmtree(run_dir / "checkpoints" / "epoch-000001")  # as a run that never finished its first epoch
    (run_dir / "tb" / "mine").mkdir()
    (run_dir / "tb" / "mine" / "notes.md").write_text("mine")
    (run_dir / "tb" / "kreg_ddpg_1" / "my-plot.png").write_text("mine")  # in SB3's folder: not only events now
    (run_dir / "checkpoints" / "README").write_text("mine")
    assert _train(tmp_path, run_dir, "--quiet", n_timesteps=200) == 0
    assert (run_dir / "tb" / "mine" / "notes.md").read_text() == "mine"
    assert (run_dir / "tb" / "kreg_ddpg_1" / "my-plot.png").read_text() == "mine"
    assert (run_dir / "checkpoints" / "README").read_text() == "mine"
    assert (run_dir / "done").is_file()


def test_a_folder_with_a_marker_that_is_not_ours_is_refused(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / ".sb3-kreg-run").write_text("not json")
    (run_dir / "data.csv").write_text("mine")
    assert _train(tmp_path, run_dir, "--quiet") == 2
    assert ".sb3-kreg-run cannot be read" in _one_error_line(capsys)
    assert sorted(path.name for path in run_dir.iterdir()) == [".sb3-kreg-run", "data.csv"]


def json_marker(run_dir: Path) -> dict[str, Any]:
    import json

    return json.loads((run_dir / ".sb3-kreg-run").read_text())
