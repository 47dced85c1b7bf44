r"""Stepping a slow-fast system over one control period (DESIGN 3).

The fast part of every system here is *semi-linear*: :math:`g(z, x, u) = D z + r(z, x, u)` with a
constant diagonal :math:`D` (arm: :math:`-R`; toy: :math:`-1`; optimiser: :math:`(-2, 0)`) and a
remainder :math:`r` that is either independent of :math:`z` or only weakly coupled. Writing the full
state as :math:`y = (x, z)`, the system is :math:`\dot y = \Lambda y + N(y)` with
:math:`\Lambda = \mathrm{diag}(0, D/\epsilon)`, and we integrate it with the fourth-order
exponential Runge-Kutta scheme of Cox & Matthews (ETDRK4), which treats the stiff linear part
exactly. For the slow components (:math:`\Lambda = 0`) it reduces to the classical RK4, and as
:math:`\epsilon \to 0` it stays stable and accurate with a number of sub-steps set by the *slow*
dynamics only, so a control step costs about the same for every :math:`\epsilon` in
:math:`[10^{-4}, 1]`. ``eps = 0`` integrates the reduced model
:math:`\dot x = f(x, z^{eq}(x, u), u)` with RK4 (``z`` algebraic).

**Feedback inside the step.** The input is produced by a :class:`Feedback` law
:math:`u = k(x, z, a)` evaluated at every integrator stage (``a`` is the env's action, held over
the step). The default law holds the action (:data:`HOLD`); the safety-filter wrapper installs a
compiled CBF filter. A plain Python callable also works (the stepper then runs uncompiled).

**Safety accounting.** Every stage state and every sub-step end is checked against the
constraints; the stepper returns the minimum margin :math:`\min_j \bar h_j` seen and which
constraint attained it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sp_gym._jit import njit, njit_inline
from sp_gym._layout import (
    ADAPT_H_LAST,
    C_EXP,
    C_EXP_B,
    C_HALF,
    C_HALF_B,
    C_HALF_N,
    C_HALF_N_B,
    C_N1,
    C_N1_B,
    C_N4,
    C_N4_B,
    C_N23,
    C_N23_B,
    HDR_ATOL,
    HDR_BMAT,
    HDR_COEF,
    HDR_CVAL,
    HDR_DIAG,
    HDR_DT,
    HDR_EPS,
    HDR_FP,
    HDR_LYAP,
    HDR_N_C,
    HDR_N_FP,
    HDR_N_P,
    HDR_N_SUB,
    HDR_OUT,
    HDR_P,
    HDR_RTOL,
    HDR_W,
    HDR_WORK,
    N_COEF,
    N_HEADER,
    N_STATS,
    N_WORK,
    OUT_ARGMIN,
    OUT_FINITE,
    OUT_H,
    OUT_MARGIN,
    OUT_STATS,
    OUT_U,
    OUT_V,
    STAT_EVALS,
    STAT_FALLBACK,
    STAT_INFEASIBLE,
    STAT_INTERVENED,
    STAT_MAX_CORRECTION,
    n_out,
)
from sp_gym.systems.base import SlowFastSystem

__all__ = [
    "DEFAULT_ATOL", "DEFAULT_RTOL", "FLOAT32_MAX", "HOLD", "Feedback", "Integrator", "Layout",
    "etd_coefficients", "etd_combine", "etd_stage", "fast_offset_energy", "get_stepper",
    "n_substeps", "phi1234", "python_feedback", "rk4_increment",
    # the context's layout, re-exported from sp_gym._layout (the envs and wrappers read the
    # output block and the statistics by name)
    "ADAPT_H_LAST", "HDR_ATOL", "HDR_EPS", "HDR_P", "HDR_RTOL", "N_COEF", "N_STATS",
    "OUT_ARGMIN", "OUT_FINITE", "OUT_H", "OUT_MARGIN", "OUT_STATS", "OUT_U", "OUT_V",
    "STAT_EVALS", "STAT_FALLBACK", "STAT_INFEASIBLE", "STAT_INTERVENED", "STAT_MAX_CORRECTION",
]


#: States beyond float32's range cannot be observed: both steppers count them as non-finite
#: (NaN fails the test ``abs(v) < FLOAT32_MAX`` too).
FLOAT32_MAX = 3.4028234663852886e38

#: Reciprocal factorials 1/n! for the series of :func:`phi1234`.
_INV_FACT = tuple(1.0 / math.factorial(n) for n in range(32))
#: Terms of the series for |v| < 2: the first omitted term is below 2^28/29! < 4e-23.
_N_SERIES = 28


@njit
def phi1234(v):
    r""":math:`\varphi_1, \ldots, \varphi_4` at real ``v``, without cancellation near 0.

    :math:`\varphi_k(v) = \sum_{n\ge 0} v^n/(n+k)!`, e.g. :math:`\varphi_1 = (e^v - 1)/v`.
    For :math:`|v| < 2` the series by Horner's rule (no divisions: the adaptive stepper
    evaluates this whenever its sub-step changes), else the recurrence from :math:`e^v`.
    """
    if abs(v) < 2.0:
        p1 = 0.0
        p2 = 0.0
        p3 = 0.0
        p4 = 0.0
        for m in range(_N_SERIES):
            n = _N_SERIES - 1 - m
            p1 = p1 * v + _INV_FACT[n + 1]
            p2 = p2 * v + _INV_FACT[n + 2]
            p3 = p3 * v + _INV_FACT[n + 3]
            p4 = p4 * v + _INV_FACT[n + 4]
        return p1, p2, p3, p4
    e = math.exp(v)
    p1 = (e - 1.0) / v
    p2 = (p1 - 1.0) / v
    p3 = (p2 - 0.5) / v
    p4 = (p3 - 1.0 / 6.0) / v
    return p1, p2, p3, p4


@njit
def etd_coefficients(diag, eps, h, out):
    """Block-triangular ETDRK4 coefficients for sub-step ``h`` into ``out`` ``(N_COEF, n_z)``
    (rows ``C_*`` of :mod:`sp_gym._layout`).

    With :math:`c_i = D_i/\\epsilon`, :math:`v = c_i h`, the six operators of Cox & Matthews'
    scheme act on the fast components through the scalars (even rows)
    :math:`e^{v}`, :math:`e^{v/2}`, :math:`\\tfrac h2\\varphi_1(v/2)`,
    :math:`h(\\varphi_1 - 3\\varphi_2 + 4\\varphi_3)(v)`, :math:`2h(\\varphi_2 - 2\\varphi_3)(v)`,
    :math:`h(4\\varphi_3 - \\varphi_2)(v)`, and couple into the slow components through
    :math:`B = \\partial f/\\partial z` with the index-shifted scalars (odd rows)
    :math:`h\\varphi_1(v)`, :math:`\\tfrac h2\\varphi_1(v/2)`, :math:`\\tfrac{h^2}4\\varphi_2(v/2)`,
    :math:`h^2(\\varphi_2 - 3\\varphi_3 + 4\\varphi_4)(v)`,
    :math:`2h^2(\\varphi_3 - 2\\varphi_4)(v)`, :math:`h^2(4\\varphi_4 - \\varphi_3)(v)`.
    (For :math:`M = [[0, B],[0, C]]`,
    :math:`\\varphi_k(M) = [[I/k!, B\\varphi_{k+1}(C)],[0, \\varphi_k(C)]]`.)
    """
    hh = 0.5 * h
    for i in range(diag.shape[0]):
        c = diag[i] / eps if eps > 0.0 else 0.0
        v = c * h
        p1, p2, p3, p4 = phi1234(v)
        q1, q2, _, _ = phi1234(0.5 * v)
        out[C_EXP, i] = math.exp(v)
        out[C_EXP_B, i] = h * p1
        out[C_HALF, i] = math.exp(0.5 * v)
        out[C_HALF_B, i] = hh * q1
        out[C_HALF_N, i] = hh * q1
        out[C_HALF_N_B, i] = hh * hh * q2
        out[C_N1, i] = h * (p1 - 3.0 * p2 + 4.0 * p3)
        out[C_N1_B, i] = h * h * (p2 - 3.0 * p3 + 4.0 * p4)
        out[C_N23, i] = 2.0 * h * (p2 - 2.0 * p3)
        out[C_N23_B, i] = 2.0 * h * h * (p3 - 2.0 * p4)
        out[C_N4, i] = h * (4.0 * p3 - p2)
        out[C_N4_B, i] = h * h * (4.0 * p4 - p3)


@njit_inline
def etd_stage(c_half, c_half_b, c_half_n, c_half_n_b, z_base, dz):
    """One fast component of an ETDRK4 stage state from its base ``z_base`` (the sub-step's
    start, or the second stage's state for the fourth) and the remainder increment ``dz``:
    ``(z_stage, w)``, ``w`` the part coupled into the slow state through ``B`` (the table's rows
    ``C_HALF``, ``C_HALF_B``, ``C_HALF_N``, ``C_HALF_N_B`` of this component).

    The one copy of the stage formula: the stepper template and the lane stepper call it.
    """
    return c_half * z_base + c_half_n * dz, c_half_b * z_base + c_half_n_b * dz


@njit_inline
def etd_combine(c_exp, c_exp_b, c_n1, c_n1_b, c_n23, c_n23_b, c_n4, c_n4_b, z, n1, n2, n3, n4):
    """One fast component of ETDRK4's combine step from the stage remainders ``n1..n4``:
    ``(z_new, w)``, ``w`` the part coupled into the slow state through ``B`` (the table's rows
    ``C_EXP``, ``C_EXP_B``, ``C_N1`` ... ``C_N4_B`` of this component).

    The one copy of the combine formula: the stepper template and the lane stepper call it.
    """
    w = c_exp_b * z + c_n1_b * n1 + c_n23_b * (n2 + n3) + c_n4_b * n4
    return c_exp * z + c_n1 * n1 + c_n23 * (n2 + n3) + c_n4 * n4, w


@njit_inline
def rk4_increment(h6, k1, k2, k3, k4):
    """The classical RK4 increment :math:`\tfrac h6 (k_1 + 2(k_2 + k_3) + k_4)` with
    ``h6 = h / 6`` (ETDRK4's combine on the slow components, before the coupling through ``B``)."""
    return h6 * (k1 + 2.0 * (k2 + k3) + k4)


@njit_inline
def fast_offset_energy(z, zt, lyap, n):
    r""":math:`U = \tilde z^\top P \tilde z` of the offset :math:`\tilde z = z - z^{eq}` from the
    boundary layer's equilibrium: on entry ``zt`` ``(n,)`` holds :math:`z^{eq}`, on return
    :math:`\tilde z`; ``lyap`` is :math:`P` (its leading ``(n, n)``).

    The end-of-step tail :math:`V = h(x) - U` of both steppers (and of the initial sample,
    :func:`sp_gym.evaluation.initial_values`) is this one function.
    """
    for i in range(n):
        zt[i] = z[i] - zt[i]
    uq = 0.0
    for i in range(n):
        for k in range(n):
            uq += zt[i] * lyap[i, k] * zt[k]
    return uq


#: Sub-steps per unit of ``h * explicit_rate / eps``.
EXPLICIT_STEPS_PER_UNIT_RATE = 20.0


def n_substeps(system: SlowFastSystem, eps: float, dt: float, minimum: int) -> int:
    """Sub-steps per control step: ``minimum``, raised where the fast part is stiff.

    Two raises, both measured against the reference solutions (DESIGN 3, 1e-6 relative after
    1 s):

    * **Order reduction.** Where the sub-step ``h = dt / minimum`` is longer than
      ``system.stiff_substep_ratio`` fast time constants (``h * max|D| / eps`` above it), ETDRK4
      loses order: the first stage's fast state lags (it is slaved to the sub-step's start) and the
      explicit coupling of the slow state into the fast remainder is resolved only polynomially
      across the fast transient after an input jump. The error then peaks where the fast time
      constant is a few times shorter than ``h`` (about 1e-4 <= eps <= 1e-3 for the arm at the
      defaults), and ``minimum`` is multiplied by ``system.stiff_substep_factor`` there.
    * **Explicit stiffness.** The remainder of the fast dynamics that is integrated explicitly
      has rate at most ``system.explicit_rate / eps``; we keep ``h * rate <= 1/20``. Over 21
      input sequences of the plant (eps = 1e-3, 1e-2, 1e-1) this left at most 8.6e-8 relative
      error after 1 s; 1/10 left 1.5e-6. (It was 1/40 while the plant's kinks inside a sub-step
      could go undetected, an error that more sub-steps only made rarer.)
    """
    n = int(minimum)
    if eps > 0.0:
        d_max = float(np.max(np.abs(system.fast_diag)))
        if dt / n * d_max / eps > system.stiff_substep_ratio:
            n = max(n, math.ceil(n * system.stiff_substep_factor - 1e-9))
        rate = system.explicit_rate
        if rate > 0.0:
            n = max(n, math.ceil(dt * rate * EXPLICIT_STEPS_PER_UNIT_RATE / eps - 1e-9))
    return n


@njit
def _hold(x, z, a, p, fp, u_out, stats):
    for i in range(u_out.shape[0]):
        u_out[i] = a[i]


def _rebuild_feedback(factory: Callable[..., Feedback], args: tuple[Any, ...]) -> Feedback:
    return factory(*args)


@dataclass(frozen=True, eq=False)
class Feedback:
    """A state-feedback law :math:`u = k(x, z, a)` evaluated at the integrator's stages.

    Attributes:
        kernel: ``kernel(x, z, a, p, params, u_out, stats)`` writes ``u`` into ``u_out`` and may
            accumulate statistics into ``stats`` (layout ``STAT_*``); ``p`` is the system's packed
            parameter vector. ``params`` is a writable copy: entries past the law's own parameters
            may serve as allocation-free scratch. Compiled for speed; a plain
            Python function works too (uncompiled stepper).
        params: float64 parameter vector passed to the kernel.
        name: short description.
        factory, factory_args: how to rebuild this law after unpickling (compiled kernels built at
            run time are not picklable themselves).
    """

    kernel: Callable[..., None]
    params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    name: str = "hold"
    factory: Callable[..., Feedback] | None = None
    factory_args: tuple[Any, ...] = ()

    def __reduce__(self) -> Any:
        if self is HOLD:
            return "HOLD"  # the module's singleton: ``feedback is HOLD`` holds after unpickling
        if self.factory is None:
            return (Feedback, (self.kernel, self.params, self.name))
        return (_rebuild_feedback, (self.factory, self.factory_args))


#: The default law: apply the action unchanged, ``u = a``.
HOLD = Feedback(_hold, np.zeros(0), "hold")


def python_feedback(fn: Callable[[np.ndarray, np.ndarray, np.ndarray], Any], n_u: int) -> Feedback:
    """Wrap a Python callable ``fn(x, z, a) -> u`` as a :class:`Feedback` (uncompiled stepper)."""

    def kernel(x, z, a, p, fp, u_out, stats):
        u = np.asarray(fn(x, z, a), dtype=np.float64).reshape(-1)
        if u.shape != (n_u,):
            raise ValueError(f"feedback {fn!r} returned shape {u.shape}, expected ({n_u},)")
        u_out[:] = u

    return Feedback(kernel, np.zeros(0), getattr(fn, "__name__", "python"))


def _build_stepper(system_type: type[SlowFastSystem], fb_kernel: Callable[..., None]
                   ) -> tuple[Callable[..., Any], Callable[..., Any] | None]:
    """Instantiate the stepper template for one system and feedback law."""
    from sp_gym import _codegen

    k = system_type.kernels
    bindings = {
        "slow": k.slow, "fast": k.fast, "z_eq": k.z_eq, "cvals": k.constraint_values,
        "project": k.project_fast, "jac_z": k.slow_jac_z, "switch": k.switch_function,
        "fast_mode": k.fast_in_mode, "slow_cv": k.slow_constraints,
        "slow_cv_jac": k.slow_constraints_jac,
        "barrier": k.barrier, "fb": fb_kernel,
    }
    from sp_gym.systems.common import always_smooth

    constants = {"n_x": system_type.n_x, "n_z": system_type.n_z, "n_u": system_type.n_u,
                 "has_modes": k.switch_function is not always_smooth}
    # the layout (sp_gym._layout) and the ETD helpers are imported by the template's body
    mod = _codegen.instantiate("sp_gym._stepper_template", bindings, constants, {})
    return mod.step_ctx, (mod.step_batch if _codegen.is_compiled_module(mod) else None)


class Layout:
    """Offsets of one packed integrator context (a float64 vector; see ``step_ctx``).

    The blocks, their order and the header's slots are those of :mod:`sp_gym._layout` (which
    also says why the header's offsets and sizes are integers in float slots); this class
    computes the offsets for one system and feedback law and writes a fresh context.

    Packing everything the compiled stepper needs into one array keeps the Python -> compiled
    call at three arguments (numba's dispatch cost grows with the argument count), and gives the
    vectorised envs a ``(N, size)`` array of per-env contexts for free.

    The matrices (scratch ``work``, the ETD table ``coef``, ``bmat`` and the Lyapunov matrix
    ``lyap``) are consecutive row blocks of one ``(rows, w)`` block, ``w = max(n_x, n_z, n_u)``
    (each uses its leading columns), so the stepper makes its 2-D views with one reshape per
    call instead of four (each reshape is a C call; about 1.5% of an arm step).
    """

    #: The row blocks of the matrix block, in order (the stepper relies on it).
    MATRIX_BLOCKS = ("work", "coef", "bmat", "lyap")

    def __init__(self, system: SlowFastSystem, n_feedback_params: int) -> None:
        n_x, n_z, n_u = system.n_x, system.n_z, system.n_u
        self.w = w = max(n_x, n_z, n_u)
        self.rows = {"work": N_WORK, "coef": N_COEF, "bmat": n_x, "lyap": n_z}
        sizes = [
            ("diag", n_z), ("p", system.p.shape[0]), ("fp", n_feedback_params),
            ("out", n_out(n_u)), ("cval", system.n_constraints),
            *((name, self.rows[name] * w) for name in self.MATRIX_BLOCKS),
        ]
        off = N_HEADER
        self.offsets: dict[str, int] = {}
        self.sizes: dict[str, int] = dict(sizes)
        for name, size in sizes:
            self.offsets[name] = off
            off += size
        self.n_p = system.p.shape[0]
        self.n_fp = n_feedback_params
        self.n_c = system.n_constraints
        self.size = off

    def header(self, eps: float, dt: float, n_sub: int, rtol: float, atol: float
               ) -> dict[int, float]:
        """The header's slots -> values (the one place they are written)."""
        o = self.offsets
        return {HDR_EPS: eps, HDR_DT: dt, HDR_N_SUB: n_sub, HDR_RTOL: rtol, HDR_ATOL: atol,
                ADAPT_H_LAST: 0.0, HDR_COEF: o["coef"], HDR_DIAG: o["diag"], HDR_P: o["p"],
                HDR_N_P: self.n_p, HDR_FP: o["fp"], HDR_N_FP: self.n_fp, HDR_OUT: o["out"],
                HDR_WORK: o["work"], HDR_BMAT: o["bmat"], HDR_CVAL: o["cval"],
                HDR_LYAP: o["lyap"], HDR_N_C: self.n_c, HDR_W: self.w}

    def block(self, ctx: np.ndarray, name: str) -> np.ndarray:
        """The view of block ``name`` of ``ctx`` (a matrix block as ``(rows, w)``)."""
        o = self.offsets[name]
        view = ctx[o:o + self.sizes[name]]
        return view.reshape(self.rows[name], self.w) if name in self.rows else view

    def new(self, system: SlowFastSystem, eps: float, dt: float, n_sub: int,
            feedback_params: np.ndarray, rtol: float = 0.0, atol: float = 0.0) -> np.ndarray:
        ctx = np.zeros(self.size)
        for slot, value in self.header(eps, dt, n_sub, rtol, atol).items():
            ctx[slot] = value
        diag = np.ascontiguousarray(system.fast_diag, dtype=np.float64)
        self.block(ctx, "diag")[:] = diag
        self.block(ctx, "p")[:] = system.p
        self.block(ctx, "fp")[:] = feedback_params
        n_z = system.n_z
        self.block(ctx, "lyap")[:, :n_z] = np.asarray(system.lyapunov_P, float)
        etd_coefficients(diag, eps, dt / n_sub, self.block(ctx, "coef")[:, :n_z])
        return ctx


#: Default tolerances of the adaptive sub-stepping under a state-feedback law.
DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-8

_STEPPERS: dict[tuple[type, Any], tuple[Callable[..., Any], Any]] = {}


def get_stepper(system: SlowFastSystem, feedback: Feedback) -> tuple[Callable[..., Any], Any]:
    """The (cached) single and batched steppers for ``system`` under ``feedback``.

    Returns ``(step_ctx, step_batch)``; ``step_batch`` is ``None`` for an uncompiled law.
    """
    key = (type(system), feedback.kernel)
    if key not in _STEPPERS:
        _STEPPERS[key] = _build_stepper(type(system), feedback.kernel)
    return _STEPPERS[key]


class Integrator:
    """Steps one slow-fast system over control periods ``dt`` (allocation-free after creation).

    The state lives in ``self.y = (x, z)``; ``self.x`` and ``self.z`` are views of it.

    Args:
        system: the slow-fast system.
        eps: timescale parameter (``0``: reduced model).
        dt: control period (s).
        substeps: minimal number of ETDRK4 sub-steps per control period (the longest sub-step is
            ``dt / substeps``; more are taken where ``explicit_rate / eps`` requires).
        feedback: the stage feedback law (default :data:`HOLD`).
        rtol, atol: tolerances of the adaptive sub-stepping used under a state-feedback law
            (see ``step``); ``rtol=0`` fixes the sub-steps. Under :data:`HOLD` the open loop needs
            no adaptation and the sub-steps are fixed.
    """

    def __init__(self, system: SlowFastSystem, eps: float, dt: float, substeps: int,
                 feedback: Feedback = HOLD, rtol: float = DEFAULT_RTOL,
                 atol: float = DEFAULT_ATOL) -> None:
        self.system = system
        self.rtol = float(rtol)
        self.atol = float(atol)
        self.eps = float(eps)
        self.dt = float(dt)
        self.min_substeps = int(substeps)
        self.n_sub = n_substeps(system, self.eps, self.dt, self.min_substeps)
        self.y = np.zeros(system.n_x + system.n_z)
        self.x = self.y[: system.n_x]
        self.z = self.y[system.n_x:]
        self._slots: dict[int, tuple[Any, ...]] = {}
        self.set_feedback(feedback)

    #: How many feedback laws keep their context (see :meth:`set_feedback`).
    MAX_CONTEXTS = 8

    def set_feedback(self, feedback: Feedback) -> None:
        """Install the stage feedback law (compiles the stepper on first use of a law).

        Each law keeps its own context (parameters, scratch, adaptive sub-step, output block)
        while it is among the last :attr:`MAX_CONTEXTS` installed, so switching back and forth
        (a wrapper installing its filter for the duration of its own ``step``) is cheap and
        leaves each law's closed loop exactly as it was.
        """
        slot = self._slots.pop(id(feedback), None)
        if slot is None or slot[0] is not feedback:
            step, _ = get_stepper(self.system, feedback)
            layout = Layout(self.system, feedback.params.shape[0])
            rtol = 0.0 if feedback is HOLD else self.rtol
            ctx = layout.new(self.system, self.eps, self.dt, self.n_sub, feedback.params,
                             rtol, self.atol)
            out = layout.block(ctx, "out")
            slot = (feedback, step, layout, ctx, out, out[OUT_STATS:OUT_STATS + N_STATS],
                    out[OUT_U:])
        self._slots[id(feedback)] = slot  # most recent last
        while len(self._slots) > self.MAX_CONTEXTS:
            del self._slots[next(iter(self._slots))]
        self.feedback, self._step, self.layout, self.ctx, self.out, self.stats, self.u = slot

    @property
    def stepper(self) -> Callable[..., Any]:
        """The compiled step of the installed feedback law (:func:`get_stepper`'s first)."""
        return self._step

    def set_tolerances(self, rtol: float, atol: float) -> None:
        """Change the adaptive sub-stepping's tolerances; every law's context is rebuilt."""
        self.rtol, self.atol = float(rtol), float(atol)
        feedback = self.feedback
        self._slots.clear()
        self.set_feedback(feedback)

    def reset_adaptation(self) -> None:
        """Forget the adaptive sub-step carried over from earlier steps, for every installed
        law (call at episode start, so that an episode never depends on the previous one)."""
        for slot in self._slots.values():
            slot[3][ADAPT_H_LAST] = 0.0

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # compiled closures and views are rebuilt, not pickled: every law's context travels
        for name in ("_step", "layout", "ctx", "x", "z", "out", "stats", "u"):
            del state[name]
        state["_slots"] = [(s[0], s[2], s[3]) for s in self._slots.values()]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        slots = state.pop("_slots")
        self.__dict__.update(state)
        n_x = self.system.n_x
        self.x = self.y[:n_x]
        self.z = self.y[n_x:]
        self._slots = {}
        for feedback, layout, ctx in slots:
            step, _ = get_stepper(self.system, feedback)
            out = layout.block(ctx, "out")
            self._slots[id(feedback)] = (feedback, step, layout, ctx, out,
                                         out[OUT_STATS:OUT_STATS + N_STATS], out[OUT_U:])
        self.set_feedback(self.feedback)

    def step(self, a: np.ndarray) -> bool:
        """Advance ``self.y`` in place under action ``a``; return whether the state is finite.

        Afterwards ``self.out`` holds ``[min_margin, argmin, finite, h, V, stats..., u...]``:
        the minimum constraint margin over all stages of the step and which constraint, the
        barrier and composite barrier at the final state, the feedback statistics of this step
        and the feedback ``u`` at the final state.
        """
        return self._step(self.y, a, self.ctx)
