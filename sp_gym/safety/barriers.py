r"""Constraint functions, the high-order CBF lift and log-sum-exp aggregation (pure math).

Notation follows the paper: the safe set is :math:`S_x = \{x : \bar h_j(x) \ge 0\ \forall j\}`.
For a constraint of relative degree two in a mechanical state :math:`x = (q, \omega)` the HOCBF
lift is

.. math:: h_j(q, \omega) = \nabla \bar h_j(q)^\top \omega + \gamma \bar h_j(q),

and the constraints are aggregated into one smooth barrier by the log-sum-exp soft minimum

.. math:: h(x) = -\tfrac{1}{\rho} \ln \sum_j e^{-\rho h_j(x)},

which satisfies :math:`\min_j h_j - \ln(N_c)/\rho \le h \le \min_j h_j`, so :math:`h \ge 0`
implies every :math:`h_j \ge 0`. All functions here are compiled kernels on float64 arrays and
write their results into caller-provided output arrays (no allocation on the hot path).
"""

from __future__ import annotations

import math

import numpy as np

from sp_gym._jit import njit, njit_inline


@njit
def soft_min(values: np.ndarray, grads: np.ndarray, rho: float, grad_out: np.ndarray) -> float:
    r"""Log-sum-exp soft minimum :math:`-\frac1\rho \ln\sum_j e^{-\rho v_j}` and its gradient.

    Computed around the hard minimum ``m = min_j v_j`` as
    ``m - ln(sum_j exp(-rho (v_j - m))) / rho``: every exponent is ``<= 0`` and the sum is ``>= 1``,
    so it neither overflows nor takes ``log(0)`` for any finite ``rho * v``.

    Args:
        values: ``(N_c,)`` constraint values :math:`h_j`.
        grads: ``(N_c, n)`` their gradients.
        rho: sharpness :math:`\rho > 0`.
        grad_out: ``(n,)`` output, the gradient :math:`\sum_j w_j \nabla h_j` with softmax weights
            :math:`w_j = e^{-\rho h_j} / \sum_k e^{-\rho h_k}`.

    Returns:
        The soft minimum.
    """
    n_c = values.shape[0]
    m = values[0]
    for j in range(1, n_c):
        m = min(m, values[j])
    total = 0.0
    for j in range(n_c):
        total += math.exp(-rho * (values[j] - m))
    for k in range(grad_out.shape[0]):
        grad_out[k] = 0.0
    for j in range(n_c):
        w = math.exp(-rho * (values[j] - m)) / total
        for k in range(grad_out.shape[0]):
            grad_out[k] += w * grads[j, k]
    return m - math.log(total) / rho


@njit
def soft_min_value(values: np.ndarray, rho: float) -> float:
    """Value-only :func:`soft_min` (same stable formula)."""
    m = values[0]
    for j in range(1, values.shape[0]):
        m = min(m, values[j])
    total = 0.0
    for j in range(values.shape[0]):
        total += math.exp(-rho * (values[j] - m))
    return m - math.log(total) / rho


@njit
def hocbf_lift(
    hbar: np.ndarray,
    grad_hbar: np.ndarray,
    hess_hbar: np.ndarray,
    w: np.ndarray,
    gamma: float,
    h_out: np.ndarray,
    grad_out: np.ndarray,
) -> None:
    r"""Relative-degree-two lift :math:`h_j = \nabla\bar h_j(q)^\top\omega + \gamma\bar h_j(q)`.

    Args:
        hbar: ``(N_c,)`` values :math:`\bar h_j(q)`.
        grad_hbar: ``(N_c, n_q)`` gradients :math:`\nabla_q \bar h_j`.
        hess_hbar: ``(N_c, n_q, n_q)`` Hessians :math:`\nabla_q^2 \bar h_j`.
        w: ``(n_q,)`` velocities :math:`\omega = \dot q`.
        gamma: :math:`\gamma > 0`.
        h_out: ``(N_c,)`` output :math:`h_j`.
        grad_out: ``(N_c, 2 n_q)`` output: gradient in :math:`(q, \omega)`,
            :math:`[\nabla_q^2\bar h_j\,\omega + \gamma\nabla_q\bar h_j,\ \nabla_q\bar h_j]`.
    """
    n_c, n_q = grad_hbar.shape
    for j in range(n_c):
        acc = gamma * hbar[j]
        for a in range(n_q):
            acc += grad_hbar[j, a] * w[a]
            s = gamma * grad_hbar[j, a]
            for b in range(n_q):
                s += hess_hbar[j, a, b] * w[b]
            grad_out[j, a] = s
            grad_out[j, n_q + a] = grad_hbar[j, a]
        h_out[j] = acc


#: Exponent beyond which a log-sum-exp term is dropped: e^-40 < 5e-18 relative to the minimum's
#: weight (which is 1), i.e. below float64 resolution, so dropping it changes nothing.
SOFT_MIN_CUTOFF = 40.0


@njit_inline
def soft_min_update(m: float, s: float, v: float, rho: float) -> tuple[float, float, float, float]:
    r"""One step of a streaming (allocation-free) :func:`soft_min`.

    The running state is the hard minimum ``m`` so far, ``s = sum_j exp(-rho (v_j - m))`` and a
    weighted gradient sum ``G = sum_j exp(-rho (v_j - m)) grad v_j``. Start from
    ``m = inf, s = 0, G = 0``. Pushing ``v`` returns ``(m', s', a, b)``; the caller updates
    ``G' = a G + b grad v``. At the end the soft minimum is ``m - ln(s) / rho`` with gradient
    ``G / s``. Every exponent is ``<= 0``, so nothing overflows.
    """
    if v < m:
        d = rho * (m - v)
        a = math.exp(-d) if d < SOFT_MIN_CUTOFF else 0.0
        return v, s * a + 1.0, a, 1.0
    d = rho * (v - m)
    if d >= SOFT_MIN_CUTOFF:  # weight < 1e-17 of the minimum's: below float64 resolution
        return m, s, 1.0, 0.0
    b = math.exp(-d)
    return m, s + b, 1.0, b
