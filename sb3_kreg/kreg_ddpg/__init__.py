from stable_baselines3.td3.policies import CnnPolicy, MultiInputPolicy

from sb3_kreg.common.policies import MlpPolicy
from sb3_kreg.kreg_ddpg.kreg_ddpg import KRegDDPG

__all__ = ["CnnPolicy", "KRegDDPG", "MlpPolicy", "MultiInputPolicy"]
