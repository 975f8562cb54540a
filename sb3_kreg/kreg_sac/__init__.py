from stable_baselines3.sac.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

from sb3_kreg.kreg_sac.kreg_sac import KRegSAC

__all__ = ["CnnPolicy", "KRegSAC", "MlpPolicy", "MultiInputPolicy"]
