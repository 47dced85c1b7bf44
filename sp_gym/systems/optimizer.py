r"""A plant driven by a primal-dual optimisation algorithm (paper "Suboptimal Safe Control",
DESIGN 4.3).

Plant :math:`\dot x = u`, constraints :math:`\bar h_1 = x - x_{lo}`, :math:`\bar h_2 = x_{hi} - x`,
barrier :math:`h = -\frac1\rho\ln(e^{-\rho\bar h_1} + e^{-\rho\bar h_2})`. The fast state
:math:`z = (u, \lambda)` runs the primal-dual gradient flow of the CBF-QP

.. math:: \min_u (u - \pi_{des})^2 \quad\text{s.t.}\quad
          c(u, x) := h'(x)u + \gamma h(x) - \eta \ge 0,

i.e. with the Lagrangian :math:`(u - \pi_{des})^2 - \lambda c`:

.. math:: \epsilon\dot u = -2(u - \pi_{des}) + \lambda h'(x), \qquad
          \epsilon\dot\lambda = [-c(u, x)]^+_\lambda,

where the projection keeps :math:`\lambda \ge 0`: :math:`[v]^+_\lambda = v` if :math:`\lambda > 0`
and :math:`\max(v, 0)` if :math:`\lambda = 0`. (The paper writes the flow loosely; this is the
saddle flow of that Lagrangian.) Its equilibrium is the KKT point of the QP, so
:math:`z^{eq}(x, \pi_{des}) = (u^\star, \lambda^\star)` in closed form, and the reduced model is the
exact CBF-QP closed loop :math:`\dot x = u^\star(x, \pi_{des})`. The *input* of this slow-fast
system is :math:`\pi_{des}`; ``reduced_affine`` describes the physical plant in its own input
:math:`u` (:math:`f_0 = 0`, :math:`G = 1`), on which the CBF-QP is posed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sp_gym._jit import njit, njit_inline
from sp_gym.errors import InvalidParameterError
from sp_gym.systems.base import SlowFastSystem, SystemKernels, check_finite_positive

_GAMMA, _ETA, _RHO, _LO, _HI = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class PlantParams:
    """Parameters of the plant + optimiser.

    Attributes:
        gamma: class-K gain of the CBF constraint, :math:`\\alpha(h) = \\gamma h` (1/s).
        eta: robustness margin :math:`\\eta` of the constraint.
        rho: log-sum-exp sharpness.
        x_lo, x_hi: the safe interval :math:`[x_{lo}, x_{hi}]`.
    """

    gamma: float = 2.0
    eta: float = 0.1
    rho: float = 50.0
    x_lo: float = 0.0
    x_hi: float = 10.0

    def __post_init__(self) -> None:
        check_finite_positive("gamma", self.gamma)
        check_finite_positive("eta", self.eta, allow_zero=True)
        check_finite_positive("rho", self.rho)
        if not (np.isfinite(self.x_lo) and np.isfinite(self.x_hi) and self.x_lo < self.x_hi):
            raise InvalidParameterError(
                f"need finite x_lo < x_hi, got x_lo={self.x_lo!r}, x_hi={self.x_hi!r}"
            )

    def pack(self) -> np.ndarray:
        return np.array([self.gamma, self.eta, self.rho, self.x_lo, self.x_hi], dtype=np.float64)


@njit_inline
def barrier_scalar(x, p):
    """``(h, h')`` of the log-sum-exp barrier, computed stably."""
    rho = p[_RHO]
    a = x - p[_LO]
    b = p[_HI] - x
    m = min(a, b)
    ea = math.exp(-rho * (a - m))
    eb = math.exp(-rho * (b - m))
    s = ea + eb
    return m - math.log(s) / rho, (ea - eb) / s


@njit
def constraint_residual(u, x, p):
    """:math:`c(u, x) = h'(x)u + \\gamma h(x) - \\eta` (feasible iff ``>= 0``)."""
    h, hp = barrier_scalar(x, p)
    return hp * u + p[_GAMMA] * h - p[_ETA]


@njit
def slow(x, z, u, p, out):
    out[0] = z[0]


@njit
def fast(z, x, u, p, out):
    h, hp = barrier_scalar(x[0], p)
    c = hp * z[0] + p[_GAMMA] * h - p[_ETA]
    out[0] = -2.0 * (z[0] - u[0]) + z[1] * hp
    out[1] = -c if (z[1] > 0.0 or c < 0.0) else 0.0


@njit
def qp_solution(x, pi_des, p):
    """Closed-form KKT point ``(u*, lambda*)`` of the CBF-QP.

    If :math:`c(\\pi_{des}, x) \\ge 0` the nominal is kept (:math:`\\lambda^\\star = 0`); otherwise
    :math:`u^\\star = \\pi_{des} - c/h'`, :math:`\\lambda^\\star = -2c/h'^2`. Where :math:`h' = 0`
    and the constraint fails the QP is infeasible and ``(nan, nan)`` is returned.
    """
    h, hp = barrier_scalar(x, p)
    c = hp * pi_des + p[_GAMMA] * h - p[_ETA]
    if c >= 0.0:
        return pi_des, 0.0
    if hp == 0.0:
        return math.nan, math.nan
    return pi_des - c / hp, -2.0 * c / (hp * hp)


@njit
def z_eq(x, u, p, out):
    us, lam = qp_solution(x[0], u[0], p)
    out[0] = us
    out[1] = lam


@njit
def reduced_affine(x, p, f0, G):
    f0[0] = 0.0
    G[0, 0] = 1.0


@njit
def constraint_values(x, p, out):
    out[0] = x[0] - p[_LO]
    out[1] = p[_HI] - x[0]


@njit
def constraints(x, p, out, grad):
    out[0] = x[0] - p[_LO]
    out[1] = p[_HI] - x[0]
    grad[0, 0] = 1.0
    grad[1, 0] = -1.0


@njit
def barrier(x, p, grad):
    h, hp = barrier_scalar(x[0], p)
    grad[0] = hp
    return h


@njit
def slow_jac_z(x, p, B):
    B[0, 0] = 1.0
    B[0, 1] = 0.0


@njit
def fast_in_mode(z, x, u, p, z_ref, out):
    """:math:`g` in the smooth mode of ``z_ref``: active (``lambda' = -c``) if its multiplier is
    positive, else inactive (``lambda' = 0``)."""
    h, hp = barrier_scalar(x[0], p)
    c = hp * z[0] + p[_GAMMA] * h - p[_ETA]
    out[0] = -2.0 * (z[0] - u[0]) + z[1] * hp
    out[1] = -c if z_ref[1] > 0.0 else 0.0


@njit
def switch_function(z, x, z_ref, p):
    """Where the projected multiplier flow has a kink, relative to the mode at ``z_ref``.

    Active mode (``lambda > 0`` at ``z_ref``): ``lambda`` itself (the kink is ``lambda = 0``).
    Inactive mode (``lambda = 0``): the constraint residual ``c(u, x)`` (the kink is ``c = 0``,
    where ``lambda`` starts to grow).
    """
    if z_ref[1] > 0.0:
        return z[1]
    return constraint_residual(z[0], x[0], p)


@njit
def project_fast(z, p):
    z[1] = max(z[1], 0.0)


class PlantOptimizerSystem(SlowFastSystem):
    """Integrator plant + primal-dual flow; ``eps`` is the algorithm's time constant (s).

    The slow-fast input is the desired input :math:`\\pi_{des}` that the optimiser tracks.
    """

    name: ClassVar[str] = "optimizer"
    n_x: ClassVar[int] = 1
    n_z: ClassVar[int] = 2
    n_u: ClassVar[int] = 1
    constraint_names: ClassVar[tuple[str, ...]] = ("x>=x_lo", "x<=x_hi")
    #: the seven primitives, ``constraint_values`` (cheaper than the default) and the
    #: projected flow's modes; ``slow_constraints(_jac)`` are generated
    kernels: ClassVar[SystemKernels] = SystemKernels(
        slow=slow, fast=fast, z_eq=z_eq, reduced_affine=reduced_affine,
        constraints=constraints, barrier=barrier, slow_jac_z=slow_jac_z,
        constraint_values=constraint_values, project_fast=project_fast,
        switch_function=switch_function, fast_in_mode=fast_in_mode,
    )
    default_alpha: ClassVar[float] = 2.0
    default_eta: ClassVar[float] = 0.1

    def __init__(self, params: PlantParams | None = None) -> None:
        super().__init__(params if params is not None else PlantParams())

    @property
    def lyapunov_P(self) -> np.ndarray:
        """:math:`U(\\tilde z) = \\tilde z^\\top P \\tilde z`, :math:`A^\\top P + P A = -I`.

        :math:`A = [[-2, h'], [-h', 0]]` is the active-mode boundary-layer Jacobian at
        :math:`h' = 1` (the interior :math:`x < 5` where the paper's experiment runs), giving
        :math:`P = [[1/2, -1/2], [-1/2, 3/2]]`. Where :math:`h' \\ne 1` or the multiplier is
        inactive this ``U`` is an approximation: the projected boundary layer has no single
        quadratic Lyapunov function uniform in :math:`x` (at :math:`x = 5`, :math:`h' = 0` and
        :math:`\\lambda` decouples), so Assumption 4 holds only on compact subsets away from it.
        """
        return np.array([[0.5, -0.5], [-0.5, 1.5]])

    def boundary_layer_jacobian(self, hp: float = 1.0) -> np.ndarray:
        """:math:`\\partial g/\\partial z` in the active mode, :math:`[[-2, h'], [-h', 0]]`."""
        return np.array([[-2.0, hp], [-hp, 0.0]])

    @property
    def fast_diag(self) -> np.ndarray:
        return np.array([-2.0, 0.0])

    @property
    def explicit_rate(self) -> float:
        # The skew coupling +-h'(x)/eps between u and lambda is integrated explicitly; |h'| <= 1.
        return 1.0

    def qp_solution(self, x: float, pi_des: float) -> tuple[float, float]:
        """The exact CBF-QP KKT point ``(u*, lambda*)`` (the ``eps -> 0`` baseline)."""
        return qp_solution(float(x), float(pi_des), self.p_kernel)
