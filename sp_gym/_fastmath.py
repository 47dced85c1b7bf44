r"""Inlinable elementary functions for the compiled kernels (pure math, no gymnasium).

``math.sin`` and ``math.cos`` compile to calls into the C library (6-11 ns each here, opaque
to the optimiser); the arm needs four to six of them per model call and makes several model
calls per integrator stage. :func:`sincos` computes both with one argument reduction in about
25 flops (about 7 ns for the pair), is inlined into the caller and is
accurate to 2 units in the last place.

Method (as in fdlibm's ``__ieee754_rem_pio2`` and ``__kernel_sin``/``__kernel_cos``): Cody-Waite
reduction :math:`r = x - k\pi/2` with :math:`\pi/2` split into three parts whose leading two have
33 significant bits, so :math:`k \cdot` part is exact for :math:`|k| < 2^{20}`, then the
fdlibm minimax polynomials on :math:`|r| \le \pi/4` and the quadrant swap. Arguments beyond
:math:`|x| \ge 2^{19}\pi/2` (about 8e5 rad) and non-finite ones go to ``math.sin``/``math.cos``.
"""

from __future__ import annotations

import math

from sp_gym._jit import njit_inline

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11  # next 33 bits
_PIO2_3 = 2.02226624879595063154e-21  # pi/2 - _PIO2_1 - _PIO2_2
_REDUCE_LIMIT = 8.0e5

_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10

_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11


@njit_inline
def _sincos_reduced(x: float) -> tuple[float, float, float]:
    """``(sin r, cos r, k)`` with ``r = x - k pi/2``, ``|r| <= pi/4`` (valid for ``|x| < 8e5``)."""
    k = math.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    z = r * r
    s = r + z * r * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    poly = z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + poly)
    return s, c, k


@njit_inline
def sincos(x: float) -> tuple[float, float]:
    """``(sin(x), cos(x))`` to about 1 ulp, with one shared argument reduction."""
    if not abs(x) < _REDUCE_LIMIT:  # also NaN and inf
        return math.sin(x), math.cos(x)
    s, c, k = _sincos_reduced(x)
    q = int(k) & 3
    if q == 0:
        return s, c
    if q == 1:
        return c, -s
    if q == 2:
        return -s, -c
    return -c, s


@njit_inline
def sincos_lanes(x: float) -> tuple[float, float]:
    """:func:`sincos` without branches, for loops that the compiler vectorises across lanes.

    Bit-identical to :func:`sincos` for ``|x| < 8e5`` (the quadrant is chosen by selects on the
    float ``k mod 4`` instead of jumps on the integer); beyond that range, and for NaN or inf,
    the result is meaningless and the caller must check ``in_reduce_range(x)`` and fall back.
    """
    s, c, k = _sincos_reduced(x)
    q = k - 4.0 * math.floor(0.25 * k)  # k mod 4, exact in float
    swap = (q == 1.0) | (q == 3.0)  # no short circuit: no branch
    ss = c if swap else s
    cc = s if swap else c
    ss = -ss if q >= 2.0 else ss
    cc = -cc if ((q == 1.0) | (q == 2.0)) else cc
    return ss, cc


@njit_inline
def in_reduce_range(x: float) -> bool:
    """Whether :func:`sincos_lanes` is valid at ``x`` (``|x| < 8e5``; False for NaN and inf)."""
    return abs(x) < _REDUCE_LIMIT
