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

from sp_gym._jit import is_compiled, njit, njit_nocache
from sp_gym.systems.base import SlowFastSystem

#: Layout of the feedback statistics array that filters accumulate into during a step.
STAT_EVALS, STAT_INTERVENED, STAT_INFEASIBLE, STAT_FALLBACK, STAT_MAX_CORRECTION = 0, 1, 2, 3, 4
N_STATS = 5


@njit
def phi1234(v):
    """:math:`\\varphi_1, \\ldots, \\varphi_4` at real ``v``, without cancellation near 0.

    :math:`\\varphi_k(v) = \\sum_{n\\ge 0} v^n/(n+k)!`, e.g. :math:`\\varphi_1 = (e^v - 1)/v`.
    """
    if abs(v) < 1.0:
        p1 = 0.0
        p2 = 0.0
        p3 = 0.0
        p4 = 0.0
        term = 1.0  # v^n / n!
        for n in range(24):
            d1 = n + 1.0
            p1 += term / d1
            p2 += term / (d1 * (n + 2.0))
            p3 += term / (d1 * (n + 2.0) * (n + 3.0))
            p4 += term / (d1 * (n + 2.0) * (n + 3.0) * (n + 4.0))
            term *= v / d1
        return p1, p2, p3, p4
    e = math.exp(v)
    p1 = (e - 1.0) / v
    p2 = (p1 - 1.0) / v
    p3 = (p2 - 0.5) / v
    p4 = (p3 - 1.0 / 6.0) / v
    return p1, p2, p3, p4


#: Rows of the coefficient table (see :func:`etd_coefficients`).
N_COEF = 12


@njit
def etd_coefficients(diag, eps, h, out):
    """Block-triangular ETDRK4 coefficients for sub-step ``h`` into ``out`` ``(12, n_z)``.

    With :math:`c_i = D_i/\\epsilon`, :math:`v = c_i h`, the six operators of Cox & Matthews'
    scheme act on the fast components through the scalars (even rows)
    :math:`e^{v}`, :math:`e^{v/2}`, :math:`\\tfrac h2\\varphi_1(v/2)`,
    :math:`h(\\varphi_1 - 3\\varphi_2 + 4\\varphi_3)(v)`, :math:`2h(\\varphi_2 - 2\\varphi_3)(v)`,
    :math:`h(4\\varphi_3 - \\varphi_2)(v)`, and couple into the slow components through
    :math:`B = \\partial f/\\partial z` with the index-shifted scalars (odd rows)
    :math:`h\\varphi_1(v)`, :math:`\\tfrac h2\\varphi_1(v/2)`, :math:`\\tfrac{h^2}4\\varphi_2(v/2)`,
    :math:`h^2(\\varphi_2 - 3\\varphi_3 + 4\\varphi_4)(v)`, :math:`2h^2(\\varphi_3 - 2\\varphi_4)(v)`,
    :math:`h^2(4\\varphi_4 - \\varphi_3)(v)`. (For :math:`M = [[0, B],[0, C]]`,
    :math:`\\varphi_k(M) = [[I/k!, B\\varphi_{k+1}(C)],[0, \\varphi_k(C)]]`.)
    """
    hh = 0.5 * h
    for i in range(diag.shape[0]):
        c = diag[i] / eps if eps > 0.0 else 0.0
        v = c * h
        p1, p2, p3, p4 = phi1234(v)
        q1, q2, _, _ = phi1234(0.5 * v)
        out[0, i] = math.exp(v)
        out[1, i] = h * p1
        out[2, i] = math.exp(0.5 * v)
        out[3, i] = hh * q1
        out[4, i] = hh * q1
        out[5, i] = hh * hh * q2
        out[6, i] = h * (p1 - 3.0 * p2 + 4.0 * p3)
        out[7, i] = h * h * (p2 - 3.0 * p3 + 4.0 * p4)
        out[8, i] = 2.0 * h * (p2 - 2.0 * p3)
        out[9, i] = 2.0 * h * h * (p3 - 2.0 * p4)
        out[10, i] = h * (4.0 * p3 - p2)
        out[11, i] = h * h * (4.0 * p4 - p3)


#: Sub-steps per unit of ``h * explicit_rate / eps``.
EXPLICIT_STEPS_PER_UNIT_RATE = 40.0


def n_substeps(system: SlowFastSystem, eps: float, dt: float, minimum: int) -> int:
    """Sub-steps per control step: ``minimum``, raised where the explicit part is stiff.

    The remainder of the fast dynamics that is integrated explicitly has rate at most
    ``system.explicit_rate / eps``; we keep ``h * rate <= 1/40``, which holds the error of the
    explicit part near 1e-7 per unit time (measured against the event-based reference solution).
    """
    n = int(minimum)
    rate = system.explicit_rate
    if eps > 0.0 and rate > 0.0:
        n = max(n, math.ceil(dt * rate * EXPLICIT_STEPS_PER_UNIT_RATE / eps - 1e-9))
    return n


@njit
def _hold(x, z, a, p, fp, u_out, stats):  # noqa: ARG001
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
        if self.factory is None:
            return (Feedback, (self.kernel, self.params, self.name))
        return (_rebuild_feedback, (self.factory, self.factory_args))


#: The default law: apply the action unchanged, ``u = a``.
HOLD = Feedback(_hold, np.zeros(0), "hold")


def python_feedback(fn: Callable[[np.ndarray, np.ndarray, np.ndarray], Any], n_u: int) -> Feedback:
    """Wrap a Python callable ``fn(x, z, a) -> u`` as a :class:`Feedback` (uncompiled stepper)."""

    def kernel(x, z, a, p, fp, u_out, stats):  # noqa: ARG001
        u = np.asarray(fn(x, z, a), dtype=np.float64).reshape(-1)
        if u.shape != (n_u,):
            raise ValueError(f"feedback {fn!r} returned shape {u.shape}, expected ({n_u},)")
        u_out[:] = u

    return Feedback(kernel, np.zeros(0), getattr(fn, "__name__", "python"))


def _build_stepper(system_type: type[SlowFastSystem], fb_kernel: Callable[..., None]) -> Callable[..., Any]:
    k = system_type.kernels
    slow, fast, z_eq, cvals, project, jac_z, switch = (
        k.slow, k.fast, k.z_eq, k.constraint_values, k.project_fast, k.slow_jac_z, k.switch_function,
    )
    barrier = k.barrier
    fb = fb_kernel
    n_x, n_z, n_u = system_type.n_x, system_type.n_z, system_type.n_u
    compiled = is_compiled(fb) and is_compiled(slow)
    jit = njit_nocache if compiled else (lambda f: f)

    def stage_margin(xs, p, cval, best, arg):
        cvals(xs, p, cval)
        for j in range(cval.shape[0]):
            if cval[j] < best:
                best = cval[j]
                arg = j
        return best, arg

    stage_margin = jit(stage_margin)

    def substep(x, z, a, eps, h, coef, diag, p, fp, stats, u, cval, work, bmat, best, arg,
                have_k1):
        """One ETDRK4 sub-step of length ``h`` in place; the final ``z`` is *not* projected.

        With ``have_k1`` the first stage reuses the feedback and full derivatives cached at
        ``(x, z)`` in work rows 18-20 (first same as last).
        """
        stiff = eps > 0.0
        f1c, g1c, u1c = work[18, :n_x], work[19, :n_z], work[20, :n_u]
        kx1, kx2, kx3, kx4 = work[0, :n_x], work[1, :n_x], work[2, :n_x], work[3, :n_x]
        kz1, kz2, kz3, kz4 = work[4, :n_z], work[5, :n_z], work[6, :n_z], work[7, :n_z]
        xs, zs = work[8, :n_x], work[9, :n_z]
        xa, za = work[10, :n_x], work[11, :n_z]
        wz = work[12, :n_z]
        if stiff:
            jac_z(x, p, bmat)  # B frozen over the sub-step
        for s in range(4):
            # -- the stage state (xs, zs); wz collects the z-vector coupled through B ----------
            if s == 0:
                for i in range(n_x):
                    xs[i] = x[i]
                for i in range(n_z):
                    zs[i] = z[i]
            elif s == 1 or s == 2:
                kxp = kx1 if s == 1 else kx2
                kzp = kz1 if s == 1 else kz2
                if s == 2:
                    for i in range(n_x):
                        xa[i] = xs[i]
                    for i in range(n_z):
                        za[i] = zs[i]
                for i in range(n_x):
                    xs[i] = x[i] + 0.5 * h * kxp[i]
                if stiff:
                    for i in range(n_z):
                        zs[i] = coef[2, i] * z[i] + coef[4, i] * kzp[i]
                        wz[i] = coef[3, i] * z[i] + coef[5, i] * kzp[i]
            else:
                for i in range(n_x):
                    xs[i] = xa[i] + 0.5 * h * (2.0 * kx3[i] - kx1[i])
                if stiff:
                    for i in range(n_z):
                        d = 2.0 * kz3[i] - kz1[i]
                        zs[i] = coef[2, i] * za[i] + coef[4, i] * d
                        wz[i] = coef[3, i] * za[i] + coef[5, i] * d
            if stiff and s > 0:
                for i in range(n_x):
                    acc = 0.0
                    for j in range(n_z):
                        acc += bmat[i, j] * wz[j]
                    xs[i] += acc
                project(zs, p)
            if s > 0:
                best, arg = stage_margin(xs, p, cval, best, arg)
            # -- the nonlinear remainder N at the stage ----------------------------------------
            kx = kx1 if s == 0 else (kx2 if s == 1 else (kx3 if s == 2 else kx4))
            kz = kz1 if s == 0 else (kz2 if s == 1 else (kz3 if s == 2 else kz4))
            if s == 0 and have_k1:
                for i in range(n_u):
                    u[i] = u1c[i]
                for i in range(n_x):
                    kx[i] = f1c[i]
                if stiff:
                    for i in range(n_z):
                        kz[i] = g1c[i]
            else:
                fb(xs, zs, a, p, fp, u, stats)
                if stiff:
                    slow(xs, zs, u, p, kx)
                    fast(zs, xs, u, p, kz)
                else:
                    z_eq(xs, u, p, zs)
                    slow(xs, zs, u, p, kx)
            if stiff:
                for i in range(n_x):
                    acc = 0.0
                    for j in range(n_z):
                        acc += bmat[i, j] * zs[j]
                    kx[i] -= acc
                for i in range(n_z):
                    kz[i] = (kz[i] - diag[i] * zs[i]) / eps
        # -- combine ---------------------------------------------------------------------------
        if stiff:
            for i in range(n_z):
                wz[i] = (coef[1, i] * z[i] + coef[7, i] * kz1[i]
                         + coef[9, i] * (kz2[i] + kz3[i]) + coef[11, i] * kz4[i])
                z[i] = (coef[0, i] * z[i] + coef[6, i] * kz1[i]
                        + coef[8, i] * (kz2[i] + kz3[i]) + coef[10, i] * kz4[i])
        for i in range(n_x):
            acc = 0.0
            if stiff:
                for j in range(n_z):
                    acc += bmat[i, j] * wz[j]
            x[i] += acc + h / 6.0 * (kx1[i] + 2.0 * (kx2[i] + kx3[i]) + kx4[i])
        return best, arg

    substep = jit(substep)

    def cache_k1(x, z, a, eps, p, fp, stats, u, work):
        """Feedback and full derivatives at ``(x, z)`` into the first-stage cache (rows 18-20)."""
        f1c, g1c, u1c, zs = work[18, :n_x], work[19, :n_z], work[20, :n_u], work[17, :n_z]
        fb(x, z, a, p, fp, u, stats)
        for i in range(n_u):
            u1c[i] = u[i]
        if eps > 0.0:
            slow(x, z, u, p, f1c)
            fast(z, x, u, p, g1c)
        else:
            z_eq(x, u, p, zs)
            slow(x, zs, u, p, f1c)

    cache_k1 = jit(cache_k1)

    def step(x, z, a, eps, dt, n_sub, coef, diag, p, fp, stats, u, cval, work, bmat, adapt):
        """Advance ``(x, z)`` in place over ``dt``; return ``(min_margin, argmin, finite)``.

        ``work`` is a ``(22 + N_COEF, W)`` scratch array with ``W >= max(n_x, n_z, n_u)``,
        ``bmat`` an ``(n_x, n_z)`` scratch; ``u`` ``(n_u,)`` receives the feedback at the final
        state; ``cval`` ``(n_c,)`` is scratch. ``coef`` is the table of :func:`etd_coefficients`
        for the sub-step ``dt / n_sub``.

        ``adapt = [rtol, atol, h_last]``: with ``rtol > 0`` the sub-step is adapted (never longer
        than ``dt / n_sub``) by the embedded third-order estimate of classical RK4,
        :math:`\\tfrac h6\\|N_x(y_{n+1}) - N_x(Y_4)\\|` in the slow components (``N_x`` the
        remainder with the sub-step's frozen ``B``), whose last evaluation is reused as the next
        sub-step's first (first same as last). A state-feedback
        law (e.g. a CBF filter, whose closed loop has eigenvalues down to about -1e4/s where two
        constraints compete in the log-sum-exp) makes the closed loop stiff where the open loop
        is not; this keeps it accurate there and costs little elsewhere. ``h_last`` carries the
        step size to the next call.

        Where the dynamics change mode inside a sub-step (the kink of a projected flow,
        ``switch_function`` changing sign), the crossing time is located by the Illinois variant of
        regula falsi, the sub-step is split there and the projection applied at the kink.
        """
        h_max = dt / n_sub
        stiff = eps > 0.0
        rtol, atol = adapt[0], adapt[1]
        adaptive = rtol > 0.0
        x0, z0 = work[14, :n_x], work[15, :n_z]
        f1c, kx4 = work[18, :n_x], work[3, :n_x]
        coef_t = work[22:22 + N_COEF, :n_z]
        h_coef = -1.0  # the sub-step that coef_t currently holds
        best, arg = stage_margin(x, p, cval, math.inf, -1)
        h = h_max
        if adaptive and 0.0 < adapt[2] < h_max:
            h = adapt[2]
        h_min = dt * 1e-7
        t = 0.0
        have_k1 = False
        fac = 1.0
        while t < dt * (1.0 - 1e-12):
            if h > dt - t:
                h = dt - t
            if h == h_max:
                c = coef
            else:
                if h != h_coef:
                    etd_coefficients(diag, eps, h, coef_t)
                    h_coef = h
                c = coef_t
            for i in range(n_x):
                x0[i] = x[i]
            for i in range(n_z):
                z0[i] = z[i]
            d0 = switch(z, x, z0, p)
            b1, a1 = substep(x, z, a, eps, h, c, diag, p, fp, stats, u, cval, work, bmat,
                             best, arg, have_k1)
            d1 = switch(z, x, z0, p)
            if stiff and d0 > 0.0 and d1 < 0.0:
                # Locate the kink: theta in (0, 1) with switch(z(theta h)) = 0.
                lo, hi, f_lo, f_hi = 0.0, 1.0, d0, d1
                side = 0
                theta = 1.0
                for _it in range(40):
                    theta = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
                    for i in range(n_x):
                        x[i] = x0[i]
                    for i in range(n_z):
                        z[i] = z0[i]
                    etd_coefficients(diag, eps, theta * h, coef_t)
                    substep(x, z, a, eps, theta * h, coef_t, diag, p, fp, stats, u, cval,
                            work, bmat, best, arg, False)
                    f_t = switch(z, x, z0, p)
                    if abs(f_t) <= 1e-14 * (1.0 + abs(d0)) or hi - lo < 1e-13:
                        break
                    if f_t < 0.0:
                        hi, f_hi = theta, f_t
                        if side == -1:
                            f_lo *= 0.5
                        side = -1
                    else:
                        lo, f_lo = theta, f_t
                        if side == 1:
                            f_hi *= 0.5
                        side = 1
                # accept [0, theta h] (re-run for the margins), project, finish the sub-step
                for i in range(n_x):
                    x[i] = x0[i]
                for i in range(n_z):
                    z[i] = z0[i]
                best, arg = substep(x, z, a, eps, theta * h, coef_t, diag, p, fp, stats, u, cval,
                                    work, bmat, best, arg, False)
                project(z, p)
                etd_coefficients(diag, eps, (1.0 - theta) * h, coef_t)
                best, arg = substep(x, z, a, eps, (1.0 - theta) * h, coef_t, diag, p, fp, stats,
                                    u, cval, work, bmat, best, arg, False)
                h_coef = -1.0
                if stiff:
                    project(z, p)
                have_k1 = False
            else:
                if stiff:
                    project(z, p)
                if adaptive:
                    cache_k1(x, z, a, eps, p, fp, stats, u, work)
                    err = 0.0
                    for i in range(n_x):
                        # remainder N_x at y_{n+1} with the sub-step's frozen B, against k4
                        r5 = f1c[i]
                        if stiff:
                            for j in range(n_z):
                                r5 -= bmat[i, j] * z[j]
                        sc = atol + rtol * max(abs(x[i]), abs(x0[i]))
                        e = h / 6.0 * abs(r5 - kx4[i]) / sc
                        if e > err:
                            err = e
                    if not math.isfinite(err):
                        err = 1e10
                    fac = 4.0 if err <= 0.0 else min(4.0, max(0.2, 0.9 * err ** -0.25))
                    if err > 1.0 and h > h_min:
                        for i in range(n_x):
                            x[i] = x0[i]
                        for i in range(n_z):
                            z[i] = z0[i]
                        h = max(h * fac, h_min)
                        have_k1 = False
                        continue
                    have_k1 = True
                best, arg = b1, a1
            t += h
            if adaptive:
                h = min(h * fac, h_max)
            best, arg = stage_margin(x, p, cval, best, arg)
            finite = True
            for i in range(n_x):
                if not math.isfinite(x[i]):
                    finite = False
            for i in range(n_z):
                if not math.isfinite(z[i]):
                    finite = False
            if not finite:
                return best, arg, False
        if adaptive:
            adapt[2] = h
        if have_k1:
            u1c = work[20, :n_u]
            for i in range(n_u):
                u[i] = u1c[i]
        else:
            fb(x, z, a, p, fp, u, stats)
        if not stiff:
            z_eq(x, u, p, z)
        finite = True
        for i in range(n_z):
            if not math.isfinite(z[i]):
                finite = False
        return best, arg, finite

    step = jit(step)

    def step_ctx(y, a, ctx):
        """:func:`step` on a packed state ``y = (x, z)`` and context ``ctx`` (see :class:`Layout`).

        Writes ``[min_margin, argmin, finite, h(x), V(x, z), stats..., u...]`` into the output
        block of ``ctx`` and returns ``finite``. ``V = h(x) - (z - z_eq(x, u))^T P (z - z_eq(x, u))``
        is the composite barrier evaluated with the applied input ``u`` at the final state.
        """
        eps, dt, n_sub = ctx[0], ctx[1], int(ctx[2])
        o_coef, o_diag, o_p, n_p = int(ctx[3]), int(ctx[4]), int(ctx[5]), int(ctx[6])
        o_fp, n_fp, o_out, o_work = int(ctx[7]), int(ctx[8]), int(ctx[9]), int(ctx[10])
        o_bmat, o_cval, o_lyap, n_c = int(ctx[11]), int(ctx[12]), int(ctx[13]), int(ctx[14])
        w = int(ctx[15])
        x = y[:n_x]
        z = y[n_x:n_x + n_z]
        coef = ctx[o_coef:o_coef + N_COEF * n_z].reshape((N_COEF, n_z))
        diag = ctx[o_diag:o_diag + n_z]
        p = ctx[o_p:o_p + n_p]
        fp = ctx[o_fp:o_fp + n_fp]
        out = ctx[o_out:o_out + OUT_U + n_u]
        stats = out[OUT_STATS:OUT_STATS + N_STATS]
        u = out[OUT_U:OUT_U + n_u]
        work = ctx[o_work:o_work + (22 + N_COEF) * w].reshape((22 + N_COEF, w))
        bmat = ctx[o_bmat:o_bmat + n_x * n_z].reshape((n_x, n_z))
        cval = ctx[o_cval:o_cval + n_c]
        lyap = ctx[o_lyap:o_lyap + n_z * n_z].reshape((n_z, n_z))
        for i in range(N_STATS):
            stats[i] = 0.0
        adapt = ctx[16:19]
        m, j, ok = step(x, z, a, eps, dt, n_sub, coef, diag, p, fp, stats, u, cval, work, bmat,
                        adapt)
        out[OUT_MARGIN] = m
        out[OUT_ARGMIN] = j
        out[OUT_FINITE] = 1.0 if ok else 0.0
        grad = work[0, :n_x]
        hx = barrier(x, p, grad)
        zt = work[1, :n_z]
        z_eq(x, u, p, zt)
        for i in range(n_z):
            zt[i] = z[i] - zt[i]
        uq = 0.0
        for i in range(n_z):
            for k2 in range(n_z):
                uq += zt[i] * lyap[i, k2] * zt[k2]
        out[OUT_H] = hx
        out[OUT_V] = hx - uq
        return ok

    step_ctx = jit(step_ctx)
    if compiled:

        def step_batch(Y, A, CTX, active):
            """Batched :func:`step_ctx` over the leading axis (per-env ``eps`` in each context).

            ``active[i] == False`` skips env ``i`` (e.g. an episode that already ended).
            """
            for e in range(Y.shape[0]):
                if active[e]:
                    step_ctx(Y[e], A[e], CTX[e])

        step_batch = njit_nocache(step_batch)
    else:
        step_batch = None  # type: ignore[assignment]
    return step_ctx, step_batch


# Output block of the context: positions.
OUT_MARGIN, OUT_ARGMIN, OUT_FINITE, OUT_H, OUT_V, OUT_STATS = 0, 1, 2, 3, 4, 5
OUT_U = OUT_STATS + N_STATS
_HEADER = 20


class Layout:
    """Offsets of one packed integrator context (a float64 vector; see ``step_ctx``).

    Packing everything the compiled stepper needs into one array keeps the Python -> compiled
    call at three arguments (numba's dispatch cost grows with the argument count), and gives the
    vectorised envs a ``(N, size)`` array of per-env contexts for free.
    """

    def __init__(self, system: SlowFastSystem, n_feedback_params: int) -> None:
        n_x, n_z, n_u = system.n_x, system.n_z, system.n_u
        self.w = max(n_x, n_z, n_u)
        sizes = [
            ("coef", N_COEF * n_z), ("diag", n_z), ("p", system.p.shape[0]),
            ("fp", n_feedback_params), ("out", OUT_U + n_u), ("work", (22 + N_COEF) * self.w),
            ("bmat", n_x * n_z), ("cval", system.n_constraints), ("lyap", n_z * n_z),
        ]
        off = _HEADER
        self.offsets: dict[str, int] = {}
        for name, size in sizes:
            self.offsets[name] = off
            off += size
        self.n_p = system.p.shape[0]
        self.n_fp = n_feedback_params
        self.size = off

    def new(self, system: SlowFastSystem, eps: float, dt: float, n_sub: int,
            feedback_params: np.ndarray, rtol: float = 0.0, atol: float = 0.0) -> np.ndarray:
        ctx = np.zeros(self.size)
        o = self.offsets
        ctx[0], ctx[1], ctx[2] = eps, dt, n_sub
        ctx[16], ctx[17], ctx[18] = rtol, atol, 0.0
        ctx[3:16] = [o["coef"], o["diag"], o["p"], self.n_p, o["fp"], self.n_fp, o["out"],
                     o["work"], o["bmat"], o["cval"], o["lyap"], system.n_constraints, self.w]
        diag = np.ascontiguousarray(system.fast_diag, dtype=np.float64)
        ctx[o["diag"]:o["diag"] + system.n_z] = diag
        ctx[o["p"]:o["p"] + self.n_p] = system.p
        ctx[o["fp"]:o["fp"] + self.n_fp] = feedback_params
        ctx[o["lyap"]:o["lyap"] + system.n_z ** 2] = np.asarray(system.lyapunov_P, float).ravel()
        coef = np.empty((N_COEF, system.n_z))
        etd_coefficients(diag, eps, dt / n_sub, coef)
        ctx[o["coef"]:o["coef"] + coef.size] = coef.ravel()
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
        self.set_feedback(feedback)

    def set_feedback(self, feedback: Feedback) -> None:
        """Install the stage feedback law (compiles the stepper on first use of a law)."""
        self.feedback = feedback
        self._step, _ = get_stepper(self.system, feedback)
        self.layout = Layout(self.system, feedback.params.shape[0])
        rtol = 0.0 if feedback is HOLD else self.rtol
        self.ctx = self.layout.new(self.system, self.eps, self.dt, self.n_sub, feedback.params,
                                   rtol, self.atol)
        o = self.layout.offsets["out"]
        self.out = self.ctx[o:o + OUT_U + self.system.n_u]
        self.stats = self.out[OUT_STATS:OUT_STATS + N_STATS]
        self.u = self.out[OUT_U:]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["_step"]  # compiled closures are rebuilt, not pickled
        for view in ("x", "z", "out", "stats", "u"):
            del state[view]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._step, _ = get_stepper(self.system, self.feedback)
        n_x = self.system.n_x
        self.x = self.y[:n_x]
        self.z = self.y[n_x:]
        o = self.layout.offsets["out"]
        self.out = self.ctx[o:o + OUT_U + self.system.n_u]
        self.stats = self.out[OUT_STATS:OUT_STATS + N_STATS]
        self.u = self.out[OUT_U:]

    def step(self, a: np.ndarray) -> bool:
        """Advance ``self.y`` in place under action ``a``; return whether the state is finite.

        Afterwards ``self.out`` holds ``[min_margin, argmin, finite, h, V, stats..., u...]``:
        the minimum constraint margin over all stages of the step and which constraint, the
        barrier and composite barrier at the final state, the feedback statistics of this step
        and the feedback ``u`` at the final state.
        """
        return self._step(self.y, a, self.ctx)
