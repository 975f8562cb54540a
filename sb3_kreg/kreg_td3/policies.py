"""Policies of KRegTD3 (shared with KRegDDPG)."""

from stable_baselines3.td3.policies import CnnPolicy, MultiInputPolicy

from sb3_kreg.common.policies import MlpPolicy

__all__ = ["CnnPolicy", "MlpPolicy", "MultiInputPolicy"]
