"""Policies of KRegDDPG and KRegTD3: SB3's TD3 policies, without a mode switch where it cannot matter."""

from __future__ import annotations

from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.td3.policies import Actor, TD3Policy

from sb3_kreg.fast.ops import is_mode_free

__all__ = ["MlpPolicy"]


class MlpPolicy(TD3Policy):
    """
    SB3's TD3/DDPG ``MlpPolicy``, with a cheaper :meth:`set_training_mode`.

    SB3 calls ``set_training_mode`` before every collected step and every ``train()`` call, and each call
    walks every submodule of the actor and the critic (≈ 0.1 ms on one CPU thread for [400, 300] networks,
    ≈ 1 % of a fast training step). When no submodule's output depends on the mode (no batch norm,
    dropout, ...) and the policy is already in the mode asked for, the walk changes nothing and is skipped.
    Everything else, saved weights included, is :class:`~stable_baselines3.td3.policies.TD3Policy`'s.
    """

    _mode_free: bool | None = None

    def set_training_mode(self, mode: bool) -> None:
        if self._mode_free is None:
            self._mode_free = is_mode_free(self, containers=(MlpPolicy, Actor, ContinuousCritic, FlattenExtractor))
        if mode == self.training and self._mode_free:
            return
        super().set_training_mode(mode)
