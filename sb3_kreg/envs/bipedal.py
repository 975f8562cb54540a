"""BipedalWalker-v3 with the walker's overall mass scaled: the paper's source and target tasks.

- :class:`BipedalWalkerMass` scales the mass (and rotational inertia) of the hull and of all four leg
  segments by ``mass_scale``. Reward, spaces, terrain and time limit are those of ``BipedalWalker-v3``;
  only the transition model changes.
- :func:`walker_body_masses` reads the masses back from any BipedalWalker, wrapped or not.
- :data:`BIPEDAL_GOAL_X`: the hull x beyond which BipedalWalker ends an episode as finished.

Example:

>>> import gymnasium as gym
>>> import sb3_kreg.envs
>>> env = gym.make("sb3_kreg/BipedalWalkerHalfMass-v0")
>>> _ = env.reset(seed=0)
>>> round(walker_body_masses(env)["hull"], 3)
2.711
"""

from __future__ import annotations

import warnings
from typing import Any

# Box2D's SWIG module warns on import ("builtin type SwigPyPacked has no __module__ attribute"); where warnings
# are errors (python -W error, pytest's filterwarnings = error) that warning raised inside its init crashes
# the interpreter (a segfault). Only that warning is silenced, only for this import.
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="builtin type [Ss]wig", category=DeprecationWarning)
    import Box2D
    from gymnasium.envs.box2d import bipedal_walker as _bw
    from gymnasium.envs.box2d.bipedal_walker import BipedalWalker

import gymnasium as gym
import numpy as np
from gymnasium.utils import EzPickle

from sb3_kreg.envs.mass import check_mass_scale

__all__ = ["BIPEDAL_GOAL_X", "WALKER_BODY_NAMES", "BipedalWalkerMass", "walker_body_masses"]

#: Hull x at which ``BipedalWalker.step`` ends the episode as finished (``terminated`` without a fall).
BIPEDAL_GOAL_X: float = (_bw.TERRAIN_LENGTH - _bw.TERRAIN_GRASS) * _bw.TERRAIN_STEP

#: Names of the walker's bodies, in the order of ``[env.hull, *env.legs]`` (leg0/leg1 as in the observation).
WALKER_BODY_NAMES: tuple[str, ...] = ("hull", "leg0_upper", "leg0_lower", "leg1_upper", "leg1_lower")


def _walker(env: gym.Env) -> BipedalWalker:
    base = env.unwrapped
    if not isinstance(base, BipedalWalker):
        raise TypeError(f"expected a BipedalWalker env, got {type(base).__name__}")
    return base


def _walker_bodies(walker: BipedalWalker) -> list[Box2D.b2Body]:
    # [hull, *legs], in the order of WALKER_BODY_NAMES; gymnasium types the hull as optional (None until reset).
    if walker.hull is None:
        raise RuntimeError("the walker has no bodies yet: call env.reset() first")
    return [walker.hull, *walker.legs]


def walker_body_masses(env: gym.Env) -> dict[str, float]:
    """Read the masses of the walker's bodies.

    :param env: a BipedalWalker (``BipedalWalker-v3`` or a ``sb3_kreg/BipedalWalker*`` id), wrapped or not,
        reset at least once.
    :return: mass per body, keyed by :data:`WALKER_BODY_NAMES`.
    """
    bodies = _walker_bodies(_walker(env))
    return {name: float(body.mass) for name, body in zip(WALKER_BODY_NAMES, bodies, strict=True)}


class BipedalWalkerMass(BipedalWalker):
    """``BipedalWalker-v3`` whose walker (hull and four leg segments) has its mass scaled by ``mass_scale``.

    ``BipedalWalker.reset()`` destroys the walker and builds new bodies from the module-level fixture
    definitions (``HULL_FD``, ``LEG_FD``, ``LOWER_FD``, shared by every walker in the process, never
    modified here), then calls ``self.step()`` once, which runs the episode's first physics step. The
    new bodies are rescaled at the start of that ``step()`` call, before ``world.Step``, so the scaled
    mass is in effect from the first physics step of every episode. Each body's own fixture density is
    scaled and its mass data recomputed by Box2D, which scales mass and rotational inertia alike.

    Every reset also starts a fresh Box2D world, so an episode depends on its seed only: re-running a seed
    reproduces the episode exactly (in ``BipedalWalker-v3`` it diverges, as its world carries internal
    state over from earlier episodes), and each episode equals the first episode of a freshly made
    ``BipedalWalker-v3`` reset with the same seed, when ``mass_scale`` is 1.0.

    ``info["hull_x"]`` holds the hull's x after every step (read it from the final step of an episode).

    :param render_mode: as for ``BipedalWalker-v3``.
    :param hardcore: use the hardcore terrain (ladders, stumps, pitfalls).
    :param mass_scale: factor applied to the default masses; 1.0 gives ``BipedalWalker-v3``'s physics.
    :raises ValueError: when ``mass_scale`` is not a finite number > 0.
    """

    def __init__(self, render_mode: str | None = None, hardcore: bool = False, mass_scale: float = 1.0):
        scale = check_mass_scale(mass_scale)
        super().__init__(render_mode=render_mode, hardcore=hardcore)
        EzPickle.__init__(self, render_mode, hardcore, scale)
        self.mass_scale = scale
        self._rescale_pending = False

    def _rescale_new_bodies(self) -> None:
        # Runs once per reset, on the freshly built bodies (their densities are still the defaults).
        if not self._rescale_pending:
            return
        self._rescale_pending = False
        if self.mass_scale == 1.0:
            return
        for body in _walker_bodies(self):
            for fixture in body.fixtures:  # the body's own fixtures, not the shared fixture definitions
                fixture.density = fixture.density * self.mass_scale
            body.ResetMassData()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Reset as ``BipedalWalker-v3`` does, with the walker's new bodies rescaled before any physics step.

        :param seed: seed for the terrain and the initial push.
        :param options: unused, as in ``BipedalWalker-v3``.
        :return: the first observation and an info dict with ``hull_x``.
        """
        # A fresh Box2D world per episode: BipedalWalker-v3 reuses its world, which keeps state across resets,
        # so re-running a seed in the same env diverges from the first physics step on. The old world's bodies
        # are destroyed first; super().reset() then builds terrain and walker in the new one.
        self._destroy()
        self.world = Box2D.b2World()
        self._rescale_pending = True
        obs, info = super().reset(seed=seed, options=options)
        # No-op when super().reset() stepped (the usual case); keeps the scale if it ever stops stepping.
        self._rescale_new_bodies()
        info = dict(info)
        info["hull_x"] = float(self.hull.position.x)  # type: ignore[union-attr]
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Step as ``BipedalWalker-v3`` does; ``info["hull_x"]`` is the hull's x after the step.

        :param action: motor speeds in [-1, 1] for the four joints.
        """
        self._rescale_new_bodies()
        obs, reward, terminated, truncated, info = super().step(action)
        info["hull_x"] = float(self.hull.position.x)  # type: ignore[union-attr]
        return obs, float(reward), terminated, truncated, info

    def body_masses(self) -> dict[str, float]:
        """:return: mass per body of the current walker, keyed by :data:`WALKER_BODY_NAMES`."""
        return walker_body_masses(self)
