r"""Lane-parallel (SIMD) step of many arms under a held input: the vector env's fast path.

:func:`step_batch_hold` has the signature of the generated ``step_batch`` (see
:mod:`sp_gym._stepper_template`) plus two masks, and gives the *same numbers*: it runs the same
ETDRK4 scheme with the same fixed sub-steps, the same operations in the same order, on the
arm's one copy of the physics (:func:`sp_gym.systems.arm.accel_scalars`, the motor's
:func:`~sp_gym.systems.arm.motor_torque` and :func:`~sp_gym.systems.arm.motor_voltage_balance`,
``B`` from :func:`~sp_gym.systems.arm.input_gain`, :func:`~sp_gym.systems.arm.joint_limit_values`,
:func:`~sp_gym.systems.arm.obstacle_distance`, :func:`sp_gym._fastmath.sincos_lanes`) and the
one copy of the scheme (:func:`sp_gym.integrate.etd_stage`, :func:`~sp_gym.integrate.etd_combine`,
:func:`~sp_gym.integrate.rk4_increment` and the end-of-step
:func:`~sp_gym.integrate.fast_offset_energy`), and the tests compare the two for equality.

What differs is the loop order. The generic stepper integrates one env over its whole control
step, then the next: its inner loops run over 4 slow and 2 fast components, too short for the
compiler's vectoriser. Here blocks of :data:`LANES` envs are copied into stack buffers in
struct-of-arrays form (component-major) and every stage is one loop *across the block's envs*,
straight-line code with selects instead of branches, which LLVM vectorises (4 doubles per AVX2
instruction). On these machines that made the arm's step about 3-4x cheaper per env
(``benchmarks/run.py``).

Scope: held inputs (:data:`sp_gym.integrate.HOLD`, so fixed sub-steps), ``eps > 0`` and one
parameter vector for all lanes (``lane_ok``, set by the vector env). Everything else, and every
lane whose step leaves the fast path's domain (an angle beyond the argument reduction's range
of :func:`~sp_gym._fastmath.sincos`, or a non-finite state), is marked in ``fallback`` with its
state untouched, and the caller runs the generic ``step_batch`` on those lanes.
"""

from __future__ import annotations

import math

import numpy as np

from sp_gym._fastmath import in_reduce_range, sincos_lanes
from sp_gym._jit import HAVE_NUMBA, njit_inline, njit_lanes, stack_buffer
from sp_gym._layout import (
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
    HDR_COEF,
    HDR_DIAG,
    HDR_DT,
    HDR_EPS,
    HDR_LYAP,
    HDR_N_P,
    HDR_N_SUB,
    HDR_OUT,
    HDR_P,
    HDR_W,
    N_COEF,
    N_STATS,
    OUT_ARGMIN,
    OUT_FINITE,
    OUT_H,
    OUT_MARGIN,
    OUT_STATS,
    OUT_U,
    OUT_V,
)
from sp_gym.integrate import (
    FLOAT32_MAX,
    etd_combine,
    etd_stage,
    fast_offset_energy,
    rk4_increment,
)
from sp_gym.systems.arm import (
    P_B,
    P_C0,
    P_KI,
    P_KW,
    P_NOBS,
    P_R,
    P_RADIUS,
    accel_scalars,
    barrier_value_trig,
    end_effector_trig,
    input_gain,
    joint_limit_values,
    motor_torque,
    motor_voltage_balance,
    obstacle_distance,
    z_eq,
)

#: Envs per block: the block's buffers (about 40 rows of 64 doubles) stay in the L1 cache.
LANES = 64
#: Obstacles the fast path handles (the paper's arm has five); an arm with more takes the
#: generic stepper (``lane_params_ok`` is False for it).
MAX_OBSTACLES = 5

N_X, N_Z, N_U = 4, 2, 2
N_Y = N_X + N_Z


if HAVE_NUMBA:
    from numba import carray
else:  # pragma: no cover - the vector env needs compiled kernels
    def carray(ptr, shape):  # type: ignore[no-redef]
        raise RuntimeError("the lane-parallel stepper needs numba")


@njit_inline
def _fold(v, j, best, arg, act):
    """The running minimum ``(best, arg)`` updated by constraint ``j``'s value ``v`` where
    ``act`` (strictly smaller wins, as ``fold_margin``: the first constraint attaining it)."""
    take = act & (v < best)
    return (v if take else best), (j if take else arg)


@njit_inline
def _angles_lanes(q1, q2):
    """``(s1, c1, s2, c2, sin q12, cos q12)`` as :func:`sp_gym.systems.arm.angles`, branch-free."""
    s1, c1 = sincos_lanes(q1)
    s2, c2 = sincos_lanes(q2)
    return s1, c1, s2, c2, s1 * c2 + c1 * s2, c1 * c2 - s1 * s2


@njit_inline
def _fold_constraints(q1, q2, s1, c1, s12, c12, p, ob, r2, act, best, arg):
    """The nine constraint values at ``q`` folded into ``(best, arg)`` where ``act``, in
    constraint order (as ``fold_margin`` over ``constraint_values``); the obstacle loop has a
    constant trip count, so it is unrolled (unused slots of ``ob`` are +inf)."""
    v1, v2, v3, v4 = joint_limit_values(q1, q2, p)
    best, arg = _fold(v1, 0.0, best, arg, act)
    best, arg = _fold(v2, 1.0, best, arg, act)
    best, arg = _fold(v3, 2.0, best, arg, act)
    best, arg = _fold(v4, 3.0, best, arg, act)
    px, py = end_effector_trig(s1, c1, s12, c12, p)
    for k in range(MAX_OBSTACLES):
        best, arg = _fold(obstacle_distance(px, py, ob[2 * k], ob[2 * k + 1], r2), 4.0 + k,
                          best, arg, act)
    return best, arg


@njit_inline
def _stage(x1, x2, x3, x4, z1, z2, u1, u2, p, d1, d2, inv_eps, ob, r2, act, best, arg, first,
           b20, b21, b30, b31):
    """One ETDRK4 stage of one lane at the stage state ``(x, z)``, as the generic stepper
    evaluates it (``slow_constraints[_jac]``, ``fast``, ``fold_margin``).

    Returns the slow derivative ``k`` (after the split ``- B z``), the fast remainder
    ``(D z + r - D z) / eps``, ``B`` (computed here at the ``first`` stage, else passed
    through), the margin folded over the nine constraints where ``act``, and whether both angles
    are inside the argument reduction's range. ``first`` is a constant at every call site.
    """
    s1, c1, s2, c2, s12, c12 = _angles_lanes(x1, x2)
    b, ki, r, kw = p[P_B], p[P_KI], p[P_R], p[P_KW]
    dw1, dw2, m11, m12, m22, det = accel_scalars(x3, x4, motor_torque(ki, b, z1, x3),
                                                 motor_torque(ki, b, z2, x4), s1, s2, c2, s12, p)
    if first:  # B = df/dI, frozen over the sub-step (as slow_constraints_jac)
        b20, b21, b30, b31 = input_gain(ki / det, m11, m12, m22)
    g1 = motor_voltage_balance(u1, z1, x3, r, kw)
    g2 = motor_voltage_balance(u2, z2, x4, r, kw)
    best, arg = _fold_constraints(x1, x2, s1, c1, s12, c12, p, ob, r2, act, best, arg)
    ok = in_reduce_range(x1) & in_reduce_range(x2)
    return (x3, x4, dw1 - (b20 * z1 + b21 * z2), dw2 - (b30 * z1 + b31 * z2),
            (g1 - d1 * z1) * inv_eps, (g2 - d2 * z2) * inv_eps, b20, b21, b30, b31,
            best, arg, ok)


@njit_inline
def _stage_state(b1, b2, b3, b4, c1, c2, k1, k2, k3, k4, dz1, dz2, hh, cz, cw, cdz, cdw,
                 b20, b21, b30, b31):
    """A stage state of ETDRK4 from the base ``(b, c)`` (the sub-step's start, or the second
    stage's state for the fourth) and the increments ``(k, dz)``, as ``substep_inline``
    (:func:`sp_gym.integrate.etd_stage` per fast component, with the table's rows ``C_HALF``,
    ``C_HALF_B``, ``C_HALF_N``, ``C_HALF_N_B`` in ``cz``, ``cw``, ``cdz``, ``cdw``), its
    coupling into the slow part through ``B``."""
    z1, wz1 = etd_stage(cz[0], cw[0], cdz[0], cdw[0], c1, dz1)
    z2, wz2 = etd_stage(cz[1], cw[1], cdz[1], cdw[1], c2, dz2)
    x3 = (b3 + hh * k3) + (b20 * wz1 + b21 * wz2)
    x4 = (b4 + hh * k4) + (b30 * wz1 + b31 * wz2)
    return b1 + hh * k1, b2 + hh * k2, x3, x4, z1, z2


@njit_lanes
def step_batch_hold(Y, A, CTX, active, OUT, lane_ok, fallback):
    """:func:`step_batch` of the arm under a held input, lane-parallel (see the module doc).

    ``Y`` ``(N, 6)``, ``A`` ``(N, 2)``, ``CTX`` ``(N, L)`` and ``OUT`` ``(N, OUT_U + 2)`` as for
    the generic ``step_batch``; ``lane_ok[i]`` says env ``i`` may take the fast path (``eps > 0``,
    the common parameter vector). Sets ``fallback[i]`` for every active env that it did not
    step (its ``Y``, context and ``OUT`` rows untouched): run the generic ``step_batch`` on them.
    """
    n = Y.shape[0]
    # the block's struct-of-arrays buffers: state, input, the ETD table (row 2 r + i for the
    # table's row r, a C_* of sp_gym._layout, and component i), per-lane scalars, the margin
    ly = carray(stack_buffer(384), (N_Y, LANES))
    la = carray(stack_buffer(128), (N_U, LANES))
    lc = carray(stack_buffer(1536), (N_Z * N_COEF, LANES))
    lie = carray(stack_buffer(64), (LANES,))
    lh = carray(stack_buffer(64), (LANES,))
    lns = carray(stack_buffer(64), (LANES,))
    best = carray(stack_buffer(64), (LANES,))
    arg = carray(stack_buffer(64), (LANES,))
    bad = carray(stack_buffer(64), (LANES,))
    ob = carray(stack_buffer(10), (2 * MAX_OBSTACLES,))  # obstacle centres, +inf padded
    tr = carray(stack_buffer(256), (4, LANES))  # the end state's sin q1, cos q1, sin, cos q12
    # per-lane scratch of the scalar tail (the generic kernels on small arrays)
    xv = carray(stack_buffer(8), (8,))
    gv = carray(stack_buffer(8), (8,))
    zv = carray(stack_buffer(8), (8,))
    # the common parameters and fast diagonal, from the first fast-path env
    first = -1
    for g in range(n):
        if active[g] and lane_ok[g]:
            first = g
            break
    for g in range(n):
        fallback[g] = active[g] and not lane_ok[g]
    if first < 0:
        return
    o_p = int(CTX[first, HDR_P])
    o_d = int(CTX[first, HDR_DIAG])
    p = CTX[first, o_p:o_p + int(CTX[first, HDR_N_P])]
    d1, d2 = CTX[first, o_d], CTX[first, o_d + 1]
    n_obs = int(p[P_NOBS])
    for k in range(2 * MAX_OBSTACLES):
        ob[k] = p[P_C0 + k] if k < 2 * n_obs else math.inf
    r2 = p[P_RADIUS] * p[P_RADIUS]
    for b0 in range(0, n, LANES):
        # -- gather ----------------------------------------------------------------------------
        nmax = 0
        for e in range(LANES):
            g = b0 + e
            use = g < n and active[g] and lane_ok[g]
            best[e] = math.inf
            arg[e] = -1.0
            bad[e] = 0.0
            if use:
                ctx = CTX[g]
                for k in range(N_Y):
                    ly[k, e] = Y[g, k]
                la[0, e] = A[g, 0]
                la[1, e] = A[g, 1]
                o_c, w = int(ctx[HDR_COEF]), int(ctx[HDR_W])
                for r in range(N_COEF):
                    lc[N_Z * r, e] = ctx[o_c + r * w]
                    lc[N_Z * r + 1, e] = ctx[o_c + r * w + 1]
                lie[e] = 1.0 / ctx[HDR_EPS]
                ns = int(ctx[HDR_N_SUB])
                lns[e] = ns
                lh[e] = ctx[HDR_DT] / ns
                nmax = max(nmax, ns)
            else:  # a harmless idle lane
                for k in range(N_Y):
                    ly[k, e] = 0.0
                la[0, e] = 0.0
                la[1, e] = 0.0
                for r in range(N_Z * N_COEF):
                    lc[r, e] = 0.0
                lie[e] = 0.0
                lns[e] = 0.0
                lh[e] = 0.0
        for sub in range(nmax):
            # one ETDRK4 sub-step (as substep_inline) of every lane whose sub-step this is: one
            # straight-line loop body across the lanes, which the compiler vectorises
            for e in range(LANES):
                act = sub < lns[e]
                hh = 0.5 * lh[e]
                ie = lie[e]
                u1, u2 = la[0, e], la[1, e]
                q1, q2, w1, w2, i1, i2 = ly[0, e], ly[1, e], ly[2, e], ly[3, e], ly[4, e], ly[5, e]
                cz = (lc[N_Z * C_HALF, e], lc[N_Z * C_HALF + 1, e])
                cw = (lc[N_Z * C_HALF_B, e], lc[N_Z * C_HALF_B + 1, e])
                cdz = (lc[N_Z * C_HALF_N, e], lc[N_Z * C_HALF_N + 1, e])
                cdw = (lc[N_Z * C_HALF_N_B, e], lc[N_Z * C_HALF_N_B + 1, e])
                mb, ma = best[e], arg[e]
                (k11, k12, k13, k14, n11, n12, b20, b21, b30, b31, mb, ma, ok1) = _stage(
                    q1, q2, w1, w2, i1, i2, u1, u2, p, d1, d2, ie, ob, r2, act, mb, ma, True,
                    0.0, 0.0, 0.0, 0.0)
                a1, a2, a3, a4, a5, a6 = _stage_state(
                    q1, q2, w1, w2, i1, i2, k11, k12, k13, k14, n11, n12, hh, cz, cw, cdz, cdw,
                    b20, b21, b30, b31)
                (k21, k22, k23, k24, n21, n22, _, _, _, _, mb, ma, ok2) = _stage(
                    a1, a2, a3, a4, a5, a6, u1, u2, p, d1, d2, ie, ob, r2, act, mb, ma, False,
                    b20, b21, b30, b31)
                c1, c2, c3, c4, c5, c6 = _stage_state(
                    q1, q2, w1, w2, i1, i2, k21, k22, k23, k24, n21, n22, hh, cz, cw, cdz, cdw,
                    b20, b21, b30, b31)
                (k31, k32, k33, k34, n31, n32, _, _, _, _, mb, ma, ok3) = _stage(
                    c1, c2, c3, c4, c5, c6, u1, u2, p, d1, d2, ie, ob, r2, act, mb, ma, False,
                    b20, b21, b30, b31)
                d1_, d2_, d3_, d4_, d5_, d6_ = _stage_state(
                    a1, a2, a3, a4, a5, a6, 2.0 * k31 - k11, 2.0 * k32 - k12, 2.0 * k33 - k13,
                    2.0 * k34 - k14, 2.0 * n31 - n11, 2.0 * n32 - n12, hh, cz, cw, cdz, cdw,
                    b20, b21, b30, b31)
                (k41, k42, k43, k44, n41, n42, _, _, _, _, mb, ma, ok4) = _stage(
                    d1_, d2_, d3_, d4_, d5_, d6_, u1, u2, p, d1, d2, ie, ob, r2, act, mb, ma,
                    False, b20, b21, b30, b31)
                # combine (as substep_inline; B couples nothing into the angles' rows)
                z1n, wz1 = etd_combine(
                    lc[N_Z * C_EXP, e], lc[N_Z * C_EXP_B, e], lc[N_Z * C_N1, e],
                    lc[N_Z * C_N1_B, e], lc[N_Z * C_N23, e], lc[N_Z * C_N23_B, e],
                    lc[N_Z * C_N4, e], lc[N_Z * C_N4_B, e], i1, n11, n21, n31, n41)
                z2n, wz2 = etd_combine(
                    lc[N_Z * C_EXP + 1, e], lc[N_Z * C_EXP_B + 1, e], lc[N_Z * C_N1 + 1, e],
                    lc[N_Z * C_N1_B + 1, e], lc[N_Z * C_N23 + 1, e], lc[N_Z * C_N23_B + 1, e],
                    lc[N_Z * C_N4 + 1, e], lc[N_Z * C_N4_B + 1, e], i2, n12, n22, n32, n42)
                h6 = lh[e] / 6.0
                y1 = q1 + rk4_increment(h6, k11, k21, k31, k41)
                y2 = q2 + rk4_increment(h6, k12, k22, k32, k42)
                y3 = w1 + ((b20 * wz1 + b21 * wz2) + rk4_increment(h6, k13, k23, k33, k43))
                y4 = w2 + ((b30 * wz1 + b31 * wz2) + rk4_increment(h6, k14, k24, k34, k44))
                fine = (ok1 & ok2 & ok3 & ok4
                        & (abs(y1) < FLOAT32_MAX) & (abs(y2) < FLOAT32_MAX)
                        & (abs(y3) < FLOAT32_MAX) & (abs(y4) < FLOAT32_MAX)
                        & (abs(z1n) < FLOAT32_MAX) & (abs(z2n) < FLOAT32_MAX))
                bad[e] = 1.0 if (act & (not fine)) else bad[e]
                best[e] = mb
                arg[e] = ma
                ly[0, e] = y1 if act else q1
                ly[1, e] = y2 if act else q2
                ly[2, e] = y3 if act else w1
                ly[3, e] = y4 if act else w2
                ly[4, e] = z1n if act else i1
                ly[5, e] = z2n if act else i2
        # -- the end state's margins (as stage_margin) and its angles for the barrier ----------
        for e in range(LANES):
            act = lns[e] > 0.0
            q1, q2 = ly[0, e], ly[1, e]
            s1, c1, _, _, s12, c12 = _angles_lanes(q1, q2)
            tr[0, e], tr[1, e], tr[2, e], tr[3, e] = s1, c1, s12, c12
            best[e], arg[e] = _fold_constraints(q1, q2, s1, c1, s12, c12, p, ob, r2, act,
                                                best[e], arg[e])
            fine = in_reduce_range(q1) & in_reduce_range(q2)
            bad[e] = 1.0 if (act & (not fine)) else bad[e]
        # -- scatter, and the rest of the step's tail (as step and step_ctx) per lane ----------
        for e in range(LANES):
            g = b0 + e
            if g >= n or not (active[g] and lane_ok[g]):
                continue
            if bad[e] != 0.0:
                fallback[g] = True
                continue
            ctx = CTX[g]
            for k in range(N_Y):
                Y[g, k] = ly[k, e]
                xv[k] = ly[k, e]
            x = xv[:N_X]
            z = xv[N_X:N_Y]
            m, j = best[e], arg[e]
            u = A[g]
            hx = barrier_value_trig(x[0], x[1], x[2], x[3], p, tr[0, e], tr[1, e], tr[2, e],
                                    tr[3, e], gv)
            zt = zv[:N_Z]
            z_eq(x, u, p, zt)
            o_l, w = int(ctx[HDR_LYAP]), int(ctx[HDR_W])
            uq = fast_offset_energy(z, zt, ctx[o_l:o_l + N_Z * w].reshape((N_Z, w)), N_Z)
            o = int(ctx[HDR_OUT])
            ctx[o + OUT_MARGIN] = m
            ctx[o + OUT_ARGMIN] = j
            ctx[o + OUT_FINITE] = 1.0
            ctx[o + OUT_H] = hx
            ctx[o + OUT_V] = hx - uq
            for i in range(N_STATS):
                ctx[o + OUT_STATS + i] = 0.0
            for i in range(N_U):
                ctx[o + OUT_U + i] = u[i]
            for k in range(OUT_U + N_U):
                OUT[g, k] = ctx[o + k]


def lane_params_ok(CTX: np.ndarray) -> np.ndarray:
    """``lane_ok`` for :func:`step_batch_hold`: envs with ``eps > 0`` whose parameter vector and
    fast diagonal equal those of the first such env (and at most :data:`MAX_OBSTACLES`)."""
    ok = CTX[:, HDR_EPS] > 0.0
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return ok
    ref = CTX[idx[0]]
    o_p, o_d = int(ref[HDR_P]), int(ref[HDR_DIAG])
    n_p = int(ref[HDR_N_P])
    if int(ref[o_p + P_NOBS]) > MAX_OBSTACLES:
        return np.zeros_like(ok)
    for i in idx:
        c = CTX[i]
        if (int(c[HDR_P]) != o_p or int(c[HDR_DIAG]) != o_d
                or not np.array_equal(c[o_p:o_p + n_p], ref[o_p:o_p + n_p])
                or not np.array_equal(c[o_d:o_d + N_Z], ref[o_d:o_d + N_Z])):
            ok[i] = False
    return ok
