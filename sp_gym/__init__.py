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

#: The public API, imported on first access (``import sp_gym`` stays light: no numba/osqp until
#: something is used).
_LAZY = {
    "ArmSystem": "sp_gym.systems", "ToySystem": "sp_gym.systems",
    "PlantOptimizerSystem": "sp_gym.systems", "ArmParams": "sp_gym.systems",
    "ToyParams": "sp_gym.systems", "PlantParams": "sp_gym.systems",
    "CBFFilter": "sp_gym.safety.filters", "OSQPFilter": "sp_gym.safety.filters",
    "FilterStatus": "sp_gym.safety.filters", "filter_feedback": "sp_gym.safety.filters",
    "Feedback": "sp_gym.integrate", "Integrator": "sp_gym.integrate",
    "CBFSafetyFilter": "sp_gym.wrappers", "SafetyMonitor": "sp_gym.wrappers",
    "RandomEps": "sp_gym.wrappers", "SafetyPenalty": "sp_gym.wrappers",
    "VectorCBFSafetyFilter": "sp_gym.wrappers",
    "VectorSafetyMonitor": "sp_gym.wrappers",
    "make_env": "sp_gym.evaluation", "make_vector_env": "sp_gym.evaluation",
    "violation_rates": "sp_gym.evaluation", "simulate": "sp_gym.evaluation",
    "critical_eps": "sp_gym.evaluation",
}


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sp_gym' has no attribute {name!r}")


__all__ = [
    "ENV_IDS", "InvalidActionError", "InvalidParameterError", "SPGymError", "SolverError",
    "UnknownArgumentError", "__version__", *_LAZY,
]
