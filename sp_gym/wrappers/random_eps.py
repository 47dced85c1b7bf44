"""Draw the timescale parameter ``eps`` afresh for every episode."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from sp_gym.envs.base import SlowFastEnv
from sp_gym.errors import InvalidParameterError

DISTRIBUTIONS = ("loguniform", "uniform")


def parse_eps_dist(spec: str) -> tuple[str, float, float]:
    """Parse ``"loguniform:1e-3:3e-2"`` (or ``uniform:LOW:HIGH``) into ``(dist, low, high)``."""
    parts = spec.split(":")
    if len(parts) != 3 or parts[0] not in DISTRIBUTIONS:
        raise InvalidParameterError(
            "eps distribution must look like 'loguniform:1e-3:3e-2' or 'uniform:0:0.03', "
            f"got {spec!r}")
    try:
        low, high = float(parts[1]), float(parts[2])
    except ValueError:
        raise InvalidParameterError(
            f"eps distribution bounds must be numbers, got {spec!r}") from None
    check_eps_range(parts[0], low, high)
    return parts[0], low, high


def check_eps_range(dist: str, low: float, high: float) -> None:
    """Raise unless ``0 <= low < high`` (``0 < low`` for ``loguniform``), all finite."""
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 <= low < high) or (
            dist == "loguniform" and low <= 0.0):
        raise InvalidParameterError(
            f"need 0 <= low < high (0 < low for loguniform), got low={low!r}, high={high!r}")


class RandomEps(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                gym.utils.RecordConstructorArgs):
    """Sample ``eps`` at every reset, so one policy is trained across timescales.

    ``info["eps"]`` of every step reports the episode's value. Seeding ``reset(seed=...)`` seeds
    this wrapper's sampler too (deterministic episodes).

    Args:
        env: an sp_gym slow-fast env.
        low, high: the range (``0 < low < high`` for ``"loguniform"``, ``0 <= low < high`` else).
        dist: ``"loguniform"`` or ``"uniform"``.

    Example:
        >>> import gymnasium as gym, sp_gym
        >>> env = RandomEps(gym.make("sp_gym/Toy-v0"), 1e-3, 1e-1)
        >>> _, info = env.reset(seed=0)
        >>> 1e-3 <= env.unwrapped.eps <= 1e-1
        True
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], low: float, high: float,
                 dist: str = "loguniform") -> None:
        gym.utils.RecordConstructorArgs.__init__(self, low=low, high=high, dist=dist)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.unwrapped, SlowFastEnv):
            raise TypeError("RandomEps needs an sp_gym slow-fast env, "
                            f"got {type(env.unwrapped).__name__}")
        if dist not in DISTRIBUTIONS:
            raise InvalidParameterError(f"dist must be one of {DISTRIBUTIONS}, got {dist!r}")
        low, high = float(low), float(high)
        check_eps_range(dist, low, high)
        env.unwrapped.check_eps_allowed(low)  # e.g. the exact-QP plant admits only eps = 0
        self.low, self.high, self.dist = low, high, dist
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x5E95])
        if self.dist == "loguniform":
            eps = math.exp(self._rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            eps = self._rng.uniform(self.low, self.high)
        self.env.unwrapped.set_eps(eps)  # type: ignore[attr-defined]
        return self.env.reset(seed=seed, options=options)
