import csv
import math

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DDPG

import sb3_kreg  # noqa: F401  (registers the ids)
from sb3_kreg.callbacks import DEFAULT_EPOCH_STEPS, ScoreCallback
from sb3_kreg.envs import BIPEDAL_GOAL_X
from sb3_kreg.evaluation import (
    BipedalScore,
    EpisodeSummary,
    NormalizedReturnScore,
    evaluate_score,
    make_score,
    robustness_curve,
)
from sb3_kreg.priors.demonstrations import BipedalHeuristic

PENDULUM_SCORE = {"low": -1600.0, "high": -150.0}


def test_goal_x_is_where_the_walker_finishes():
    from gymnasium.envs.box2d import bipedal_walker as bw

    assert BIPEDAL_GOAL_X == (bw.TERRAIN_LENGTH - bw.TERRAIN_GRASS) * bw.TERRAIN_STEP
    assert BipedalScore().goal_x == BIPEDAL_GOAL_X


@pytest.mark.parametrize(
    ("final_x", "episode_return", "distance", "reward"),
    [
        (50.0, 150.0, 0.5, 0.5),  # half way, half the reward
        (-3.0, -100.0, 0.0, 0.0),  # behind the start, fell: both clipped to 0
        (120.0, 330.0, 1.0, 1.0),  # beyond the goal, above 300: both clipped to 1
        (25.0, 300.0, 0.25, 1.0),
    ],
)
def test_bipedal_score_on_hand_made_episodes(final_x, episode_return, distance, reward):
    result = BipedalScore(goal_x=100.0)(EpisodeSummary(episode_return=episode_return, length=10, final_x=final_x))
    assert result["distance_score"] == pytest.approx(distance)
    assert result["reward_score"] == pytest.approx(reward)
    assert result["score"] == pytest.approx((distance + reward) / 2)


def test_bipedal_score_needs_final_x():
    with pytest.raises(ValueError, match="final_x"):
        BipedalScore()(EpisodeSummary(episode_return=1.0, length=1))


def test_normalized_return_score():
    score = NormalizedReturnScore(low=-200.0, high=0.0)
    assert score(EpisodeSummary(-50.0, 1))["score"] == pytest.approx(0.75)
    assert score(EpisodeSummary(-500.0, 1))["score"] == 0.0
    assert score(EpisodeSummary(10.0, 1))["score"] == 1.0
    with pytest.raises(ValueError, match="high must be > low"):
        NormalizedReturnScore(low=1.0, high=1.0)
    with pytest.raises(ValueError, match="nan"):
        NormalizedReturnScore(low=math.nan, high=1.0)


def _own_score(episode):
    return {"score": 1.0 if episode.length > 3 else 0.0, "long": float(episode.length)}


def test_make_score_by_name_path_and_callable(monkeypatch):
    from sb3_kreg.registry import TRUST_ENV, trust_modules

    monkeypatch.delenv(TRUST_ENV, raising=False)
    assert isinstance(make_score("bipedal"), BipedalScore)
    assert isinstance(make_score("normalized_return", PENDULUM_SCORE), NormalizedReturnScore)
    assert make_score(_own_score) is _own_score
    with pytest.raises(ValueError, match=f"not trusted.*--trust-module {__name__}"):
        make_score(f"{__name__}:_own_score")  # a path names code: only of a trusted module
    trust_modules([__name__])
    assert make_score(f"{__name__}:_own_score") is _own_score
    assert isinstance(make_score("sb3_kreg.evaluation:NormalizedReturnScore", PENDULUM_SCORE), NormalizedReturnScore)
    with pytest.raises(ValueError, match="unknown score 'nope'"):
        make_score("nope")


def test_evaluate_score_reads_final_hull_x():
    env = gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0", max_episode_steps=150)
    result = evaluate_score(BipedalHeuristic(), env, n_episodes=2, seed=0)
    assert result.lengths.tolist() == [150, 150]
    assert result.final_x.min() > 7.0  # moved forward from x ≈ 4.7
    assert result.final_x[0] != result.final_x[1]  # different seeds, different terrains
    expected = [BipedalScore()(EpisodeSummary(r, 150, x)) for r, x in zip(result.returns, result.final_x, strict=True)]
    np.testing.assert_allclose(result.scores, [e["score"] for e in expected])
    np.testing.assert_allclose(result.subscores["distance_score"], result.final_x / BIPEDAL_GOAL_X)
    # Same seeds, same episodes.
    again = evaluate_score(BipedalHeuristic(), env, n_episodes=2, seed=0)
    np.testing.assert_array_equal(result.scores, again.scores)
    # Plain BipedalWalker-v3 has no info["hull_x"]: the hull is read from the env. (A fresh env: its world
    # carries state over between episodes, so only its first episode equals ours.)
    plain = evaluate_score(BipedalHeuristic(), gym.make("BipedalWalker-v3", max_episode_steps=150), n_episodes=1)
    assert plain.final_x[0] == result.final_x[0]
    summary = result.summary()
    assert summary["score_min"] <= summary["score_mean"] <= summary["score_max"]
    assert {"distance_score_mean", "reward_score_mean", "return_mean"} <= summary.keys()


def test_evaluate_score_rejects_vec_envs_and_bad_counts():
    from stable_baselines3.common.env_util import make_vec_env

    with pytest.raises(TypeError, match="VecEnv"):
        evaluate_score(BipedalHeuristic(), make_vec_env("Pendulum-v1"), score_fn="normalized_return")
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_score(BipedalHeuristic(), gym.make("Pendulum-v1"), n_episodes=0)


def test_robustness_curve_rows():
    rows = robustness_curve(BipedalHeuristic(), [0.5, 1.0], n_episodes=2, seed=0, env_kwargs={"max_episode_steps": 40})
    assert [row.mass_scale for row in rows] == [0.5, 1.0]
    for row in rows:
        assert 0.0 <= row.score_min <= row.score_mean <= row.score_max <= 1.0
    assert rows[0] != rows[1]


def _tiny_ddpg(tmp_path, seed=0):
    return DDPG(
        "MlpPolicy",
        "sb3_kreg/PendulumMass-v0",
        learning_starts=50,
        buffer_size=1_000,
        policy_kwargs={"net_arch": [16]},
        tensorboard_log=str(tmp_path / "tb"),
        seed=seed,
        device="cpu",
    )


def _callback(tmp_path, **kwargs):
    return ScoreCallback(
        "sb3_kreg/PendulumMass-v0",
        eval_env_kwargs={"mass_scale": 0.5},
        n_eval_episodes=2,
        score="normalized_return",
        score_kwargs=PENDULUM_SCORE,
        run_dir=str(tmp_path / "run"),
        **kwargs,
    )


def _rows(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_score_callback_writes_csv_and_tensorboard_then_resumes(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = _tiny_ddpg(tmp_path)
    model.learn(300, callback=_callback(tmp_path, epoch_steps=100), tb_log_name="run")
    rows = _rows(tmp_path / "run" / "scores.csv")
    # Epoch 0: the initial policy, scored before the first step.
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]
    assert [int(r["timesteps"]) for r in rows] == [0, 100, 200, 300]
    for column in ("score_mean", "score_min", "score_max", "return_mean"):
        assert column in rows[0]
    for row in rows:
        assert 0.0 <= float(row["score_min"]) <= float(row["score_mean"]) <= float(row["score_max"]) <= 1.0

    events = EventAccumulator(str(tmp_path / "tb" / "run_1"))
    events.Reload()
    tags = events.Tags()["scalars"]
    for tag in ("eval/score_mean", "eval/score_min", "eval/score_max", "eval/return_mean", "eval/epoch"):
        assert tag in tags
    assert [e.step for e in events.Scalars("eval/score_mean")] == [0, 100, 200, 300]
    assert [e.value for e in events.Scalars("eval/score_mean")] == pytest.approx([float(r["score_mean"]) for r in rows])

    # A resumed run continues the numbering and keeps the rows already written.
    model.learn(200, callback=_callback(tmp_path, epoch_steps=100), reset_num_timesteps=False, tb_log_name="run")
    resumed = _rows(tmp_path / "run" / "scores.csv")
    assert [int(r["epoch"]) for r in resumed] == [0, 1, 2, 3, 4, 5]  # no second epoch 0 on resume
    assert [int(r["timesteps"]) for r in resumed] == [0, 100, 200, 300, 400, 500]
    assert resumed[:4] == rows
    assert not (tmp_path / "run" / "scores.csv.tmp").exists()


def test_score_callback_epochs_in_episodes(tmp_path):
    model = _tiny_ddpg(tmp_path)
    model.learn(400, callback=_callback(tmp_path, epoch_episodes=1))  # Pendulum episodes last 200 steps
    rows = _rows(tmp_path / "run" / "scores.csv")
    assert [(int(r["epoch"]), int(r["timesteps"])) for r in rows] == [(0, 0), (1, 200), (2, 400)]


def test_score_callback_without_the_initial_evaluation(tmp_path):
    model = _tiny_ddpg(tmp_path)
    model.learn(200, callback=_callback(tmp_path, epoch_steps=100, initial_eval=False))
    rows = _rows(tmp_path / "run" / "scores.csv")
    assert [(int(r["epoch"]), int(r["timesteps"])) for r in rows] == [(1, 100), (2, 200)]
    with pytest.raises(TypeError, match="initial_eval must be a bool, got 'yes'"):
        _callback(tmp_path, initial_eval="yes")


def test_score_callback_refuses_a_csv_with_other_columns(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "scores.csv").write_text("epoch,timesteps,score_mean\n1,100,0.5\n")
    model = _tiny_ddpg(tmp_path)
    with pytest.raises(ValueError, match="columns"), pytest.warns(UserWarning, match="timesteps restart"):
        model.learn(100, callback=_callback(tmp_path, epoch_steps=100))


def test_score_callback_arguments():
    callback = ScoreCallback("sb3_kreg/BipedalWalkerHalfMass-v0")
    assert callback.epoch_steps == DEFAULT_EPOCH_STEPS
    assert callback.epoch_episodes is None
    with pytest.raises(ValueError, match="not both"):
        ScoreCallback("sb3_kreg/PendulumMass-v0", epoch_steps=10, epoch_episodes=2)
    with pytest.raises(ValueError, match="epoch_steps must be an int >= 1, got 0"):
        ScoreCallback("sb3_kreg/PendulumMass-v0", epoch_steps=0)
    with pytest.raises(ValueError, match="unknown score"):
        ScoreCallback("sb3_kreg/PendulumMass-v0", score="nope")
    with pytest.raises(TypeError, match="score must be"):
        ScoreCallback("sb3_kreg/PendulumMass-v0", score=_own_score)  # type: ignore[arg-type]


def test_evaluation_defaults_by_env_family():
    from sb3_kreg import callbacks, evaluation
    from sb3_kreg.evaluation import default_demonstrator, default_score, mass_scaled_env

    walkers = ["BipedalWalker-v3", "BipedalWalkerHardcore-v3", "sb3_kreg/BipedalWalkerHalfMass-v0"]
    for env_id in walkers:
        assert default_score(env_id) == "bipedal" and default_demonstrator(env_id) == "bipedal_heuristic"
        assert mass_scaled_env(env_id) == "sb3_kreg/BipedalWalkerMass-v0"
    for env_id in ("Pendulum-v1", "sb3_kreg/PendulumMass-v0"):
        assert default_score(env_id) is None and default_demonstrator(env_id) is None
        assert mass_scaled_env(env_id) == env_id
    assert callbacks.DEFAULT_EVAL_SEED == evaluation.DEFAULT_EVAL_SEED == ScoreCallback().eval_seed == 1_000_000
    assert evaluation.ROBUSTNESS_MASS_SCALES == (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5)
    assert evaluation.PRIOR_MASS_SCALES == (1.0, 0.5)


def test_torch_threads_sets_and_restores_the_count():
    import torch as th

    from sb3_kreg.evaluation import one_torch_thread, torch_threads

    before = th.get_num_threads()
    other = 2 if before != 2 else 3
    with torch_threads(other):
        assert th.get_num_threads() == other
        with one_torch_thread():
            assert th.get_num_threads() == 1
        assert th.get_num_threads() == other
    assert th.get_num_threads() == before
    with pytest.raises(RuntimeError, match="inside"), torch_threads(other):
        raise RuntimeError("inside")
    assert th.get_num_threads() == before  # restored after an error too
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match=rf"torch thread count must be an int >= 1, got {bad!r}"):
            torch_threads(bad).__enter__()  # type: ignore[arg-type]


def test_the_initial_evaluation_leaves_training_as_it_was(tmp_path):
    """Epoch 0 scores the policy on its own env: the run trains exactly as without it (so the runs of a study
    from before epoch 0 existed and those after pool as draws of the same kind)."""
    import torch
    from stable_baselines3.common.noise import NormalActionNoise

    from sb3_kreg import KRegDDPG

    def train(initial_eval: bool):
        folder = tmp_path / str(initial_eval)
        model = KRegDDPG(
            "MlpPolicy",
            "sb3_kreg/PendulumMass-v0",
            learning_starts=50,
            buffer_size=1_000,
            policy_kwargs={"net_arch": [16]},
            action_noise=NormalActionNoise(np.zeros(1), np.full(1, 0.1)),
            seed=0,
            device="cpu",
        )
        model.learn(300, callback=_callback(folder, epoch_steps=100, initial_eval=initial_eval))
        rows = {int(r["epoch"]): float(r["score_mean"]) for r in _rows(folder / "run" / "scores.csv")}
        return rows, torch.nn.utils.parameters_to_vector(model.actor.parameters()).detach()

    with_epoch_0, actor_with = train(True)
    without, actor_without = train(False)
    assert sorted(with_epoch_0) == [0, 1, 2, 3] and sorted(without) == [1, 2, 3]
    assert {epoch: with_epoch_0[epoch] for epoch in without} == without
    assert torch.equal(actor_with, actor_without)
