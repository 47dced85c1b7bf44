"""Template of a system's kernels evaluated at every row of a batch of states, in one call.

Instantiated once per system class by :func:`sp_gym.safety.composite.row_kernels` (through
:mod:`sp_gym._codegen`, cached on disk like the steppers). Free names bound per system: its
``barrier`` and ``slow_jac_z`` kernels. Each loop calls the kernel row after row on views of
the caller's arrays, so that its results are those of calling the kernel from Python on each
row, bit for bit, without the cost of one Python call per row (the sampled suprema of Theorem
1's constants take tens of thousands of rows).
"""
# ruff: noqa: F821
# --- template body ---


@jit
def barrier_rows(xs, p, h, grads):
    """``h[i] = barrier(xs[i])`` with its gradient into ``grads[i]``, for every row."""
    for i in range(xs.shape[0]):
        h[i] = barrier(xs[i], p, grads[i])


@jit
def slow_jac_z_rows(xs, p, jacs):
    """``jacs[i] = slow_jac_z(xs[i])`` (:math:`\\partial f/\\partial z`), for every row."""
    for i in range(xs.shape[0]):
        slow_jac_z(xs[i], p, jacs[i])
