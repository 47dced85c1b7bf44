"""Batched counterparts of the safety wrappers for :class:`sp_gym.envs.vector.SlowFastVectorEnv`.

They work under both of its autoreset modes (``"next_step"``, gymnasium's default, and
``"same_step"``, which :mod:`sp_gym.sb3` uses).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from sp_gym.envs.info import full_mask
from sp_gym.envs.vector import SlowFastVectorEnv
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import (
    STAT_EVALS,
    STAT_FALLBACK,
    STAT_INFEASIBLE,
    STAT_MAX_CORRECTION,
)
from sp_gym.safety.filters import METHODS, check_filter_args, filter_feedback
from sp_gym.systems.base import check_finite_positive
from sp_gym.wrappers.safety_filter import resolve_bounds, worst_status
from sp_gym.wrappers.safety_monitor import MONITOR_INFO_KEYS


def _base(env: VectorEnv, owner: str) -> SlowFastVectorEnv:
    base = env.unwrapped
    if not isinstance(base, SlowFastVectorEnv):
        raise TypeError(f"{owner} needs an sp_gym native vector env (gym.make_vec(..., "
                        f"vectorization_mode='vector_entry_point')), got {type(base).__name__}")
    return base


class VectorCBFSafetyFilter(VectorWrapper):
    """The stage-rate reduced-order CBF filter for every env of a native vector env.

    Same filter, input bounds (default: the action space; ``u_max=None`` unbounded) and
    ``info`` keys as :class:`sp_gym.wrappers.CBFSafetyFilter` with ``rate="stage"`` (arrays
    over envs; ``filter/status`` as the integer ``FilterStatus``).
    """

    def __init__(self, env: VectorEnv, method: str = "qp", alpha: float | None = None,
                 eta: float | None = None, sigma: float = 0.1, u_max: Any = "action_space",
                 u_min: Any = None) -> None:
        super().__init__(env)
        base = _base(env, "VectorCBFSafetyFilter")
        if not base.prototype.supports_cbf_filter:
            raise TypeError("VectorCBFSafetyFilter: this env's fast system is itself the filter")
        if method not in METHODS:
            raise InvalidParameterError(
                f"unknown filter method {method!r}; choose one of {METHODS}")
        _, self.alpha, self.eta, self.sigma = check_filter_args(base.system, method, alpha, eta,
                                                                sigma)
        self.method = method
        self.u_min, self.u_max = resolve_bounds(base.prototype, u_min, u_max)
        self._feedback = filter_feedback(base.system, method, self.alpha, self.eta, self.sigma,
                                         u_min=self.u_min, u_max=self.u_max)
        base.set_feedback(self._feedback)
        self._base = base

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rew, term, trunc, info = self.env.step(actions)
        base = self._base
        st = base.feedback_stats  # feedback statistics of this step
        status = worst_status(st)
        n = base.num_envs
        add = {
            "filter/nominal": np.asarray(actions, dtype=np.float64).reshape(n, -1),
            "filter/applied": info["u"].copy(),
            "filter/intervened": status > 0,
            "filter/status": status,
            "filter/correction": st[:, STAT_MAX_CORRECTION].copy(),
            "filter/evals": st[:, STAT_EVALS].astype(np.int64),
            "filter/fallbacks": (st[:, STAT_INFEASIBLE] + st[:, STAT_FALLBACK]).astype(np.int64),
        }
        every = full_mask(n)
        for k, v in add.items():
            if k in info:
                raise KeyError(f"VectorCBFSafetyFilter: info already has key {k!r}")
            info[k] = v
            info["_" + k] = every
        return obs, rew, term, trunc, info


class VectorSafetyMonitor(VectorWrapper):
    """Per-env episode safety statistics (keys of :data:`MONITOR_INFO_KEYS`, with ``_`` masks).

    The same numbers as :class:`sp_gym.wrappers.SafetyMonitor` on each env (the minimum margin
    includes the initial state's, interventions are counted from ``filter/intervened``, so the
    monitor must wrap :class:`VectorCBFSafetyFilter` to count them).
    """

    def __init__(self, env: VectorEnv) -> None:
        super().__init__(env)
        base = _base(env, "VectorSafetyMonitor")
        self._same_step = base.metadata.get("autoreset_mode") is AutoresetMode.SAME_STEP
        self._dt = base.dt
        self._names = np.array(base.constraint_names + ("",), dtype=object)
        self._reset_stats(np.ones(base.num_envs, dtype=bool))

    def _reset_stats(self, mask: np.ndarray) -> None:
        n = self.env.unwrapped.num_envs
        if not hasattr(self, "_viol"):
            self._viol = np.zeros(n, dtype=np.int64)
            self._interv = np.zeros(n, dtype=np.int64)
            self._steps = np.zeros(n, dtype=np.int64)
            self._min_margin = np.full(n, np.inf)
            self._min_idx = np.full(n, -1, dtype=np.int64)
            self._min_h = np.full(n, np.inf)
            self._min_v = np.full(n, np.inf)
            self._resetting = np.zeros(n, dtype=bool)
        self._viol[mask] = 0
        self._interv[mask] = 0
        self._steps[mask] = 0
        self._min_margin[mask] = np.inf
        self._min_idx[mask] = -1
        self._min_h[mask] = np.inf
        self._min_v[mask] = np.inf

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        n = self.env.unwrapped.num_envs
        every = np.ones(n, dtype=bool)
        self._reset_stats(every)
        self._start_margin(every, info["min_margin"], info["min_margin_constraint"])
        self._resetting[:] = False
        return obs, info

    def _start_margin(self, mask: np.ndarray, margin: np.ndarray, which: np.ndarray) -> None:
        """The initial state's margin starts the running minimum (as the single monitor)."""
        sel = mask & (margin < self._min_margin)
        self._min_margin[sel] = margin[sel]
        self._min_idx[sel] = which[sel]

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rew, term, trunc, info = self.env.step(actions)
        resetting = self._resetting  # these envs were reset in this call (NEXT_STEP)
        margin = info["min_margin"]
        if np.count_nonzero(resetting):
            self._reset_stats(resetting)  # info holds the reset states' margins for these
            self._start_margin(resetting, margin, info["min_margin_constraint"])
            live = ~resetting
            self._steps += live
            self._viol += live & (info["cost"] > 0)
            if "filter/intervened" in info:
                self._interv += live & info["filter/intervened"]
            better = live & (margin < self._min_margin)
            h = np.where(live, info["h"], np.inf)
            v = np.where(live, info["V"], np.inf)
        else:  # every env live (always under SAME_STEP): the same numbers, fewer operations
            self._steps += 1
            self._viol += info["cost"] > 0
            if "filter/intervened" in info:
                self._interv += info["filter/intervened"]
            better = margin < self._min_margin
            h, v = info["h"], info["V"]
        if np.count_nonzero(better):
            self._min_margin[better] = margin[better]
            self._min_idx[better] = info["min_margin_constraint"][better]
        self._min_h = np.fmin(self._min_h, h)  # fmin skips NaN (non-finite steps), as the
        self._min_v = np.fmin(self._min_v, v)  # single monitor's comparisons do
        done = term | trunc
        if np.count_nonzero(done):
            stats = {
                "safety/violation": self._viol > 0,
                "safety/violating_steps": self._viol.copy(),
                "safety/time_unsafe": self._viol * self._dt,
                "safety/min_margin": self._min_margin.copy(),
                "safety/min_margin_constraint": self._names[self._min_idx],
                "safety/min_h": self._min_h.copy(),
                "safety/min_V": self._min_v.copy(),
                "safety/episode_steps": self._steps.copy(),
                "safety/interventions": self._interv.copy(),
            }
            for k in MONITOR_INFO_KEYS:
                if k in info:
                    raise KeyError(f"VectorSafetyMonitor: info already has key {k!r}")
                info[k] = stats[k]
                info[f"_{k}"] = done.copy()
            if self._same_step:  # these envs were reset in this very step
                self._reset_stats(done)
                self._start_margin(done, info["reset_min_margin"],
                                   info["reset_min_margin_constraint"])
                done = np.zeros_like(done)
        self._resetting = done.copy()
        return obs, rew, term, trunc, info


class VectorSafetyPenalty(VectorWrapper):
    """:class:`sp_gym.wrappers.SafetyPenalty` for every env of a native vector env.

    Subtracts ``intervention`` on every step whose ``info["filter/intervened"]`` is set (so with
    ``intervention > 0`` it must wrap :class:`VectorCBFSafetyFilter`) and ``violation`` on every
    step with ``info["cost"] > 0``; ``info["penalty"]`` reports what was subtracted. The same
    float64 arithmetic as the single wrapper, so the rewards are bit-identical.

    Args:
        env: a (wrapped) native vector env.
        intervention: penalty per intervening step (``>= 0``, reward units).
        violation: penalty per violating step (``>= 0``, reward units).
    """

    def __init__(self, env: VectorEnv, intervention: float = 0.0, violation: float = 0.0) -> None:
        super().__init__(env)
        _base(env, "VectorSafetyPenalty")
        self.intervention = check_finite_positive("intervention", intervention, allow_zero=True)
        self.violation = check_finite_positive("violation", violation, allow_zero=True)
        if self.intervention > 0.0 and not _has_vector_filter(env):
            raise TypeError("VectorSafetyPenalty(intervention > 0) needs an env wrapped by "
                            "VectorCBFSafetyFilter (it reads info['filter/intervened']); wrap "
                            f"the filter first or pass intervention=0, got {env}")

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rew, term, trunc, info = self.env.step(actions)
        n = self.env.unwrapped.num_envs
        # (0 + a) + b with a, b each the penalty or 0.0, as the single wrapper adds them;
        # flag * penalty is exactly the penalty or 0.0 (finite penalties)
        penalty = np.zeros(n)
        if "filter/intervened" in info:
            penalty += info["filter/intervened"] * self.intervention
        penalty += (info["cost"] > 0.0) * self.violation
        if "penalty" in info:
            raise KeyError("VectorSafetyPenalty: info already has key 'penalty'")
        info["penalty"] = penalty
        info["_penalty"] = full_mask(n)
        return obs, np.asarray(rew, dtype=np.float64) - penalty, term, trunc, info


def _has_vector_filter(env: VectorEnv) -> bool:
    e: Any = env
    while isinstance(e, VectorWrapper):
        if isinstance(e, VectorCBFSafetyFilter):
            return True
        e = e.env
    return False
