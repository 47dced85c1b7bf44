"""Template of the compiled CBF stage feedback (see :mod:`sp_gym._codegen`).

Free names: the system's ``reduced_affine`` kernel, the ``barrier`` and ``nominal`` kernels,
``model_barrier`` (the system's ``reduced_affine_barrier``, both at once, used by
``kernel_fused``), the dimensions ``n_x``, ``n_u``, the decorators ``jit`` and ``jit_inline``,
and from :mod:`sp_gym.safety.filters` ``apply_filter_bounded``. The parameter block's ``FP_*``
offsets and the statistics' ``STAT_*`` slots are imported from :mod:`sp_gym._layout` below.
"""
# ruff: noqa: F821
# --- template body ---
from sp_gym._layout import (
    FP_ALPHA,
    FP_BOUNDED,
    FP_ETA,
    FP_HEAD,
    FP_METHOD,
    FP_N_NOM,
    FP_SIGMA,
    STAT_EVALS,
    STAT_MAX_CORRECTION,
    STAT_OF_STATUS,
    STATUS_SOLVED,
)


@jit_inline
def _views(fp):
    """The nominal's parameters, the input bounds and the scratch vectors packed in ``fp``."""
    n_nom = int(fp[FP_N_NOM])
    nom = fp[FP_HEAD:FP_HEAD + n_nom]
    o = FP_HEAD + n_nom
    lo = fp[o:o + n_u]
    o += n_u
    hi = fp[o:o + n_u]
    o += n_u
    f0 = fp[o:o + n_x]
    o += n_x
    gmat = fp[o:o + n_x * n_u].reshape((n_x, n_u))
    o += n_x * n_u
    grad = fp[o:o + n_x]
    o += n_x
    ud = fp[o:o + n_u]
    o += n_u
    b = fp[o:o + n_u]
    o += n_u
    t = fp[o:o + n_u]
    return nom, f0, gmat, grad, ud, b, lo, hi, t


@jit_inline
def _filter(h, f0, gmat, grad, ud, b, lo, hi, t, fp, u_out, stats):
    """The affine condition from ``h``, its gradient and the reduced model; the filter."""
    alpha, eta, sigma, method = fp[FP_ALPHA], fp[FP_ETA], fp[FP_SIGMA], int(fp[FP_METHOD])
    av = alpha * h - eta
    for i in range(n_x):
        av += grad[i] * f0[i]
    for j in range(n_u):
        acc = 0.0
        for i in range(n_x):
            acc += gmat[i, j] * grad[i]
        b[j] = acc
    status, corr = apply_filter_bounded(av, b, ud, method, sigma, fp[FP_BOUNDED] != 0.0, lo, hi,
                                        t, u_out)
    stats[STAT_EVALS] += 1.0
    if status != STATUS_SOLVED:
        stats[STAT_OF_STATUS[status]] += 1.0
    stats[STAT_MAX_CORRECTION] = max(stats[STAT_MAX_CORRECTION], corr)


@jit
def kernel(x, z, a, p, fp, u_out, stats):
    """Stage feedback: nominal, then the CBF filter on the reduced model at ``x``."""
    nom, f0, gmat, grad, ud, b, lo, hi, t = _views(fp)
    nominal(x, a, p, nom, ud)
    reduced_affine(x, p, f0, gmat)
    h = barrier(x, p, grad)
    _filter(h, f0, gmat, grad, ud, b, lo, hi, t, fp, u_out, stats)


@jit
def kernel_fused(x, z, a, p, fp, u_out, stats):
    """:func:`kernel` with the reduced model and the barrier from one ``model_barrier`` call
    (bit-identical; the system's default barrier only)."""
    nom, f0, gmat, grad, ud, b, lo, hi, t = _views(fp)
    nominal(x, a, p, nom, ud)
    h = model_barrier(x, p, f0, gmat, grad)
    _filter(h, f0, gmat, grad, ud, b, lo, hi, t, fp, u_out, stats)
