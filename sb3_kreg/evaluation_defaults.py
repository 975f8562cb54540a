"""Evaluation defaults in one place: the first evaluation seed, the mass scales, and per env family the score,
the demonstrator and the mass-scaled env a config gets when it names none.

A leaf module (no imports from the package), so that the config checks and the evaluation code read the
same values; :mod:`sb3_kreg.evaluation` re-exports them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = [
    "DEFAULT_EVAL_SEED",
    "ENV_DEFAULTS",
    "PRIOR_MASS_SCALES",
    "ROBUSTNESS_MASS_SCALES",
    "EnvDefaults",
    "default_demonstrator",
    "default_score",
    "mass_scale_advice",
    "mass_scaled_env",
    "takes_any_kwargs",
    "takes_mass_scale",
]

#: Seed of the first evaluation episode unless a config says otherwise; far from the small seeds training
#: runs use. Episode ``i`` of an evaluation is seeded ``eval_seed + i``.
DEFAULT_EVAL_SEED = 1_000_000
#: The mass scales of the paper's Fig. 4: 0.5, 0.6, ..., 1.5.
ROBUSTNESS_MASS_SCALES: tuple[float, ...] = tuple(round(0.5 + 0.1 * i, 2) for i in range(11))
#: The mass scales a prior file is scored on: the walker's own mass and the paper's target, half of it.
PRIOR_MASS_SCALES: tuple[float, ...] = (1.0, 0.5)


@dataclass(frozen=True)
class EnvDefaults:
    """What a config of an env family gets when it leaves a setting out.

    :param score: the score's name in :data:`SCORES`.
    :param demonstrator: the demonstrator's name (see :data:`sb3_kreg.config.DEMONSTRATORS`); ``None``: none fits.
    :param mass_env: an env id of the family with a ``mass_scale`` kwarg, to score its policies across masses;
        ``None``: the env's own id.
    """

    score: str
    demonstrator: str | None = None
    mass_env: str | None = None


#: Defaults by env family: the family's key starts the env's name (its id without namespace), e.g.
#: ``BipedalWalker-v3``, ``BipedalWalkerHardcore-v3`` and ``sb3_kreg/BipedalWalkerHalfMass-v0`` are walkers.
#: Other envs have no default score: their configs name one (e.g. ``normalized_return`` with its bounds).
ENV_DEFAULTS: dict[str, EnvDefaults] = {
    "BipedalWalker": EnvDefaults("bipedal", "bipedal_heuristic", "sb3_kreg/BipedalWalkerMass-v0"),
}


def _env_defaults(env_id: str) -> EnvDefaults | None:
    name = env_id.rsplit("/", 1)[-1]
    for family, defaults in ENV_DEFAULTS.items():
        if name.startswith(family):
            return defaults
    return None


def default_score(env_id: str) -> str | None:
    """The score an env's config gets when it names none (``"bipedal"`` for walkers), ``None`` if none fits.

    :param env_id: a Gymnasium id.
    """
    defaults = _env_defaults(env_id)
    return None if defaults is None else defaults.score


def default_demonstrator(env_id: str) -> str | None:
    """The demonstrator an env's config gets when it names none (``"bipedal_heuristic"`` for walkers), ``None``
    if none fits.

    :param env_id: a Gymnasium id.
    """
    defaults = _env_defaults(env_id)
    return None if defaults is None else defaults.demonstrator


def mass_scaled_env(env_id: str) -> str:
    """The env id to score a policy of ``env_id`` on across mass scales: its family's mass-scaled id
    (``sb3_kreg/BipedalWalkerMass-v0`` for walkers), else ``env_id`` itself.

    :param env_id: a Gymnasium id.
    """
    defaults = _env_defaults(env_id)
    return env_id if defaults is None or defaults.mass_env is None else defaults.mass_env


def _entry_point_parameters(env_id: str) -> tuple[dict[str, Any] | None, str | None]:
    """The parameters of ``env_id``'s entry point by name (``None`` where it has no readable signature), and
    why it cannot be loaded (``None`` when it can)."""
    import inspect

    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    entry_point = gym.spec(env_id).entry_point
    if entry_point is None:
        return None, None
    try:
        creator = entry_point if callable(entry_point) else load_env_creator(str(entry_point))
    except (ImportError, AttributeError, gym.error.Error) as error:
        return None, f"its entry point {entry_point!r} cannot be loaded ({type(error).__name__}: {error})"
    try:
        return dict(inspect.signature(creator).parameters), None
    except (TypeError, ValueError):  # a builtin or C callable without a signature
        return None, None


def mass_scale_advice(env_id: str) -> str:
    """How to give ``env_id`` a ``mass_scale`` kwarg that :func:`takes_mass_scale` sees, for error messages.

    :param env_id: a registered Gymnasium id.
    """
    _, cannot_load = _entry_point_parameters(env_id)
    if cannot_load is not None:
        return cannot_load
    if takes_any_kwargs(env_id):
        return (
            "its entry point takes **kwargs, so its signature cannot say whether it uses mass_scale: register it "
            "with the kwarg's default, gym.register(..., kwargs={'mass_scale': 1.0})"
        )
    return "register one with a mass_scale kwarg, e.g. with sb3_kreg.envs.RescaleMass"


def takes_any_kwargs(env_id: str) -> bool:
    """Whether the registered env ``env_id``'s entry point takes ``**kwargs`` (so that its signature cannot say
    whether it uses ``mass_scale``).

    :param env_id: a registered Gymnasium id.
    """
    import inspect

    parameters, _ = _entry_point_parameters(env_id)
    return any(parameter.kind is inspect.Parameter.VAR_KEYWORD for parameter in (parameters or {}).values())


def takes_mass_scale(env_id: str) -> bool:
    """Whether the registered env ``env_id`` has a ``mass_scale`` kwarg (its registration sets one, or its
    entry point names one), so that its policies can be scored across masses. An entry point that cannot be
    loaded has none (:func:`mass_scale_advice` says why).

    :param env_id: a registered Gymnasium id.
    """
    import gymnasium as gym

    if "mass_scale" in gym.spec(env_id).kwargs:
        return True
    parameters, _ = _entry_point_parameters(env_id)
    return parameters is not None and "mass_scale" in parameters
