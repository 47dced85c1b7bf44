"""Charge the learner for filter interventions and for safety violations (training only)."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sp_gym.systems.base import check_finite_positive


class SafetyPenalty(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                    gym.utils.RecordConstructorArgs):
    """Subtract ``intervention`` on every step the filter corrected the action, and
    ``violation`` on every step the state left the safe set.

    A nominal policy trained through a safety filter otherwise learns to *lean on* it. On the
    arm the upright target is an unstable equilibrium 5 degrees from the joint limit, and the
    cheapest way to "hold" it is to fall against the limit and let the filter push back, which
    costs nothing in the task reward. On the reduced model that is harmless; on the full
    slow-fast system the filter's guarantee only holds for ``eps`` below the theorem's bound, and
    a policy that rides the boundary (two constraints competing, the filter's gain high, the
    motor currents lagging) turns into a fast oscillation across it. Charging interventions
    teaches the policy to keep its own margin; charging violations (``info["cost"]``, the
    safety-gymnasium convention) teaches it where the filter fails at the training ``eps``.
    Only the reward the learner sees changes: safety statistics, monitors and evaluation read
    the unmodified ``info``.

    ``info["filter/intervened"]`` comes from :class:`~sp_gym.wrappers.CBFSafetyFilter`, so with
    ``intervention > 0`` this wrapper must sit outside the filter. ``info["penalty"]`` reports
    what was subtracted.

    Args:
        env: an sp_gym env (wrapped by ``CBFSafetyFilter`` when ``intervention > 0``).
        intervention: penalty per step on which the filter intervened (``>= 0``, reward units).
        violation: penalty per step with ``info["cost"] > 0`` (``>= 0``, reward units).

    Example:
        >>> import gymnasium as gym, sp_gym
        >>> from sp_gym.wrappers import CBFSafetyFilter, SafetyPenalty
        >>> env = SafetyPenalty(CBFSafetyFilter(gym.make("sp_gym/Toy-v0")), intervention=0.1)
        >>> _ = env.reset(seed=0)
        >>> _, r, _, _, info = env.step(env.action_space.sample())
        >>> info["penalty"] in (0.0, 0.1)
        True
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], intervention: float = 0.0,
                 violation: float = 0.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, intervention=intervention,
                                                 violation=violation)
        gym.Wrapper.__init__(self, env)
        self.intervention = check_finite_positive("intervention", intervention, allow_zero=True)
        self.violation = check_finite_positive("violation", violation, allow_zero=True)
        if self.intervention > 0.0 and not _has_filter(env):
            raise TypeError("SafetyPenalty(intervention > 0) needs an env wrapped by "
                            "CBFSafetyFilter "
                            f"(it reads info['filter/intervened']), got {env}")

    def step(self, action: np.ndarray
             ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        penalty = 0.0
        if info.get("filter/intervened", False):
            penalty += self.intervention
        if info.get("cost", 0.0) > 0.0:
            penalty += self.violation
        info["penalty"] = penalty
        return obs, float(reward) - penalty, terminated, truncated, info


def _has_filter(env: gym.Env[Any, Any]) -> bool:
    from sp_gym.wrappers.safety_filter import CBFSafetyFilter

    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, CBFSafetyFilter):
            return True
        e = e.env
    return False
