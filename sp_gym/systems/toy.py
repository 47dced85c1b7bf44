r"""The paper's 2-D illustration of Theorem 1 (DESIGN 4.1).

.. math::
    \dot x = z - x, \qquad \epsilon \dot z = u + x - z,

with :math:`z^{eq}(x, u) = u + x`, reduced model :math:`\dot x = u`, safe set
:math:`S_x = \{|x| \le \beta\}` and barrier :math:`h(x) = \beta^2 - x^2`. The boundary layer
:math:`d\tilde z/d\tau = -\tilde z` has :math:`U(\tilde z) = \tilde z^2/2` with
:math:`b_1 = b_2 = 1/2`, :math:`b_3 = b_4 = 1` (the default ``lyapunov_P`` :math:`= 1/2`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sp_gym._jit import njit
from sp_gym.systems.base import SlowFastSystem, SystemKernels, check_finite_positive


@dataclass(frozen=True)
class ToyParams:
    """Parameters of the toy system.

    Attributes:
        beta: half-width of the safe interval :math:`|x| \\le \\beta` (dimensionless).
    """

    beta: float = 1.0

    def __post_init__(self) -> None:
        check_finite_positive("beta", self.beta)

    def pack(self) -> np.ndarray:
        return np.array([self.beta], dtype=np.float64)


@njit
def slow(x, z, u, p, out):
    out[0] = z[0] - x[0]


@njit
def fast(z, x, u, p, out):
    out[0] = u[0] + x[0] - z[0]


@njit
def z_eq(x, u, p, out):
    out[0] = u[0] + x[0]


@njit
def reduced_affine(x, p, f0, G):
    f0[0] = 0.0
    G[0, 0] = 1.0


@njit
def constraint_values(x, p, out):
    out[0] = p[0] * p[0] - x[0] * x[0]


@njit
def constraints(x, p, out, grad):
    out[0] = p[0] * p[0] - x[0] * x[0]
    grad[0, 0] = -2.0 * x[0]


@njit
def barrier(x, p, grad):
    grad[0] = -2.0 * x[0]
    return p[0] * p[0] - x[0] * x[0]


@njit
def slow_jac_z(x, p, B):
    B[0, 0] = 1.0


@njit
def sine_nominal(x, a, p, nom, out):
    """Filter nominal: the paper's :math:`\\pi_{des}(x) = k\\sin x` (``nom = (k,)``, k = 2) plus the
    action as a residual."""
    out[0] = nom[0] * math.sin(x[0]) + a[0]


class ToySystem(SlowFastSystem):
    """The 2-D toy slow-fast system (paper, illustration of Theorem 1)."""

    name: ClassVar[str] = "toy"
    n_x: ClassVar[int] = 1
    n_z: ClassVar[int] = 1
    n_u: ClassVar[int] = 1
    constraint_names: ClassVar[tuple[str, ...]] = ("|x|<=beta",)
    #: the seven primitives, plus ``constraint_values`` (cheaper than the default, which also
    #: computes the gradient; it runs at every integrator stage); the rest is generated
    kernels: ClassVar[SystemKernels] = SystemKernels(
        slow=slow, fast=fast, z_eq=z_eq, reduced_affine=reduced_affine,
        constraints=constraints, barrier=barrier, slow_jac_z=slow_jac_z,
        constraint_values=constraint_values,
    )
    #: Default filter gain (alpha(h) = alpha * h) and margin eta of the paper's toy.
    default_alpha: ClassVar[float] = 1.0
    default_eta: ClassVar[float] = 0.1

    def __init__(self, params: ToyParams | None = None) -> None:
        super().__init__(params if params is not None else ToyParams())

    @property
    def fast_diag(self) -> np.ndarray:
        return np.array([-1.0])

    @property
    def stiff_substep_ratio(self) -> float:
        """The toy's order reduction starts earlier than the arm's: at ``h / eps = 1`` (eps = 5e-3,
        2 sub-steps) it left 1.3e-6 relative error after 1 s; at 0.5 (eps = 1e-2) 4.2e-7."""
        return 0.5

    @property
    def stiff_substep_factor(self) -> float:
        """Twice the sub-steps where ``h / eps > 0.5``: there ETDRK4's order reduction left up
        to 3.5e-6 relative error after 1 s at the minimal 2 sub-steps (eps = 3e-3; 20 input
        sequences against a 300-sub-step solution, ``benchmarks/substep_accuracy.py``), 2.1e-7
        with 4."""
        return 2.0
