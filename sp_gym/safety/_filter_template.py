"""Template of the compiled CBF stage feedback (see :mod:`sp_gym._codegen`).

Free names: the system's ``reduced_affine`` kernel, the ``barrier`` and ``nominal`` kernels,
the dimensions ``n_x``, ``n_u``, the decorator ``jit``, and from :mod:`sp_gym.safety.filters`
``apply_filter`` and the ``_FP_*`` parameter offsets.
"""
# ruff: noqa: F821
# --- template body ---
@jit
def kernel(x, z, a, p, fp, u_out, stats):
    """Stage feedback: nominal, then the CBF filter on the reduced model at ``x``."""
    alpha, eta, sigma, method = fp[_FP_ALPHA], fp[_FP_ETA], fp[_FP_SIGMA], int(fp[_FP_METHOD])
    n_nom = int(fp[_FP_NNOM])
    nom = fp[_FP_HEAD:_FP_HEAD + n_nom]
    o = _FP_HEAD + n_nom
    f0 = fp[o:o + n_x]
    o += n_x
    gmat = fp[o:o + n_x * n_u].reshape((n_x, n_u))
    o += n_x * n_u
    grad = fp[o:o + n_x]
    o += n_x
    ud = fp[o:o + n_u]
    o += n_u
    b = fp[o:o + n_u]
    nominal(x, a, p, nom, ud)
    reduced_affine(x, p, f0, gmat)
    h = barrier(x, p, grad)
    av = alpha * h - eta
    for i in range(n_x):
        av += grad[i] * f0[i]
    for j in range(n_u):
        acc = 0.0
        for i in range(n_x):
            acc += gmat[i, j] * grad[i]
        b[j] = acc
    status, corr = apply_filter(av, b, ud, method, sigma, u_out)
    stats[0] += 1.0  # STAT_EVALS
    if status >= 1:
        stats[status] += 1.0  # STAT_INTERVENED, STAT_INFEASIBLE, STAT_FALLBACK
    stats[4] = max(stats[4], corr)  # STAT_MAX_CORRECTION
