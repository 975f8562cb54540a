"""The sane range of every numeric config key (:data:`NUMERIC_RANGES`) and :func:`check_range`.

A value of the right type outside its range cannot train or would not finish (a batch of 0, an evaluation of
10¹² episodes, a learning rate of 2⁶³). The table is documented on the reliability page; a test checks that
every numeric constructor argument has an entry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sb3_kreg.config.values import ConfigError

__all__ = [
    "MAX_EPISODE_STEPS_RANGE",
    "NET_ARCH_MAX_LAYERS",
    "NET_ARCH_RANGE",
    "NUMERIC_RANGES",
    "SEED_RANGE",
    "Range",
    "check_range",
]


@dataclass(frozen=True)
class Range:
    """The values a numeric config key may take: a finite number from ``low`` to ``high``, and ``also``.

    :param low: the least value.
    :param high: the greatest value.
    :param integer: whether the key takes ints (``"an int"``) or floats (``"a float"``).
    :param low_open: whether ``low`` itself is excluded (``(0, 1]``).
    :param also: values outside the interval that are allowed too (``-1`` for "as many as env steps").
    """

    low: float
    high: float
    integer: bool = False
    low_open: bool = False
    also: tuple[float, ...] = ()

    def contains(self, value: float) -> bool:
        """Whether ``value`` is in the range (a NaN or an infinity never is).

        :param value: a number.
        """
        if value in self.also:
            return True
        if not math.isfinite(value):
            return False
        return (self.low < value if self.low_open else self.low <= value) and value <= self.high

    def describe(self) -> str:
        """The range in words, e.g. ``"an int in [1, 1_000_000]"`` or ``"a float in (0, 1]"``."""

        def number(bound: float) -> str:
            if float(bound).is_integer() and abs(bound) >= 10_000:
                return f"{int(bound):_}"
            return f"{bound:g}"

        kind = "an int" if self.integer else "a float"
        text = f"{kind} in {'(' if self.low_open else '['}{number(self.low)}, {number(self.high)}]"
        return text + "".join(f", or {number(value)}" for value in self.also)


_COUNT = 1_000_000_000  # steps of a run, or of anything counted in steps: far beyond the paper's 10⁶

#: The range of each numeric hyperparameter (runner keys and constructor arguments of every algorithm).
NUMERIC_RANGES: dict[str, Range] = {
    # keys the runner consumes
    "n_timesteps": Range(1, _COUNT, integer=True),
    "n_envs": Range(1, 128, integer=True),
    "noise_std": Range(0, 10),
    "epoch_steps": Range(1, _COUNT, integer=True),
    "n_eval_episodes": Range(1, 1000, integer=True),
    "eval_seed": Range(0, 2_000_000_000, integer=True),  # episode i starts from seed eval_seed + i
    "demonstrations": Range(0, 10_000_000, integer=True),
    # SB3's off-policy arguments
    "learning_rate": Range(0, 1, low_open=True),
    "buffer_size": Range(1, 100_000_000, integer=True),
    "learning_starts": Range(0, _COUNT, integer=True),
    "batch_size": Range(1, 100_000, integer=True),
    "tau": Range(0, 1, low_open=True),
    "gamma": Range(0, 1),
    "train_freq": Range(1, 1_000_000, integer=True),
    "gradient_steps": Range(1, 1000, integer=True, also=(-1,)),
    "n_steps": Range(1, 1000, integer=True),
    "stats_window_size": Range(1, 1_000_000, integer=True),
    # TD3's
    "policy_delay": Range(1, 1000, integer=True),
    "target_policy_noise": Range(0, 10),
    "target_noise_clip": Range(0, 10),
    # SAC's (ent_coef and target_entropy when they are numbers: 'auto' is checked with them)
    "ent_coef": Range(0, 100, low_open=True),
    "target_entropy": Range(-1000, 1000),
    "target_update_interval": Range(1, 1_000_000, integer=True),
    "sde_sample_freq": Range(-1, 1_000_000, integer=True),
    # the knowledge regularizer's
    "kreg_coef": Range(0, 10_000),
    "huber_delta": Range(0, 1_000_000, low_open=True),
    # the keep-the-prior options
    "prior_steps": Range(0, _COUNT, integer=True),
    "prior_noise": Range(0, 10),
    "critic_warmup_steps": Range(0, _COUNT, integer=True),
    "actor_learning_rate": Range(0, 1, low_open=True),
    "conservative_coef": Range(0, 10_000),
}

#: The range of a run's seed (``--seed``, an experiment's seeds): numpy's seeds.
SEED_RANGE = Range(0, 2**32 - 1, integer=True)

#: The range of a layer size in ``policy_kwargs: net_arch`` (and the most layers a net may have).
NET_ARCH_RANGE = Range(1, 8192, integer=True)
NET_ARCH_MAX_LAYERS = 32

#: The range of ``max_episode_steps`` in ``env_kwargs``/``eval_env_kwargs`` (``gym.make``'s own argument).
MAX_EPISODE_STEPS_RANGE = Range(1, 1_000_000, integer=True)


def check_range(value: Any, allowed: Range, where: str) -> None:
    """Refuse a number outside ``allowed`` (a value that is not a number is left to the type checks).

    :param value: the value, of the key's type already.
    :param allowed: its range.
    :param where: how to name it in errors.
    :raises ConfigError: naming the range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    try:
        inside = allowed.contains(value)
    except OverflowError:  # an int too large for a float
        inside = False
    if not inside:
        raise ConfigError(f"{where}: expected {allowed.describe()}, got {value!r}")
