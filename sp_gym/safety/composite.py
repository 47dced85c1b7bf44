r"""The composite CBF of Theorem 1 and the boundary-layer Lyapunov function (pure math).

For a quadratic boundary-layer Lyapunov function :math:`U(\tilde z) = \tilde z^\top P \tilde z`
with :math:`A^\top P + P A = -Q` for the boundary-layer Jacobian
:math:`A = \partial g/\partial z`, Assumption 4 holds with

.. math:: b_1 = \lambda_{min}(P),\quad b_2 = \lambda_{max}(P),\quad
          b_3 = \lambda_{min}(Q),\quad b_4 = 2\lambda_{max}(P),

since :math:`\nabla U = 2P\tilde z` and :math:`\nabla U^\top A\tilde z = -\tilde z^\top Q\tilde z`.
The composite CBF is :math:`V(x, z) = h(x) - U(z - z^{eq}(x, \pi(x)))` (eq. 11); its
zero-superlevel set :math:`C_{full}` is forward invariant for every :math:`\epsilon < \bar\epsilon`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sp_gym.errors import InvalidParameterError
from sp_gym.systems.base import SlowFastSystem


def solve_lyapunov(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Solve :math:`A^\\top P + P A = -Q` for symmetric ``P`` (Kronecker form; small ``A``).

    Raises:
        InvalidParameterError: if ``A`` is not Hurwitz (no positive-definite solution).
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    n = a.shape[0]
    if a.shape != (n, n) or q.shape != (n, n):
        raise InvalidParameterError(f"A and Q must be square of the same size, got {a.shape}, {q.shape}")
    if np.max(np.linalg.eigvals(a).real) >= 0:
        raise InvalidParameterError(
            f"the boundary-layer Jacobian must be Hurwitz, eigenvalues {np.linalg.eigvals(a)}")
    eye = np.eye(n)
    k = np.kron(eye, a.T) + np.kron(a.T, eye)
    p = np.linalg.solve(k, -q.reshape(-1, order="F")).reshape(n, n, order="F")
    return 0.5 * (p + p.T)


@dataclass(frozen=True)
class BoundaryLayerBounds:
    """The constants of Assumption 4 for :math:`U(\\tilde z) = \\tilde z^\\top P \\tilde z`."""

    P: np.ndarray
    b1: float
    b2: float
    b3: float
    b4: float


def quadratic_bounds(p: np.ndarray, a: np.ndarray | list[np.ndarray]) -> BoundaryLayerBounds:
    """``b1..b4`` for ``U = z^T P z`` and one or several boundary-layer Jacobians ``A``.

    With several Jacobians (e.g. sampled over :math:`S_x \\times \\mathcal{U}`), ``b3`` is the
    worst case :math:`\\min_A \\lambda_{min}(-(A^\\top P + PA))`.
    """
    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    mats = [np.atleast_2d(np.asarray(m, dtype=np.float64)) for m in (a if isinstance(a, list) else [a])]
    ev = np.linalg.eigvalsh(p)
    b3 = min(float(np.linalg.eigvalsh(-(m.T @ p + p @ m)).min()) for m in mats)
    return BoundaryLayerBounds(P=p, b1=float(ev.min()), b2=float(ev.max()), b3=b3,
                               b4=float(2.0 * ev.max()))


def boundary_layer_bounds(system: SlowFastSystem) -> BoundaryLayerBounds:
    """Assumption 4's constants for the system's own quadratic ``U`` (``system.lyapunov_P``).

    The boundary-layer Jacobian is :math:`\\partial g/\\partial z`; for the arm and the toy it is
    the constant ``diag(fast_diag)``; for the plant it is :math:`[[-2, h'], [-h', 0]]` in the
    active mode, taken at :math:`h' = 1` (see ``PlantOptimizerSystem.lyapunov_P``).
    """
    jac = getattr(system, "boundary_layer_jacobian", None)
    a = jac() if callable(jac) else np.diag(system.fast_diag)
    return quadratic_bounds(system.lyapunov_P, a)


def composite_barrier(system: SlowFastSystem, x: Any, z: Any, policy: Callable[[np.ndarray], Any],
                      barrier: Callable[[np.ndarray], tuple[float, np.ndarray]] | None = None,
                      ) -> float:
    """:math:`V(x, z) = h(x) - U(z - z^{eq}(x, \\pi(x)))` (eq. 11) for a policy ``pi(x)``."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    h = (barrier(x) if barrier is not None else system.barrier(x))[0]
    zt = z - system.z_eq(x, np.asarray(policy(x), dtype=np.float64).reshape(-1))
    return float(h - zt @ system.lyapunov_P @ zt)
