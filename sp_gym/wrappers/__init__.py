"""Safety wrappers: the reduced-order CBF filter, the per-episode safety monitor, eps sampling
and the safety penalty (reward shaping) for training."""

from sp_gym.wrappers.random_eps import RandomEps, parse_eps_dist
from sp_gym.wrappers.safety_filter import FILTER_INFO_KEYS, CBFSafetyFilter
from sp_gym.wrappers.safety_monitor import MONITOR_INFO_KEYS, SafetyMonitor
from sp_gym.wrappers.safety_penalty import SafetyPenalty
from sp_gym.wrappers.vector import VectorCBFSafetyFilter, VectorSafetyMonitor

__all__ = [
    "FILTER_INFO_KEYS", "MONITOR_INFO_KEYS", "CBFSafetyFilter", "RandomEps", "SafetyPenalty", "SafetyMonitor",
    "VectorCBFSafetyFilter", "VectorSafetyMonitor", "parse_eps_dist",
]
