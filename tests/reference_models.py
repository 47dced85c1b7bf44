"""Independent reference implementation of the three slow-fast systems (tests only).

Written from ``DESIGN.md`` section 4 and the paper, *without* importing ``sp_gym``, so that the
package can be checked against a second, separately derived copy of the physics.  Pure numpy +
scipy; speed is not a goal, accuracy and transparency are.

Systems (state ``y = [x, z]``, slow part first):

* ``"arm"``   -- 2-link arm in the vertical plane + 2 DC motors.
  ``y = [q1, q2, w1, w2, I1, I2]`` (rad, rad, rad/s, rad/s, A, A), input ``V`` (2,) in volts.
* ``"toy"``   -- ``x' = z - x``, ``eps z' = u + x - z``.  ``y = [x, z]``, scalar input ``u``.
* ``"plant"`` -- integrator plant ``x' = u`` driven by a projected primal-dual flow solving the
  CBF-QP.  ``y = [x, u, lam]``, scalar input ``pi_des``.

``eps = 0`` always means the reduced model: the fast state is algebraic, ``z = z_eq(x, input)``.

Integration uses ``scipy.integrate.solve_ivp`` with a stiff method at rtol 1e-10, atol 1e-12 by
default: ``rollout`` (piecewise-constant inputs, analytic Jacobians) LSODA (ODEPACK's BDF with
stiffness detection, compiled), ``closed_loop`` (feedback at the solver's stages,
finite-difference Jacobians) Radau.  On the accuracy cases of the tests (arm, toy and plant at
eps 1e-4 to 1e-2) LSODA's rollouts agree with Radau's to within 2e-10 relative and take 0.2-0.6 s
against Radau's 6-16 s (``test_reference_models.py`` checks the agreement).  The plant's
projected flow has a kink at ``lam = 0``; it is integrated mode by mode with terminal events
(see ``_plant_hybrid``), never across the kink.  The same holds for the reduced plant
``x' = u*(x, pi_des)``, whose right-hand side has a kink where the QP constraint becomes
active.

Every physical / design parameter is a keyword argument whose default is the value of
``DESIGN.md``.  ``rollout`` and ``closed_loop`` take them as a ``params`` dict, validated against
the system's parameter names (a typo raises ``TypeError``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "ARM_DEFAULTS",
    "ARM_OBSTACLES",
    "PLANT_DEFAULTS",
    "TOY_DEFAULTS",
    "arm_constraints",
    "arm_coriolis",
    "arm_end_effector",
    "arm_energy",
    "arm_gravity",
    "arm_i_eq",
    "arm_jac",
    "arm_mass_matrix",
    "arm_pd_voltage",
    "arm_potential",
    "arm_reduced_rhs",
    "arm_rhs",
    "closed_loop",
    "plant_d2h",
    "plant_dh",
    "plant_exact_qp",
    "plant_exact_qp_u",
    "plant_g",
    "plant_h",
    "plant_reduced_rhs",
    "plant_rhs",
    "plant_z_eq",
    "rollout",
    "toy_reduced_rhs",
    "toy_rhs",
    "toy_z_eq",
]

# --------------------------------------------------------------------------------------------
# Defaults (DESIGN.md section 4)
# --------------------------------------------------------------------------------------------

#: Arm + motor parameters (paper Table I).  ``lc=None`` means ``l / 2``.
ARM_DEFAULTS: dict[str, Any] = {
    "m": 0.5,
    "l": 1.0,
    "lc": None,
    "J": 0.167,
    "g": 9.81,
    "b": 0.5,
    "R": 0.6,
    "K_I": 0.4,
    "K_w": 0.4,
}
#: The toy system has no dynamic parameters (its safe set / filter parameters are not needed
#: for the open-loop dynamics).
TOY_DEFAULTS: dict[str, Any] = {}
#: Plant + primal-dual optimiser parameters.
PLANT_DEFAULTS: dict[str, Any] = {"rho": 50.0, "gamma": 2.0, "eta": 0.1, "x_max": 10.0}

#: Obstacle centres (m) of DESIGN 4.2; radius 0.3 m.
ARM_OBSTACLES: tuple[tuple[float, float], ...] = (
    (1.1, -1.7),
    (2.2, 0.0),
    (1.9, 0.6),
    (1.3, 1.7),
    (-0.4, 2.1),
)
ARM_OBSTACLE_RADIUS = 0.3
ARM_Q_MIN = (0.0, math.radians(-80.0))
ARM_Q_MAX = (math.radians(185.0), math.radians(80.0))

_DEFAULTS = {"arm": ARM_DEFAULTS, "toy": TOY_DEFAULTS, "plant": PLANT_DEFAULTS}
_N_SLOW = {"arm": 4, "toy": 1, "plant": 1}
_N_FAST = {"arm": 2, "toy": 1, "plant": 2}
_N_INPUT = {"arm": 2, "toy": 1, "plant": 1}


def _diag2(v: Any, name: str) -> tuple[float, float]:
    """A scalar or a length-2 vector (the diagonal of a 2x2 matrix) as two floats."""
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return float(a), float(a)
    if a.shape == (2,):
        return float(a[0]), float(a[1])
    raise ValueError(f"{name} must be a scalar or the diagonal (2,), got shape {a.shape}")


class _ArmP:
    """Resolved arm parameters (floats), built once per integration for speed."""

    __slots__ = ("J", "KI", "Kw", "R", "b", "g", "l", "lc", "m")

    def __init__(self, m=0.5, l=1.0, lc=None, J=0.167, g=9.81, b=0.5, R=0.6, K_I=0.4, K_w=0.4):
        self.m = float(m)
        self.l = float(l)
        self.lc = 0.5 * self.l if lc is None else float(lc)
        self.J = float(J)
        self.g = float(g)
        self.b = _diag2(b, "b")
        self.R = _diag2(R, "R")
        self.KI = _diag2(K_I, "K_I")
        self.Kw = _diag2(K_w, "K_w")
        if self.R[0] <= 0 or self.R[1] <= 0:
            raise ValueError("R must be positive")


def _check_params(system: str, params: dict[str, Any] | None) -> dict[str, Any]:
    params = {} if params is None else dict(params)
    unknown = set(params) - set(_DEFAULTS[system])
    if unknown:
        raise TypeError(f"unknown parameter(s) for {system!r}: {sorted(unknown)}")
    return params


# --------------------------------------------------------------------------------------------
# Arm
# --------------------------------------------------------------------------------------------


def _arm_M(q2: float, P: _ArmP) -> tuple[float, float, float]:
    c2 = math.cos(q2)
    m, l, lc, J = P.m, P.l, P.lc, P.J
    M11 = 2.0 * J + m * (l * l + 2.0 * lc * lc + 2.0 * l * lc * c2)
    M12 = J + m * (lc * lc + l * lc * c2)
    M22 = J + m * lc * lc
    return M11, M12, M22


def _arm_G(q1: float, q2: float, P: _ArmP) -> tuple[float, float]:
    s1 = math.sin(q1)
    s12 = math.sin(q1 + q2)
    mg = P.m * P.g
    return mg * ((P.lc + P.l) * s1 + P.lc * s12), mg * P.lc * s12


def arm_mass_matrix(q: Sequence[float], **params: Any) -> np.ndarray:
    """Inertia matrix ``M(q)`` (kg m^2), see the derivation in :func:`arm_rhs`."""
    P = _ArmP(**params)
    M11, M12, M22 = _arm_M(float(q[1]), P)
    return np.array([[M11, M12], [M12, M22]])


def arm_coriolis(q: Sequence[float], w: Sequence[float], **params: Any) -> np.ndarray:
    """Coriolis/centrifugal matrix ``C(q, w)`` (Christoffel form, ``Mdot - 2C`` skew)."""
    P = _ArmP(**params)
    h = P.m * P.l * P.lc * math.sin(float(q[1]))
    w1, w2 = float(w[0]), float(w[1])
    return np.array([[-h * w2, -h * (w1 + w2)], [h * w1, 0.0]])


def arm_gravity(q: Sequence[float], **params: Any) -> np.ndarray:
    """Gravity torque ``G(q) = dP/dq`` (N m)."""
    P = _ArmP(**params)
    return np.array(_arm_G(float(q[0]), float(q[1]), P))


def arm_potential(q: Sequence[float], **params: Any) -> float:
    """Potential energy (J), zero reference at the pivot height (``y = 0``)."""
    P = _ArmP(**params)
    q1, q2 = float(q[0]), float(q[1])
    c1, c12 = math.cos(q1), math.cos(q1 + q2)
    return -P.m * P.g * P.lc * c1 - P.m * P.g * (P.l * c1 + P.lc * c12)


def arm_energy(y: Sequence[float], **params: Any) -> float:
    """Mechanical energy ``1/2 w^T M(q) w + P(q)`` (J) of ``y = [q1, q2, w1, w2, ...]``.

    The motor currents (if present) do not enter.  Extra keys of ``params`` that only concern
    the motors (``b``, ``R``, ``K_I``, ``K_w``) are accepted and ignored.
    """
    y = np.asarray(y, dtype=float)
    q, w = y[0:2], y[2:4]
    M = arm_mass_matrix(q, **params)
    return 0.5 * float(w @ M @ w) + arm_potential(q, **params)


def arm_end_effector(q: Sequence[float], l: float = 1.0) -> np.ndarray:
    """``p(q) = (l sin q1 + l sin(q1+q2), -l cos q1 - l cos(q1+q2))`` (m)."""
    q1, q2 = float(q[0]), float(q[1])
    return np.array(
        [l * math.sin(q1) + l * math.sin(q1 + q2), -l * math.cos(q1) - l * math.cos(q1 + q2)]
    )


def arm_constraints(
    q: Sequence[float],
    *,
    l: float = 1.0,
    q_min: Sequence[float] = ARM_Q_MIN,
    q_max: Sequence[float] = ARM_Q_MAX,
    obstacles: Sequence[Sequence[float]] = ARM_OBSTACLES,
    r: float = ARM_OBSTACLE_RADIUS,
) -> np.ndarray:
    """The 9 constraint values ``hbar_j(q)`` (safe iff all >= 0).

    ``hbar = [q1 - qmin1, qmax1 - q1, q2 - qmin2, qmax2 - q2, |p - c_k|^2 - r^2 (k = 1..5)]``
    with angles in rad and distances in m.
    """
    q1, q2 = float(q[0]), float(q[1])
    p = arm_end_effector((q1, q2), l=l)
    out = [q1 - q_min[0], q_max[0] - q1, q2 - q_min[1], q_max[1] - q2]
    for c in obstacles:
        d = p - np.asarray(c, dtype=float)
        out.append(float(d @ d) - r * r)
    return np.array(out)


def arm_i_eq(x: Sequence[float], V: Sequence[float], *, R: Any = 0.6, K_w: Any = 0.4) -> np.ndarray:
    """Motor-current equilibrium ``I_eq = R^-1 (V - K_w w)`` (A)."""
    R1, R2 = _diag2(R, "R")
    K1, K2 = _diag2(K_w, "K_w")
    return np.array([(float(V[0]) - K1 * float(x[2])) / R1, (float(V[1]) - K2 * float(x[3])) / R2])


def _arm_wdot(q1, q2, w1, w2, tau1, tau2, P: _ArmP):
    """``M^-1 (tau - C w - G)`` with scalar arithmetic; also returns pieces for the Jacobian."""
    M11, M12, M22 = _arm_M(q2, P)
    det = M11 * M22 - M12 * M12
    h = P.m * P.l * P.lc * math.sin(q2)
    Cw1 = -h * (2.0 * w1 * w2 + w2 * w2)
    Cw2 = h * w1 * w1
    G1, G2 = _arm_G(q1, q2, P)
    r1 = tau1 - Cw1 - G1
    r2 = tau2 - Cw2 - G2
    a1 = (M22 * r1 - M12 * r2) / det
    a2 = (-M12 * r1 + M11 * r2) / det
    return a1, a2, (M11, M12, M22, det, h, r1, r2)


def _arm_rhs_p(y: np.ndarray, V: np.ndarray, eps: float, P: _ArmP) -> np.ndarray:
    q1, q2, w1, w2, I1, I2 = (float(v) for v in y)
    V1, V2 = float(V[0]), float(V[1])
    tau1 = P.KI[0] * I1 - P.b[0] * w1
    tau2 = P.KI[1] * I2 - P.b[1] * w2
    a1, a2, _ = _arm_wdot(q1, q2, w1, w2, tau1, tau2, P)
    dI1 = (V1 - P.R[0] * I1 - P.Kw[0] * w1) / eps
    dI2 = (V2 - P.R[1] * I2 - P.Kw[1] * w2) / eps
    return np.array([w1, w2, a1, a2, dI1, dI2])


def _arm_mech_jac(q1, q2, w1, w2, tau1, tau2, P: _ArmP) -> np.ndarray:
    """d(wdot)/d(q1, q2, w1, w2, tau1, tau2) at fixed tau (2 x 6); tau's own w-dependence
    (damping) is added by the caller."""
    a1, a2, (M11, M12, M22, det, h, _r1, _r2) = _arm_wdot(q1, q2, w1, w2, tau1, tau2, P)
    Minv = np.array([[M22, -M12], [-M12, M11]]) / det
    mg = P.m * P.g
    c1, c12 = math.cos(q1), math.cos(q1 + q2)
    dG = np.array(
        [
            [mg * ((P.lc + P.l) * c1 + P.lc * c12), mg * P.lc * c12],
            [mg * P.lc * c12, mg * P.lc * c12],
        ]
    )
    hc = P.m * P.l * P.lc * math.cos(q2)  # dh/dq2
    dCw_dq2 = np.array([-hc * (2.0 * w1 * w2 + w2 * w2), hc * w1 * w1])
    dCw_dw = np.array([[-2.0 * h * w2, -2.0 * h * (w1 + w2)], [2.0 * h * w1, 0.0]])
    s2 = math.sin(q2)
    dM_dq2 = np.array(
        [[-2.0 * P.m * P.l * P.lc * s2, -P.m * P.l * P.lc * s2], [-P.m * P.l * P.lc * s2, 0.0]]
    )
    acc = np.array([a1, a2])
    J = np.zeros((2, 6))
    J[:, 0] = Minv @ (-dG[:, 0])
    J[:, 1] = -Minv @ (dM_dq2 @ acc) + Minv @ (-dCw_dq2 - dG[:, 1])
    J[:, 2:4] = Minv @ (-dCw_dw)
    J[:, 4:6] = Minv
    return J


def arm_rhs(y: Sequence[float], V: Sequence[float], eps: float, **params: Any) -> np.ndarray:
    r"""Full arm + motor vector field ``y' = F(y, V)`` for ``eps > 0``.

    ``y = [q1, q2, w1, w2, I1, I2]``; ``V`` (2,) in V; keyword parameters (defaults of
    DESIGN 4.2): ``m=0.5`` kg, ``l=1.0`` m, ``lc=l/2`` m, ``J=0.167`` kg m^2, ``g=9.81`` m/s^2,
    ``b=0.5`` N m s (damping ``B = b I``), ``R=0.6`` Ohm, ``K_I=0.4`` N m/A, ``K_w=0.4`` V s
    (``b, R, K_I, K_w`` may also be given as 2-vectors, the diagonals).

    Equations::

        q'    = w
        M(q) w' = K_I I - B w - C(q, w) w - G(q)
        eps I'  = V - R I - K_w w              (L = eps * identity)

    Derivation of M, C, G (Lagrangian).  Angles from the -y axis, ``q1`` absolute, ``q2``
    relative; ``s1 = sin q1``, ``c12 = cos(q1+q2)`` etc.  Centres of mass::

        p1 = (lc s1, -lc c1)
        p2 = (l s1 + lc s12, -l c1 - lc c12)

    Link angular velocities are ``w1`` and ``w1 + w2``.  Squared COM speeds::

        |p1'|^2 = lc^2 w1^2
        |p2'|^2 = l^2 w1^2 + lc^2 (w1+w2)^2 + 2 l lc c2 w1 (w1+w2)

    Kinetic energy ``T = 1/2 m|p1'|^2 + 1/2 J w1^2 + 1/2 m|p2'|^2 + 1/2 J (w1+w2)^2
    = 1/2 w^T M(q) w`` with::

        M11 = 2 J + m (l^2 + 2 lc^2 + 2 l lc c2)
        M12 = M21 = J + m (lc^2 + l lc c2)
        M22 = J + m lc^2

    Potential energy (gravity g along -y)::

        P(q) = -m g lc c1 - m g (l c1 + lc c12)

    Euler-Lagrange ``d/dt dL/dw - dL/dq = tau`` with ``L = T - P`` gives
    ``M w' + C w + G = tau``, with C from the Christoffel symbols
    ``c_ijk = 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i)``, ``C_ij = sum_k c_ijk w_k``.  Only
    ``dM/dq2`` is non-zero: ``dM11/dq2 = -2 h``, ``dM12/dq2 = -h``, ``h := m l lc s2``, so::

        C = [[-h w2, -h (w1 + w2)],
             [ h w1,  0          ]]

    (``Mdot - 2 C`` is skew-symmetric) and ``G = dP/dq``::

        G1 = m g ((lc + l) s1 + lc s12)
        G2 = m g lc s12

    Generalised forces: motor torque ``K_I I`` and viscous damping ``-B w`` at each joint.
    """
    if eps <= 0:
        raise ValueError("arm_rhs needs eps > 0; use arm_reduced_rhs for eps = 0")
    return _arm_rhs_p(np.asarray(y, dtype=float), np.asarray(V, dtype=float), eps, _ArmP(**params))


def _arm_jac_p(y: np.ndarray, V: np.ndarray, eps: float, P: _ArmP) -> np.ndarray:
    q1, q2, w1, w2, I1, I2 = (float(v) for v in y)
    tau1 = P.KI[0] * I1 - P.b[0] * w1
    tau2 = P.KI[1] * I2 - P.b[1] * w2
    Jm = _arm_mech_jac(q1, q2, w1, w2, tau1, tau2, P)
    Minv = Jm[:, 4:6]
    Jac = np.zeros((6, 6))
    Jac[0, 2] = 1.0
    Jac[1, 3] = 1.0
    Jac[2:4, 0:2] = Jm[:, 0:2]
    Jac[2:4, 2:4] = Jm[:, 2:4] - Minv @ np.diag(P.b)
    Jac[2:4, 4:6] = Minv @ np.diag(P.KI)
    Jac[4, 2] = -P.Kw[0] / eps
    Jac[5, 3] = -P.Kw[1] / eps
    Jac[4, 4] = -P.R[0] / eps
    Jac[5, 5] = -P.R[1] / eps
    return Jac


def arm_jac(y: Sequence[float], V: Sequence[float], eps: float, **params: Any) -> np.ndarray:
    """Analytic Jacobian ``dF/dy`` (6 x 6) of :func:`arm_rhs`."""
    return _arm_jac_p(np.asarray(y, dtype=float), np.asarray(V, dtype=float), eps, _ArmP(**params))


def _arm_reduced_p(x: np.ndarray, V: np.ndarray, P: _ArmP) -> np.ndarray:
    q1, q2, w1, w2 = (float(v) for v in x)
    I1 = (float(V[0]) - P.Kw[0] * w1) / P.R[0]
    I2 = (float(V[1]) - P.Kw[1] * w2) / P.R[1]
    tau1 = P.KI[0] * I1 - P.b[0] * w1
    tau2 = P.KI[1] * I2 - P.b[1] * w2
    a1, a2, _ = _arm_wdot(q1, q2, w1, w2, tau1, tau2, P)
    return np.array([w1, w2, a1, a2])


def _arm_reduced_jac_p(x: np.ndarray, V: np.ndarray, P: _ArmP) -> np.ndarray:
    I = arm_i_eq(x, V, R=P.R, K_w=P.Kw)
    Jf = _arm_jac_p(np.concatenate([x, I]), V, 1.0, P)
    # chain rule through I_eq(w): dI/dw = -diag(K_w / R)
    dI_dw = -np.diag([P.Kw[0] / P.R[0], P.Kw[1] / P.R[1]])
    Jr = Jf[0:4, 0:4].copy()
    Jr[:, 2:4] += Jf[0:4, 4:6] @ dI_dw
    return Jr


def arm_reduced_rhs(x: Sequence[float], V: Sequence[float], **params: Any) -> np.ndarray:
    """Reduced arm model (paper eq. 9), ``x = [q1, q2, w1, w2]``, ``I = I_eq(x, V)``.

    Equivalently ``M w' = K_I R^-1 V - B_f w - C w - G`` with ``B_f = B + K_I R^-1 K_w``.
    """
    return _arm_reduced_p(np.asarray(x, dtype=float), np.asarray(V, dtype=float), _ArmP(**params))


def arm_pd_voltage(
    x: Sequence[float],
    *,
    Kp: float = 10.0,
    Kd: float = 4.0,
    q_target: Sequence[float] = (math.pi, 0.0),
    **params: Any,
) -> np.ndarray:
    """Paper's nominal: PD + gravity compensation mapped to volts through the reduced model,
    ``V = R K_I^-1 (Kp (q_target - q) - Kd w + G(q)) + K_w w`` (V)."""
    P = _ArmP(**params)
    x = np.asarray(x, dtype=float)
    q, w = x[0:2], x[2:4]
    G = np.array(_arm_G(float(q[0]), float(q[1]), P))
    tau = Kp * (np.asarray(q_target, dtype=float) - q) - Kd * w + G
    R = np.array(P.R)
    KI = np.array(P.KI)
    Kw = np.array(P.Kw)
    return R / KI * tau + Kw * w


# --------------------------------------------------------------------------------------------
# Toy
# --------------------------------------------------------------------------------------------


def toy_z_eq(x: Any, u: Any) -> float:
    """``z_eq(x, u) = u + x``."""
    return float(np.asarray(u, dtype=float).reshape(-1)[0]) + float(
        np.asarray(x, dtype=float).reshape(-1)[0]
    )


def toy_rhs(y: Sequence[float], u: Any, eps: float) -> np.ndarray:
    """``x' = z - x``, ``z' = (u + x - z) / eps`` for ``y = [x, z]``, ``eps > 0``."""
    if eps <= 0:
        raise ValueError("toy_rhs needs eps > 0; use toy_reduced_rhs for eps = 0")
    x, z = float(y[0]), float(y[1])
    u = float(np.asarray(u, dtype=float).reshape(-1)[0])
    return np.array([z - x, (u + x - z) / eps])


def _toy_jac(eps: float) -> np.ndarray:
    return np.array([[-1.0, 1.0], [1.0 / eps, -1.0 / eps]])


def toy_reduced_rhs(x: Any, u: Any) -> np.ndarray:
    """Reduced toy: ``x' = z_eq - x = u``; returns shape (1,)."""
    xs = float(np.asarray(x, dtype=float).reshape(-1)[0])
    return np.array([toy_z_eq(xs, u) - xs])


# --------------------------------------------------------------------------------------------
# Plant + primal-dual optimiser
# --------------------------------------------------------------------------------------------


def plant_h(x: Any, *, rho: float = 50.0, x_max: float = 10.0, **_: Any) -> float:
    """Log-sum-exp barrier ``h = -(1/rho) ln(e^{-rho x} + e^{-rho (x_max - x)})``, computed
    stably as ``min(h1, h2) - ln(1 + e^{-rho |h1 - h2|}) / rho``."""
    x = float(np.asarray(x, dtype=float).reshape(-1)[0])
    h1, h2 = x, x_max - x
    return min(h1, h2) - math.log1p(math.exp(-rho * abs(h1 - h2))) / rho


def plant_dh(x: Any, *, rho: float = 50.0, x_max: float = 10.0, **_: Any) -> float:
    """``h'(x) = w1 - w2`` (softmin weights of h1, h2) ``= tanh(rho (x_max - 2 x) / 2)``."""
    x = float(np.asarray(x, dtype=float).reshape(-1)[0])
    return math.tanh(0.5 * rho * (x_max - 2.0 * x))


def plant_d2h(x: Any, *, rho: float = 50.0, x_max: float = 10.0, **_: Any) -> float:
    """``h''(x) = -rho (1 - h'(x)^2)``."""
    a = plant_dh(x, rho=rho, x_max=x_max)
    return -rho * (1.0 - a * a)


def plant_g(
    u: float,
    x: Any,
    *,
    rho: float = 50.0,
    gamma: float = 2.0,
    eta: float = 0.1,
    x_max: float = 10.0,
) -> float:
    """QP constraint ``g(u, x) = h'(x) u + gamma h(x) - eta`` (feasible iff >= 0)."""
    return (
        plant_dh(x, rho=rho, x_max=x_max) * float(u)
        + gamma * plant_h(x, rho=rho, x_max=x_max)
        - eta
    )


def plant_rhs(
    y: Sequence[float],
    pi_des: Any,
    eps: float,
    *,
    rho: float = 50.0,
    gamma: float = 2.0,
    eta: float = 0.1,
    x_max: float = 10.0,
) -> np.ndarray:
    """Projected primal-dual flow, ``y = [x, u, lam]``, ``eps > 0`` (Lagrangian
    ``(u - pi_des)^2 - lam g``)::

        x'       = u
        eps u'   = -2 (u - pi_des) + lam h'(x)
        eps lam' = -g(u, x)            if lam > 0
                   max(-g(u, x), 0)    if lam <= 0   (projection onto lam >= 0)

    This is the (discontinuous) field itself; the integrators do not feed it to Radau but
    integrate the two smooth modes separately (``_plant_hybrid``).
    """
    if eps <= 0:
        raise ValueError("plant_rhs needs eps > 0; use plant_reduced_rhs for eps = 0")
    x, u, lam = float(y[0]), float(y[1]), float(y[2])
    pi = float(np.asarray(pi_des, dtype=float).reshape(-1)[0])
    a = plant_dh(x, rho=rho, x_max=x_max)
    ng = -(a * u + gamma * plant_h(x, rho=rho, x_max=x_max) - eta)
    dlam = ng if lam > 0 else max(ng, 0.0)
    return np.array([u, (-2.0 * (u - pi) + lam * a) / eps, dlam / eps])


def plant_exact_qp(
    x: Any,
    pi_des: Any,
    *,
    rho: float = 50.0,
    gamma: float = 2.0,
    eta: float = 0.1,
    x_max: float = 10.0,
) -> tuple[float, float]:
    """Closed-form CBF-QP ``min_u (u - pi_des)^2  s.t.  a u + c >= 0`` with ``a = h'(x)``,
    ``c = gamma h(x) - eta``; returns ``(u*, lam*)`` (lam* the multiplier of the Lagrangian
    ``(u - pi_des)^2 - lam (a u + c)``).

    * ``a pi_des + c >= 0``: ``u* = pi_des``, ``lam* = 0``;
    * otherwise (then ``a != 0`` or the QP is infeasible): ``u* = -c / a`` i.e.
      ``pi_des - (a pi_des + c) / a``, ``lam* = -2 (a pi_des + c) / a^2``.
    """
    xs = float(np.asarray(x, dtype=float).reshape(-1)[0])
    pi = float(np.asarray(pi_des, dtype=float).reshape(-1)[0])
    a = plant_dh(xs, rho=rho, x_max=x_max)
    c = gamma * plant_h(xs, rho=rho, x_max=x_max) - eta
    s = a * pi + c
    if s >= 0.0:
        return pi, 0.0
    if a == 0.0:
        raise ValueError(f"CBF-QP infeasible at x={xs} (h'(x)=0 and gamma h - eta < 0)")
    return pi - s / a, -2.0 * s / (a * a)


def plant_exact_qp_u(x: Any, pi_des: Any, **params: Any) -> float:
    """``u*(x, pi_des)`` of :func:`plant_exact_qp`."""
    return plant_exact_qp(x, pi_des, **params)[0]


def plant_z_eq(x: Any, pi_des: Any, **params: Any) -> np.ndarray:
    """Fast equilibrium ``z_eq = (u*, lam*)``, the KKT point of the CBF-QP."""
    return np.array(plant_exact_qp(x, pi_des, **params))


def plant_reduced_rhs(x: Any, pi_des: Any, **params: Any) -> np.ndarray:
    """Reduced plant ``x' = u*(x, pi_des)``; returns shape (1,)."""
    return np.array([plant_exact_qp_u(x, pi_des, **params)])


def _plant_active_rhs(y, pi, eps, p):
    x, u, lam = float(y[0]), float(y[1]), float(y[2])
    a = plant_dh(x, **p)
    ng = -(a * u + p["gamma"] * plant_h(x, **p) - p["eta"])
    return np.array([u, (-2.0 * (u - pi) + lam * a) / eps, ng / eps])


def _plant_inactive_rhs(y, pi, eps, p):
    u = float(y[1])
    return np.array([u, -2.0 * (u - pi) / eps, 0.0])


def _plant_active_jac(y, pi, eps, p):
    x, u, lam = float(y[0]), float(y[1]), float(y[2])
    a = plant_dh(x, **p)
    da = plant_d2h(x, **p)
    return np.array(
        [
            [0.0, 1.0, 0.0],
            [lam * da / eps, -2.0 / eps, a / eps],
            [-(da * u + p["gamma"] * a) / eps, -a / eps, 0.0],
        ]
    )


def _plant_inactive_jac(y, pi, eps, p):
    return np.array([[0.0, 1.0, 0.0], [0.0, -2.0 / eps, 0.0], [0.0, 0.0, 0.0]])


def _plant_neg_g(y, p) -> float:
    x, u = float(y[0]), float(y[1])
    return -(plant_dh(x, **p) * u + p["gamma"] * plant_h(x, **p) - p["eta"])


def _plant_initial_mode(y, pi, eps, p) -> str:
    """'active' iff lam > 0, or lam = 0 and -g > 0, or -g = 0 and -g is increasing under the
    inactive dynamics (tie-break by the time derivative)."""
    lam = float(y[2])
    if lam < 0:
        raise ValueError(f"lam must be >= 0, got {lam}")
    if lam > 0:
        return "active"
    ng = _plant_neg_g(y, p)
    scale = 1e-13 * (1.0 + abs(float(y[1])) + abs(plant_h(y[0], **p)))
    if ng > scale:
        return "active"
    if ng < -scale:
        return "inactive"
    x, u = float(y[0]), float(y[1])
    a, da = plant_dh(x, **p), plant_d2h(x, **p)
    du = -2.0 * (u - pi) / eps
    dng = -((da * u + p["gamma"] * a) * u + a * du)
    return "active" if dng > 0 else "inactive"


def _segments(
    modes: dict[str, tuple[Callable, Callable | None, Callable, int, str]],
    mode: str,
    y0: np.ndarray,
    t0: float,
    t1: float,
    method: str,
    rtol: float,
    atol: float,
    max_step: float,
    keep_steps: bool,
    fix_state: Callable[[np.ndarray, str], np.ndarray],
    max_switches: int = 10_000,
):
    """Integrate a hybrid system mode by mode.

    ``modes[name] = (fun(t, y), jac(t, y) or None, event(t, y), direction, next_mode)``: in
    mode ``name`` the smooth field ``fun`` is integrated until the terminal ``event`` crosses
    zero in ``direction``, then the state is passed through ``fix_state(y, next_mode)`` and
    integration continues in ``next_mode``.  Returns ``(ts, ys, y_end, mode_end, switches)``
    with ``switches`` a list of ``(t, from_mode, to_mode)``.
    """
    ts: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    switches: list[tuple[float, str, str]] = []
    t, y = float(t0), np.array(y0, dtype=float)
    n_stall = 0
    while True:
        fun, jac, event, direction, nxt = modes[mode]

        def ev(tt, yy, _e=event):
            return _e(tt, yy)

        ev.terminal = True
        ev.direction = direction
        kw: dict[str, Any] = {
            "method": method,
            "rtol": rtol,
            "atol": atol,
            "max_step": max_step,
            "events": ev,
        }
        if jac is not None and method in ("Radau", "BDF", "LSODA"):
            kw["jac"] = jac
        sol = solve_ivp(fun, (t, t1), y, **kw)
        if sol.status < 0:
            raise RuntimeError(f"solve_ivp failed in mode {mode!r}: {sol.message}")
        if keep_steps:
            ts.append(sol.t if not ts else sol.t[1:])
            ys.append(sol.y.T if not ys else sol.y.T[1:])
        if sol.status == 1:  # terminal event
            # solve_ivp ends sol.t / sol.y at the event point itself
            te = float(sol.t_events[0][0])
            ye = np.array(sol.y_events[0][0], dtype=float)
            n_stall = n_stall + 1 if te - t <= 1e-14 * max(1.0, abs(t)) else 0
            if n_stall > 2:
                raise RuntimeError(f"hybrid integration stalled at t={te} (mode {mode!r})")
            switches.append((te, mode, nxt))
            if len(switches) > max_switches:
                raise RuntimeError("too many mode switches (Zeno?)")
            y = fix_state(ye, nxt)
            t = te
            mode = nxt
            if keep_steps:  # store the fixed-up state (lam := 0 exactly) at the event
                ys[-1] = ys[-1].copy()
                ys[-1][-1] = y
            continue
        return ts, ys, np.array(sol.y[:, -1]), mode, switches


def _plant_hybrid(y0, t0, t1, pi_of, eps, p, method, rtol, atol, max_step, keep_steps, jac_ok):
    """Projected primal-dual flow: mode 'active' (smooth, lam' = -g/eps) until lam hits 0
    from above -> 'inactive' (lam held at exactly 0, lam' = 0) until -g crosses 0 upwards ->
    'active'.  ``pi_of(y)`` gives pi_des (a constant or a feedback law)."""

    def f_act(t, y):
        return _plant_active_rhs(y, pi_of(y), eps, p)

    def f_ina(t, y):
        return _plant_inactive_rhs(y, pi_of(y), eps, p)

    j_act = (lambda t, y: _plant_active_jac(y, pi_of(y), eps, p)) if jac_ok else None
    j_ina = (lambda t, y: _plant_inactive_jac(y, pi_of(y), eps, p)) if jac_ok else None

    modes = {
        "active": (f_act, j_act, lambda t, y: y[2], -1, "inactive"),
        "inactive": (f_ina, j_ina, lambda t, y: _plant_neg_g(y, p), +1, "active"),
    }

    def fix(y, mode):
        y = y.copy()
        if mode == "inactive" or y[2] < 0:
            y[2] = 0.0
        return y

    y0 = np.array(y0, dtype=float)
    mode = _plant_initial_mode(y0, pi_of(y0), eps, p)
    if mode == "inactive":
        y0[2] = 0.0
    return _segments(modes, mode, y0, t0, t1, method, rtol, atol, max_step, keep_steps, fix)


def _plant_reduced_s(x, pi, p) -> float:
    """QP slack at ``u = pi``: ``h'(x) pi + gamma h(x) - eta`` (< 0 -> constraint active)."""
    return plant_dh(x, **p) * pi + p["gamma"] * plant_h(x, **p) - p["eta"]


def _plant_reduced_hybrid(x0, t0, t1, pi_of, p, method, rtol, atol, max_step, keep_steps):
    """Reduced plant ``x' = u*(x, pi)``: 'free' (u = pi) while the slack ``s >= 0``,
    'constrained' (u = -(gamma h - eta) / h') while ``s < 0``; switch on ``s = 0``."""

    def s_of(y):
        return _plant_reduced_s(float(y[0]), pi_of(y), p)

    def f_free(t, y):
        return np.array([pi_of(y)])

    def f_con(t, y):
        x = float(y[0])
        return np.array([-(p["gamma"] * plant_h(x, **p) - p["eta"]) / plant_dh(x, **p)])

    modes = {
        "free": (f_free, None, lambda t, y: s_of(y), -1, "constrained"),
        "constrained": (f_con, None, lambda t, y: s_of(y), +1, "free"),
    }
    y0 = np.array(x0, dtype=float).reshape(1)
    s0 = s_of(y0)
    tol = 1e-13 * (1.0 + abs(plant_h(y0[0], **p)))
    if s0 < -tol:
        mode = "constrained"
    elif s0 > tol:
        mode = "free"
    else:  # on the switching surface: look where the (common) flow takes s
        d = 1e-7 * (1.0 + abs(pi_of(y0)))
        mode = "constrained" if s_of(y0 + d * np.sign(pi_of(y0))) < s0 else "free"
    return _segments(
        modes, mode, y0, t0, t1, method, rtol, atol, max_step, keep_steps, lambda y, m: y
    )


# --------------------------------------------------------------------------------------------
# Integrators
# --------------------------------------------------------------------------------------------


def _input_vec(system: str, u: Any) -> np.ndarray:
    return np.asarray(u, dtype=float).reshape(_N_INPUT[system])


def _z_eq(system: str, x: np.ndarray, u: np.ndarray, P: Any, p: dict) -> np.ndarray:
    if system == "arm":
        return arm_i_eq(x, u, R=P.R, K_w=P.Kw)
    if system == "toy":
        return np.array([toy_z_eq(x, u)])
    return plant_z_eq(x, u, **p)


def _split_y0(system: str, y0: Any, eps: float) -> np.ndarray:
    y0 = np.asarray(y0, dtype=float).reshape(-1)
    ns, nf = _N_SLOW[system], _N_FAST[system]
    if eps > 0:
        if y0.size != ns + nf:
            raise ValueError(f"{system}: y0 must have {ns + nf} entries for eps > 0")
        return y0.copy()
    if y0.size not in (ns, ns + nf):
        raise ValueError(f"{system}: y0 must have {ns} or {ns + nf} entries for eps = 0")
    return y0[:ns].copy()


def _resolve(system: str, params: dict[str, Any] | None):
    if system not in _DEFAULTS:
        raise ValueError(f"system must be one of {sorted(_DEFAULTS)}, got {system!r}")
    params = _check_params(system, params)
    if system == "arm":
        return _ArmP(**params), {}
    p = dict(_DEFAULTS[system])
    p.update(params)
    if system == "plant":
        p = {k: float(v) for k, v in p.items()}
    return None, p


def _smooth_fun_jac(system: str, eps: float, u_of: Callable, P: Any, with_jac: bool):
    """Right-hand side (and Jacobian) of the smooth systems arm / toy, full or reduced."""
    if system == "arm":
        if eps > 0:
            fun = lambda t, y: _arm_rhs_p(y, u_of(y), eps, P)
            jac = (lambda t, y: _arm_jac_p(y, u_of(y), eps, P)) if with_jac else None
        else:
            fun = lambda t, x: _arm_reduced_p(x, u_of(x), P)
            jac = (lambda t, x: _arm_reduced_jac_p(x, u_of(x), P)) if with_jac else None
    else:
        if eps > 0:
            fun = lambda t, y: toy_rhs(y, u_of(y), eps)
            jac = (lambda t, y: _toy_jac(eps)) if with_jac else None
        else:
            fun = lambda t, x: toy_reduced_rhs(x, u_of(x))
            jac = (lambda t, x: np.zeros((1, 1))) if with_jac else None
    return fun, jac


def rollout(
    system: str,
    y0: Any,
    inputs: Any,
    dt: float,
    eps: float,
    *,
    params: dict[str, Any] | None = None,
    method: str = "LSODA",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_step: float = np.inf,
    return_switches: bool = False,
):
    """Open-loop rollout with piecewise-constant input.

    ``inputs[k]`` is held over ``[k dt, (k+1) dt]``.  Returns the states at the step
    boundaries, shape ``(len(inputs) + 1, n_slow + n_fast)``.

    * ``eps > 0``: each interval is integrated with ``solve_ivp(method, rtol, atol)`` (analytic
      Jacobians for Radau/BDF/LSODA); the plant mode by mode with events (``_plant_hybrid``).
    * ``eps == 0``: the reduced model is integrated for the slow state; the fast columns hold
      ``z_eq``.  Convention: row 0 is ``z_eq(x_0, inputs[0])`` (the fast part of ``y0``, if given,
      is ignored), row ``k >= 1`` is ``z_eq(x_k, inputs[k-1])`` -- the left limit at ``t = k dt``,
      which is the ``eps -> 0`` limit of the full solution there.  For the plant ``z_eq`` is
      ``(u*, lam*)`` (QP solution and multiplier); the reduced plant is integrated with events on
      the QP's active-set switch.

    ``return_switches=True`` (plant only) also returns the list of ``(t, from_mode, to_mode)``
    mode switches (modes ``active``/``inactive`` for eps > 0, ``free``/``constrained`` for 0).
    """
    if eps < 0:
        raise ValueError("eps must be >= 0")
    if dt <= 0:
        raise ValueError("dt must be > 0")
    P, p = _resolve(system, params)
    U = np.asarray(inputs, dtype=float)
    N = U.shape[0]
    U = U.reshape(N, _N_INPUT[system])
    if return_switches and system != "plant":
        raise ValueError("return_switches is only meaningful for the plant")
    y = _split_y0(system, y0, eps)
    ns = _N_SLOW[system]
    n = ns + _N_FAST[system]
    out = np.empty((N + 1, n))
    if eps > 0:
        out[0] = y
    else:
        out[0, :ns] = y
        out[0, ns:] = _z_eq(system, y, U[0] if N else np.zeros(_N_INPUT[system]), P, p)
    all_switches: list[tuple[float, str, str]] = []
    for k in range(N):
        uk = U[k]
        t0, t1 = k * dt, (k + 1) * dt
        if system == "plant":
            pik = float(uk[0])
            if eps > 0:
                _, _, y, _, sw = _plant_hybrid(
                    y,
                    t0,
                    t1,
                    lambda yy, c=pik: c,
                    eps,
                    p,
                    method,
                    rtol,
                    atol,
                    max_step,
                    False,
                    True,
                )
            else:
                _, _, y, _, sw = _plant_reduced_hybrid(
                    y, t0, t1, lambda yy, c=pik: c, p, method, rtol, atol, max_step, False
                )
            all_switches.extend(sw)
        else:
            fun, jac = _smooth_fun_jac(system, eps, lambda yy, c=uk: c, P, True)
            kw: dict[str, Any] = {
                "method": method,
                "rtol": rtol,
                "atol": atol,
                "max_step": max_step,
            }
            if method in ("Radau", "BDF", "LSODA"):
                kw["jac"] = jac
            sol = solve_ivp(fun, (t0, t1), y, **kw)
            if sol.status != 0:
                raise RuntimeError(f"solve_ivp failed: {sol.message}")
            y = np.array(sol.y[:, -1])
        if eps > 0:
            out[k + 1] = y
        else:
            out[k + 1, :ns] = y
            out[k + 1, ns:] = _z_eq(system, y, uk, P, p)
    if return_switches:
        return out, all_switches
    return out


def closed_loop(
    system: str,
    y0: Any,
    feedback: Callable[[np.ndarray, np.ndarray | None], Any],
    T: float,
    eps: float,
    max_step: float | None = None,
    *,
    params: dict[str, Any] | None = None,
    method: str = "Radau",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    return_switches: bool = False,
):
    """Continuous closed loop ``u = feedback(x, z)`` evaluated at every solver stage, over
    ``[0, T]``.

    ``feedback(x, z)`` gets the slow state ``x`` (array, shape (n_slow,)) and the fast state
    ``z`` (shape (n_fast,)) and returns the input (arm: (2,) volts; toy: u; plant: pi_des).
    Returns ``(t, Y, y_T)``: the solver's own step times (plus event points for the plant), the
    full states there (shape (len(t), n_slow + n_fast)), and the final state.

    ``eps == 0``: the reduced model ``x' = f(x, z_eq(x, u), u)`` with ``u = feedback(x, None)``
    -- in that case the feedback must depend on ``x`` only (``z`` is passed as ``None``; a law
    that needs ``z`` would make ``u = k(x, z_eq(x, u))`` an implicit equation, which this
    reference does not solve).  The fast columns of ``Y`` are ``z_eq(x, feedback(x, None))``.

    Radau uses finite-difference Jacobians here (the feedback's derivative is unknown).  The
    plant is integrated with the same mode/event logic as :func:`rollout`.
    """
    if eps < 0:
        raise ValueError("eps must be >= 0")
    if T <= 0:
        raise ValueError("T must be > 0")
    P, p = _resolve(system, params)
    ns = _N_SLOW[system]
    max_step = np.inf if max_step is None else float(max_step)
    y = _split_y0(system, y0, eps)

    if eps > 0:

        def u_of(yy):
            return _input_vec(system, feedback(np.array(yy[:ns]), np.array(yy[ns:])))

    else:

        def u_of(yy):
            return _input_vec(system, feedback(np.array(yy[:ns]), None))

    switches: list[tuple[float, str, str]] = []
    if system == "plant":
        pi_of = lambda yy: float(u_of(yy)[0])
        if eps > 0:
            ts, ys, yT, _, switches = _plant_hybrid(
                y, 0.0, T, pi_of, eps, p, method, rtol, atol, max_step, True, False
            )
        else:
            ts, ys, yT, _, switches = _plant_reduced_hybrid(
                y, 0.0, T, pi_of, p, method, rtol, atol, max_step, True
            )
        t = np.concatenate(ts)
        Y = np.concatenate(ys, axis=0)
    else:
        if return_switches:
            raise ValueError("return_switches is only meaningful for the plant")
        fun, _ = _smooth_fun_jac(system, eps, u_of, P, False)
        sol = solve_ivp(fun, (0.0, T), y, method=method, rtol=rtol, atol=atol, max_step=max_step)
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        t, Y, yT = sol.t, sol.y.T, np.array(sol.y[:, -1])
    if eps == 0:
        Z = np.array([_z_eq(system, xx, u_of(xx), P, p) for xx in Y])
        Y = np.concatenate([Y, Z], axis=1)
        yT = Y[-1].copy()
    if return_switches:
        return t, Y, yT, switches
    return t, Y, yT
