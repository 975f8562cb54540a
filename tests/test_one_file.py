"""One hyperparameter file for both tools: rl-zoo3's ``ExperimentManager`` and ``sb3-kreg train``/``sweep``."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import yaml
from stable_baselines3 import DDPG
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_kreg.callbacks import DemonstrationCallback, ScoreCallback
from sb3_kreg.cli import main
from sb3_kreg.config import (
    EXPERIMENTS_DIR,
    HYPERPARAMS_DIR,
    ConfigError,
    RunSpec,
    check_hyperparams,
    flatten_callbacks,
    load_experiment,
    make_spec,
)
from sb3_kreg.registry import TRUST_ENV, check_callback
from sb3_kreg.runs.preparation import prepare_run
from sb3_kreg.runs.runner import train_run
from tests._tiny import PENDULUM, TINY, score_rows

needs_zoo = pytest.mark.skipif(importlib.util.find_spec("rl_zoo3") is None, reason="rl-zoo3 is not installed")

SCORE = "sb3_kreg.callbacks.ScoreCallback"
DEMO = "sb3_kreg.callbacks.DemonstrationCallback"
RESULTS = Path(__file__).resolve().parents[1] / "results"

#: TINY with the score as a callback entry, as the shipped files write it.
SCORE_KEYS = ("epoch_steps", "n_eval_episodes", "score", "score_kwargs")
TINY_ENTRY = {
    **{key: value for key, value in TINY.items() if key not in SCORE_KEYS},
    "callback": [{SCORE: {key: TINY[key] for key in SCORE_KEYS}}],
}


def _entries() -> list[tuple[str, str]]:
    return [
        (path.stem, env_id)
        for path in sorted(HYPERPARAMS_DIR.glob("*.yml"))
        for env_id in yaml.safe_load(path.read_text())
    ]


@needs_zoo
@pytest.mark.parametrize(("algo", "env_id"), _entries())
def test_zoo_experiment_manager_builds_every_entry_of_every_shipped_file(algo, env_id, tmp_path):
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_kreg.zoo import register

    register()
    manager = ExperimentManager(
        argparse.Namespace(), algo, env_id, str(tmp_path), config=str(HYPERPARAMS_DIR / f"{algo}.yml"), verbose=0
    )
    model, _ = manager.setup_experiment()
    (score,) = [callback for callback in manager.callbacks if isinstance(callback, ScoreCallback)]
    try:
        names = {"ddpg": "DDPG", "td3": "TD3", "kreg_ddpg": "KRegDDPG", "kreg_td3": "KRegTD3", "kreg_sac": "KRegSAC"}
        assert type(model).__name__ == names[algo]
        model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
        score.init_callback(model)  # finds its eval env from the training env, as it does under the zoo
        assert score.eval_env_id == env_id
        assert score.csv_path == tmp_path / "log" / "scores.csv"
        # The same entry drives sb3-kreg train: the same settings as the zoo read them.
        spec = make_spec(
            algo, env_id, 0, [("file", yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())[env_id])]
        )
        assert spec.hyperparams["epoch_steps"] == score.epoch_steps
        assert spec.hyperparams["n_eval_episodes"] == score.n_eval_episodes
        assert spec.hyperparams["score"] == score.score_name
    finally:
        score._on_training_end()
        model.env.close()


def test_shipped_files_use_no_key_the_zoo_would_pass_to_the_constructor():
    ours = {"epoch_steps", "n_eval_episodes", "eval_seed", "score", "score_kwargs", "demonstrations", "demonstrator"}
    for algo, env_id in _entries():
        entry = yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())[env_id]
        assert not set(entry) & ours, (algo, env_id)
        assert [next(iter(item)) for item in entry["callback"]] == [SCORE], (algo, env_id)


def test_callback_entries_and_flat_keys_give_the_same_run():
    flat = make_spec("kreg_ddpg", PENDULUM, 0, [("flat", TINY)])
    entry = make_spec("kreg_ddpg", PENDULUM, 0, [("entry", TINY_ENTRY)])
    assert entry.identity() == flat.identity()
    assert "callback" not in entry.hyperparams
    demo = flatten_callbacks({"callback": [{DEMO: {"n_steps": 10, "demonstrator": "bipedal_heuristic"}}]})
    assert demo == {"demonstrations": 10, "demonstrator": "bipedal_heuristic"}


def test_a_later_flat_key_overrides_an_earlier_callback_entry():
    spec = make_spec("kreg_ddpg", PENDULUM, 0, [("file", TINY_ENTRY), ("command line", {"epoch_steps": 300})])
    assert spec.hyperparams["epoch_steps"] == 300
    assert spec.hyperparams["n_eval_episodes"] == TINY["n_eval_episodes"]


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({SCORE: {"epoch_step": 10}}, "unknown argument; did you mean 'epoch_steps'"),
        ({SCORE: {"run_dir": "x"}}, "run_dir is the run folder"),
        ({DEMO: {"seed": 1}}, "seed is the run's seed"),
        ({"os.system": {}}, "not trusted"),
        ({"stable_baselines3.common.callbacks.EvalCallback": {}}, "not trusted"),
        ("nodots", "unknown callback 'nodots'"),
        ({SCORE: {}, "x.Y": {}}, "one per list item"),
    ],
)
def test_bad_callback_entries_are_refused_naming_the_problem(entry, message):
    with pytest.raises(ConfigError, match=message):
        make_spec("kreg_ddpg", PENDULUM, 0, [("file", {**TINY_ENTRY, "callback": [entry]})])


def test_a_key_set_both_flat_and_in_an_entry_is_refused():
    with pytest.raises(ConfigError, match="epoch_steps is also set as a key of its own here"):
        check_hyperparams("kreg_ddpg", {**TINY_ENTRY, "epoch_steps": 200}, PENDULUM)


def test_an_untrusted_callback_module_is_not_imported(monkeypatch, tmp_path):
    (tmp_path / "my_callbacks.py").write_text(
        "from stable_baselines3.common.callbacks import BaseCallback\n"
        "IMPORTED = True\n"
        "class Count(BaseCallback):\n"
        "    def __init__(self, path):\n"
        "        super().__init__()\n"
        "        self.path = path\n"
        "    def _on_step(self):\n"
        "        return True\n"
        "    def _on_training_end(self):\n"
        "        open(self.path, 'w').write(str(self.num_timesteps))\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv(TRUST_ENV, raising=False)
    entry = {**TINY_ENTRY, "callback": [*TINY_ENTRY["callback"], {"my_callbacks.Count": {"path": "x"}}]}
    with pytest.raises(ConfigError, match="--trust-module my_callbacks"):
        make_spec("kreg_ddpg", PENDULUM, 0, [("file", entry)])
    assert "my_callbacks" not in sys.modules

    monkeypatch.setenv(TRUST_ENV, "my_callbacks")
    out = tmp_path / "count.txt"
    entry["callback"][1] = {"my_callbacks.Count": {"path": str(out)}}
    spec = make_spec("kreg_ddpg", PENDULUM, 0, [("file", entry)])
    assert spec.hyperparams["callback"] == [{"my_callbacks.Count": {"path": str(out)}}]
    assert train_run(prepare_run(spec, tmp_path / "run"), echo=None).status == "finished"
    assert out.read_text() == str(TINY["n_timesteps"])


def test_a_registered_sb3_callback_runs_in_the_runner(tmp_path, monkeypatch):
    """A relative save_path is inside the run folder; a path outside it needs stable_baselines3 trusted."""
    monkeypatch.delenv(TRUST_ENV, raising=False)
    check_callback("stable_baselines3.common.callbacks.CheckpointCallback")

    def spec_saving_to(save_path: str) -> Any:
        checkpoint = {
            "stable_baselines3.common.callbacks.CheckpointCallback": {"save_freq": 300, "save_path": save_path}
        }
        entry = {**TINY_ENTRY, "callback": [*TINY_ENTRY["callback"], checkpoint]}
        return make_spec("kreg_ddpg", PENDULUM, 0, [("file", entry)])

    assert train_run(prepare_run(spec_saving_to("saves"), tmp_path / "run"), echo=None).status == "finished"
    saved = sorted(path.name for path in (tmp_path / "run" / "saves").iterdir())
    assert saved == ["rl_model_300_steps.zip", "rl_model_600_steps.zip"]
    elsewhere = tmp_path / "saves"
    with pytest.raises(ConfigError, match="is outside the run folder"):
        prepare_run(spec_saving_to(str(elsewhere)), tmp_path / "other")
    monkeypatch.setenv(TRUST_ENV, "stable_baselines3")
    assert train_run(prepare_run(spec_saving_to(str(elsewhere)), tmp_path / "other"), echo=None).status == "finished"
    assert len(list(elsewhere.iterdir())) == 2


def test_every_shipped_experiment_run_is_the_run_its_committed_config_records():
    """A sweep folder of the study resumes: the planned spec of each committed run equals its stored one."""
    checked = 0
    for path in sorted(EXPERIMENTS_DIR.glob("*.yml")):
        experiment = load_experiment(path)
        folder = RESULTS / f"{experiment.name}-cpu"
        for arm, seed, spec in experiment.runs("cpu"):
            config = folder / arm / f"seed-{seed}" / "config.yml"
            if config.is_file():
                assert RunSpec.from_file(config).identity() == spec.identity(), config
                checked += 1
    assert checked >= 20


def test_demonstrations_through_the_callback_entry_fill_the_runners_buffer_once(tmp_path):
    walker = "sb3_kreg/BipedalWalkerHalfMass-v0"
    entry = {
        **{key: value for key, value in TINY_ENTRY.items() if key not in ("noise_type", "noise_std")},
        "n_timesteps": 200,
        "learning_starts": 0,
        "env_kwargs": {"max_episode_steps": 50},
        "callback": [
            {SCORE: {"epoch_steps": 100, "n_eval_episodes": 1, "score": "bipedal"}},
            {DEMO: {"n_steps": 50, "demonstrator": "my_walkers:Walker"}},
        ],
    }
    with pytest.raises(ConfigError, match="not trusted"):
        make_spec("kreg_ddpg", walker, 0, [("file", entry)])
    entry["callback"][1] = {DEMO: {"n_steps": 50}}
    spec = make_spec("kreg_ddpg", walker, 0, [("file", entry)])
    assert (spec.hyperparams["demonstrations"], spec.hyperparams["demonstrator"]) == (50, "bipedal_heuristic")
    lines: list[str] = []
    assert train_run(prepare_run(spec, tmp_path / "run"), echo=lines.append).status == "finished"
    assert sum("replay buffer filled with 50 demonstration steps" in line for line in lines) == 1
    assert json.loads((tmp_path / "run" / "done").read_text())["replay_buffer_size"] == 250


def test_demonstration_callback_fills_a_fresh_model_only():
    env = gym.make("sb3_kreg/BipedalWalkerHalfMass-v0", max_episode_steps=50)
    model = DDPG("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, buffer_size=1000, learning_starts=0, seed=0)
    callback = DemonstrationCallback(n_steps=60)
    model.learn(10, callback=callback)
    assert callback.filled == 60 and model.replay_buffer.size() == 70
    again = DemonstrationCallback(n_steps=60)
    model.learn(10, callback=again, reset_num_timesteps=False)
    assert again.filled == 0 and model.replay_buffer.size() == 80
    with pytest.raises(ValueError, match="not trusted"):
        DemonstrationCallback(n_steps=1, demonstrator="os:system")


def test_score_callback_takes_the_eval_env_from_a_vec_env_of_two(tmp_path):
    env = make_vec_env(PENDULUM, n_envs=2, env_kwargs={"mass_scale": 0.5}, seed=0)
    model = DDPG("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, learning_starts=50, seed=0)
    callback = ScoreCallback(
        epoch_steps=100,
        n_eval_episodes=1,
        score="normalized_return",
        score_kwargs={"low": -1600, "high": -150},
        run_dir=str(tmp_path),
    )
    model.learn(200, callback=callback)
    assert callback.eval_env_id == PENDULUM and callback.eval_env_kwargs["mass_scale"] == 0.5
    assert [row["timesteps"] for row in score_rows(tmp_path)] == ["100", "200"]


def test_score_callback_takes_the_eval_env_from_a_subproc_vec_env(tmp_path):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    env = make_vec_env("Pendulum-v1", n_envs=2, vec_env_cls=SubprocVecEnv, env_kwargs={"g": 9.0}, seed=0)
    try:
        model = DDPG("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, learning_starts=50, seed=0)
        callback = ScoreCallback(
            epoch_steps=100, n_eval_episodes=1, score="normalized_return", score_kwargs={"low": -1600, "high": -150}
        )
        model.set_logger(configure(str(tmp_path), ["csv"]))
        callback.init_callback(model)
    finally:
        env.close()
    assert (callback.eval_env_id, callback.eval_env_kwargs) == ("Pendulum-v1", {"g": 9.0})
    assert callback.csv_path == tmp_path / "scores.csv"
    callback._on_training_end()


class _Interrupt(BaseCallback):
    """Ctrl-C once the run has passed ``at`` steps."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps > self.at:
            raise KeyboardInterrupt
        return True


def test_n_envs_2_trains_checkpoints_and_resumes(tmp_path):
    spec = make_spec("kreg_ddpg", PENDULUM, 0, [("file", {**TINY_ENTRY, "n_envs": 2})])
    run_dir = tmp_path / "run"
    prepared = prepare_run(spec, run_dir)
    assert prepared.env.num_envs == 2  # type: ignore[union-attr]
    prepared.callbacks.append(_Interrupt(300))
    assert train_run(prepared, echo=None).status == "interrupted"

    lines: list[str] = []
    resumed = prepare_run(spec, run_dir)
    assert resumed.checkpoint is not None and resumed.checkpoint.epoch == 1
    assert train_run(resumed, echo=lines.append).status == "finished"
    assert any("resuming after epoch 1 (step 200" in line for line in lines), lines
    assert [row["timesteps"] for row in score_rows(run_dir)] == ["200", "400", "600"]
    done = json.loads((run_dir / "done").read_text())
    assert done["num_timesteps"] == 600 and done["replay_buffer_size"] == 600


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"n_envs": 3}, "epoch_steps \\(200\\) is not a multiple of n_envs \\(3\\)"),
        ({"n_envs": 2, "demonstrations": 10, "demonstrator": "bipedal_heuristic"}, "demonstrations need n_envs: 1"),
    ],
)
def test_n_envs_that_cannot_work_are_refused(extra, message):
    with pytest.raises(ConfigError, match=message):
        check_hyperparams("kreg_ddpg", {**TINY, **extra}, PENDULUM)


def test_zoo_flag_twins_on_train(tmp_path, capsys):
    file = tmp_path / "tiny.yml"
    file.write_text(yaml.safe_dump({PENDULUM: TINY_ENTRY}))
    args = ["train", "--algo", "kreg_ddpg", "--env", PENDULUM, "-conf", str(file), "-f", str(tmp_path / "root")]
    args += ["-n", "800", "-params", "batch_size:64", "gamma=0.9", "--eval-freq", "400", "--device", "cpu", "--dry_run"]
    assert main(args) == 0
    out = capsys.readouterr().out
    config = yaml.safe_load(out[out.index("algo:") :].split("\n\n")[0])
    hyperparams = config["hyperparams"]
    assert (hyperparams["n_timesteps"], hyperparams["epoch_steps"], hyperparams["batch_size"]) == (800, 400, 64)
    assert (hyperparams["gamma"], hyperparams["device"]) == (0.9, "cpu")
    assert str(tmp_path / "root") in out

    assert main([*args[:-1], "-tb", "tb"]) == 2
    assert "writes the TensorBoard log into the run folder" in capsys.readouterr().err
    assert main([*args[:-1], "--eval-freq", "-1"]) == 2
    assert "cannot turn scoring off" in capsys.readouterr().err


@needs_zoo
def test_zoo_train_writes_the_paper_score_into_its_tensorboard_folder(tmp_path):
    file = tmp_path / "tiny.yml"
    entry = {key: value for key, value in TINY_ENTRY.items() if key not in ("n_timesteps",)}
    file.write_text(yaml.safe_dump({PENDULUM: {**entry, "n_timesteps": 400}}))
    args = ["zoo", "train", "--algo", "kreg_ddpg", "--env", PENDULUM, "-conf", str(file), "-f", str(tmp_path / "logs")]
    assert main([*args, "-tb", str(tmp_path / "tb"), "--eval-freq", "-1", "--seed", "0"]) == 0
    (scores,) = (tmp_path / "tb").rglob("scores.csv")
    assert [row["epoch"] for row in score_rows(scores.parent)] == ["1", "2"]
