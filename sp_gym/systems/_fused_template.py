"""Template of the kernels a system may leave out: generated from its primitive kernels.

Instantiated once per system class by :func:`sp_gym.systems._fused.complete_kernels` (through
:mod:`sp_gym._codegen`, so the generated module is cached on disk like the steppers). Free names
bound per system: the primitives ``slow``, ``fast``, ``constraints``, ``jac_z`` (its
``slow_jac_z``) and ``given_values`` (its ``constraint_values`` where it writes one; else a
placeholder), the constants ``n_x``, ``n_c`` (number of constraints), ``HAVE_VALUES`` and
``COMPILED``, and the shared ``stack_matrix`` / ``py_stack_matrix`` (scratch without allocation).

Each generated kernel is the plain composition of the primitives, so its results are those of
calling them one after the other, bit for bit; a system overrides one where sharing work is
faster (the arm's trigonometry).
"""
# ruff: noqa: F821
# --- template body ---

scratch_matrix = stack_matrix if COMPILED else py_stack_matrix


@jit
def default_constraint_values(x, p, out):
    """``constraint_values`` from ``constraints`` (the gradients go to stack scratch)."""
    grad = scratch_matrix(n_c, n_x)
    constraints(x, p, out, grad)


cvals = given_values if HAVE_VALUES else default_constraint_values


@jit
def default_slow_constraints(x, z, u, p, out, cval):
    """``slow`` then ``constraint_values``."""
    slow(x, z, u, p, out)
    cvals(x, p, cval)


@jit
def default_slow_constraints_jac(x, z, u, p, out, cval, B):
    """``slow``, ``constraint_values`` then ``slow_jac_z``."""
    slow(x, z, u, p, out)
    cvals(x, p, cval)
    jac_z(x, p, B)


@jit
def default_fast_in_mode(z, x, u, p, z_ref, out):
    """``fast`` (a system without modes has one smooth mode)."""
    fast(z, x, u, p, out)
