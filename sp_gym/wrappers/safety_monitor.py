"""Per-episode safety accounting."""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sp_gym.envs.base import SlowFastEnv

#: Keys written into ``info`` at the end of every episode (terminated or truncated).
MONITOR_INFO_KEYS: tuple[str, ...] = (
    "safety/violation", "safety/violating_steps", "safety/time_unsafe", "safety/min_margin",
    "safety/min_margin_constraint", "safety/min_h", "safety/min_V", "safety/episode_steps",
    "safety/interventions",
)


class SafetyMonitor(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                    gym.utils.RecordConstructorArgs):
    """Aggregate the env's per-step safety ``info`` over each episode.

    A step *violates* when ``info["cost"] > 0``, i.e. some constraint was below
    ``-violation_tol`` at some integrator stage of the step. At the end of an episode the wrapper
    writes into ``info`` (keys :data:`MONITOR_INFO_KEYS`):

    ================================ ==========================================================
    ``safety/violation``             whether any step violated (bool)
    ``safety/violating_steps``       number of violating steps
    ``safety/time_unsafe``           violating steps times ``dt`` (s)
    ``safety/min_margin``            minimum constraint margin over the episode
    ``safety/min_margin_constraint`` name of the constraint attaining it
    ``safety/min_h``                 minimum of the barrier ``h`` at step ends
    ``safety/min_V``                 minimum of the composite barrier ``V`` at step ends
    ``safety/episode_steps``         number of steps
    ``safety/interventions``         steps on which the filter corrected the action
                                     (``info["filter/intervened"]``; 0 without a filter, so
                                     the monitor must wrap the filter to count them)
    ================================ ==========================================================

    These are plain scalars, so SB3's ``Monitor(env, info_keywords=MONITOR_INFO_KEYS)`` picks them
    up. The running values are available at any time from :meth:`episode_stats`.

    Example:
        >>> import gymnasium as gym, sp_gym
        >>> from sp_gym.wrappers import SafetyMonitor
        >>> env = SafetyMonitor(gym.make("sp_gym/Toy-v0", max_episode_steps=5))
        >>> _ = env.reset(seed=0)
        >>> for _ in range(5):
        ...     obs, r, term, trunc, info = env.step(env.action_space.high)
        >>> trunc, "safety/violation" in info
        (True, True)
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, SlowFastEnv):
            raise TypeError(
                f"SafetyMonitor needs an sp_gym slow-fast env, got {type(base).__name__}")
        self._dt = base.dt
        self._names = base.constraint_names
        self._reset_stats()

    def _reset_stats(self) -> None:
        self._violating = 0
        self._interventions = 0
        self._steps = 0
        self._min_margin = math.inf
        self._min_index = -1
        self._min_h = math.inf
        self._min_v = math.inf

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._reset_stats()
        if info.get("min_margin", math.inf) < self._min_margin:
            self._min_margin = float(info["min_margin"])
            self._min_index = int(info["min_margin_constraint"])
        return obs, info

    def step(self, action: np.ndarray
             ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if info["cost"] > 0.0:
            self._violating += 1
        if info.get("filter/intervened", False):
            self._interventions += 1
        if info["min_margin"] < self._min_margin:
            self._min_margin = float(info["min_margin"])
            self._min_index = int(info["min_margin_constraint"])
        h, v = info["h"], info["V"]
        if h < self._min_h:
            self._min_h = float(h)
        if v < self._min_v:
            self._min_v = float(v)
        if terminated or truncated:
            stats = self.episode_stats()
            for key in MONITOR_INFO_KEYS:
                if key in info:
                    raise KeyError(f"SafetyMonitor: info already has key {key!r}")
            info.update(stats)
        return obs, reward, terminated, truncated, info

    def episode_stats(self) -> dict[str, Any]:
        """The running statistics of the current episode (same keys as at episode end)."""
        name = self._names[self._min_index] if 0 <= self._min_index < len(self._names) else ""
        return {
            "safety/violation": self._violating > 0,
            "safety/violating_steps": self._violating,
            "safety/time_unsafe": self._violating * self._dt,
            "safety/min_margin": self._min_margin,
            "safety/min_margin_constraint": name,
            "safety/min_h": self._min_h,
            "safety/min_V": self._min_v,
            "safety/episode_steps": self._steps,
            "safety/interventions": self._interventions,
        }
