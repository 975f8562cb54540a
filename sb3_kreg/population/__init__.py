"""Population training: K independent KRegDDPG/KRegTD3 runs in one process, one batched update."""

from sb3_kreg.population.core import Population, PopulationUpdate, StackedMLP
from sb3_kreg.population.members import shared_settings

__all__ = ["Population", "PopulationUpdate", "StackedMLP", "shared_settings"]
