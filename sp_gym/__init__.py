"""sp_gym: Gymnasium environments for singularly perturbed (slow-fast) control systems.

Importing the package registers the environments::

    import gymnasium as gym
    import sp_gym  # noqa: F401

    env = gym.make("sp_gym/ArmMotor-v0", eps=1e-3)
"""

from __future__ import annotations

from sp_gym import _background
from sp_gym import registry as _registry
from sp_gym.errors import (
    InvalidActionError,
    InvalidParameterError,
    SolverError,
    SPGymError,
    UnknownArgumentError,
)

__version__ = "0.1.0"

_background.compile_mode()  # a bad SP_GYM_COMPILE is reported at once, naming the choices

_registry.register_builtins()
#: ``id -> (entry point, vector entry point, max_episode_steps)`` of every registered env: the
#: built-ins and any registered since with :func:`sp_gym.registry.register_env` (the registry's
#: own live table, :data:`sp_gym.registry.ENV_IDS`).
ENV_IDS = _registry.ENV_IDS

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
    "register_env": "sp_gym.registry", "SlowFastSystem": "sp_gym.systems",
    "SystemKernels": "sp_gym.systems", "SlowFastEnv": "sp_gym.envs",
    "wait_for_kernels": "sp_gym._background",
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
