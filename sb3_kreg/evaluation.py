"""The paper's score (section IV.A) and evaluation helpers.

- :class:`EpisodeSummary`: what a score function sees of one finished episode.
- :class:`BipedalScore`: the walker's score, the mean of a distance and a reward sub-score, in [0, 1].
- :class:`NormalizedReturnScore`: the return mapped linearly from ``[low, high]`` onto [0, 1], for other envs.
- :class:`SuccessScore`: 1 for an episode that ends with ``info["is_success"]``, for goal-conditioned envs.
- :func:`make_score`: a score function from a name (``"bipedal"``, ``"normalized_return"``, ``"success"``), a
  ``"module:attribute"`` path, or a callable.
- :func:`evaluate_score`: run episodes of a model, policy or controller on a plain Gymnasium env and score them.
- :func:`robustness_curve`: the paper's Fig. 4, the score of one policy across walker mass scales.
- Defaults (defined in :mod:`sb3_kreg.evaluation_defaults`, importable from here): ``DEFAULT_EVAL_SEED``,
  ``ROBUSTNESS_MASS_SCALES``, ``PRIOR_MASS_SCALES``, and per env family the score, the demonstrator and the
  mass-scaled env of an env id (``default_score``, ``default_demonstrator``, ``mass_scaled_env``).

A score function is any callable ``score_fn(episode: EpisodeSummary) -> Mapping[str, float]`` whose result
holds ``"score"`` (in [0, 1]) and, optionally, sub-scores under other keys.

Example:

>>> from sb3_kreg.evaluation import BipedalScore, EpisodeSummary
>>> BipedalScore(goal_x=100.0)(EpisodeSummary(episode_return=150.0, length=1600, final_x=50.0))
{'score': 0.5, 'distance_score': 0.5, 'reward_score': 0.5}
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from sb3_kreg.envs.bipedal import BIPEDAL_GOAL_X

# The defaults, importable from here too (documented in sb3_kreg.evaluation_defaults).
from sb3_kreg.evaluation_defaults import (  # noqa: F401
    DEFAULT_EVAL_SEED,
    ENV_DEFAULTS,
    PRIOR_MASS_SCALES,
    ROBUSTNESS_MASS_SCALES,
    EnvDefaults,
    default_demonstrator,
    default_score,
    mass_scaled_env,
)
from sb3_kreg.registry import import_registered

__all__ = [
    "SCORES",
    "BipedalScore",
    "EpisodeSummary",
    "EvaluationResult",
    "NormalizedReturnScore",
    "RobustnessPoint",
    "ScoreFn",
    "SuccessScore",
    "episode_final_x",
    "evaluate_score",
    "evaluation_machine",
    "make_score",
    "one_torch_thread",
    "robustness_curve",
    "torch_threads",
    "training_machine",
]


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run the block with ``count`` torch threads, then restore the previous count.

    For evaluations that must reproduce: a walker episode is chaotic, and the rounding differences between
    one and two BLAS threads change a policy's 10-episode score at one mass by up to 0.2.

    :param count: the number of threads (at least 1).
    """
    import torch as th

    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"torch thread count must be an int >= 1, got {count!r}")
    threads = th.get_num_threads()
    th.set_num_threads(count)
    try:
        yield
    finally:
        th.set_num_threads(threads)


def one_torch_thread() -> contextlib.AbstractContextManager[None]:
    """:func:`torch_threads` with one thread: ``train`` runs with one thread by default, so its ``best.json``
    scores reproduce under this."""
    return torch_threads(1)


def evaluation_machine() -> dict[str, str]:
    """What a walker's score depends on beyond the code and the seeds: the CPU, the torch and Box2D releases.

    The same policy, env and episodes score differently on another CPU (its floating-point kernels round
    otherwise, and a walker's episodes are chaotic): the shipped strong prior scores 0.913 on the half-mass
    walker on one machine and 0.845 on another. A prior's sidecar records this with its scores, so that a
    check of those scores runs only where they can repeat.
    """
    import hashlib
    import platform

    import torch as th

    cpu, flags = platform.processor() or "", ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as file:
            lines = file.read().splitlines()
    except OSError:
        lines = []
    fields = {key.strip(): value.strip() for key, _, value in (line.partition(":") for line in lines) if value}
    cpu, flags = fields.get("model name", cpu), fields.get("flags", "")
    return {
        "cpu": cpu or "unknown",
        "arch": platform.machine() or "unknown",
        # the instruction sets the kernels may use (AVX2, AVX-512, ...): one CPU name covers several generations
        "cpu_flags": hashlib.sha256(flags.encode()).hexdigest()[:12] if flags else "unknown",
        "torch": th.__version__,
        "box2d": _version("box2d"),  # the walker's physics
    }


def training_machine() -> dict[str, str]:
    """What a run's training depends on beyond its config and seed: :func:`evaluation_machine`'s CPU, torch and
    Box2D, and the Python, NumPy, Gymnasium, SB3 and sb3-kreg releases.

    A run's checkpoints and its ``done`` record list one per process that trained it (``machines``), so that runs
    of a study made on other machines or with other releases can be told apart.
    """
    import platform

    from sb3_kreg import __version__

    return {
        **evaluation_machine(),
        "python": platform.python_version(),
        "numpy": _version("numpy"),
        "gymnasium": _version("gymnasium"),
        "stable_baselines3": _version("stable_baselines3"),
        "sb3_kreg": __version__,
    }


def _version(package: str) -> str:
    """An installed package's version, ``"none"`` if it is not installed."""
    import importlib.metadata

    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "none"


@dataclass(frozen=True)
class EpisodeSummary:
    """One finished evaluation episode.

    :param episode_return: undiscounted sum of the episode's rewards.
    :param length: number of steps.
    :param final_x: the walker's hull x at the episode's end, ``None`` for envs without a walker.
    :param terminated: whether the episode ended in a terminal state (fall or goal for the walker).
    :param truncated: whether the time limit ended it.
    :param final_info: the ``info`` dict of the last step.
    """

    episode_return: float
    length: int
    final_x: float | None = None
    terminated: bool = False
    truncated: bool = False
    final_info: Mapping[str, Any] = field(default_factory=dict)


ScoreFn = Callable[[EpisodeSummary], Mapping[str, float]]


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


class BipedalScore:
    """The paper's BipedalWalker score: the mean of two sub-scores, each clipped to [0, 1].

    - ``distance_score`` = hull x at the episode's end ÷ ``goal_x`` (0 for x < 0, 1 beyond the goal).
      The default ``goal_x`` is the x at which BipedalWalker ends an episode as finished.
    - ``reward_score`` = undiscounted episode return ÷ ``target_return``; the walker's authors tuned its
      reward so that an energy-efficient walk to the goal earns about 300.

    :param goal_x: hull x counted as the goal.
    :param target_return: return that earns the full reward sub-score.
    """

    def __init__(self, goal_x: float = BIPEDAL_GOAL_X, target_return: float = 300.0):
        self.goal_x = _finite("goal_x", goal_x)
        self.target_return = _finite("target_return", target_return)
        if self.goal_x <= 0:
            raise ValueError(f"goal_x must be > 0, got {goal_x!r}")
        if self.target_return <= 0:
            raise ValueError(f"target_return must be > 0, got {target_return!r}")

    def __call__(self, episode: EpisodeSummary) -> dict[str, float]:
        """:param episode: a finished walker episode (``final_x`` set).
        :return: ``score``, ``distance_score`` and ``reward_score``.
        """
        if episode.final_x is None:
            raise ValueError("the bipedal score needs the walker's final hull x (EpisodeSummary.final_x is None)")
        distance = float(np.clip(episode.final_x / self.goal_x, 0.0, 1.0))
        reward = float(np.clip(episode.episode_return / self.target_return, 0.0, 1.0))
        return {"score": 0.5 * (distance + reward), "distance_score": distance, "reward_score": reward}

    def __repr__(self) -> str:
        return f"BipedalScore(goal_x={self.goal_x!r}, target_return={self.target_return!r})"


class NormalizedReturnScore:
    """Score for any env: the return mapped linearly from ``[low, high]`` onto [0, 1], clipped.

    Choose ``low`` as the return of a poor policy (e.g. a random one) and ``high`` as the return counted as
    solved, e.g. for ``Pendulum-v1`` about ``low=-1600`` and ``high=-150``.

    :param low: return scored 0.
    :param high: return scored 1; must exceed ``low``.
    """

    def __init__(self, low: float, high: float):
        self.low = _finite("low", low)
        self.high = _finite("high", high)
        if self.high <= self.low:
            raise ValueError(f"high must be > low, got low={low!r}, high={high!r}")

    def __call__(self, episode: EpisodeSummary) -> dict[str, float]:
        """:param episode: a finished episode.
        :return: ``score``.
        """
        normalized = (episode.episode_return - self.low) / (self.high - self.low)
        return {"score": float(np.clip(normalized, 0.0, 1.0))}

    def __repr__(self) -> str:
        return f"NormalizedReturnScore(low={self.low!r}, high={self.high!r})"


class SuccessScore:
    """Score for goal-conditioned envs: 1 for an episode whose last step reports ``info["is_success"]`` true,
    else 0, so the mean over the evaluation episodes is the success rate (Gymnasium-Robotics' goal envs and
    SB3's ``BitFlippingEnv`` report it).

    :param key: the ``info`` key that holds the success flag.
    """

    def __init__(self, key: str = "is_success"):
        if not isinstance(key, str) or not key:
            raise ValueError(f"key must be a non-empty string, got {key!r}")
        self.key = key

    def __call__(self, episode: EpisodeSummary) -> dict[str, float]:
        """:param episode: a finished episode.
        :return: ``score`` (0 or 1).
        :raises ValueError: if the last step's ``info`` has no ``key``.
        """
        if self.key not in episode.final_info:
            raise ValueError(
                f"the success score reads info[{self.key!r}] at an episode's last step, and this env's info has "
                f"only {sorted(map(str, episode.final_info))}: use a goal-conditioned env, or score "
                "'normalized_return'"
            )
        return {"score": 1.0 if bool(np.asarray(episode.final_info[self.key]).any()) else 0.0}

    def __repr__(self) -> str:
        return f"SuccessScore(key={self.key!r})"


#: Score functions by name, as configs and :class:`~sb3_kreg.callbacks.ScoreCallback` name them.
SCORES: dict[str, Callable[..., ScoreFn]] = {
    "bipedal": BipedalScore,
    "normalized_return": NormalizedReturnScore,
    "success": SuccessScore,
}


def make_score(score: str | ScoreFn = "bipedal", score_kwargs: Mapping[str, Any] | None = None) -> ScoreFn:
    """Build a score function.

    :param score: a name in :data:`SCORES`, a ``"package.module:attribute"`` path to a score function or to
        a factory (class) of one (only of a trusted module, see :mod:`sb3_kreg.registry`), or a score
        function itself.
    :param score_kwargs: keyword arguments for the named factory (e.g. ``{"low": -1600, "high": -150}``).
        With a path, the attribute is called with them when given; a class is instantiated without them
        otherwise, and a plain function is used as it is.
    :return: a callable ``EpisodeSummary -> Mapping[str, float]``.
    """
    kwargs = dict(score_kwargs or {})
    if callable(score) and not isinstance(score, str):
        if kwargs:
            raise ValueError("score_kwargs apply to a named score, not to a score function passed directly")
        return score
    if not isinstance(score, str):
        raise TypeError(f"score must be a name, a 'module:attribute' path or a callable, got {score!r}")
    if score in SCORES:
        return SCORES[score](**kwargs)
    registered = {name: f"{factory.__module__}:{factory.__qualname__}" for name, factory in SCORES.items()}
    target = import_registered(score, registered, "score")
    if kwargs or isinstance(target, type):
        target = target(**kwargs)
    if not callable(target):
        raise TypeError(f"score {score!r} is not callable")
    return target


@dataclass(frozen=True)
class EvaluationResult:
    """Per-episode results of :func:`evaluate_score`.

    :param scores: the score of each episode.
    :param subscores: each sub-score the score function returned, per episode.
    :param returns: undiscounted episode returns.
    :param lengths: episode lengths.
    :param final_x: hull x at each episode's end (NaN for envs without a walker).
    """

    scores: np.ndarray
    subscores: dict[str, np.ndarray]
    returns: np.ndarray
    lengths: np.ndarray
    final_x: np.ndarray

    def summary(self) -> dict[str, float]:
        """Mean, min and max score, and the means of the sub-scores, returns and lengths.

        :return: ``score_mean``, ``score_min``, ``score_max``, ``<subscore>_mean`` for each sub-score,
            ``return_mean`` and ``length_mean``.
        """
        out = {
            "score_mean": float(np.mean(self.scores)),
            "score_min": float(np.min(self.scores)),
            "score_max": float(np.max(self.scores)),
        }
        out.update({f"{name}_mean": float(np.mean(values)) for name, values in self.subscores.items()})
        out["return_mean"] = float(np.mean(self.returns))
        out["length_mean"] = float(np.mean(self.lengths))
        return out


def episode_final_x(env: gym.Env, info: Mapping[str, Any]) -> float | None:
    """The walker's hull x after the last step (from ``info["hull_x"]`` or the env's hull), ``None`` for other
    envs: the :attr:`EpisodeSummary.final_x` of an episode of ``env``.

    :param env: the env, before it is reset.
    :param info: the last step's ``info``.
    """
    if "hull_x" in info:
        return float(info["hull_x"])
    hull = getattr(env.unwrapped, "hull", None)  # plain BipedalWalker-v3: the bodies live until the next reset
    return None if hull is None else float(hull.position.x)


def evaluate_score(
    model_or_policy: Any,
    env: gym.Env,
    n_episodes: int = 10,
    seed: int = 0,
    score_fn: str | ScoreFn = "bipedal",
    score_kwargs: Mapping[str, Any] | None = None,
    deterministic: bool = True,
) -> EvaluationResult:
    """Run and score episodes on a plain (non-vectorized) Gymnasium env.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``, so repeated evaluations see the same start states.
    A plain env is used, not a VecEnv, so the final hull x is read before any reset. Observations go to the
    model unchanged: a model trained with ``VecNormalize`` needs an env that normalizes the same way.

    :param model_or_policy: an SB3 model or policy (anything with ``predict(obs, state, episode_start,
        deterministic)``), or a :class:`~sb3_kreg.priors.demonstrations.Controller` (called with the observation,
        reset before each episode).
    :param env: the evaluation env.
    :param n_episodes: number of episodes (the paper uses 10).
    :param seed: seed of the first episode.
    :param score_fn: a score function or a name/path for :func:`make_score`.
    :param score_kwargs: keyword arguments for a named score.
    :param deterministic: whether SB3 models act deterministically.
    :return: per-episode scores, sub-scores, returns, lengths and final x.
    """
    from stable_baselines3.common.vec_env import VecEnv

    if isinstance(env, VecEnv):
        raise TypeError("evaluate_score needs a plain gymnasium env, not a VecEnv (it resets automatically)")
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    score = make_score(score_fn, score_kwargs)
    has_predict = callable(getattr(model_or_policy, "predict", None))
    if not has_predict and not callable(model_or_policy):
        raise TypeError(f"expected an SB3 model/policy or a controller, got {type(model_or_policy).__name__}")

    results: list[Mapping[str, float]] = []
    returns, lengths, final_xs = [], [], []
    for i in range(n_episodes):
        obs, info = env.reset(seed=seed + i)
        if not has_predict and hasattr(model_or_policy, "reset"):
            model_or_policy.reset()
        state: Any = None
        episode_return, length, done = 0.0, 0, False
        terminated = truncated = False
        while not done:
            if has_predict:
                action, state = model_or_policy.predict(
                    obs, state=state, episode_start=np.array([length == 0]), deterministic=deterministic
                )
            else:
                action = model_or_policy(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            episode_return += float(reward)
            length += 1
            done = terminated or truncated
        summary = EpisodeSummary(
            episode_return=episode_return,
            length=length,
            final_x=episode_final_x(env, info),
            terminated=bool(terminated),
            truncated=bool(truncated),
            final_info=info,
        )
        result = score(summary)
        if "score" not in result:
            raise ValueError(f"score function {score!r} returned no 'score' key: {dict(result)!r}")
        results.append(result)
        returns.append(episode_return)
        lengths.append(length)
        final_xs.append(math.nan if summary.final_x is None else summary.final_x)

    subscore_names = [name for name in results[0] if name != "score"]
    return EvaluationResult(
        scores=np.array([r["score"] for r in results], dtype=np.float64),
        subscores={name: np.array([r[name] for r in results], dtype=np.float64) for name in subscore_names},
        returns=np.array(returns, dtype=np.float64),
        lengths=np.array(lengths, dtype=np.int64),
        final_x=np.array(final_xs, dtype=np.float64),
    )


class RobustnessPoint(NamedTuple):
    """One point of a robustness curve: the score over the episodes at one mass scale."""

    mass_scale: float
    score_mean: float
    score_min: float
    score_max: float


def robustness_curve(
    model_or_policy: Any,
    mass_scales: Iterable[float],
    n_episodes: int = 10,
    seed: int = 0,
    env_id: str = "sb3_kreg/BipedalWalkerMass-v0",
    env_kwargs: Mapping[str, Any] | None = None,
    score_fn: str | ScoreFn = "bipedal",
    score_kwargs: Mapping[str, Any] | None = None,
    deterministic: bool = True,
) -> list[RobustnessPoint]:
    """Score one policy across mass scales (the paper's Fig. 4).

    For a saved policy, load it first (:func:`sb3_kreg.runs.models.load_model` detects its algorithm).

    :param model_or_policy: what :func:`evaluate_score` accepts.
    :param mass_scales: the scales to test, e.g. ``np.linspace(0.5, 1.5, 11)``.
    :param n_episodes: episodes per scale, the same start states (seeds) at every scale.
    :param seed: seed of the first episode.
    :param env_id: an id with a ``mass_scale`` kwarg.
    :param env_kwargs: other kwargs for ``gym.make`` (e.g. ``{"hardcore": True}``).
    :param score_fn: a score function or a name/path for :func:`make_score`.
    :param score_kwargs: keyword arguments for a named score.
    :param deterministic: whether SB3 models act deterministically.
    :return: one :class:`RobustnessPoint` per scale, in the given order.
    """
    import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ ids)

    kwargs = dict(env_kwargs or {})
    if "mass_scale" in kwargs:
        raise ValueError("pass the scales as mass_scales, not env_kwargs['mass_scale']")
    score = make_score(score_fn, score_kwargs)
    points = []
    for mass_scale in mass_scales:
        env = gym.make(env_id, mass_scale=mass_scale, **kwargs)
        try:
            result = evaluate_score(model_or_policy, env, n_episodes, seed, score, deterministic=deterministic)
        finally:
            env.close()
        stats = result.summary()
        points.append(RobustnessPoint(float(mass_scale), stats["score_mean"], stats["score_min"], stats["score_max"]))
    return points
