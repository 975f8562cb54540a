"""Rescale the mass of an environment's bodies: the transition-model change of the paper's tasks.

Wrappers and helpers:

- :func:`check_mass_scale` validates a scale factor (used by every mass-scaled env here).
- :class:`RescaleMass` scales the mass of an already-built env, per instance:

  - ``Pendulum-v1``: the pendulum's point mass ``m``;
  - MuJoCo envs (with the ``mujoco`` extra): every body's ``model.body_mass`` and ``model.body_inertia``
    (a uniform density scale, like the walker's), followed by ``mujoco.mj_setConst`` so derived
    constants such as subtree masses agree.

The BipedalWalker rebuilds its bodies on every reset, so a wrapper cannot scale it once: use
:class:`sb3_kreg.envs.bipedal.BipedalWalkerMass` (id ``sb3_kreg/BipedalWalkerMass-v0``) instead.

Example:

>>> import gymnasium as gym
>>> from sb3_kreg.envs.mass import RescaleMass
>>> env = RescaleMass(gym.make("Pendulum-v1"), mass_scale=0.5)
>>> env.masses()
array([0.5])
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.bipedal_walker import BipedalWalker
from gymnasium.envs.classic_control.pendulum import PendulumEnv

__all__ = ["PendulumMassEnv", "RescaleMass", "check_mass_scale"]


def check_mass_scale(mass_scale: Any) -> float:
    """Validate a mass scale factor.

    :param mass_scale: factor applied to the default masses; a finite real number > 0.
    :return: the factor as a ``float``.
    :raises ValueError: when ``mass_scale`` is not a number (bools and strings included), is NaN,
        infinite, or ≤ 0.
    """
    if isinstance(mass_scale, bool) or not isinstance(mass_scale, numbers.Real):
        raise ValueError(f"mass_scale must be a finite number > 0, got {mass_scale!r} ({type(mass_scale).__name__})")
    value = float(mass_scale)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"mass_scale must be a finite number > 0, got {mass_scale!r}")
    return value


class PendulumMassEnv(PendulumEnv):
    """``Pendulum-v1`` with its point mass ``m`` scaled by ``mass_scale`` (id ``sb3_kreg/PendulumMass-v0``).

    Only the dynamics change: reward, spaces and the 200-step limit are those of ``Pendulum-v1``.

    :param render_mode: as for ``Pendulum-v1``.
    :param g: gravity, as for ``Pendulum-v1``.
    :param mass_scale: factor applied to the default mass (1.0).
    """

    def __init__(self, render_mode: str | None = None, g: float = 10.0, mass_scale: float = 1.0):
        scale = check_mass_scale(mass_scale)
        super().__init__(render_mode=render_mode, g=g)
        self.mass_scale = scale
        self.default_mass = float(self.m)
        self.m = self.default_mass * scale

    def masses(self) -> np.ndarray:
        """:return: the pendulum's mass, as a 1-element array."""
        return np.array([self.m], dtype=np.float64)


def _is_mujoco_env(env: gym.Env) -> bool:
    model = getattr(env, "model", None)
    return model is not None and hasattr(model, "body_mass") and hasattr(model, "body_inertia")


class RescaleMass(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Scale the mass of an env's bodies by ``mass_scale``, once, at construction.

    The scaled values are written into this env instance only (the pendulum's ``m`` attribute; a
    MuJoCo env's own ``MjModel``), so other envs in the process keep their masses. The defaults are
    those the env has when it is wrapped; they are kept in :attr:`default_masses`.

    :param env: a ``Pendulum-v1`` env or a MuJoCo env (anything whose unwrapped env has
        ``model.body_mass``).
    :param mass_scale: factor applied to every body's mass.
    :raises ValueError: for an invalid ``mass_scale`` (see :func:`check_mass_scale`).
    :raises TypeError: when the env has no mass this wrapper knows how to scale.
    """

    def __init__(self, env: gym.Env, mass_scale: float):
        scale = check_mass_scale(mass_scale)
        gym.utils.RecordConstructorArgs.__init__(self, mass_scale=scale)
        gym.Wrapper.__init__(self, env)
        self.mass_scale = scale
        base = env.unwrapped
        if _is_mujoco_env(base):
            model = base.model  # type: ignore[attr-defined]
            self._kind = "mujoco"
            self.default_masses = np.array(model.body_mass, dtype=np.float64, copy=True)
            self._default_inertia = np.array(model.body_inertia, dtype=np.float64, copy=True)
            # In place: the arrays are views into this env's own MjModel.
            model.body_mass[:] = self.default_masses * scale
            model.body_inertia[:] = self._default_inertia * scale
            import mujoco

            # Subtree masses and other derived constants are computed from the masses at load time.
            mujoco.mj_setConst(model, base.data)  # type: ignore[attr-defined]
        elif isinstance(base, PendulumEnv):
            self._kind = "pendulum"
            self.default_masses = np.array([base.m], dtype=np.float64)
            base.m = float(self.default_masses[0] * scale)
        elif isinstance(base, BipedalWalker):
            raise TypeError(
                f"RescaleMass cannot scale {type(base).__name__}: it rebuilds its bodies on every reset; "
                "use the id 'sb3_kreg/BipedalWalkerMass-v0' (kwarg mass_scale) instead"
            )
        else:
            raise TypeError(
                f"RescaleMass does not know the mass of {type(base).__name__}: supported are Pendulum-v1 "
                "(attribute m) and MuJoCo envs (model.body_mass)"
            )

    def masses(self) -> np.ndarray:
        """:return: the current masses (one per MuJoCo body, or the pendulum's ``m``)."""
        base = self.env.unwrapped
        if self._kind == "mujoco":
            return np.array(base.model.body_mass, dtype=np.float64, copy=True)  # type: ignore[attr-defined]
        return np.array([base.m], dtype=np.float64)  # type: ignore[attr-defined]
