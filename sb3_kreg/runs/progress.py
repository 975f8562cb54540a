"""Progress of a training run: its speed and ETA, and a progress bar within an epoch.

- :class:`SpeedEstimate`: steps/s and ETA from the steps after the random warm-up (``learning_starts``),
  smoothed over epochs. The warm-up takes no gradient steps and runs many times faster than training, so a
  rate averaged since the start promises far too early an end.
- :class:`EpochBar`: a tqdm bar over the steps of the current epoch, on a terminal only (files and sweeps
  keep the one line per epoch).

Example:

>>> estimate = SpeedEstimate(learning_starts=1000, n_timesteps=11_000)
>>> estimate.update(steps=0, now=0.0)
>>> estimate.update(steps=1000, now=1.0)   # warm-up: 1000 steps/s
>>> estimate.update(steps=2000, now=11.0)  # training: 100 steps/s
>>> estimate.speed, estimate.eta(2000)
(100.0, 90.0)
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["EpochBar", "SpeedEstimate"]


class SpeedEstimate:
    """
    Steps/s and ETA of a run, from its post-warm-up steps.

    Each :meth:`update` adds one interval (an epoch). Intervals within the warm-up give the warm-up's rate
    only; the training rate is an exponential moving average of the later intervals' rates, where an
    interval that straddles the end of the warm-up has its warm-up steps' time (at the warm-up's rate)
    taken out.

    :param learning_starts: the warm-up's length in steps (random actions, no gradient steps)
    :param n_timesteps: the run's budget in steps
    :param smoothing: the weight of the newest interval in the moving average, in (0, 1]
    """

    def __init__(self, learning_starts: int, n_timesteps: int, smoothing: float = 0.5) -> None:
        if not 0 < smoothing <= 1:
            raise ValueError(f"smoothing must be in (0, 1], got {smoothing!r}")
        self.learning_starts = max(0, int(learning_starts))
        self.n_timesteps = int(n_timesteps)
        self.smoothing = smoothing
        #: The smoothed training rate in steps/s (``None`` until a post-warm-up interval is seen).
        self.speed: float | None = None
        #: The warm-up's rate in steps/s (``None`` if no warm-up interval was seen).
        self.warmup_speed: float | None = None
        self._last: tuple[int, float] | None = None

    def update(self, steps: int, now: float) -> None:
        """
        Add the interval since the previous call (the first call only sets the start).

        :param steps: the run's step count now
        :param now: a monotonic clock's time now, in seconds
        """
        if self._last is None:
            self._last = (steps, now)
            return
        last_steps, last_time = self._last
        self._last = (steps, now)
        elapsed = now - last_time
        if steps <= last_steps or elapsed <= 0:
            return
        warmup_steps = max(0, min(steps, self.learning_starts) - last_steps)
        train_steps = steps - last_steps - warmup_steps
        if train_steps == 0:
            self.warmup_speed = warmup_steps / elapsed
            return
        if warmup_steps and self.warmup_speed is not None:
            # The warm-up steps' time at the warm-up's rate out, but never below the training steps' share.
            elapsed = max(elapsed - warmup_steps / self.warmup_speed, elapsed * train_steps / (steps - last_steps))
        rate = train_steps / elapsed
        self.speed = rate if self.speed is None else (1 - self.smoothing) * self.speed + self.smoothing * rate

    def eta(self, steps: int) -> float | None:
        """
        Seconds until the budget is reached, or ``None`` while only the warm-up was measured.

        :param steps: the run's step count now
        """
        if self.speed is None:
            return None
        warmup_left = max(0, self.learning_starts - steps)
        warmup_time = warmup_left / self.warmup_speed if self.warmup_speed else 0.0
        return warmup_time + max(0, self.n_timesteps - max(steps, self.learning_starts)) / self.speed


class EpochBar:
    """
    A tqdm bar over the current epoch's steps, shown only when stdout and stderr are a terminal.

    :param epoch_steps: steps per epoch (``None``: no epochs, no bar)
    :param name: the bar's prefix (the run's name)
    :param enabled: show it (``None``: when attached to a terminal)
    """

    def __init__(self, epoch_steps: int | None, name: str, enabled: bool | None = None) -> None:
        self.epoch_steps = max(1, int(epoch_steps or 1))
        self.name = name
        self.enabled = epoch_steps is not None and (_on_terminal() if enabled is None else enabled)
        self._bar: Any = None
        self._epoch = -1

    def update(self, steps: int) -> None:
        """
        Move the bar to ``steps`` (a new bar at each epoch's start).

        :param steps: the run's step count now
        """
        if not self.enabled:
            return
        epoch, done = divmod(steps, self.epoch_steps)
        if self._bar is None or epoch != self._epoch:
            from tqdm import tqdm

            self.close()
            self._epoch = epoch
            self._bar = tqdm(
                total=self.epoch_steps,
                desc=f"[{self.name}] epoch {epoch + 1}",
                unit="step",
                leave=False,
                file=sys.stderr,
            )
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        """Remove the bar (before an epoch's line is printed)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _on_terminal() -> bool:
    return sys.stdout.isatty() and sys.stderr.isatty()
