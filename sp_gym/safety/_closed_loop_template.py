"""Template of a closed loop :math:`\\pi(x)` evaluated at every row of a batch of states.

Instantiated once per (system class, feedback kernel) by
:func:`sp_gym.safety.composite.closed_loop_kernels` (through :mod:`sp_gym._codegen`, cached on
disk). Free names bound: the system's ``z_eq`` and ``slow`` kernels and ``policy``, a stage
feedback kernel ``policy(x, z, a, p, params, u, stats)`` evaluated with ``z = 0`` and ``a = 0``
(a law that ignores both, e.g. a filter of a nominal on the reduced model). The rows are
evaluated in order, each call as :func:`~sp_gym.safety.composite.feedback_policy` makes it
from Python (the same ``params`` scratch, the same state sequence), so that the results are
those of the per-row Python loop, bit for bit.
"""
# ruff: noqa: F821
# --- template body ---


@jit
def reduced_rows(xs, p, params, z0, a0, u, stats, zbuf, out):
    """``out[i] = f(x, z_eq(x, pi(x)), pi(x))`` at ``x = xs[i]``: the reduced closed loop."""
    for i in range(xs.shape[0]):
        x = xs[i]
        policy(x, z0, a0, p, params, u, stats)
        z_eq(x, u, p, zbuf)
        slow(x, zbuf, u, p, out[i])


@jit
def zeq_jacobian_rows(xs, steps, fd_step, p, params, z0, a0, u, stats, xp, zbuf, jacs):
    """``jacs[i]``: :math:`\\nabla z^{eq}_\\pi` at ``xs[i]`` by central differences, column
    ``k`` from ``xs[i] +- steps[k]`` (``steps[k]``: ``fd_step`` times the ``k``-th unit vector)."""
    n_x, n_z = xs.shape[1], zbuf.shape[0]
    for i in range(xs.shape[0]):
        x, jac = xs[i], jacs[i]
        for k in range(n_x):
            for j in range(n_x):
                xp[j] = x[j] + steps[k, j]
            policy(xp, z0, a0, p, params, u, stats)
            z_eq(xp, u, p, zbuf)
            for j in range(n_z):
                jac[j, k] = zbuf[j]
            for j in range(n_x):
                xp[j] = x[j] - steps[k, j]
            policy(xp, z0, a0, p, params, u, stats)
            z_eq(xp, u, p, zbuf)
            for j in range(n_z):
                jac[j, k] -= zbuf[j]
                jac[j, k] /= 2 * fd_step
