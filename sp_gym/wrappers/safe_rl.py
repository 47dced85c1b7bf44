"""Safety-Gymnasium's step signature for an sp_gym env (safe-RL libraries: OmniSafe & co.)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

#: Keys written into ``info`` at the end of every episode by :class:`SafeRLCost`.
SAFE_RL_INFO_KEYS: tuple[str, ...] = ("EpRet", "EpCost", "EpLen")


class SafeRLCost(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Return ``obs, reward, cost, terminated, truncated, info`` from :meth:`step`.

    Safety-Gymnasium's envs, and the safe-RL libraries built on them (OmniSafe, SafePO, ...),
    return a per-step *cost* beside the reward and judge a policy by its episode cost
    (``EpCost``) against a cost limit. Here the cost of a step is the env's ``info["cost"]``:
    ``1.0`` when some constraint was below ``-violation_tol`` (``1e-6`` by default) at any
    integrator stage of the step, else ``0.0``; so ``EpCost`` is the episode's number of
    violating steps (``safety/violating_steps`` of :class:`~sp_gym.wrappers.SafetyMonitor`).

    At the end of every episode (terminated or truncated) ``info`` gets ``EpRet`` (the sum of
    the rewards this wrapper returned), ``EpCost`` (the sum of the costs) and ``EpLen`` (the
    number of steps); :meth:`episode_stats` gives the running values at any time. ``reset``
    keeps gymnasium's ``obs, info``.

    This wrapper changes the step signature, so it must be the outermost one (gymnasium's and
    SB3's wrappers expect five values).

    Args:
        env: an env whose ``info`` has ``"cost"`` (every sp_gym env, filtered or not).

    Example:
        >>> import gymnasium as gym, sp_gym
        >>> from sp_gym.wrappers import SafeRLCost
        >>> env = SafeRLCost(gym.make("sp_gym/Toy-v0", max_episode_steps=3))
        >>> _ = env.reset(seed=0)
        >>> for _ in range(3):
        ...     obs, reward, cost, terminated, truncated, info = env.step(env.action_space.high)
        >>> truncated, info["EpLen"], 0.0 <= info["EpCost"] <= 3.0
        (True, 3, True)
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray]) -> None:
        super().__init__(env)
        self._ret = 0.0
        self._cost = 0.0
        self._len = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._ret, self._cost, self._len = 0.0, 0.0, 0
        return obs, info

    def step(self, action: np.ndarray  # type: ignore[override]
             ) -> tuple[np.ndarray, float, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "cost" not in info:
            raise KeyError("SafeRLCost needs info['cost'] from the wrapped env (every sp_gym env "
                           f"reports it); {self.env} did not")
        cost = float(info["cost"])
        reward = float(reward)
        self._ret += reward
        self._cost += cost
        self._len += 1
        if terminated or truncated:
            for key in SAFE_RL_INFO_KEYS:
                if key in info:
                    raise KeyError(f"SafeRLCost: info already has key {key!r}")
            info.update(self.episode_stats())
        return obs, reward, cost, bool(terminated), bool(truncated), info

    def episode_stats(self) -> dict[str, Any]:
        """``EpRet``, ``EpCost`` and ``EpLen`` of the current episode so far."""
        return {"EpRet": self._ret, "EpCost": self._cost, "EpLen": self._len}
