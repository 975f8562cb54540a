"""A population's rollouts: every member's env steps with SB3's bookkeeping, the actions from one batched forward.

:func:`collect_population_rollouts` does for each member what SB3's ``OffPolicyAlgorithm.collect_rollouts``
does for one model, in the same order per member: ``on_rollout_start``; per step the action (the actor's
output plus the member's own action noise, clipped, stored scaled and sent to the env unscaled, as
:meth:`~sb3_kreg.common.kreg_base.KRegBase._sample_action` computes it), the env step, ``num_timesteps``, the
callback's ``update_locals`` and ``on_step`` (which may stop the member: then nothing more is stored), the
Monitor episode info, the transition with its terminal observation (SB3's own ``_store_transition``), the
progress, ``_on_step``, the episode count, the noise reset and ``dump_logs`` every ``log_interval``
episodes; ``on_rollout_end``. The only difference is where the actions come from: one batched product per
layer for all members (:meth:`~sb3_kreg.population.core.Population.act`, float32 like a single run's
acting, equal to it up to reassociation) instead of each model's own actor, so the models' actors need not be
kept current between their write-backs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import TrainFrequencyUnit

from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.population.core import Population

__all__ = ["can_act_batched", "collect_population_rollouts"]


def can_act_batched(population: Population) -> bool:
    """
    Whether :func:`collect_population_rollouts` covers these members now: past ``learning_starts`` (before, SB3
    samples random actions), Box actions, no gSDE, the same number of envs each, and a rollout length
    SB3 allows (episodes only with one env).
    """
    first = population.members[0]
    n_envs = first.n_envs
    for member in population.members:
        if member.num_timesteps < member.learning_starts or member.use_sde or member.env is None:
            return False
        if not isinstance(member.action_space, spaces.Box) or member.env.num_envs != n_envs:
            return False
        train_freq = member.train_freq
        if train_freq.unit == TrainFrequencyUnit.EPISODE and n_envs > 1:  # type: ignore[union-attr]
            return False
    return True


def _collecting(member: KRegBase, steps: int, episodes: int) -> bool:
    train_freq = member.train_freq
    if train_freq.unit == TrainFrequencyUnit.STEP:  # type: ignore[union-attr]
        return steps < train_freq.frequency  # type: ignore[union-attr]
    return episodes < train_freq.frequency  # type: ignore[union-attr]


def collect_population_rollouts(
    population: Population, callbacks: Sequence[BaseCallback], log_interval: int | None = 4
) -> list[bool]:
    """
    One rollout of every member (``train_freq`` steps or episodes each), acting with the population's actors.

    :param population: the members (:func:`can_act_batched` must hold)
    :param callbacks: each member's callback (as ``_setup_learn`` returns it)
    :param log_interval: ``dump_logs`` every this many episodes of a member (None: never)
    :return: whether each member goes on (its callback did not stop it)
    """
    members = population.members
    count = len(members)
    steps, episodes = [0] * count, [0] * count
    continuing = [True] * count
    for member, callback in zip(members, callbacks, strict=True):
        if member._fast_step is None or not member._fast_step.mode_free:
            member.policy.set_training_mode(False)
        callback.on_rollout_start()
    active = [index for index, member in enumerate(members) if _collecting(member, 0, 0)]
    while active:
        observations = np.stack([np.asarray(members[index]._last_obs) for index in range(count)])
        features = th.as_tensor(observations, dtype=th.float32, device=population.device)
        scaled = population.act(features.reshape(count, observations.shape[1], -1)).cpu().numpy()
        still: list[int] = []
        for index in active:
            member, callback = members[index], callbacks[index]
            if _step(member, callback, scaled[index], steps, episodes, index, log_interval):
                if _collecting(member, steps[index], episodes[index]):
                    still.append(index)
            else:
                continuing[index] = False
        active = still
    for index, callback in enumerate(callbacks):
        if continuing[index]:
            callback.on_rollout_end()
    return continuing


def _step(
    member: KRegBase,
    callback: BaseCallback,
    scaled_action: np.ndarray,
    steps: list[int],
    episodes: list[int],
    index: int,
    log_interval: int | None,
) -> bool:
    """One env step of one member; False if its callback stopped training."""
    env = member.env
    assert env is not None
    scaled_action = scaled_action.reshape((-1, *member.action_space.shape))  # type: ignore[arg-type, misc]
    action_noise = member.action_noise
    if action_noise is not None:
        scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
    buffer_actions = scaled_action
    actions = member.policy.unscale_action(scaled_action)
    new_obs, rewards, dones, infos = env.step(actions)
    member.num_timesteps += env.num_envs
    steps[index] += 1
    # What SB3's collect_rollouts shows its callback (its local variables).
    rollout_locals: dict[str, Any] = {
        "self": member,
        "env": env,
        "callback": callback,
        "train_freq": member.train_freq,
        "replay_buffer": member.replay_buffer,
        "action_noise": action_noise,
        "learning_starts": member.learning_starts,
        "log_interval": log_interval,
        "num_collected_steps": steps[index],
        "num_collected_episodes": episodes[index],
        "continue_training": True,
        "actions": actions,
        "buffer_actions": buffer_actions,
        "new_obs": new_obs,
        "rewards": rewards,
        "dones": dones,
        "infos": infos,
    }
    callback.update_locals(rollout_locals)
    if not callback.on_step():
        return False
    member._update_info_buffer(infos, dones)
    member._store_transition(member.replay_buffer, buffer_actions, new_obs, rewards, dones, infos)  # type: ignore[arg-type]
    member._update_current_progress_remaining(member.num_timesteps, member._total_timesteps)
    member._on_step()
    for env_index, done in enumerate(dones):
        if done:
            episodes[index] += 1
            member._episode_num += 1
            if action_noise is not None:
                action_noise.reset(**({"indices": [env_index]} if env.num_envs > 1 else {}))
            if log_interval is not None and member._episode_num % log_interval == 0:
                member.dump_logs()
    return True
