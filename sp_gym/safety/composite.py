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

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sp_gym._jit import is_compiled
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


@functools.lru_cache(maxsize=64)
def _rows_instance(barrier: Callable[..., Any], slow_jac_z: Callable[..., Any]) -> Any:
    from sp_gym import _codegen

    return _codegen.instantiate("sp_gym.safety._rows_template",
                                {"barrier": barrier, "slow_jac_z": slow_jac_z}, {}, {})


def row_kernels(system: SlowFastSystem) -> Any:
    """The system's ``barrier_rows(xs, p, h, grads)`` and ``slow_jac_z_rows(xs, p, jacs)``:
    its kernels at every row of ``xs`` in one compiled loop (:mod:`sp_gym.safety._rows_template`;
    cached on disk, generated once per system class)."""
    k = system.kernels
    return _rows_instance(k.barrier, k.slow_jac_z)


@functools.lru_cache(maxsize=64)
def _closed_loop_instance(z_eq: Callable[..., Any], slow: Callable[..., Any],
                          policy: Callable[..., Any]) -> Any:
    from sp_gym import _codegen

    return _codegen.instantiate("sp_gym.safety._closed_loop_template",
                                {"z_eq": z_eq, "slow": slow, "policy": policy}, {}, {})


def closed_loop_kernels(system: SlowFastSystem, kernel: Callable[..., Any]) -> Any:
    """``reduced_rows`` and ``zeq_jacobian_rows`` of :mod:`sp_gym.safety._closed_loop_template`
    for the system and a stage feedback ``kernel(x, z, a, p, params, u, stats)``: compiled
    (and cached on disk) where every kernel is, else the same loops in Python."""
    k = system.kernels
    if not is_compiled(kernel):  # a closure built at run time: not worth an lru slot
        return _closed_loop_instance.__wrapped__(k.z_eq, k.slow, kernel)
    return _closed_loop_instance(k.z_eq, k.slow, kernel)


def _rows(samples: Any, n_x: int, owner: str) -> np.ndarray:
    xs = np.ascontiguousarray(np.atleast_2d(np.asarray(samples, dtype=np.float64)))
    if xs.ndim != 2 or xs.shape[1] != n_x:
        raise InvalidParameterError(
            f"samples must have shape (n, {n_x}) for {owner}, got {np.shape(samples)}")
    return xs


def barrier_values(system: SlowFastSystem, xs: Any) -> tuple[np.ndarray, np.ndarray]:
    """:math:`h` and :math:`\\nabla h` at each row of ``xs`` ``(n, n_x)``: ``system.barrier``
    row by row, bit for bit, in one compiled loop (:func:`row_kernels`)."""
    rows = _rows(xs, system.n_x, type(system).__name__)
    h, grads = np.empty(rows.shape[0]), np.empty(rows.shape)
    row_kernels(system).barrier_rows(rows, system.p_kernel, h, grads)
    return h, grads


def _policy_kernel(policy: Callable[[np.ndarray], Any], n_u: int, owner: str
                   ) -> Callable[..., None]:
    """A Python callable ``x -> u`` as a (Python) stage feedback kernel."""
    def kernel(x: np.ndarray, z: np.ndarray, a: np.ndarray, p: np.ndarray, params: np.ndarray,
               u: np.ndarray, stats: np.ndarray) -> None:
        v = np.asarray(policy(x), dtype=np.float64).reshape(-1)
        if v.shape != (n_u,):
            raise InvalidParameterError(
                f"policy(x) must return {n_u} inputs for {owner}, got shape {np.shape(v)}")
        u[:] = v

    return kernel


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
    :class:`~sp_gym.integrate.Feedback` that ignores ``z`` and ``a`` (its own kernel, the one
    the integrator runs, as :func:`feedback_policy` calls it). :math:`\\nabla z^{eq}_\\pi` is
    taken by central differences of step ``fd_step``. The system's kernels and a compiled
    policy are evaluated over all samples in compiled loops (:func:`row_kernels`,
    :func:`closed_loop_kernels`; the arm's 20,000 samples: ``benchmarks/reproduce_speed.py``).
    """
    owner = type(system).__name__
    samples = _rows(samples, system.n_x, owner)
    n_x, n_z, n_u = system.n_x, system.n_z, system.n_u
    p = system.p_kernel
    if isinstance(policy, Feedback):
        kernel, params = policy.kernel, policy.params.copy()  # the law's writable copy
    else:
        kernel, params = _policy_kernel(policy, n_u, owner), np.zeros(0)
    rows, loop = row_kernels(system), closed_loop_kernels(system, kernel)
    z0, a0 = np.zeros(n_z), np.zeros(n_u)
    u, stats, zbuf, xp = np.empty(n_u), np.zeros(N_STATS), np.empty(n_z), np.empty(n_x)
    steps = np.eye(n_x) * fd_step  # row k: fd_step times the k-th unit vector

    # each constant: its per-row values over a batch of rows (a matrix constant's value is the
    # matrix's spectral norm, a vector constant's its vector's norm)
    def f_jac_z(xs: np.ndarray) -> np.ndarray:
        jacs = np.empty((xs.shape[0], n_x, n_z))
        rows.slow_jac_z_rows(xs, p, jacs)
        return np.linalg.norm(jacs, 2, axis=(1, 2))

    def zeq_jac(xs: np.ndarray) -> np.ndarray:
        jacs = np.empty((xs.shape[0], n_z, n_x))
        loop.zeq_jacobian_rows(xs, steps, fd_step, p, params, z0, a0, u, stats, xp, zbuf, jacs)
        return np.linalg.norm(jacs, 2, axis=(1, 2))

    def lh(xs: np.ndarray) -> np.ndarray:
        return _row_norms(barrier_values(system, xs)[1])

    def lrs(xs: np.ndarray) -> np.ndarray:
        out = np.empty(xs.shape)
        loop.reduced_rows(xs, p, params, z0, a0, u, stats, zbuf, out)
        return _row_norms(out)

    def sup(values: Callable[[np.ndarray], np.ndarray]) -> float:
        vals = values(samples)
        best = float(np.max(vals))
        if refine > 0:
            from scipy.optimize import minimize

            def neg(v: np.ndarray) -> float:
                if in_set is not None and not in_set(v):
                    return 0.0
                return -float(values(np.ascontiguousarray(v, dtype=np.float64)[None, :])[0])

            for j in np.argsort(vals)[-refine:]:
                res = minimize(neg, samples[j], method="Nelder-Mead",
                               options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 400})
                if in_set is None or in_set(res.x):
                    best = max(best, -float(res.fun))
        return best

    b = bounds if bounds is not None else boundary_layer_bounds(system)
    return TheoremConstants(
        L_f=sup(f_jac_z), L_h=sup(lh), L_rs=sup(lrs), L_zeq=sup(zeq_jac), L_alpha=float(alpha),
        b1=b.b1, b2=b.b2, b3=b.b3, b4=b.b4, eta=float(eta), exact=exact)


def _row_norms(vectors: np.ndarray) -> np.ndarray:
    """The Euclidean norm of each row, as ``np.linalg.norm`` of that row gives it, bit for bit
    (its ``sqrt(v.dot(v))``; a reduction along the rows rounds differently)."""
    return np.sqrt(np.array([v.dot(v) for v in vectors]))
