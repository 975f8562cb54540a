"""Learning from demonstration, the paper's baseline: fill a replay buffer with a controller's transitions.

- :class:`Controller`: the protocol of a demonstrator (``reset()`` each episode, ``controller(obs) -> action``).
- :class:`BipedalHeuristic`: BipedalWalker's hard-coded walking heuristic, as a controller.
- :func:`fill_replay_buffer`: step an env with a controller and add the transitions to an SB3 replay buffer.
- :func:`fill_model_replay_buffer`: the same into an SB3 off-policy model's own buffer, in one call.

Example:

>>> import gymnasium as gym
>>> from stable_baselines3 import DDPG
>>> from sb3_kreg.priors.demonstrations import BipedalHeuristic, fill_model_replay_buffer
>>> model = DDPG("MlpPolicy", "sb3_kreg/BipedalWalkerOriginalMass-v0", buffer_size=10_000)
>>> buffer = fill_model_replay_buffer(model, gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0"),
...                                  BipedalHeuristic(), n_transitions=100, seed=0)
>>> buffer.size()
100
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

__all__ = [
    "BipedalHeuristic",
    "Controller",
    "DemonstrationStats",
    "fill_model_replay_buffer",
    "fill_replay_buffer",
]


@runtime_checkable
class Controller(Protocol):
    """A demonstrator: maps an observation to an action in the env's action space.

    Controllers may keep state within an episode; :meth:`reset` is called before each episode.
    """

    def reset(self) -> None:
        """Forget the previous episode."""
        ...

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """:param obs: the current observation.
        :return: the action to take.
        """
        ...


class BipedalHeuristic:
    """BipedalWalker's hard-coded walker (gymnasium's ``BipedalWalkerHeuristics``) as a :class:`Controller`.

    A three-phase gait state machine with PD control of the joints: stand on the supporting leg while the
    moving leg swings forward, put the moving leg down, push off with the supporting leg, swap legs. It walks
    sub-optimally and has no notion of balance (gymnasium's words); it is stateful, so call :meth:`reset`
    at every episode start.

    :param speed: forward speed (observation index 2) above which the gait stops pushing; higher falls forward.
    :param support_knee_angle: knee target of a leg put down to support.
    """

    STAY_ON_ONE_LEG, PUT_OTHER_DOWN, PUSH_OFF = 1, 2, 3

    def __init__(self, speed: float = 0.29, support_knee_angle: float = 0.1):
        self.speed = float(speed)
        self.support_knee_angle = float(support_knee_angle)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: stand on leg 1, swing leg 0."""
        self.phase = self.STAY_ON_ONE_LEG
        self.moving_leg = 0
        self.supporting_leg = 1
        self.supporting_knee_target = self.support_knee_angle

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """:param obs: a BipedalWalker observation (24 floats).
        :return: the four motor commands in [-1, 1], as ``float32``.
        """
        s = np.asarray(obs, dtype=np.float64)
        # Per leg, the observation holds (hip angle, hip speed, knee angle + 1, knee speed, ground contact).
        moving = 4 + 5 * self.moving_leg
        supporting = 4 + 5 * self.supporting_leg
        hip_target: list[float | None] = [None, None]
        knee_target: list[float | None] = [None, None]

        if self.phase == self.STAY_ON_ONE_LEG:
            hip_target[self.moving_leg] = 1.1
            knee_target[self.moving_leg] = -0.6
            # Straighten the supporting knee gradually, faster when moving fast.
            self.supporting_knee_target += 0.03
            if s[2] > self.speed:
                self.supporting_knee_target += 0.03
            self.supporting_knee_target = min(self.supporting_knee_target, self.support_knee_angle)
            knee_target[self.supporting_leg] = self.supporting_knee_target
            if s[supporting] < 0.10:  # the supporting leg is behind the hull
                self.phase = self.PUT_OTHER_DOWN
        if self.phase == self.PUT_OTHER_DOWN:
            hip_target[self.moving_leg] = 0.1
            knee_target[self.moving_leg] = self.support_knee_angle
            knee_target[self.supporting_leg] = self.supporting_knee_target
            if s[moving + 4]:  # the moving leg touches the ground
                self.phase = self.PUSH_OFF
                self.supporting_knee_target = min(s[moving + 2], self.support_knee_angle)
        if self.phase == self.PUSH_OFF:
            knee_target[self.moving_leg] = self.supporting_knee_target
            knee_target[self.supporting_leg] = 1.0
            if s[supporting + 2] > 0.88 or s[2] > 1.2 * self.speed:
                self.phase = self.STAY_ON_ONE_LEG
                self.moving_leg, self.supporting_leg = self.supporting_leg, self.moving_leg

        hip_cmd = [0.0, 0.0]
        knee_cmd = [0.0, 0.0]
        for leg in (0, 1):
            base = 4 + 5 * leg
            hip, knee = hip_target[leg], knee_target[leg]
            # As in gymnasium's heuristic, a target of exactly 0.0 counts as no target.
            if hip:
                hip_cmd[leg] = 0.9 * (hip - s[base]) - 0.25 * s[base + 1]
            if knee:
                knee_cmd[leg] = 4.0 * (knee - s[base + 2]) - 0.25 * s[base + 3]
            hip_cmd[leg] -= 0.9 * (0.0 - s[0]) - 1.5 * s[1]  # keep the hull level
            knee_cmd[leg] -= 15.0 * s[3]  # damp vertical oscillations
        action = 0.5 * np.array([hip_cmd[0], knee_cmd[0], hip_cmd[1], knee_cmd[1]])
        return np.clip(action, -1.0, 1.0).astype(np.float32)


@dataclass(frozen=True)
class DemonstrationStats:
    """What :func:`fill_replay_buffer` added.

    :param n_transitions: transitions added.
    :param n_episodes: episodes completed (a last, unfinished one is not counted).
    :param episode_returns: undiscounted return of each completed episode.
    :param n_truncations: completed episodes ended by the time limit.
    """

    n_transitions: int
    n_episodes: int
    episode_returns: list[float] = field(default_factory=list)
    n_truncations: int = 0


def _to_buffer_action(action: np.ndarray, space: spaces.Space) -> np.ndarray:
    # SB3 off-policy algorithms store Box actions rescaled from [low, high] to [-1, 1] (policy.scale_action).
    if not isinstance(space, spaces.Box):
        return action
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    return (2.0 * (action - low) / (high - low) - 1.0).astype(np.float32)


def _batch(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {key: np.asarray(value)[None] for key, value in obs.items()}
    return np.asarray(obs)[None]


def fill_replay_buffer(
    buffer: ReplayBuffer,
    env: gym.Env,
    controller: Controller,
    n_transitions: int,
    seed: int | None = None,
) -> DemonstrationStats:
    """Step ``env`` with ``controller`` and add ``n_transitions`` transitions to ``buffer``.

    The controller is reset at every episode start. Its actions are clipped to the env's action space,
    executed, and stored rescaled to [-1, 1] as SB3 off-policy algorithms store theirs. A time-limit
    truncation is never stored as a terminal: with ``buffer.handle_timeout_termination`` (SB3's default) it
    is stored as SB3 stores it, ``done=True`` with ``info["TimeLimit.truncated"]``, so sampled ``dones`` are
    0; without it, it is stored with ``done=False``.

    :param buffer: an SB3 ``ReplayBuffer`` (or subclass) for one env (``n_envs == 1``).
    :param env: a plain Gymnasium env with a time limit (e.g. from ``gym.make``).
    :param controller: the demonstrator.
    :param n_transitions: number of transitions to add; at most the buffer's size.
    :param seed: seed of the first reset (later episodes continue its random stream).
    :return: counts and returns of the demonstration episodes.
    """
    if isinstance(n_transitions, bool) or not isinstance(n_transitions, (int, np.integer)) or n_transitions < 1:
        raise ValueError(f"n_transitions must be an int >= 1, got {n_transitions!r}")
    if buffer.n_envs != 1:
        raise ValueError(f"fill_replay_buffer fills a buffer for one env, this one has n_envs={buffer.n_envs}")
    if n_transitions > buffer.buffer_size:
        raise ValueError(f"n_transitions={n_transitions} exceeds the buffer size {buffer.buffer_size}")
    if not callable(controller):
        raise TypeError(f"controller must be callable, got {type(controller).__name__}")
    if isinstance(buffer.action_space, spaces.Box) and not (
        np.all(np.isfinite(buffer.action_space.low)) and np.all(np.isfinite(buffer.action_space.high))
    ):
        raise ValueError(f"cannot rescale actions of an unbounded action space {buffer.action_space}")
    handle_timeouts = bool(getattr(buffer, "handle_timeout_termination", False))
    env_space = env.action_space

    obs, _ = env.reset(seed=seed)
    controller.reset()
    returns: list[float] = []
    truncations = 0
    episode_return = 0.0
    for _ in range(int(n_transitions)):
        action = np.asarray(controller(obs))
        if isinstance(env_space, spaces.Box):
            action = np.clip(action, env_space.low, env_space.high).astype(env_space.dtype)
        next_obs, reward, terminated, truncated, _info = env.step(action)
        timeout = bool(truncated and not terminated)
        done = bool(terminated) or (timeout and handle_timeouts)
        buffer.add(
            _batch(obs),
            _batch(next_obs),
            _to_buffer_action(action, buffer.action_space)[None],
            np.array([reward], dtype=np.float32),
            np.array([done]),
            [{"TimeLimit.truncated": timeout}],
        )
        episode_return += float(reward)
        if terminated or truncated:
            returns.append(episode_return)
            truncations += int(timeout)
            episode_return = 0.0
            obs, _ = env.reset()
            controller.reset()
        else:
            obs = next_obs
    return DemonstrationStats(int(n_transitions), len(returns), returns, truncations)


def fill_model_replay_buffer(
    model: Any,
    env: gym.Env,
    controller: Controller,
    n_transitions: int,
    seed: int | None = None,
) -> ReplayBuffer:
    """Fill an SB3 off-policy model's own replay buffer with demonstrations (the paper's baseline arm).

    The model keeps its buffer class, size and timeout handling. Afterwards ``model.learn()`` trains on the
    demonstrations; it still collects ``learning_starts`` steps of its own first (set ``learning_starts=0`` to
    train from the first step).

    :param model: an SB3 off-policy model (``DDPG``, ``TD3``, ``SAC``, :class:`~sb3_kreg.KRegDDPG`, ...)
        with one env.
    :param env: a plain Gymnasium env of the same task.
    :param controller: the demonstrator.
    :param n_transitions: number of transitions to add.
    :param seed: seed of the first reset.
    :return: the filled buffer, ``model.replay_buffer`` (call :func:`fill_replay_buffer` on it for the stats).
    """
    buffer = getattr(model, "replay_buffer", None)
    if not isinstance(buffer, ReplayBuffer):
        raise TypeError(f"{type(model).__name__} has no SB3 replay buffer to fill")
    fill_replay_buffer(buffer, env, controller, n_transitions, seed=seed)
    return buffer
