"""sb3-kreg: the knowledge regularizer of "Learning to Walk with Prior Knowledge" for Stable-Baselines3."""

from pathlib import Path

from sb3_kreg.common.prior import Prior, load_prior, shipped_priors
from sb3_kreg.common.regularizer import KnowledgeRegularizer
from sb3_kreg.envs import register_envs
from sb3_kreg.kreg_ddpg import KRegDDPG
from sb3_kreg.kreg_sac import KRegSAC
from sb3_kreg.kreg_td3 import KRegTD3

register_envs()

__version__ = (Path(__file__).parent / "version.txt").read_text().strip()

__all__ = [
    "KRegDDPG",
    "KRegSAC",
    "KRegTD3",
    "KnowledgeRegularizer",
    "Prior",
    "__version__",
    "load_prior",
    "shipped_priors",
]
