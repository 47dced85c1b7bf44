"""The reduced-order CBF safety-filter wrapper."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sp_gym._jit import compile_subject, is_compiled
from sp_gym.envs.base import SlowFastEnv
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import (
    HOLD,
    STAT_EVALS,
    STAT_FALLBACK,
    STAT_INFEASIBLE,
    STAT_INTERVENED,
    STAT_MAX_CORRECTION,
)
from sp_gym.safety.filters import (
    METHODS,
    CBFFilter,
    FilterStatus,
    OSQPFilter,
    check_barrier,
    check_filter_args,
    filter_feedback,
    python_filter_feedback,
)

RATES = ("stage", "step")


def worst_status(stats: np.ndarray) -> np.ndarray:
    """Worst :class:`FilterStatus` over a step from feedback statistics ``(..., N_STATS)``.

    ``fallback`` > ``infeasible`` > ``intervened`` > ``solved``; works on one env's statistics
    (returns a 0-d array) and on a batch ``(num_envs, N_STATS)``.
    """
    return np.where(stats[..., STAT_FALLBACK] > 0, int(FilterStatus.FALLBACK),
                    np.where(stats[..., STAT_INFEASIBLE] > 0, int(FilterStatus.INFEASIBLE),
                             np.where(stats[..., STAT_INTERVENED] > 0,
                                      int(FilterStatus.INTERVENED), int(FilterStatus.SOLVED))))


def step_status(stats: list[float]) -> FilterStatus:
    """:func:`worst_status` of one env's statistics given as a list (the per-step hot path).

    ``np.where`` on 0-d arrays costs about 9 us a step here; plain comparisons cost 0.2 us.
    """
    if stats[STAT_FALLBACK] > 0:
        return FilterStatus.FALLBACK
    if stats[STAT_INFEASIBLE] > 0:
        return FilterStatus.INFEASIBLE
    if stats[STAT_INTERVENED] > 0:
        return FilterStatus.INTERVENED
    return FilterStatus.SOLVED


_STATUS_NAMES = {status: status.name.lower() for status in FilterStatus}

#: ``info`` keys added by :class:`CBFSafetyFilter`.
FILTER_INFO_KEYS = (
    "filter/nominal", "filter/applied", "filter/intervened", "filter/status", "filter/correction",
    "filter/evals", "filter/fallbacks",
)


class CBFSafetyFilter(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                      gym.utils.RecordConstructorArgs):
    """Project any policy's action through a CBF filter designed on the *reduced-order* model.

    The action the agent sends is the nominal input :math:`u_{des}`; the env applies
    :math:`u = \\text{filter}(x, u_{des})` for the condition
    :math:`\\nabla h^\\top(f_0 + G u) + \\alpha h - \\eta \\ge 0` of the reduced model
    :math:`\\dot x = f_0(x) + G(x)u` (``eps -> 0``), while the env integrates the *full* slow-fast
    system. With ``rate="stage"`` (default) the filter is installed as the env's inner feedback
    and re-evaluated at every integrator stage on the current slow state, the continuous-time
    closed loop of Theorem 1; ``rate="step"`` filters once per step and holds the result
    (sample-and-hold, for comparison).

    ``info`` gains (never overwriting the env's keys): ``filter/nominal`` (the action),
    ``filter/applied`` (the input applied at the end of the step for ``"stage"``, the held input
    for ``"step"``), ``filter/intervened`` (any stage corrected the input),
    ``filter/status`` (worst :class:`FilterStatus` name over the step: ``"fallback"`` >
    ``"infeasible"`` > ``"intervened"`` > ``"solved"``), ``filter/correction`` (largest
    :math:`\\|u - u_{des}\\|`), ``filter/evals`` and ``filter/fallbacks`` (infeasible + fallback
    evaluations in this step). Totals are kept in ``n_interventions``, ``n_fallbacks``.

    Args:
        env: an sp_gym slow-fast env (``Toy-v0``, ``ArmMotor-v0``), possibly wrapped.
        method: ``"qp"``, ``"half_sontag"``, ``"softplus"`` (closed form, compiled) or
            ``"osqp"`` (several constraints and/or input bounds; Python, slower).
        alpha: class-K gain (default: the system's: arm 10, toy 1).
        eta: robustness margin :math:`\\eta` (default 0.1).
        sigma: smoothing of the smooth filters.
        rate: ``"stage"`` or ``"step"``.
        barrier: custom barrier: a compiled kernel ``barrier(x, p, grad) -> h`` (stays compiled)
            or a Python callable ``x -> (h, grad)`` (uncompiled stage feedback).
        u_max: input bound for ``method="osqp"``.
        components: for ``"osqp"``, one condition per barrier component (default) or only the
            aggregated barrier.

    Example:
        >>> import gymnasium as gym, sp_gym
        >>> from sp_gym.wrappers import CBFSafetyFilter
        >>> env = CBFSafetyFilter(gym.make("sp_gym/Toy-v0", eps=0.01), method="qp")
        >>> obs, info = env.reset(seed=0)
        >>> obs, r, term, trunc, info = env.step(env.action_space.high)
        >>> info["filter/intervened"]
        True
    """

    def __init__(
        self,
        env: gym.Env[np.ndarray, np.ndarray],
        method: str = "qp",
        alpha: float | None = None,
        eta: float | None = None,
        sigma: float = 0.1,
        rate: str = "stage",
        barrier: Callable[..., Any] | None = None,
        u_max: Any = None,
        components: bool = True,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, method=method, alpha=alpha, eta=eta, sigma=sigma, rate=rate, barrier=barrier,
            u_max=u_max, components=components)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, SlowFastEnv):
            raise TypeError(
                f"CBFSafetyFilter needs an sp_gym slow-fast env, got {type(base).__name__}")
        compile_subject(f"{type(base).__name__.removesuffix('Env')} + CBF filter ({method})")
        if not getattr(base, "supports_cbf_filter", True):
            raise TypeError(
                f"CBFSafetyFilter: {type(base).__name__}'s action is not the physical input "
                "(its fast system is itself the filter); use its optimizer='exact' mode for the "
                "CBF-QP baseline")
        if rate not in RATES:
            raise InvalidParameterError(f"rate must be one of {RATES}, got {rate!r}")
        if method not in (*METHODS, "osqp"):
            raise InvalidParameterError(
                f"unknown filter method {method!r}; choose one of {(*METHODS, 'osqp')}")
        system = base.system
        _, self.alpha, self.eta, self.sigma = check_filter_args(
            system, "qp" if method == "osqp" else method, alpha, eta, sigma)
        self.method = method
        self.rate = rate
        if u_max is not None and method != "osqp":
            raise InvalidParameterError('u_max (input bounds) needs method="osqp"')
        compiled_barrier = barrier is not None and is_compiled(barrier)
        if barrier is not None and not compiled_barrier:
            check_barrier(barrier, system, base.x)
        if compiled_barrier:
            grad = np.zeros(system.n_x)
            barrier(base.x, system.p, grad)  # raises on a wrong signature
        self._filter: CBFFilter | OSQPFilter
        if method == "osqp":
            if barrier is not None:
                raise InvalidParameterError('a custom barrier is not supported with method="osqp"')
            self._filter = OSQPFilter(system, self.alpha, self.eta, u_max=u_max,
                                      components=components)
        else:
            py_barrier = None
            if barrier is not None and not compiled_barrier:
                py_barrier = barrier
            self._filter = CBFFilter(system, method, self.alpha, self.eta, self.sigma, py_barrier)
        if rate == "stage":
            if method == "osqp" or (barrier is not None and not compiled_barrier):
                self._feedback = python_filter_feedback(self._filter)
            else:
                self._feedback = filter_feedback(
                    system, method, self.alpha, self.eta, self.sigma,
                    barrier=barrier if compiled_barrier else None)
        else:
            self._feedback = HOLD
        base.set_feedback(self._feedback)
        self.n_steps = 0
        self.n_interventions = 0
        self.n_fallbacks = 0

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        base: SlowFastEnv = self.env.unwrapped  # type: ignore[assignment]
        a = base._check_action(action)
        if base.feedback is not self._feedback:  # e.g. after unpickling: reinstall
            base.set_feedback(self._feedback)
        if self.rate == "step":
            res = self._filter(base._integrator.x, a)
            obs, reward, terminated, truncated, info = self.env.step(res.u)
            status = res.status
            applied = res.u
            correction = res.correction
            evals, fallbacks = 1, int(res.status >= FilterStatus.INFEASIBLE)
            intervened = res.status != FilterStatus.SOLVED
        else:
            obs, reward, terminated, truncated, info = self.env.step(a)
            st = base._integrator.stats.tolist()
            evals = int(st[STAT_EVALS])
            fallbacks = int(st[STAT_INFEASIBLE] + st[STAT_FALLBACK])
            status = step_status(st)
            intervened = status != FilterStatus.SOLVED
            applied = info["u"]
            correction = float(st[STAT_MAX_CORRECTION])
        for key in FILTER_INFO_KEYS:
            if key in info:
                raise KeyError(f"CBFSafetyFilter: info already has key {key!r}; "
                               "is the env filtered twice?")
        info["filter/nominal"] = a
        info["filter/applied"] = np.array(applied, dtype=np.float64)
        info["filter/intervened"] = bool(intervened)
        info["filter/status"] = _STATUS_NAMES[status]
        info["filter/correction"] = correction
        info["filter/evals"] = evals
        info["filter/fallbacks"] = fallbacks
        self.n_steps += 1
        self.n_interventions += int(intervened)
        self.n_fallbacks += fallbacks
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        base = self.env.unwrapped
        if isinstance(base, SlowFastEnv):
            base.set_feedback(None)
        super().close()
