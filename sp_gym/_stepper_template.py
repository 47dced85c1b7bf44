"""Template of the compiled stepper (instantiated by :func:`sp_gym._codegen.instantiate`).

Not imported directly. Each (system, feedback law) pair gets its own instance in which the free
names below are bound: the system kernels ``slow``, ``fast``, ``z_eq``, ``cvals`` (constraint
values), ``slow_cv`` (both at once), ``slow_cv_jac`` (with ``jac_z`` too), ``project``,
``jac_z``, ``switch``, ``fast_mode``, ``barrier``, the feedback kernel ``fb``, the dimensions
``n_x``, ``n_z``, ``n_u``, ``has_modes`` (whether ``switch`` is a system's own, not
``always_smooth``: without modes the kink location below is left out of the compiled code,
with the separate ``substep`` it alone calls, about 7 s of a cold start), the decorators
``jit`` and ``jit_inline`` and ``unliteral``. The
body imports the context's layout (header slots ``HDR_*``, output slots ``OUT_*``, the ETD
table's rows ``C_*`` and the scratch rows ``W_*``) from :mod:`sp_gym._layout` and the ETDRK4
helpers from :mod:`sp_gym.integrate` (the lane stepper calls the same ones). A cacheable instance
is a generated module file, so numba's on-disk cache works for it (closures are never cached).
"""
# ruff: noqa: F821
# --- template body ---
from sp_gym._layout import (
    A_ATOL,
    A_H_LAST,
    A_RTOL,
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
    N_STATS,
    OUT_ARGMIN,
    OUT_FINITE,
    OUT_H,
    OUT_MARGIN,
    OUT_STATS,
    OUT_U,
    OUT_V,
    W_COEF,
    W_F1,
    W_FM,
    W_FS,
    W_G1,
    W_GRAD,
    W_KX1,
    W_KX2,
    W_KX3,
    W_KX4,
    W_KZ1,
    W_KZ2,
    W_KZ3,
    W_KZ4,
    W_U1,
    W_UM,
    W_WZ,
    W_X0,
    W_XA,
    W_XM,
    W_XS,
    W_Z0,
    W_ZA,
    W_ZEQ,
    W_ZKINK,
    W_ZM,
    W_ZS,
    W_ZT,
)
from sp_gym.integrate import (
    FLOAT32_MAX,
    etd_coefficients,
    etd_combine,
    etd_stage,
    fast_offset_energy,
    rk4_increment,
)


@jit_inline
def fold_margin(cval, best, arg):
    """The running minimum ``(best, arg)`` of the constraint values seen, updated by ``cval``."""
    for j in range(cval.shape[0]):
        if cval[j] < best:
            best = cval[j]
            arg = j
    return best, arg


@jit_inline
def stage_margin(xs, p, cval, best, arg):
    cvals(xs, p, cval)
    return fold_margin(cval, best, arg)


@jit_inline
def substep_inline(x, z, a, eps, h, coef, diag, p, fp, stats, u, cval, work, bmat, best, arg,
            have_k1, frozen, z_ref):
    """One ETDRK4 sub-step of length ``h`` in place; the final ``z`` is *not* projected.

    Inlined into :func:`step`'s main path: a numba call passes every array as a struct of about
    seven words on the stack, and the five calls per step cost about 9% of the arm's step.

    With ``have_k1`` the first stage reuses the feedback and full derivatives cached at
    ``(x, z)`` in the work rows ``W_F1``, ``W_G1``, ``W_U1`` (first same as last).
    """
    stiff = eps > 0.0
    inv_eps = 1.0 / eps if stiff else 0.0
    f1c, g1c, u1c = work[W_F1, :n_x], work[W_G1, :n_z], work[W_U1, :n_u]
    kx1, kx2, kx3, kx4 = work[W_KX1, :n_x], work[W_KX2, :n_x], work[W_KX3, :n_x], work[W_KX4, :n_x]
    kz1, kz2, kz3, kz4 = work[W_KZ1, :n_z], work[W_KZ2, :n_z], work[W_KZ3, :n_z], work[W_KZ4, :n_z]
    xs, zs = work[W_XS, :n_x], work[W_ZS, :n_z]
    xa, za = work[W_XA, :n_x], work[W_ZA, :n_z]
    wz = work[W_WZ, :n_z]
    if stiff and have_k1:
        jac_z(x, p, bmat)  # B frozen over the sub-step (else: with the first stage)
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
                    zs[i], wz[i] = etd_stage(coef[C_HALF, i], coef[C_HALF_B, i],
                                             coef[C_HALF_N, i], coef[C_HALF_N_B, i], z[i], kzp[i])
        else:
            for i in range(n_x):
                xs[i] = xa[i] + 0.5 * h * (2.0 * kx3[i] - kx1[i])
            if stiff:
                for i in range(n_z):
                    zs[i], wz[i] = etd_stage(coef[C_HALF, i], coef[C_HALF_B, i],
                                             coef[C_HALF_N, i], coef[C_HALF_N_B, i], za[i],
                                             2.0 * kz3[i] - kz1[i])
        if stiff and s > 0:
            for i in range(n_x):
                acc = 0.0
                for j in range(n_z):
                    acc += bmat[i, j] * wz[j]
                xs[i] += acc
            if not frozen:
                project(zs, p)
        # -- the nonlinear remainder N at the stage (and, for s > 0, the stage's margins) ----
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
            if not stiff:
                z_eq(xs, u, p, zs)
            if stiff and s == 0:
                slow_cv_jac(xs, zs, u, p, kx, cval, bmat)
            else:
                slow_cv(xs, zs, u, p, kx, cval)
            best, arg = fold_margin(cval, best, arg)
            if stiff:
                if frozen:
                    fast_mode(zs, xs, u, p, z_ref, kz)
                else:
                    fast(zs, xs, u, p, kz)
        if stiff:
            for i in range(n_x):
                acc = 0.0
                for j in range(n_z):
                    acc += bmat[i, j] * zs[j]
                kx[i] -= acc
            for i in range(n_z):
                kz[i] = (kz[i] - diag[i] * zs[i]) * inv_eps
    # -- combine ---------------------------------------------------------------------------
    if stiff:
        for i in range(n_z):
            z[i], wz[i] = etd_combine(coef[C_EXP, i], coef[C_EXP_B, i], coef[C_N1, i],
                                      coef[C_N1_B, i], coef[C_N23, i], coef[C_N23_B, i],
                                      coef[C_N4, i], coef[C_N4_B, i], z[i], kz1[i], kz2[i],
                                      kz3[i], kz4[i])
    h6 = h / 6.0
    for i in range(n_x):
        acc = 0.0
        if stiff:
            for j in range(n_z):
                acc += bmat[i, j] * wz[j]
        x[i] += acc + rk4_increment(h6, kx1[i], kx2[i], kx3[i], kx4[i])
    return best, arg


@jit
def substep(x, z, a, eps, h, coef, diag, p, fp, stats, u, cval, work, bmat, best, arg,
            have_k1, frozen, z_ref):
    """:func:`substep_inline` as a called function (the rare kink-location path: inlining it
    there too would multiply the compile time)."""
    return substep_inline(x, z, a, eps, h, coef, diag, p, fp, stats, u, cval, work, bmat, best,
                          arg, have_k1, frozen, z_ref)


@jit
def cache_k1(x, z, a, eps, p, fp, stats, u, cval, work):
    """Feedback and full derivatives at ``(x, z)`` into the first-stage cache (``W_F1``,
    ``W_G1``, ``W_U1``).

    Also leaves the constraint values at ``x`` in ``cval`` (folded in if the sub-step is accepted).
    """
    f1c, g1c, u1c, zs = work[W_F1, :n_x], work[W_G1, :n_z], work[W_U1, :n_u], work[W_ZEQ, :n_z]
    fb(x, z, a, p, fp, u, stats)
    for i in range(n_u):
        u1c[i] = u[i]
    if eps > 0.0:
        slow_cv(x, z, u, p, f1c, cval)
        fast(z, x, u, p, g1c)
    else:
        z_eq(x, u, p, zs)
        slow_cv(x, zs, u, p, f1c, cval)


@jit
def step(x, z, a, eps, dt, n_sub, coef, diag, p, fp, stats, u, cval, work, bmat, adapt):
    """Advance ``(x, z)`` in place over ``dt``; return ``(min_margin, argmin, finite)``.

    ``work`` is the ``(N_WORK, W)`` scratch (rows ``W_*``) with ``W >= max(n_x, n_z, n_u)``,
    ``bmat`` an ``(n_x, n_z)`` scratch; ``u`` ``(n_u,)`` receives the feedback at the final
    state; ``cval`` ``(n_c,)`` is scratch. ``coef`` is the table of :func:`etd_coefficients`
    for the sub-step ``dt / n_sub``.

    ``adapt = [rtol, atol, h_last]``: with ``rtol > 0`` the sub-step is adapted (never longer
    than ``dt / n_sub``) by the embedded third-order estimate of classical RK4,
    :math:`\\tfrac h6\\|N_x(y_{n+1}) - N_x(Y_4)\\|` in the slow components (``N_x`` the
    remainder with the sub-step's frozen ``B``), whose last evaluation is reused as the next
    sub-step's first (first same as last), and by the midpoint defect of the cubic Hermite
    interpolant of ``x`` (one more evaluation per sub-step), which sees a sharp change of the
    feedback inside the sub-step that the end-point comparison misses. A state-feedback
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
    rtol, atol = adapt[A_RTOL], adapt[A_ATOL]
    adaptive = rtol > 0.0
    x0, z0 = work[W_X0, :n_x], work[W_Z0, :n_z]
    f1c, g1c, kx4, kz4 = work[W_F1, :n_x], work[W_G1, :n_z], work[W_KX4, :n_x], work[W_KZ4, :n_z]
    coef_t = work[W_COEF:W_COEF + N_COEF, :n_z]
    h_coef = -1.0  # the sub-step that coef_t currently holds
    # the margins are folded in at every evaluated stage (the first stage of a sub-step is its
    # start), from the first-stage cache of an accepted adaptive sub-step, and at the end
    best, arg = math.inf, unliteral(-1)  # plain types: one specialisation of substep
    no, yes = unliteral(False), unliteral(True)
    h = h_max
    if adaptive and 0.0 < adapt[A_H_LAST] < h_max:
        h = adapt[A_H_LAST]
    h_min = dt * 1e-7
    t = 0.0
    have_k1 = no
    fac = 1.0
    while t < dt * (1.0 - 1e-12):
        h = min(h, dt - t)
        if abs(h - h_max) <= 1e-12 * h_max:
            # a last sub-step shortened only by the round-off of t (e.g. 8 x 0.01/8) keeps the
            # full length and so the precomputed table (instead of new phi functions per step)
            h = h_max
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
        # Where the start is inside a smooth mode (d0 > 0), the sub-step integrates that mode
        # (no projection at the stages), so that a kink inside it shows as a sign change of the
        # switching function: with the projection at every stage the multiplier of a projected
        # flow stopped at 0 and the kink went unnoticed (one-step error 4.6e-5 on the plant).
        # Without modes (always_smooth) the two flows are the same function.
        b1, a1 = substep_inline(x, z, a, eps, h, c, diag, p, fp, stats, u, cval, work, bmat,
                                best, arg, have_k1, d0 > 0.0, z0)
        d1 = switch(z, x, z0, p)
        # (has_modes is a compile-time constant: numba prunes this branch before typing it)
        if has_modes and stiff and d0 > 0.0 and d1 < 0.0:
            # Locate the kink: theta in (0, 1) with switch(z(theta h)) = 0, integrating the trial
            # sub-steps in the smooth mode of the start (no projection, no mode change inside),
            # so that the switching function is a smooth function of theta.
            zm = work[W_ZKINK, :n_z]
            for i in range(n_z):
                zm[i] = z0[i]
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
                        work, bmat, best, arg, no, yes, zm)
                f_t = switch(z, x, zm, p)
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
                                work, bmat, best, arg, no, yes, zm)
            project(z, p)
            etd_coefficients(diag, eps, (1.0 - theta) * h, coef_t)
            best, arg = substep(x, z, a, eps, (1.0 - theta) * h, coef_t, diag, p, fp, stats,
                                u, cval, work, bmat, best, arg, no, no, z0)
            h_coef = -1.0
            if stiff:
                project(z, p)
            have_k1 = no
        else:
            if stiff:
                project(z, p)
            if adaptive:
                cache_k1(x, z, a, eps, p, fp, stats, u, cval, work)
                err = 0.0
                for i in range(n_x):
                    # remainder N_x at y_{n+1} with the sub-step's frozen B, against k4
                    r5 = f1c[i]
                    if stiff:
                        for j in range(n_z):
                            r5 -= bmat[i, j] * z[j]
                    sc = atol + rtol * max(abs(x[i]), abs(x0[i]))
                    e = h / 6.0 * abs(r5 - kx4[i]) / sc
                    err = max(err, e)
                # scratch of the midpoint defect below (the stage rows are free by now)
                kx1, kz1 = work[W_KX1, :n_x], work[W_KZ1, :n_z]
                xm, zm = work[W_XM, :n_x], work[W_ZM, :n_z]
                fm, um = work[W_FM, :n_x], work[W_UM, :n_u]
                fs = work[W_FS, :n_x]
                if stiff:
                    # fast components: the remainder's change weighted by its ETDRK4 weight
                    # (h/6 where non-stiff; about eps/|D| where stiff, i.e. the change of the
                    # quasi-steady state itself)
                    for i in range(n_z):
                        r5 = (g1c[i] - diag[i] * z[i]) / eps
                        sc = atol + rtol * max(abs(z[i]), abs(z0[i]))
                        e = abs(c[C_N4, i]) * abs(r5 - kz4[i]) / sc
                        err = max(err, e)
                        # the fast state at h/2 for the defect: the exact linear response to
                        # the remainder interpolated linearly between the ends (kz1, r5)
                        zm[i] = (c[C_HALF, i] * z0[i] + c[C_HALF_N, i] * kz1[i]
                                 + c[C_HALF_N_B, i] * (r5 - kz1[i]) / h)
                # Midpoint defect of the cubic Hermite interpolant of x through both ends (one
                # more evaluation): the estimate above compares two evaluations at the end of
                # the sub-step and misses a sharp change of the feedback inside it (a filter
                # engaging), whose error it underestimated twenty-fold and more. For smooth
                # solutions h * defect is O(h^5), the order of RK4's own local error.
                for i in range(n_x):
                    acc = kx1[i]
                    if stiff:
                        for j in range(n_z):
                            acc += bmat[i, j] * z0[j]
                    fs[i] = acc
                    xm[i] = 0.5 * (x0[i] + x[i]) + 0.125 * h * (acc - f1c[i])
                fb(xm, zm, a, p, fp, um, stats)
                if not stiff:
                    z_eq(xm, um, p, zm)
                slow(xm, zm, um, p, fm)
                for i in range(n_x):
                    pm = 1.5 * (x[i] - x0[i]) / h - 0.25 * (fs[i] + f1c[i])
                    sc = atol + rtol * max(abs(x[i]), abs(x0[i]))
                    err = max(err, h * abs(fm[i] - pm) / sc)
                if not math.isfinite(err):
                    err = 1e10
                fac = 4.0 if err <= 0.0 else min(4.0, max(0.2, 0.9 / math.sqrt(math.sqrt(err))))
                if err > 1.0 and h > h_min:
                    for i in range(n_x):
                        x[i] = x0[i]
                    for i in range(n_z):
                        z[i] = z0[i]
                    h = max(h * fac, h_min)
                    have_k1 = no
                    continue
                have_k1 = yes
            best, arg = b1, a1
            if have_k1:  # the margins at the new state, from cache_k1
                best, arg = fold_margin(cval, best, arg)
        t += h
        if adaptive:
            h = min(h * fac, h_max)
        if not have_k1 and t >= dt * (1.0 - 1e-12):  # the end state (else: the next start)
            best, arg = stage_margin(x, p, cval, best, arg)
        finite = True
        for i in range(n_x):
            if not abs(x[i]) < FLOAT32_MAX:
                finite = False
        for i in range(n_z):
            if not abs(z[i]) < FLOAT32_MAX:
                finite = False
        if not finite:
            return best, arg, False
    if adaptive:
        adapt[A_H_LAST] = h
    if have_k1:
        u1c = work[W_U1, :n_u]
        for i in range(n_u):
            u[i] = u1c[i]
    else:
        fb(x, z, a, p, fp, u, stats)
    if not stiff:
        z_eq(x, u, p, z)
    finite = True
    for i in range(n_z):
        if not abs(z[i]) < FLOAT32_MAX:
            finite = False
    return best, arg, finite


@jit
def step_ctx(y, a, ctx):
    """:func:`step` on a packed state ``y = (x, z)`` and context ``ctx`` (see :class:`Layout`).

    Writes ``[min_margin, argmin, finite, h(x), V(x, z), stats..., u...]`` into the output
    block of ``ctx`` and returns ``finite``. ``V = h(x) - (z - z_eq(x, u))^T P (z - z_eq(x, u))``
    is the composite barrier evaluated with the applied input ``u`` at the final state.
    """
    eps, dt, n_sub = ctx[HDR_EPS], ctx[HDR_DT], int(ctx[HDR_N_SUB])
    o_coef, o_diag, o_p, n_p = (int(ctx[HDR_COEF]), int(ctx[HDR_DIAG]), int(ctx[HDR_P]),
                                int(ctx[HDR_N_P]))
    o_fp, n_fp, o_out, o_work = (int(ctx[HDR_FP]), int(ctx[HDR_N_FP]), int(ctx[HDR_OUT]),
                                 int(ctx[HDR_WORK]))
    o_bmat, o_cval, o_lyap, n_c = (int(ctx[HDR_BMAT]), int(ctx[HDR_CVAL]), int(ctx[HDR_LYAP]),
                                   int(ctx[HDR_N_C]))
    w = int(ctx[HDR_W])
    x = y[:n_x]
    z = y[n_x:n_x + n_z]
    # work, coef, bmat and lyap: consecutive row blocks of one (rows, w) block (see Layout)
    r_coef, r_bmat, r_lyap = (o_coef - o_work) // w, (o_bmat - o_work) // w, (o_lyap - o_work) // w
    mat = ctx[o_work:o_work + (r_lyap + n_z) * w].reshape((r_lyap + n_z, w))
    work = mat[:r_coef]
    coef = mat[r_coef:r_coef + N_COEF, :n_z]
    bmat = mat[r_bmat:r_bmat + n_x, :n_z]
    lyap = mat[r_lyap:r_lyap + n_z, :n_z]
    diag = ctx[o_diag:o_diag + n_z]
    p = ctx[o_p:o_p + n_p]
    fp = ctx[o_fp:o_fp + n_fp]
    out = ctx[o_out:o_out + OUT_U + n_u]
    stats = out[OUT_STATS:OUT_STATS + N_STATS]
    u = out[OUT_U:OUT_U + n_u]
    cval = ctx[o_cval:o_cval + n_c]
    for i in range(N_STATS):
        stats[i] = 0.0
    adapt = ctx[HDR_RTOL:ADAPT_H_LAST + 1]  # [rtol, atol, h_last]
    m, j, ok = step(x, z, a, eps, dt, n_sub, coef, diag, p, fp, stats, u, cval, work, bmat,
                    adapt)
    out[OUT_MARGIN] = m
    out[OUT_ARGMIN] = j
    out[OUT_FINITE] = 1.0 if ok else 0.0
    hx = barrier(x, p, work[W_GRAD, :n_x])
    zt = work[W_ZT, :n_z]
    z_eq(x, u, p, zt)
    uq = fast_offset_energy(z, zt, lyap, n_z)
    out[OUT_H] = hx
    out[OUT_V] = hx - uq
    return ok


@jit
def step_batch(Y, A, CTX, active, OUT):
    """Batched :func:`step_ctx` over the leading axis (per-env ``eps`` in each context).

    ``active[i] == False`` skips env ``i`` (e.g. an episode that already ended). Each stepped
    env's output block is copied to its row of ``OUT`` ``(N, OUT_U + n_u)`` while it is in
    cache: the caller then copies one contiguous block instead of gathering one row per env
    about 2 kB apart (for 4096 envs, 27 us instead of 94 us of a 3 ms two-process step).
    """
    n_out = OUT_U + n_u
    for e in range(Y.shape[0]):
        if active[e]:
            step_ctx(Y[e], A[e], CTX[e])
            o = int(CTX[e, HDR_OUT])  # the output block's offset
            for k in range(n_out):
                OUT[e, k] = CTX[e, o + k]
