import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics
from stable_baselines3 import DDPG
from stable_baselines3.common.buffers import ReplayBuffer

import sb3_kreg  # noqa: F401  (registers the ids)
from sb3_kreg.priors.demonstrations import (
    BipedalHeuristic,
    Controller,
    fill_model_replay_buffer,
    fill_replay_buffer,
)


def test_heuristic_matches_gymnasiums_heuristic():
    env = gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0")
    ours, reference = BipedalHeuristic(), BipedalWalkerHeuristics()
    obs, _ = env.reset(seed=0)
    phases = set()
    for _ in range(300):
        action = ours(obs)
        np.testing.assert_allclose(action, reference.step_heuristic(obs), atol=1e-6)
        phases.add(ours.phase)
        obs, *_ = env.step(action)
    assert phases == {1, 2, 3}  # every phase of the gait was exercised


def test_heuristic_walks_forward():
    env = gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0")
    controller = BipedalHeuristic()
    assert isinstance(controller, Controller)
    obs, info = env.reset(seed=0)
    start_x = info["hull_x"]
    for _ in range(300):
        obs, _, terminated, _, info = env.step(controller(obs))
        assert not terminated
    assert info["hull_x"] - start_x > 8.0


def test_heuristic_reset_restores_initial_state():
    env = gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0")
    controller = BipedalHeuristic()
    obs, _ = env.reset(seed=0)
    for _ in range(100):
        obs, *_ = env.step(controller(obs))
    controller.reset()
    fresh = BipedalHeuristic()
    assert vars(controller) == vars(fresh)


class _CountingEnv(gym.Env):
    """obs = step count; an action above 1.5 ends the episode as terminal."""

    observation_space = spaces.Box(0.0, 100.0, (1,), np.float32)
    action_space = spaces.Box(-2.0, 2.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([self.t], np.float32), 1.0, bool(action[0] > 1.5), False, {}


class _AlternatingController:
    """Even episodes: zeros until the time limit; odd episodes: 3.0 (clipped to 2.0) at the 2nd step."""

    def __init__(self):
        self.episodes = -1

    def reset(self):
        self.episodes += 1
        self.t = 0

    def __call__(self, obs):
        self.t += 1
        terminate = self.episodes % 2 == 1 and self.t == 2
        return np.array([3.0 if terminate else 0.0], np.float32)


def _buffer(handle_timeout_termination=True):
    env = _CountingEnv()
    return ReplayBuffer(
        20, env.observation_space, env.action_space, handle_timeout_termination=handle_timeout_termination
    )


def test_fill_replay_buffer_marks_truncations_non_terminal():
    env = gym.wrappers.TimeLimit(_CountingEnv(), max_episode_steps=4)
    buffer, controller = _buffer(), _AlternatingController()
    stats = fill_replay_buffer(buffer, env, controller, n_transitions=10, seed=0)
    # Episodes: 4 steps truncated, 2 steps terminated, 4 steps truncated.
    assert (stats.n_transitions, stats.n_episodes, stats.n_truncations) == (10, 3, 2)
    assert controller.episodes == 3  # reset before each of the 4 episodes (the last one unfinished)
    np.testing.assert_array_equal(buffer.observations[:10, 0, 0], [0, 1, 2, 3, 0, 1, 0, 1, 2, 3])
    np.testing.assert_array_equal(buffer.next_observations[:10, 0, 0], [1, 2, 3, 4, 1, 2, 1, 2, 3, 4])
    truncated, terminal = [3, 9], [5]
    np.testing.assert_array_equal(np.flatnonzero(buffer.timeouts[:10, 0]), truncated)
    np.testing.assert_array_equal(np.flatnonzero(buffer.dones[:10, 0]), sorted(truncated + terminal))
    samples = buffer._get_samples(np.array([3, 5, 9, 0]))
    np.testing.assert_array_equal(samples.dones.numpy().ravel(), [0.0, 1.0, 0.0, 0.0])
    # Actions are stored rescaled from [-2, 2] to [-1, 1]; 3.0 was clipped to 2.0.
    assert buffer.actions[5, 0, 0] == 1.0
    assert buffer.actions[0, 0, 0] == 0.0


def test_fill_replay_buffer_without_timeout_handling_stores_truncation_as_not_done():
    env = gym.wrappers.TimeLimit(_CountingEnv(), max_episode_steps=4)
    buffer = _buffer(handle_timeout_termination=False)
    fill_replay_buffer(buffer, env, _AlternatingController(), n_transitions=10)
    np.testing.assert_array_equal(np.flatnonzero(buffer.dones[:10, 0]), [5])


def test_fill_replay_buffer_validates():
    env = gym.wrappers.TimeLimit(_CountingEnv(), max_episode_steps=4)
    with pytest.raises(ValueError, match="exceeds the buffer size 20"):
        fill_replay_buffer(_buffer(), env, _AlternatingController(), n_transitions=21)
    with pytest.raises(ValueError, match="n_transitions must be an int >= 1, got 0"):
        fill_replay_buffer(_buffer(), env, _AlternatingController(), n_transitions=0)


def test_fill_model_replay_buffer_with_the_walker_heuristic():
    env_id = "sb3_kreg/BipedalWalkerOriginalMass-v0"
    model = DDPG("MlpPolicy", env_id, buffer_size=500, policy_kwargs={"net_arch": [16]}, device="cpu")
    buffer = fill_model_replay_buffer(model, gym.make(env_id, max_episode_steps=100), BipedalHeuristic(), 250, seed=0)
    assert buffer is model.replay_buffer
    assert buffer.size() == 250
    assert np.flatnonzero(buffer.timeouts[:250, 0]).tolist() == [99, 199]
    assert np.abs(buffer.actions[:250]).max() <= 1.0
    assert np.abs(buffer.actions[:250]).max() > 0.0
    model.learning_starts = 0
    model.learn(10)  # trains on the demonstrations without error
