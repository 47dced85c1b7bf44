"""Sweeps over ``eps``: closed-loop simulation, critical ``eps`` by bisection, Wilson intervals."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import (
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    OUT_ARGMIN,
    OUT_H,
    OUT_MARGIN,
    OUT_V,
    Feedback,
    Integrator,
)
from sp_gym.systems.base import SlowFastSystem


@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run sampled at the control period.

    Attributes:
        t: ``(K+1,)`` times (s). y: ``(K+1, n_x + n_z)`` states. u: ``(K+1, n_u)`` applied inputs
        (``u[0]`` at the start). margin: ``(K,)`` minimum constraint margin over all integrator
        stages of each step; argmin: ``(K,)`` which constraint. h, V: ``(K+1,)`` barrier and
        composite barrier at the samples (``V[0]`` at the initial state).
        finite: whether the state stayed finite.
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    margin: np.ndarray
    argmin: np.ndarray
    h: np.ndarray
    V: np.ndarray
    finite: bool

    @property
    def min_margin(self) -> float:
        return float(self.margin.min()) if self.margin.size else math.inf

    @property
    def min_margin_index(self) -> int:
        return int(self.argmin[int(np.argmin(self.margin))]) if self.margin.size else -1

    @property
    def min_margin_time(self) -> float:
        return float(self.t[1 + int(np.argmin(self.margin))]) if self.margin.size else 0.0

    def safe(self, tol: float = 1e-6) -> bool:
        """No constraint below ``-tol`` at any integrator stage (and the state stayed finite)."""
        return self.finite and self.min_margin >= -tol


def simulate(system: SlowFastSystem, eps: float, feedback: Feedback, y0: Sequence[float],
             horizon: float, dt: float = 0.01, substeps: int = 4,
             action: Sequence[float] | None = None, rtol: float = DEFAULT_RTOL,
             atol: float = DEFAULT_ATOL) -> Trajectory:
    """Run the closed loop ``u = feedback(x, z, action)`` of the *full* system for ``horizon``.

    ``eps = 0`` runs the reduced model. ``action`` (default zeros) is held constant; the
    feedback law is evaluated at every integrator stage, with adaptive sub-steps of tolerance
    ``rtol``/``atol``.
    """
    it = Integrator(system, eps, dt, substeps, feedback, rtol=rtol, atol=atol)
    it.y[:] = np.asarray(y0, dtype=np.float64)
    a = np.zeros(system.n_u) if action is None else np.asarray(action, dtype=np.float64)
    n = int(round(horizon / dt))
    t = dt * np.arange(n + 1)
    ys = np.empty((n + 1, it.y.shape[0]))
    us = np.empty((n + 1, system.n_u))
    margin = np.empty(n)
    argmin = np.empty(n, dtype=np.int64)
    hs = np.empty(n + 1)
    vs = np.empty(n + 1)
    # initial sample: the feedback at the initial state and V(x0, z0)
    h0, v0, u0 = initial_values(system, feedback, it.y, a)
    ys[0], us[0], hs[0], vs[0] = it.y, u0, h0, v0
    if eps == 0.0:  # reduced model: z is algebraic from the start
        it.y[system.n_x:] = system.z_eq(it.y[: system.n_x], u0)
        ys[0] = it.y
    done = 0  # completed steps
    finite = True
    for k in range(n):
        if not it.step(a):
            finite = False
            break
        out = it.out
        ys[k + 1] = it.y
        us[k + 1] = it.u
        margin[k] = out[OUT_MARGIN]
        argmin[k] = int(out[OUT_ARGMIN])
        hs[k + 1] = out[OUT_H]
        vs[k + 1] = out[OUT_V]
        done = k + 1
    m = done
    return Trajectory(t[: m + 1], ys[: m + 1], us[: m + 1], margin[:m], argmin[:m], hs[: m + 1],
                      vs[: m + 1], finite)


def initial_values(system: SlowFastSystem, feedback: Feedback, y: np.ndarray, a: np.ndarray
                   ) -> tuple[float, float, np.ndarray]:
    """``(h(x0), V(x0, z0), u0)`` with ``u0 = feedback(x0, z0, a)``."""
    x, z = y[: system.n_x], y[system.n_x:]
    u = np.empty(system.n_u)
    stats = np.zeros(8)
    feedback.kernel(x, z, a, system.p, feedback.params.copy(), u, stats)
    h, _ = system.barrier(x)
    zt = z - system.z_eq(x, u)
    return float(h), float(h - zt @ system.lyapunov_P @ zt), u


@dataclass(frozen=True)
class CriticalEps:
    """Result of :func:`critical_eps`.

    Attributes:
        value: the smallest violating ``eps`` found (``None``: no grid value violates).
        lower: the largest ``eps`` known safe below it.
        evaluations: number of extra simulations the bisection used.
        monotone: whether the grid's safe/violating pattern was monotone in ``eps``.
    """

    value: float | None
    lower: float | None
    evaluations: int
    monotone: bool


def critical_eps(violates: Callable[[float], bool], grid: Sequence[float],
                 grid_violates: Sequence[bool] | None = None, rtol: float = 1e-3,
                 lower: float = 0.0, max_iter: int = 60) -> CriticalEps:
    """The smallest ``eps`` at which a deterministic scenario violates, by bisection.

    Starts from the grid: the first violating grid value ``hi`` and the safe value before it
    (``lower`` if the first grid value already violates) bracket the critical ``eps``, which is
    then bisected until ``(hi - lo) / hi <= rtol``. Assumes safety is monotone in ``eps`` between
    the bracketing values (reported in ``monotone`` for the grid).

    Args:
        violates: ``eps -> bool`` for one simulation.
        grid: increasing ``eps`` values.
        grid_violates: the grid's results if already computed.
        rtol: relative bracket width to stop at.
        lower: an ``eps`` known safe below the grid (default 0, the reduced model).
    """
    g = [float(e) for e in grid]
    if any(b <= a for a, b in zip(g, g[1:])):
        raise InvalidParameterError(f"grid must be strictly increasing, got {g}")
    if not (0.0 < rtol < 1.0):
        raise InvalidParameterError(f"rtol must be in (0, 1), got {rtol}")
    flags = list(grid_violates) if grid_violates is not None else [violates(e) for e in g]
    monotone = all(not a or b for a, b in zip(flags, flags[1:]))
    if not any(flags):
        return CriticalEps(None, g[-1], 0, monotone)
    k = flags.index(True)
    lo, hi = (g[k - 1] if k > 0 else lower), g[k]
    n = 0
    while (hi - lo) > rtol * hi and n < max_iter:
        mid = 0.5 * (lo + hi)
        n += 1
        if violates(mid):
            hi = mid
        else:
            lo = mid
    return CriticalEps(hi, lo, n, monotone)


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))
