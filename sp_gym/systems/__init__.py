"""Pure slow-fast dynamics (no gymnasium): one module per system."""

from sp_gym.systems.arm import ArmParams, ArmSystem
from sp_gym.systems.base import SlowFastSystem, SystemKernels
from sp_gym.systems.optimizer import PlantOptimizerSystem, PlantParams
from sp_gym.systems.toy import ToyParams, ToySystem

__all__ = [
    "ArmParams", "ArmSystem", "PlantOptimizerSystem", "PlantParams", "SlowFastSystem",
    "SystemKernels", "ToyParams", "ToySystem",
]
