r"""CBF safety filters for control-affine reduced models (pure math; no gymnasium).

For the reduced model :math:`\dot x = f_0(x) + G(x)u` and a barrier :math:`h`, the robust CBF
condition of Assumption 3,

.. math:: \nabla h(x)^\top (f_0(x) + G(x)u) + \alpha(h(x)) - \eta \ge 0,
          \qquad \alpha(h) = \alpha\,h,

is affine in the input: :math:`a(x) + b(x)^\top u \ge 0` with
:math:`a = \nabla h^\top f_0 + \alpha h - \eta` and :math:`b = G^\top\nabla h`. Every filter here
returns :math:`u = u_{des} + \lambda\,b` with :math:`\psi = a + b^\top u_{des}`:

========================= ================================================================
``"qp"``                  exact min-norm projection (the CBF-QP
                          :math:`\min_u \|u - u_{des}\|^2` s.t. :math:`a + b^\top u \ge 0`):
                          :math:`\lambda = \max(0, -\psi)/\|b\|^2`
``"half_sontag"``         smooth (Cohen et al. 2023):
                          :math:`\lambda = (-\psi + \sqrt{\psi^2 + \sigma\|b\|^4})/(2\|b\|^2)`
``"softplus"``            smooth: :math:`\lambda = \sigma\ln(1 + e^{-\psi/(\sigma\|b\|^2)})`
========================= ================================================================

Both smooth filters satisfy the condition strictly, are :math:`C^\infty` in :math:`u_{des}` and
tend to ``"qp"`` as :math:`\sigma \to 0`. :class:`OSQPFilter` solves the QP with several
constraints (e.g. the HOCBFs without aggregation) and/or input bounds.

**Status and fallback.** Every call reports a :class:`FilterStatus`. Where no input can satisfy
the condition (``b = 0`` and ``a < 0``; or an infeasible QP) the filter returns the
*least-violating* input (for one constraint with ``b = 0`` every input violates equally, so the
nominal is kept; for the OSQP filter, the input minimising the total violation within the bounds)
with status ``INFEASIBLE``. Where the barrier or model is not finite, or a solver fails, the
nominal input is returned with status ``FALLBACK``. Nothing is raised mid-episode; the wrappers
count both.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from sp_gym._jit import njit, njit_inline
from sp_gym._layout import (
    STAT_EVALS,
    STAT_MAX_CORRECTION,
    STAT_OF_STATUS,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_INTERVENED,
    STATUS_SOLVED,
    filter_scratch_size,
)
from sp_gym.errors import InvalidParameterError, SolverError
from sp_gym.integrate import Feedback
from sp_gym.systems.base import SlowFastSystem, check_finite_positive

METHODS: tuple[str, ...] = ("qp", "half_sontag", "softplus")
_METHOD_CODE = {name: i for i, name in enumerate(METHODS)}


class FilterStatus(IntEnum):
    """Outcome of one filter evaluation (codes ``STATUS_*`` of :mod:`sp_gym._layout`; the
    statistic each counts is ``STAT_OF_STATUS[status]``)."""

    SOLVED = STATUS_SOLVED  #: the nominal satisfied the condition and was kept (up to smoothing)
    INTERVENED = STATUS_INTERVENED  #: the input was corrected
    INFEASIBLE = STATUS_INFEASIBLE  #: no input satisfies the condition; least-violating input
    FALLBACK = STATUS_FALLBACK  #: non-finite model/barrier or solver failure; nominal returned


@dataclass(frozen=True)
class FilterResult:
    """Applied input and diagnostics of one filter evaluation.

    Attributes:
        u: the applied input.
        status: a :class:`FilterStatus`.
        correction: :math:`\\|u - u_{des}\\|`.
        residual: :math:`\\min_j (a_j + b_j^\\top u)` of the enforced condition(s) (``>= 0``
            up to solver tolerance when feasible).
    """

    u: np.ndarray
    status: FilterStatus
    correction: float
    residual: float

    @property
    def found(self) -> bool:
        """Whether the returned input satisfies the condition (status SOLVED or INTERVENED)."""
        return self.status <= FilterStatus.INTERVENED

    @property
    def intervened(self) -> bool:
        return self.status != FilterStatus.SOLVED


@njit_inline
def filter_multiplier(psi, bb, method, sigma):
    """The multiplier :math:`\\lambda` of ``u = u_des + lambda b`` (see the module table).

    Args:
        psi: :math:`a + b^\\top u_{des}`.
        bb: :math:`\\|b\\|^2 > 0`.
        method: 0 ``qp``, 1 ``half_sontag``, 2 ``softplus``.
        sigma: smoothing :math:`\\sigma > 0` (unused by ``qp``).
    """
    if method == 0:
        return max(0.0, -psi) / bb
    if method == 1:
        r = math.sqrt(psi * psi + sigma * bb * bb)
        if psi > 0.0:  # rationalised: no cancellation for large positive psi
            return sigma * bb / (2.0 * (psi + r))
        return (r - psi) / (2.0 * bb)
    t = -psi / (sigma * bb)
    sp = max(t, 0.0) + math.log1p(math.exp(-abs(t)))
    return sigma * sp


@njit_inline
def apply_filter(a, b, u_des, method, sigma, u_out):
    """Filter one affine condition ``a + b.u >= 0``; returns ``(status, correction)``.

    Writes the applied input into ``u_out``. Status codes as :class:`FilterStatus`.
    """
    n = u_des.shape[0]
    bb = 0.0
    psi = a
    for i in range(n):
        bb += b[i] * b[i]
        psi += b[i] * u_des[i]
    if not (math.isfinite(psi) and math.isfinite(bb)):
        for i in range(n):
            u_out[i] = u_des[i]
        return STATUS_FALLBACK, 0.0
    if bb <= 1e-300:
        for i in range(n):
            u_out[i] = u_des[i]
        return (STATUS_SOLVED if psi >= 0.0 else STATUS_INFEASIBLE), 0.0
    lam = filter_multiplier(psi, bb, method, sigma)
    if not math.isfinite(lam):  # |b| so small that the multiplier overflows: the nominal
        for i in range(n):
            u_out[i] = u_des[i]
        return STATUS_FALLBACK, 0.0
    for i in range(n):
        u_out[i] = u_des[i] + lam * b[i]
    corr = abs(lam) * math.sqrt(bb)
    if method == 0:
        return (STATUS_INTERVENED if lam > 0.0 else STATUS_SOLVED), corr
    return (STATUS_INTERVENED if corr > 1e-9 * (1.0 + math.sqrt(bb)) else STATUS_SOLVED), corr


@njit_inline
def _clip(v, lo, hi):
    """``min(max(v, lo), hi)``."""
    return min(max(v, lo), hi)


@njit_inline
def _distance(u, v):
    """:math:`\\|u - v\\|`."""
    d = 0.0
    for i in range(u.shape[0]):
        d += (u[i] - v[i]) ** 2
    return math.sqrt(d)


@njit_inline
def _box_condition(a, b, t, lam, lo, hi):
    """:math:`a + b^\\top \\mathrm{clip}(t + \\lambda b, lo, hi)`, non-decreasing in ``lam``."""
    g = a
    for i in range(t.shape[0]):
        g += b[i] * _clip(t[i] + lam * b[i], lo[i], hi[i])
    return g


@njit_inline
def project_halfspace_box(a, b, t, lo, hi, u_out):
    """Exact Euclidean projection of ``t`` onto :math:`\\{u : a + b^\\top u \\ge 0,\\
    lo \\le u \\le hi\\}`; returns whether that set is non-empty.

    KKT: the projection is :math:`u(\\lambda) = \\mathrm{clip}(t + \\lambda b, lo, hi)` with the
    smallest :math:`\\lambda \\ge 0` such that :math:`g(\\lambda) = a + b^\\top u(\\lambda) \\ge 0`.
    ``g`` is continuous, non-decreasing and piecewise affine with a kink where a coordinate
    reaches a bound, so the breakpoints are walked in increasing order and the root is
    interpolated on its segment (at most ``2 n_u`` segments; no allocation, no iteration to a
    tolerance). Where the set is empty, ``u_out`` is the box's maximiser of the condition (the
    least-violating input in the box; coordinates with ``b_i = 0`` stay at ``clip(t_i)``).
    ``t`` and ``u_out`` must not alias.
    """
    n = t.shape[0]
    g0 = _box_condition(a, b, t, 0.0, lo, hi)
    if g0 >= 0.0:
        for i in range(n):
            u_out[i] = _clip(t[i], lo[i], hi[i])
        return True
    g_max = a
    for i in range(n):
        u_out[i] = _clip(t[i], lo[i], hi[i])
        if b[i] > 0.0:
            u_out[i] = hi[i]
        elif b[i] < 0.0:
            u_out[i] = lo[i]
        g_max += b[i] * u_out[i]
    if not g_max >= 0.0:
        return False  # u_out: the least-violating input in the box
    lam0 = 0.0
    while True:
        nxt = math.inf
        for i in range(n):
            if b[i] != 0.0:
                k_lo = (lo[i] - t[i]) / b[i]
                k_hi = (hi[i] - t[i]) / b[i]
                if lam0 < k_lo < nxt:
                    nxt = k_lo
                if lam0 < k_hi < nxt:
                    nxt = k_hi
        if nxt == math.inf:
            return True  # only rounding gets here: u_out is the maximiser, g_max >= 0
        g1 = _box_condition(a, b, t, nxt, lo, hi)
        if g1 >= 0.0:
            lam = lam0 + (-g0) * (nxt - lam0) / (g1 - g0)
            for i in range(n):
                u_out[i] = _clip(t[i] + lam * b[i], lo[i], hi[i])
            return True
        lam0, g0 = nxt, g1


@njit_inline
def apply_filter_bounded(a, b, u_des, method, sigma, bounded, lo, hi, t, u_out):
    """:func:`apply_filter`, then (``bounded``) the input bounds ``lo <= u <= hi``.

    Where the unbounded filter's input lies in the box it is kept (bit-identical to
    :func:`apply_filter`; for ``qp`` it is then also the exact box-constrained CBF-QP's
    solution). Otherwise the input is the exact projection (:func:`project_halfspace_box`) onto
    :math:`\\{a + b^\\top u \\ge 0\\} \\cap [lo, hi]` of ``u_des`` for ``qp`` (the exact
    box-constrained CBF-QP) and of the smooth filter's output for the smooth methods (the
    condition then holds with equality, up to rounding, where a bound is active). Where no input
    in the box satisfies the condition, the least-violating input in the box, status
    ``INFEASIBLE``; a ``FALLBACK`` returns the nominal saturated to the box. ``t`` is scratch of
    ``n_u`` entries.
    """
    status, corr = apply_filter(a, b, u_des, method, sigma, u_out)
    if not bounded:
        return status, corr
    n = u_des.shape[0]
    inside = True
    for i in range(n):
        if not lo[i] <= u_out[i] <= hi[i]:
            inside = False
    if inside:
        return status, corr
    if status == STATUS_FALLBACK:  # fallback: the nominal, saturated to the box
        for i in range(n):
            u_out[i] = _clip(u_des[i], lo[i], hi[i])
        return STATUS_FALLBACK, _distance(u_out, u_des)
    for i in range(n):
        t[i] = u_des[i] if method == 0 else u_out[i]
    feasible = project_halfspace_box(a, b, t, lo, hi, u_out)
    corr = _distance(u_out, u_des)
    if not feasible:
        return STATUS_INFEASIBLE, corr
    if method == 0:  # exact: any change is an intervention
        for i in range(n):
            if u_out[i] != u_des[i]:
                return STATUS_INTERVENED, corr
        return STATUS_SOLVED, corr
    # the smooth methods' own threshold (apply_filter), so that a nominal at the bound far
    # from the constraint counts as solved whether or not bounds are set
    bb = 0.0
    for i in range(n):
        bb += b[i] * b[i]
    return (STATUS_INTERVENED if corr > 1e-9 * (1.0 + math.sqrt(bb)) else STATUS_SOLVED), corr


@njit_inline
def action_nominal(x, a, p, nom, out):
    """The default nominal: the action itself, ``u_des = a``."""
    for i in range(out.shape[0]):
        out[i] = a[i]




@njit
def _no_model_barrier(x, p, f0, G, grad):  # pragma: no cover - bound, never called
    """``model_barrier`` of a system without ``reduced_affine_barrier`` (whose filter uses the
    unfused kernel); a NaN barrier would make the filter report a fallback."""
    return math.nan


def _build_filter_kernel(system_type: type[SlowFastSystem], barrier: Callable[..., Any],
                         nominal: Callable[..., Any], fused: bool | None = None
                         ) -> Callable[..., None]:
    """Instantiate the stage-feedback template for one system, barrier and nominal.

    ``fused`` (default: where the barrier is the system's own and the system has a
    ``reduced_affine_barrier`` kernel) evaluates the reduced model and the barrier in one call.
    """
    from sp_gym import _codegen

    k = system_type.kernels
    if fused is None:
        fused = barrier is k.barrier and k.reduced_affine_barrier is not None
    if fused and (barrier is not k.barrier or k.reduced_affine_barrier is None):
        raise ValueError("a fused filter kernel needs the system's own barrier and its "
                         "reduced_affine_barrier kernel")
    bindings = {"reduced_affine": k.reduced_affine, "barrier": barrier, "nominal": nominal,
                "model_barrier": (k.reduced_affine_barrier if k.reduced_affine_barrier is not None
                                  else _no_model_barrier)}
    constants = {"n_x": system_type.n_x, "n_u": system_type.n_u}
    # the template imports the FP_* layout and the STAT_* slots from sp_gym._layout itself
    shared = {"apply_filter_bounded": "sp_gym.safety.filters:apply_filter_bounded"}
    mod = _codegen.instantiate("sp_gym.safety._filter_template", bindings, constants, shared)
    return mod.kernel_fused if fused else mod.kernel


_KERNELS: dict[tuple[Any, ...], Callable[..., None]] = {}


def filter_feedback(system: SlowFastSystem, method: str = "qp", alpha: float | None = None,
                    eta: float | None = None, sigma: float = 0.1,
                    barrier: Callable[..., Any] | None = None,
                    nominal: Callable[..., Any] | None = None,
                    nominal_params: Any = (), u_min: Any = None, u_max: Any = None) -> Feedback:
    """A compiled stage feedback ``u = filter(x, nominal(x, a))`` on the reduced model.

    Args:
        system: the slow-fast system whose *reduced* model the filter is designed on.
        method: ``"qp"``, ``"half_sontag"`` or ``"softplus"``.
        alpha: class-K gain, :math:`\\alpha(h) = \\alpha h` (default: the system's).
        eta: robustness margin :math:`\\eta \\ge 0` (default: the system's, 0.1).
        sigma: smoothing of the smooth filters, ``> 0``.
        barrier: a compiled kernel ``barrier(x, p, grad) -> h`` (default: the system's).
        nominal: a compiled kernel ``nominal(x, a, p, nominal_params, out)`` producing
            :math:`u_{des}` (default: the action, :func:`action_nominal`).
        nominal_params: float parameters passed to ``nominal``.
        u_min, u_max: input bounds (see :func:`check_bounds`; default ``None``: unbounded, as in
            the paper's experiments). Bounded, the input is the exact projection onto the
            condition's half-space within the box (:func:`apply_filter_bounded`).
    """
    method_code, alpha, eta, sigma = check_filter_args(system, method, alpha, eta, sigma)
    bounds = check_bounds(system.n_u, u_min, u_max)
    barrier = barrier if barrier is not None else type(system).kernels.barrier
    nominal = nominal if nominal is not None else action_nominal
    key = (type(system), barrier, nominal)
    if key not in _KERNELS:
        _KERNELS[key] = _build_filter_kernel(type(system), barrier, nominal)
    nom = np.asarray(nominal_params, dtype=np.float64).reshape(-1)
    n_x, n_u = system.n_x, system.n_u
    scratch = filter_scratch_size(n_x, n_u)
    lo, hi = bounds if bounds is not None else (np.zeros(n_u), np.zeros(n_u))
    # the FP_* block of sp_gym._layout, in order (FP_ALPHA ... FP_BOUNDED, then from FP_HEAD)
    fp = np.concatenate([[alpha, eta, sigma, method_code, nom.shape[0], bounds is not None], nom,
                         lo, hi, np.zeros(scratch)])
    own_barrier = barrier is type(system).kernels.barrier
    return Feedback(
        _KERNELS[key], fp, f"cbf-{method}" + ("-bounded" if bounds is not None else ""),
        factory=filter_feedback,
        factory_args=(system, method, alpha, eta, sigma, None if own_barrier else barrier,
                      nominal if nominal is not action_nominal else None, tuple(nom.tolist()),
                      None if bounds is None else tuple(lo.tolist()),
                      None if bounds is None else tuple(hi.tolist())),
    )


def check_bounds(n_u: int, u_min: Any, u_max: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Validate input bounds ``u_min <= u <= u_max``; ``(lo, hi)`` of shape ``(n_u,)`` or ``None``.

    ``u_max`` is a number or ``n_u`` numbers; ``u_min`` defaults to ``-u_max``. Both ``None``:
    unbounded. Both finite, ``lo < hi`` everywhere.
    """
    if u_max is None and u_min is None:
        return None
    if u_max is None:
        raise InvalidParameterError(
            f"u_min={u_min!r} needs u_max too (u_max alone gives symmetric bounds)")
    try:
        if any(np.asarray(v).dtype.kind in "USO" for v in (u_min, u_max) if v is not None):
            raise TypeError  # text: float("60") would pass
        hi = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (n_u,)).copy()
        lo = -hi if u_min is None else np.broadcast_to(
            np.asarray(u_min, dtype=np.float64), (n_u,)).copy()
    except (TypeError, ValueError):
        raise InvalidParameterError(
            f"input bounds must be numbers or {n_u} numbers each, got u_min={u_min!r}, "
            f"u_max={u_max!r}") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise InvalidParameterError(
            f"input bounds must be finite with u_min < u_max for every input, got "
            f"u_min={lo.tolist()}, u_max={hi.tolist()}")
    return lo, hi


def check_filter_args(system: SlowFastSystem, method: str, alpha: float | None,
                      eta: float | None, sigma: float) -> tuple[int, float, float, float]:
    """Validate filter arguments; returns ``(method_code, alpha, eta, sigma)``."""
    if method not in _METHOD_CODE:
        raise InvalidParameterError(
            f"unknown filter method {method!r}; choose one of {METHODS} (or use OSQPFilter for "
            "several constraints / input bounds)"
        )
    alpha = check_finite_positive(
        "alpha", alpha if alpha is not None else getattr(system, "default_alpha", 1.0))
    eta = check_finite_positive(
        "eta", eta if eta is not None else getattr(system, "default_eta", 0.1), allow_zero=True)
    sigma = check_finite_positive("sigma", sigma)
    return _METHOD_CODE[method], alpha, eta, sigma


def cbf_condition(system: SlowFastSystem, x: Any, alpha: float, eta: float,
                  barrier: Callable[[np.ndarray], tuple[float, np.ndarray]] | None = None,
                  ) -> tuple[float, np.ndarray]:
    """``(a(x), b(x))`` of the affine condition ``a + b.u >= 0`` (allocating; for analysis)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    f0, g = system.reduced_affine(x)
    h, grad = barrier(x) if barrier is not None else system.barrier(x)
    grad = np.asarray(grad, dtype=np.float64).reshape(-1)
    return float(grad @ f0 + alpha * h - eta), g.T @ grad


class CBFFilter:
    """Closed-form CBF filter on a system's reduced model (one aggregated barrier).

    Math: :math:`u = u_{des} + \\lambda(\\psi, \\|b\\|^2)\\,b` for the condition
    :math:`a(x) + b(x)^\\top u \\ge 0` (module docstring).

    Args:
        system: the slow-fast system (its reduced model and default barrier are used).
        method: ``"qp"``, ``"half_sontag"`` or ``"softplus"``.
        alpha, eta, sigma: as :func:`filter_feedback`.
        barrier: optional Python callable ``x -> (h, grad h)``; checked at construction.
        u_min, u_max: optional input bounds (:func:`check_bounds`; default unbounded); bounded,
            the input is the exact projection of :func:`apply_filter_bounded`.

    Example:
        >>> from sp_gym.systems import ToySystem
        >>> f = CBFFilter(ToySystem(), "qp", alpha=1.0, eta=0.1)
        >>> r = f([0.9], [2.0])
        >>> bool(r.intervened), round(float(r.u[0]), 4)
        (True, 0.05)
    """

    def __init__(self, system: SlowFastSystem, method: str = "qp", alpha: float | None = None,
                 eta: float | None = None, sigma: float = 0.1,
                 barrier: Callable[[np.ndarray], tuple[float, np.ndarray]] | None = None,
                 u_min: Any = None, u_max: Any = None) -> None:
        self.system = system
        self.method = method
        self._code, self.alpha, self.eta, self.sigma = check_filter_args(
            system, method, alpha, eta, sigma)
        self.bounds = check_bounds(system.n_u, u_min, u_max)
        n_u = system.n_u
        self._lo: np.ndarray
        self._hi: np.ndarray
        self._lo, self._hi = self.bounds if self.bounds is not None else (np.zeros(n_u),) * 2
        self._scratch = np.empty(n_u)
        self.barrier = barrier
        if barrier is not None:
            check_barrier(barrier, system)

    def reset(self) -> None:
        """Nothing to forget (the closed forms keep no state between calls)."""

    def condition(self, x: Any) -> tuple[float, np.ndarray]:
        """``(a(x), b(x))``."""
        return cbf_condition(self.system, x, self.alpha, self.eta, self.barrier)

    def __call__(self, x: Any, u_des: Any) -> FilterResult:
        a, b = self.condition(x)
        ud = np.ascontiguousarray(u_des, dtype=np.float64).reshape(-1)
        if ud.shape != (self.system.n_u,):
            raise InvalidParameterError(
                f"u_des must have shape ({self.system.n_u},), got {np.shape(u_des)}")
        u = np.empty_like(ud)
        status, corr = apply_filter_bounded(a, b, ud, self._code, self.sigma,
                                            self.bounds is not None, self._lo, self._hi,
                                            self._scratch, u)
        return FilterResult(u, FilterStatus(status), float(corr), float(a + b @ u))


def check_barrier(barrier: Callable[[np.ndarray], Any], system: SlowFastSystem,
                  x: np.ndarray | None = None) -> None:
    """Raise a clear error unless ``barrier(x)`` returns ``(float, grad of shape (n_x,))``."""
    x = np.zeros(system.n_x) if x is None else np.asarray(x, float)
    try:
        out = barrier(x)
        h, grad = out
    except (TypeError, ValueError) as err:
        raise InvalidParameterError(
            f"barrier must be a callable x -> (h, grad h); calling it on x={x.tolist()} gave "
            f"{err!r}") from None
    grad = np.asarray(grad)
    if grad.shape != (system.n_x,):
        raise InvalidParameterError(
            f"barrier gradient must have shape ({system.n_x},) (one entry per slow state of "
            f"{type(system).__name__}), got shape {grad.shape}")
    float(h)


def python_filter_feedback(flt: CBFFilter | OSQPFilter,
                           nominal: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                           ) -> Feedback:
    """Stage feedback from a Python-level filter (uncompiled: slower, fully general)."""

    def kernel(x, z, a, p, fp, u_out, stats):
        ud = a if nominal is None else np.asarray(nominal(x, a), float)
        res = flt(x, ud)
        u_out[:] = res.u
        stats[STAT_EVALS] += 1.0
        if res.status != FilterStatus.SOLVED:
            stats[STAT_OF_STATUS[res.status]] += 1.0
        stats[STAT_MAX_CORRECTION] = max(stats[STAT_MAX_CORRECTION], res.correction)

    return Feedback(kernel, np.zeros(0), f"python-{type(flt).__name__}")


# ---------------------------------------------------------------------------------------------
# Several constraints and/or input bounds: OSQP
# ---------------------------------------------------------------------------------------------


class OSQPFilter:
    """CBF-QP with several affine constraints and/or input bounds, solved by OSQP.

    Math (``N`` conditions :math:`a_j + b_j^\\top u \\ge 0`, optional box):

    .. math:: \\min_u \\tfrac12\\|u - u_{des}\\|^2 \\ \\text{s.t.}\\ B u \\ge -a,\\
              -u_{max} \\le u \\le u_{max}.

    The problem is set up once (fixed sparsity) and each call only updates ``q``, ``l`` and the
    values of ``A`` (``update(q=..., l=..., Ax=...)``), warm-started. OSQP's default tolerances
    leave constraint residuals of ~1e-3 on these small problems, so we use ``eps_abs = eps_rel =
    1e-9`` with polishing. If OSQP reports the problem infeasible, a second QP (set up once)
    returns the least-violating input: :math:`\\min \\sum_j s_j + 10^{-6}\\|u - u_{des}\\|^2`
    s.t. :math:`Bu + s \\ge -a`, :math:`s \\ge 0`, box.

    Args:
        system: the slow-fast system.
        alpha, eta: the condition's gain and margin.
        u_max: optional input bound (scalar or per input); ``u_min`` (default ``-u_max``) the
            lower one (:func:`check_bounds`).
        components: ``True`` (default) enforces one condition per barrier component (the
            system's ``barrier_components``, e.g. the arm's 9 HOCBFs without aggregation);
            ``False`` the aggregated barrier only.
    """

    def __init__(self, system: SlowFastSystem, alpha: float | None = None,
                 eta: float | None = None, u_max: Any = None, components: bool = True,
                 u_min: Any = None) -> None:
        import osqp
        import scipy.sparse as sp  # osqp depends on scipy

        self.system = system
        _, self.alpha, self.eta, _ = check_filter_args(system, "qp", alpha, eta, 0.1)
        self.components = bool(components)
        n_u = system.n_u
        self.n_c = system.n_constraints if self.components else 1
        bounds = check_bounds(n_u, u_min, u_max)
        self.u_min: np.ndarray | None
        self.u_max: np.ndarray | None
        self.u_min, self.u_max = (None, None) if bounds is None else bounds
        n_b = 0 if bounds is None else n_u
        self._n_rows = self.n_c + n_b
        a_dense = np.ones((self._n_rows, n_u))
        if n_b:
            a_dense[self.n_c:] = np.eye(n_u)
        self._a_pattern = sp.csc_matrix(a_dense)
        self._l = np.full(self._n_rows, -np.inf)
        self._u = np.full(self._n_rows, np.inf)
        if n_b:
            self._l[self.n_c:] = self.u_min
            self._u[self.n_c:] = self.u_max
        # a fixed adaptive_rho_interval: OSQP's default (0) adapts rho on a timer, so the same
        # problem could take other iterations and give other last digits from run to run
        settings = dict(verbose=False, eps_abs=1e-9, eps_rel=1e-9, polishing=True,
                        warm_starting=True, max_iter=20000, adaptive_rho_interval=50)
        self._setups: list[tuple[tuple[Any, ...], dict[str, Any]]] = [
            ((sp.csc_matrix(np.eye(n_u)), np.zeros(n_u), self._a_pattern, self._l.copy(),
              self._u.copy()), settings)]
        # least-violation problem in (u, s)
        n_s = self.n_c
        p2 = sp.block_diag([2e-6 * np.eye(n_u), 1e-9 * np.eye(n_s)], format="csc")
        a2 = np.zeros((self._n_rows + n_s, n_u + n_s))
        a2[: self.n_c, :n_u] = 1.0
        a2[: self.n_c, n_u:] = np.eye(n_s)
        if n_b:
            a2[self.n_c:self._n_rows, :n_u] = np.eye(n_u)
        a2[self._n_rows:, n_u:] = np.eye(n_s)
        self._a2_pattern = sp.csc_matrix(a2)
        self._mask2 = np.zeros_like(a2, dtype=bool)
        self._mask2[: self.n_c, :n_u] = True
        l2 = np.concatenate([self._l, np.zeros(n_s)])
        u2 = np.concatenate([self._u, np.full(n_s, np.inf)])
        # the least-violation problem is nearly an LP: looser tolerances, more iterations
        settings2 = dict(settings, eps_abs=1e-7, eps_rel=1e-7, max_iter=100000)
        self._setups.append(((p2, np.concatenate([np.zeros(n_u), np.ones(n_s)]),
                              self._a2_pattern, l2.copy(), u2.copy()), settings2))
        self._l2, self._u2 = l2, u2
        self.reset()
        self.n_solves = 0
        self.n_infeasible = 0
        self.n_failed = 0
        self._solved = osqp.SolverStatus.OSQP_SOLVED if hasattr(osqp, "SolverStatus") else 1
        if not hasattr(osqp, "SolverStatus"):  # pragma: no cover - osqp < 1.0
            raise SolverError("OSQPFilter needs osqp >= 1.0")

    def reset(self) -> None:
        """Set both QPs up afresh: forget OSQP's warm start and adapted step size.

        OSQP solves to a tolerance from its warm start, so without this an episode's inputs
        would depend on the episodes before it; the filter wrapper calls it on every ``reset``
        (same seed, same results).
        """
        import osqp

        self._prob, self._prob2 = osqp.OSQP(), osqp.OSQP()
        for prob, (args, settings) in zip((self._prob, self._prob2), self._setups, strict=True):
            prob.setup(*(arg.copy() for arg in args), **settings)  # setup may scale in place

    def _in_box(self, u: np.ndarray) -> np.ndarray:
        """``u`` clipped to the bounds (OSQP meets them only to its tolerance)."""
        return u if self.u_max is None else np.clip(u, self.u_min, self.u_max)

    def conditions(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(a (N,), B (N, n_u))`` of the enforced conditions at ``x``."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        f0, g = self.system.reduced_affine(x)
        if self.components:
            h, grads = self.system.barrier_components(x)
        else:
            hh, gg = self.system.barrier(x)
            h, grads = np.array([hh]), gg[None, :]
        return grads @ f0 + self.alpha * h - self.eta, grads @ g

    def _csc_values(self, pattern: Any, dense: np.ndarray) -> np.ndarray:
        # values of a dense matrix in the (fixed) column-major order of the CSC pattern
        rows = pattern.indices
        cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
        return dense[rows, cols]

    def __call__(self, x: Any, u_des: Any) -> FilterResult:
        ud = np.ascontiguousarray(u_des, dtype=np.float64).reshape(-1)
        n_u = self.system.n_u
        if ud.shape != (n_u,):
            raise InvalidParameterError(f"u_des must have shape ({n_u},), got {np.shape(u_des)}")
        a, bmat = self.conditions(x)
        self.n_solves += 1
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(bmat))):
            self.n_failed += 1
            return FilterResult(ud.copy(), FilterStatus.FALLBACK, 0.0, float("nan"))
        residual0 = float(np.min(a + bmat @ ud))
        in_box = (self.u_min is None or self.u_max is None
                  or bool(np.all((self.u_min <= ud) & (ud <= self.u_max))))
        if residual0 >= 0.0 and in_box:
            return FilterResult(ud.copy(), FilterStatus.SOLVED, 0.0, residual0)
        dense = np.zeros((self._n_rows, n_u))
        dense[: self.n_c] = bmat
        if self.u_max is not None:
            dense[self.n_c:] = np.eye(n_u)
        l = self._l.copy()
        l[: self.n_c] = -a
        self._prob.update(q=-ud, l=l, u=self._u, Ax=self._csc_values(self._a_pattern, dense))
        res = self._prob.solve(raise_error=False)
        if res.info.status_val == self._solved and res.x is not None and np.all(np.isfinite(res.x)):
            u = self._in_box(np.asarray(res.x, dtype=np.float64))
            return FilterResult(u, FilterStatus.INTERVENED, float(np.linalg.norm(u - ud)),
                                float(np.min(a + bmat @ u)))
        # infeasible (or not solved): least-violating input
        if not np.any(bmat):  # no input changes any condition: all violate equally
            u = ud.copy() if self.u_max is None else np.clip(ud, self.u_min, self.u_max)
            self.n_infeasible += 1
            return FilterResult(u, FilterStatus.INFEASIBLE, float(np.linalg.norm(u - ud)),
                                float(np.min(a + bmat @ u)))
        dense2 = np.zeros(self._a2_pattern.shape)
        dense2[: self.n_c, :n_u] = bmat
        dense2[: self.n_c, n_u:] = np.eye(self.n_c)
        if self.u_max is not None:
            dense2[self.n_c:self._n_rows, :n_u] = np.eye(n_u)
        dense2[self._n_rows:, n_u:] = np.eye(self.n_c)
        l2 = self._l2.copy()
        l2[: self.n_c] = -a
        q2 = np.concatenate([-2e-6 * ud, np.ones(self.n_c)])
        self._prob2.update(q=q2, l=l2, u=self._u2, Ax=self._csc_values(self._a2_pattern, dense2))
        res2 = self._prob2.solve(raise_error=False)
        if res2.info.status_val == self._solved and np.all(np.isfinite(res2.x)):
            u = self._in_box(np.asarray(res2.x[:n_u], dtype=np.float64))
            self.n_infeasible += 1
            return FilterResult(u, FilterStatus.INFEASIBLE, float(np.linalg.norm(u - ud)),
                                float(np.min(a + bmat @ u)))
        self.n_failed += 1
        u = ud.copy() if self.u_max is None else np.clip(ud, self.u_min, self.u_max)
        return FilterResult(u, FilterStatus.FALLBACK, float(np.linalg.norm(u - ud)),
                            float(np.min(a + bmat @ u)))
