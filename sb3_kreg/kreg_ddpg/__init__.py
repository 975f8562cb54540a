from stable_baselines3.td3.policies import CnnPolicy, MultiInputPolicy

from sb3_kreg.kreg_ddpg.kreg_ddpg import KRegDDPG
from sb3_kreg.kreg_ddpg.policies import MlpPolicy

__all__ = ["CnnPolicy", "KRegDDPG", "MlpPolicy", "MultiInputPolicy"]
