"""A user's controller module for the clone-prior tests (named with --trust-module)."""

import numpy as np


def pendulum_pd(obs: np.ndarray) -> np.ndarray:
    """A saturated PD law toward upright: torque = -(3 θ + θ̇), θ = atan2(sin, cos), clipped to ±2."""
    theta = np.arctan2(obs[1], obs[0])
    return np.clip([-(3.0 * theta + obs[2])], -2.0, 2.0).astype(np.float32)
