"""Policies of KRegDDPG: those of KRegTD3 (as SB3's DDPG uses TD3's)."""

from stable_baselines3.td3.policies import CnnPolicy, MultiInputPolicy

from sb3_kreg.common.policies import MlpPolicy

__all__ = ["CnnPolicy", "MlpPolicy", "MultiInputPolicy"]
