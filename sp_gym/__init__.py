"""sp_gym: Gymnasium environments for singularly perturbed (slow-fast) control systems.

Importing the package registers the environments::

    import gymnasium as gym
    import sp_gym  # noqa: F401

    env = gym.make("sp_gym/ArmMotor-v0", eps=1e-3)
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from sp_gym.errors import (
    InvalidActionError,
    InvalidParameterError,
    SolverError,
    SPGymError,
    UnknownArgumentError,
)

__version__ = "0.1.0"

#: id -> (entry point, vector entry point, max_episode_steps)
ENV_IDS: dict[str, tuple[str, str, int]] = {
    "sp_gym/Toy-v0": ("sp_gym.envs.toy:ToyEnv", "sp_gym.envs.vector:make_toy_vector", 2000),
    "sp_gym/ArmMotor-v0": ("sp_gym.envs.arm_motor:ArmMotorEnv",
                           "sp_gym.envs.vector:make_arm_vector", 1000),
    "sp_gym/PlantOptimizer-v0": ("sp_gym.envs.plant_optimizer:PlantOptimizerEnv",
                                 "sp_gym.envs.vector:make_plant_vector", 1000),
}

for _id, (_entry, _vec_entry, _steps) in ENV_IDS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry, vector_entry_point=_vec_entry,
                 max_episode_steps=_steps)

__all__ = [
    "ENV_IDS", "InvalidActionError", "InvalidParameterError", "SPGymError", "SolverError",
    "UnknownArgumentError", "__version__",
]
