"""Mass-scaled tasks, registered with Gymnasium under the ``sb3_kreg/`` namespace.

- ``sb3_kreg/BipedalWalkerMass-v0``: ``BipedalWalker-v3`` with kwargs ``mass_scale`` (default 1.0) and
  ``hardcore``; 1600 steps.
- ``sb3_kreg/BipedalWalkerOriginalMass-v0``: the paper's walker with the original mass (scale 1.0); 1600 steps.
- ``sb3_kreg/BipedalWalkerHalfMass-v0``: the paper's walker with half the mass (scale 0.5); 1600 steps.
- ``sb3_kreg/BipedalWalkerHardcoreMass-v0``: hardcore terrain, kwarg ``mass_scale``; 2000 steps.
- ``sb3_kreg/PendulumMass-v0``: ``Pendulum-v1`` with kwarg ``mass_scale`` (scales ``m``); 200 steps.

``hardcore=True`` passed to ``sb3_kreg/BipedalWalkerMass-v0`` keeps that id's 1600-step limit; use
``sb3_kreg/BipedalWalkerHardcoreMass-v0`` (or ``max_episode_steps=2000``) for gymnasium's hardcore limit.
Importing :mod:`sb3_kreg` registers the ids; :func:`register_envs` may be called again safely.

Example:

>>> import gymnasium as gym
>>> from sb3_kreg.envs import register_envs
>>> register_envs()
>>> env = gym.make("sb3_kreg/BipedalWalkerMass-v0", mass_scale=0.75)
>>> env.unwrapped.mass_scale
0.75
"""

from __future__ import annotations

import gymnasium as gym

from sb3_kreg.envs.bipedal import BIPEDAL_GOAL_X, WALKER_BODY_NAMES, BipedalWalkerMass, walker_body_masses
from sb3_kreg.envs.mass import PendulumMassEnv, RescaleMass, check_mass_scale

__all__ = [
    "BIPEDAL_GOAL_X",
    "ENV_IDS",
    "WALKER_BODY_NAMES",
    "BipedalWalkerMass",
    "PendulumMassEnv",
    "RescaleMass",
    "check_mass_scale",
    "register_envs",
    "walker_body_masses",
]

_WALKER = "sb3_kreg.envs.bipedal:BipedalWalkerMass"
_PENDULUM = "sb3_kreg.envs.mass:PendulumMassEnv"


def _walker(mass_scale: float, max_episode_steps: int = 1600, **kwargs: object) -> dict:
    return {
        "entry_point": _WALKER,
        "kwargs": {"mass_scale": mass_scale, **kwargs},
        "max_episode_steps": max_episode_steps,
        "reward_threshold": 300,  # as BipedalWalker-v3
    }


# id -> registration arguments; entry points name the env classes, never gym.make.
_REGISTRATIONS: dict[str, dict] = {
    "sb3_kreg/BipedalWalkerMass-v0": _walker(1.0),
    "sb3_kreg/BipedalWalkerOriginalMass-v0": _walker(1.0),
    "sb3_kreg/BipedalWalkerHalfMass-v0": _walker(0.5),
    "sb3_kreg/BipedalWalkerHardcoreMass-v0": _walker(1.0, max_episode_steps=2000, hardcore=True),
    "sb3_kreg/PendulumMass-v0": {"entry_point": _PENDULUM, "kwargs": {"mass_scale": 1.0}, "max_episode_steps": 200},
}

#: The ids :func:`register_envs` registers.
ENV_IDS: tuple[str, ...] = tuple(_REGISTRATIONS)


def register_envs() -> None:
    """Register the ``sb3_kreg/`` ids with Gymnasium; ids already registered are left as they are."""
    for env_id, registration in _REGISTRATIONS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, **registration)


register_envs()
