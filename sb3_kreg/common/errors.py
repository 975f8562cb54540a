"""Errors raised by the algorithms of this package."""

from __future__ import annotations

__all__ = ["NonFiniteError"]


class NonFiniteError(FloatingPointError):
    """
    A training loss became NaN or infinite.

    Raised inside the training step before the optimizer applies the gradient of that loss, so the
    network it would have updated keeps its last finite parameters (the runner uses this to stop or
    restart a diverging run).

    :param quantity: which loss, e.g. ``"critic loss"``
    :param value: its value (NaN or ±inf)
    :param n_updates: the number of the gradient update in which it happened (``model._n_updates``)
    :param num_timesteps: the environment steps taken so far (``model.num_timesteps``)
    """

    def __init__(self, quantity: str, value: float, n_updates: int, num_timesteps: int) -> None:
        self.quantity = quantity
        self.value = value
        self.n_updates = n_updates
        self.num_timesteps = num_timesteps
        super().__init__(
            f"{quantity} is {value} at gradient update {n_updates} (num_timesteps={num_timesteps}); "
            "its gradient was not applied, so the network it trains keeps its last finite parameters"
        )

    def __reduce__(self) -> tuple[type[NonFiniteError], tuple[str, float, int, int]]:
        # Exceptions pickle through their args; keep the four fields (e.g. across a SubprocVecEnv or Ray).
        return type(self), (self.quantity, self.value, self.n_updates, self.num_timesteps)
