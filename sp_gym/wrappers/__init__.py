"""Safety wrappers: the reduced-order CBF filter, the per-episode safety monitor, eps sampling
and the safety penalty (reward shaping) for training."""

from sp_gym.wrappers.random_eps import RandomEps, parse_eps_dist
from sp_gym.wrappers.safe_rl import SAFE_RL_INFO_KEYS, SafeRLCost
from sp_gym.wrappers.safety_filter import FILTER_INFO_KEYS, CBFSafetyFilter
from sp_gym.wrappers.safety_monitor import MONITOR_INFO_KEYS, SafetyMonitor
from sp_gym.wrappers.safety_penalty import SafetyPenalty
from sp_gym.wrappers.vector import VectorCBFSafetyFilter, VectorSafetyMonitor, VectorSafetyPenalty

__all__ = [
    "FILTER_INFO_KEYS", "MONITOR_INFO_KEYS", "SAFE_RL_INFO_KEYS", "CBFSafetyFilter", "RandomEps",
    "SafeRLCost", "SafetyPenalty", "SafetyMonitor", "VectorCBFSafetyFilter", "VectorSafetyMonitor",
    "VectorSafetyPenalty", "parse_eps_dist",
]
