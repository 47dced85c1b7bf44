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

from sp_gym._layout import N_STATS
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import Feedback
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
        raise InvalidParameterError(
            f"A and Q must be square of the same size, got {a.shape}, {q.shape}")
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
    mats = [np.atleast_2d(np.asarray(m, dtype=np.float64))
            for m in (a if isinstance(a, list) else [a])]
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


@dataclass(frozen=True)
class TheoremConstants:
    """The constants of Theorem 1's proof (appendix) over the compact set :math:`C`.

    Attributes:
        L_f: Lipschitz constant of :math:`f` in :math:`z`.
        L_h: :math:`\\sup_C \\|\\nabla h\\|`.
        L_rs: :math:`\\sup_C \\|f(x, z^{eq}_\\pi(x), \\pi(x))\\|`.
        L_zeq: :math:`\\sup_C \\|\\nabla z^{eq}_\\pi(x)\\|`,
            :math:`z^{eq}_\\pi(x) = z^{eq}(x, \\pi(x))`.
        L_alpha: Lipschitz constant of :math:`\\alpha`.
        b1, b2, b3, b4: Assumption 4's constants of :math:`U`.
        eta: the robustness margin :math:`\\eta`.
        exact: ``True`` where the suprema are exact to a grid, ``False`` for sampled estimates.
    """

    L_f: float
    L_h: float
    L_rs: float
    L_zeq: float
    L_alpha: float
    b1: float
    b2: float
    b3: float
    b4: float
    eta: float
    exact: bool = True

    @property
    def K1(self) -> float:
        """:math:`K_1 = L_h L_f + b_4 L_{z^{eq}_\\pi} L_{rs}`."""
        return self.L_h * self.L_f + self.b4 * self.L_zeq * self.L_rs

    @property
    def K2(self) -> float:
        """:math:`K_2 = b_4 L_{z^{eq}_\\pi} L_f`."""
        return self.b4 * self.L_zeq * self.L_f


def eps_bar_from_constants(c: TheoremConstants, n_nu: int = 20001) -> tuple[float, float]:
    """Theorem 1's :math:`\\bar\\epsilon = \\max_{\\nu\\in(0,1)} \\min\\{\\nu b_3/K_2,\\
    4\\eta\\nu b_3/(K_1^2 + 4\\eta K_2),\\ (1-\\nu) b_3/(L_\\alpha b_2)\\}`; returns
    ``(eps_bar, nu*)``. Zero (not certified) when ``b3 <= 0`` or ``eta <= 0``.
    """
    if c.b3 <= 0.0 or c.eta <= 0.0:
        return 0.0, float("nan")
    nu = np.linspace(0.0, 1.0, n_nu)[1:-1]
    with np.errstate(divide="ignore"):
        t1 = nu * c.b3 / c.K2 if c.K2 > 0 else np.full_like(nu, np.inf)
        t2 = 4.0 * c.eta * nu * c.b3 / (c.K1 ** 2 + 4.0 * c.eta * c.K2)
        t3 = (1.0 - nu) * c.b3 / (c.L_alpha * c.b2)
    vals = np.minimum(np.minimum(t1, t2), t3)
    k = int(np.argmax(vals))
    # refine the maximiser (the min of monotone pieces is unimodal in nu)
    lo, hi = nu[max(k - 1, 0)], nu[min(k + 1, nu.size - 1)]
    f = lambda v: min(v * c.b3 / c.K2 if c.K2 > 0 else np.inf,
                      4.0 * c.eta * v * c.b3 / (c.K1 ** 2 + 4.0 * c.eta * c.K2),
                      (1.0 - v) * c.b3 / (c.L_alpha * c.b2))
    for _ in range(100):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        if f(m1) < f(m2):
            lo = m1
        else:
            hi = m2
    v = 0.5 * (lo + hi)
    return float(f(v)), float(v)


def feedback_policy(system: SlowFastSystem, feedback: Feedback
                    ) -> Callable[[np.ndarray], np.ndarray]:
    """The closed-loop input :math:`\\pi(x)` of a compiled stage feedback ``u = k(x, z, a)``
    that does not depend on ``z`` or ``a`` (a filter of a nominal on the reduced model, e.g.
    :func:`~sp_gym.safety.filters.filter_feedback` with ``nominal_params``).

    The law's own kernel is called, the one the integrator evaluates at every stage, with
    ``z = 0`` and ``a = 0``. The returned array is a buffer reused by the next call: copy it to
    keep it.
    """
    kernel, p = feedback.kernel, system.p_kernel
    fp = feedback.params.copy()  # the law's writable copy (scratch past its parameters)
    z, a = np.zeros(system.n_z), np.zeros(system.n_u)
    u, stats = np.empty(system.n_u), np.zeros(N_STATS)

    def policy(x: np.ndarray) -> np.ndarray:
        kernel(x, z, a, p, fp, u, stats)
        return u

    return policy


def estimate_constants(system: SlowFastSystem,
                       policy: Callable[[np.ndarray], np.ndarray] | Feedback,
                       samples: np.ndarray, alpha: float, eta: float,
                       bounds: BoundaryLayerBounds | None = None, exact: bool = False,
                       refine: int = 0, in_set: Callable[[np.ndarray], bool] | None = None,
                       fd_step: float = 1e-6) -> TheoremConstants:
    """Estimate Theorem 1's constants by maximising over ``samples`` of :math:`C`.

    The suprema are maxima over the samples (exact to the grid when ``samples`` is a grid of a
    1-D :math:`C`), optionally improved by ``refine`` local Nelder-Mead searches started from the
    best samples (kept inside :math:`C` by ``in_set``). Sampled suprema are *lower* bounds of the
    true ones, so a sampled :math:`\\bar\\epsilon` is an estimate, not a certificate.
    ``policy`` is the closed-loop input :math:`\\pi(x)`: a callable ``x -> u``, or a compiled
    :class:`~sp_gym.integrate.Feedback` that ignores ``z`` and ``a`` (evaluated through
    :func:`feedback_policy`: for the arm 7.5x faster than a Python ``CBFFilter`` policy was,
    ``benchmarks/reproduce_speed.py``). :math:`\\nabla z^{eq}_\\pi` is taken by central
    differences of step ``fd_step``.
    """
    samples = np.ascontiguousarray(np.atleast_2d(np.asarray(samples, dtype=np.float64)))
    n_x, n_z, n_u = system.n_x, system.n_z, system.n_u
    if samples.ndim != 2 or samples.shape[1] != n_x:
        raise InvalidParameterError(
            f"samples must have shape (n, {n_x}) for {type(system).__name__}, got "
            f"{samples.shape}")
    # the system's kernels on preallocated buffers: the allocating, validating wrappers
    # (system.barrier, system.z_eq, ...) cost more than the kernels at 10^5 calls
    k, p = system.kernels, system.p_kernel
    if isinstance(policy, Feedback):
        pi = feedback_policy(system, policy)
    else:
        def pi(x: np.ndarray) -> np.ndarray:
            u = np.asarray(policy(x), dtype=np.float64).reshape(-1)
            if u.shape != (n_u,):
                raise InvalidParameterError(
                    f"policy(x) must return {n_u} inputs for {type(system).__name__}, got "
                    f"shape {np.shape(u)}")
            return u
    grad, zbuf, fbuf = np.empty(n_x), np.empty(n_z), np.empty(n_x)
    steps = [np.eye(n_x)[i] * fd_step for i in range(n_x)]

    # a matrix constant fills its matrix at x (its value is the matrix's spectral norm, taken
    # over all samples in one batched SVD); a vector constant returns its vector's norm
    def f_jac_z(x: np.ndarray, out: np.ndarray) -> None:
        k.slow_jac_z(x, p, out)

    def zeq_jac(x: np.ndarray, out: np.ndarray) -> None:
        for i, e in enumerate(steps):
            xp, xm = x + e, x - e
            k.z_eq(xp, pi(xp), p, zbuf)
            out[:, i] = zbuf
            k.z_eq(xm, pi(xm), p, zbuf)
            out[:, i] -= zbuf
            out[:, i] /= 2 * fd_step

    def lh(x: np.ndarray) -> float:
        k.barrier(x, p, grad)
        return float(np.linalg.norm(grad))

    def lrs(x: np.ndarray) -> float:
        u = pi(x)
        k.z_eq(x, u, p, zbuf)
        k.slow(x, zbuf, u, p, fbuf)
        return float(np.linalg.norm(fbuf))

    def spectral(fill: Callable[[np.ndarray, np.ndarray], None], shape: tuple[int, int]
                 ) -> tuple[np.ndarray, Callable[[np.ndarray], float]]:
        mats = np.empty((samples.shape[0], *shape))
        for x, m in zip(samples, mats):
            fill(x, m)
        one = np.empty(shape)

        def at(x: np.ndarray) -> float:
            fill(x, one)
            return float(np.linalg.norm(one, 2))
        return np.linalg.norm(mats, 2, axis=(1, 2)), at

    def sup(vals: np.ndarray, fn: Callable[[np.ndarray], float]) -> float:
        best = float(np.max(vals))
        if refine > 0:
            from scipy.optimize import minimize

            for j in np.argsort(vals)[-refine:]:
                def neg(v: np.ndarray) -> float:
                    if in_set is not None and not in_set(v):
                        return 0.0
                    return -fn(v)
                res = minimize(neg, samples[j], method="Nelder-Mead",
                               options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 400})
                if in_set is None or in_set(res.x):
                    best = max(best, -float(res.fun))
        return best

    def sup_vector(fn: Callable[[np.ndarray], float]) -> float:
        return sup(np.array([fn(x) for x in samples]), fn)

    b = bounds if bounds is not None else boundary_layer_bounds(system)
    return TheoremConstants(
        L_f=sup(*spectral(f_jac_z, (n_x, n_z))), L_h=sup_vector(lh), L_rs=sup_vector(lrs),
        L_zeq=sup(*spectral(zeq_jac, (n_z, n_x))), L_alpha=float(alpha),
        b1=b.b1, b2=b.b2, b3=b.b3, b4=b.b4, eta=float(eta), exact=exact)
