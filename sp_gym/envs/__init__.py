"""Gymnasium adapters for the slow-fast systems (one module per env)."""

from sp_gym.envs.arm_motor import ArmMotorEnv
from sp_gym.envs.base import INFO_KEYS, SlowFastEnv
from sp_gym.envs.plant_optimizer import PlantOptimizerEnv
from sp_gym.envs.toy import ToyEnv

__all__ = ["INFO_KEYS", "ArmMotorEnv", "PlantOptimizerEnv", "SlowFastEnv", "ToyEnv"]
