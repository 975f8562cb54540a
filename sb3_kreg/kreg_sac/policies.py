"""Policies of KRegSAC: SB3's SAC policies, unchanged (a stock SAC opens a KRegSAC zip)."""

from stable_baselines3.sac.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "MlpPolicy", "MultiInputPolicy"]
