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
    Feedback,
)
from sp_gym.safety.filters import (
    METHODS,
    CBFFilter,
    FilterResult,
    FilterStatus,
    OSQPFilter,
    check_barrier,
    check_filter_args,
    filter_feedback,
    python_filter_feedback,
)

RATES = ("stage", "step")


# the statistics counting INTERVENED, INFEASIBLE, FALLBACK are consecutive columns, in the
# order of their status codes (worst_status takes the largest code with a count > 0)
assert (STAT_INFEASIBLE, STAT_FALLBACK) == (STAT_INTERVENED + 1, STAT_INTERVENED + 2)
assert (FilterStatus.SOLVED, FilterStatus.INTERVENED, FilterStatus.INFEASIBLE,
        FilterStatus.FALLBACK) == (0, 1, 2, 3)
_STATUS_CODES = np.array([FilterStatus.INTERVENED, FilterStatus.INFEASIBLE,
                          FilterStatus.FALLBACK], dtype=np.int64)


def worst_status(stats: np.ndarray) -> np.ndarray:
    """Worst :class:`FilterStatus` over a step from feedback statistics ``(..., N_STATS)``.

    ``fallback`` > ``infeasible`` > ``intervened`` > ``solved``; works on one env's statistics
    (returns a 0-d array) and on a batch ``(num_envs, N_STATS)`` (int64 codes).
    """
    counted = stats[..., STAT_INTERVENED:STAT_FALLBACK + 1] > 0
    return np.asarray(np.maximum.reduce(counted * _STATUS_CODES, axis=-1))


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

    The filter acts on the base env's input, in env units (e.g. volts), whatever wrappers sit
    between (e.g. ``RescaleAction``): the action reaches the base env through them and is
    filtered there. It is installed only for the duration of this wrapper's own ``step``:
    stepping the inner env directly applies no filter.

    **Input bounds.** Every method respects the input bounds ``u_min <= u <= u_max`` (a real
    motor driver saturates), by default the base env's action space (``u_max="action_space"``):
    the applied input is the exact projection onto :math:`\\{a + b^\\top u \\ge 0\\} \\cap`
    box (of the nominal for ``qp``, of the smooth filter's output for the smooth methods;
    :func:`sp_gym.safety.filters.apply_filter_bounded`). Where no input in the box meets the
    condition, the least-violating input in the box is applied, with status ``"infeasible"``
    (counted in ``filter/fallbacks``). ``u_max=None`` filters without bounds (the paper's
    experiments).

    ``info`` gains (never overwriting the env's keys): ``filter/nominal`` (the action),
    ``filter/applied`` (the input the base env applied, in its units: at the end of the step
    for ``"stage"``, the held input for ``"step"``), ``filter/intervened`` (any stage corrected
    the input), ``filter/status`` (worst :class:`FilterStatus` name over the step:
    ``"fallback"`` > ``"infeasible"`` > ``"intervened"`` > ``"solved"``), ``filter/correction``
    (largest :math:`\\|u - u_{des}\\|`), ``filter/evals`` and ``filter/fallbacks`` (infeasible +
    fallback evaluations in this step). Totals are kept in ``n_interventions``, ``n_fallbacks``.

    Args:
        env: an sp_gym slow-fast env (``Toy-v0``, ``ArmMotor-v0``), possibly wrapped.
        method: ``"qp"``, ``"half_sontag"``, ``"softplus"`` (closed form, compiled) or
            ``"osqp"`` (several constraints; Python, slower).
        alpha: class-K gain (default: the system's: arm 10, toy 1).
        eta: robustness margin :math:`\\eta` (default 0.1).
        sigma: smoothing of the smooth filters.
        rate: ``"stage"`` or ``"step"``.
        barrier: custom barrier: a compiled kernel ``barrier(x, p, grad) -> h`` (stays compiled)
            or a Python callable ``x -> (h, grad)`` (uncompiled stage feedback).
        u_max: upper input bound: ``"action_space"`` (default: the base env's action space,
            both bounds), ``None`` (unbounded), or a number / one number per input.
        u_min: lower input bound with a numeric ``u_max`` (default ``-u_max``).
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
        u_max: Any = "action_space",
        components: bool = True,
        u_min: Any = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, method=method, alpha=alpha, eta=eta, sigma=sigma, rate=rate, barrier=barrier,
            u_max=u_max, components=components, u_min=u_min)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, SlowFastEnv):
            raise TypeError(
                f"CBFSafetyFilter needs an sp_gym slow-fast env, got {type(base).__name__}")
        compile_subject(f"{type(base).__name__.removesuffix('Env')} + CBF filter ({method})")
        if not base.supports_cbf_filter:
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
        self.u_min, self.u_max = resolve_bounds(base, u_min, u_max)
        compiled_barrier = barrier is not None and is_compiled(barrier)
        if barrier is not None and not compiled_barrier:
            check_barrier(barrier, system, base.x)
        if barrier is not None and compiled_barrier:
            grad = np.zeros(system.n_x)
            barrier(base.x, system.p_kernel, grad)  # raises on a wrong signature
        self._filter: CBFFilter | OSQPFilter
        if method == "osqp":
            if barrier is not None:
                raise InvalidParameterError('a custom barrier is not supported with method="osqp"')
            self._filter = OSQPFilter(system, self.alpha, self.eta, u_max=self.u_max,
                                      components=components, u_min=self.u_min)
        else:
            py_barrier = None
            if barrier is not None and not compiled_barrier:
                py_barrier = barrier
            self._filter = CBFFilter(system, method, self.alpha, self.eta, self.sigma, py_barrier,
                                     u_min=self.u_min, u_max=self.u_max)
        if rate == "stage":
            if method == "osqp" or (barrier is not None and not compiled_barrier):
                self._feedback = python_filter_feedback(self._filter)
            else:
                self._feedback = filter_feedback(
                    system, method, self.alpha, self.eta, self.sigma,
                    barrier=barrier if compiled_barrier else None, u_min=self.u_min,
                    u_max=self.u_max)
        else:
            self._feedback = HOLD
        self._held: FilterResult | None = None
        self.n_steps = 0
        self.n_interventions = 0
        self.n_fallbacks = 0

    @property
    def feedback(self) -> Feedback:
        """The stage feedback law this wrapper installs in the base env during its ``step``
        (:data:`~sp_gym.integrate.HOLD` for ``rate="step"``, whose filter acts once per step)."""
        return self._feedback

    def _filter_held(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The ``rate="step"`` action filter installed in the base env during :meth:`step`."""
        self._held = self._filter(x, a)
        return self._held.u

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        self._filter.reset()  # OSQP's warm start must not carry into the next episode
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray
             ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        base: SlowFastEnv = self.env.unwrapped  # type: ignore[assignment]
        prev_feedback, prev_filter = base.feedback, base.action_filter
        steps_before = base.n_steps_taken
        base.set_feedback(self._feedback)
        if self.rate == "step":
            base.set_action_filter(self._filter_held)
            self._held = None
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
            st = base.feedback_stats.tolist()
        finally:
            base.set_action_filter(prev_filter)
            base.set_feedback(prev_feedback)
        if base.n_steps_taken == steps_before:
            # an inner wrapper answered without stepping the base env (e.g. gymnasium's
            # Autoreset resetting it): nothing was filtered, so no filter keys
            return obs, reward, terminated, truncated, info
        if self.rate == "step":
            res = self._held
            assert res is not None, "the base env stepped without calling its action filter"
            status = res.status
            correction = res.correction
            evals, fallbacks = 1, int(res.status >= FilterStatus.INFEASIBLE)
        else:
            evals = int(st[STAT_EVALS])
            fallbacks = int(st[STAT_INFEASIBLE] + st[STAT_FALLBACK])
            status = step_status(st)
            correction = float(st[STAT_MAX_CORRECTION])
        intervened = status != FilterStatus.SOLVED
        for key in FILTER_INFO_KEYS:
            if key in info:
                raise KeyError(f"CBFSafetyFilter: info already has key {key!r}; "
                               "is the env filtered twice?")
        info["filter/nominal"] = np.array(base.last_action, dtype=np.float64)
        info["filter/applied"] = np.array(info["u"], dtype=np.float64)
        info["filter/intervened"] = bool(intervened)
        info["filter/status"] = _STATUS_NAMES[status]
        info["filter/correction"] = correction
        info["filter/evals"] = evals
        info["filter/fallbacks"] = fallbacks
        self.n_steps += 1
        self.n_interventions += int(intervened)
        self.n_fallbacks += fallbacks
        return obs, reward, terminated, truncated, info


def resolve_bounds(base: SlowFastEnv, u_min: Any, u_max: Any) -> tuple[Any, Any]:
    """``(u_min, u_max)`` for a filter wrapper: ``u_max="action_space"`` gives the bounds of
    ``base``'s action space, anything else passes through (validated by the filter)."""
    if isinstance(u_max, str):
        if u_max != "action_space":
            raise InvalidParameterError(
                f'u_max must be "action_space", None or numbers, got {u_max!r}')
        if u_min is not None:
            raise InvalidParameterError(
                f'u_min={u_min!r} needs a numeric u_max (u_max="action_space" sets both bounds)')
        space = base.action_space
        return (np.asarray(space.low, dtype=np.float64).copy(),  # type: ignore[attr-defined]
                np.asarray(space.high, dtype=np.float64).copy())  # type: ignore[attr-defined]
    return u_min, u_max
