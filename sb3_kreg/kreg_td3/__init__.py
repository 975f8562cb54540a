from stable_baselines3.td3.policies import CnnPolicy, MultiInputPolicy

from sb3_kreg.common.policies import MlpPolicy
from sb3_kreg.kreg_td3.kreg_td3 import KRegTD3

__all__ = ["CnnPolicy", "KRegTD3", "MlpPolicy", "MultiInputPolicy"]
