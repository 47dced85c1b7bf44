r"""Planar 2-DoF robot arm driven by DC motors (paper section "Robotic Manipulator", Table I).

Slow state :math:`x = (q, \omega) \in \mathbb{R}^4` (rad, rad/s), fast state :math:`z = I` (A),
input :math:`u = V` (V):

.. math::
    \dot q = \omega, \qquad
    \dot\omega = M(q)^{-1}\big(K_I I - B\omega - C(q,\omega)\omega - G(q)\big), \qquad
    L \dot I = V - R I - K_\omega \omega,

with :math:`L = \epsilon I_2` the inductance. The equilibrium is
:math:`I_{eq} = R^{-1}(V - K_\omega\omega)` and the reduced model (eq. 9) is
:math:`\dot\omega = M^{-1}(K_I R^{-1} V - B_f\omega - C\omega - G)`,
:math:`B_f = B + K_I R^{-1}K_\omega`.

Geometry: the arm moves in the vertical plane, gravity :math:`g` along :math:`-y`, :math:`q = 0`
hangs straight down, :math:`q_1` is counter-clockwise from the :math:`-y` axis, and the end
effector is :math:`p(q) = (l\sin q_1 + l\sin(q_1+q_2),\ -l\cos q_1 - l\cos(q_1+q_2))`. With
identical links of mass :math:`m`, length :math:`l`, centre of mass at :math:`l_c` and inertia
:math:`J` about it, the standard two-link terms are

.. math::
    M = \begin{bmatrix} 2J + m(2l_c^2 + l^2 + 2 l l_c\cos q_2) & J + m(l_c^2 + l l_c\cos q_2)\\
        J + m(l_c^2 + l l_c\cos q_2) & J + m l_c^2\end{bmatrix},\quad
    C\omega = \begin{bmatrix} -m l l_c\sin q_2\,(2\omega_1\omega_2 + \omega_2^2)\\
        m l l_c \sin q_2\,\omega_1^2\end{bmatrix},\quad
    G = m g\begin{bmatrix} (l_c + l)\sin q_1 + l_c\sin(q_1+q_2)\\ l_c\sin(q_1+q_2)\end{bmatrix}.

Constraints (:math:`N_c = 9`): four joint limits :math:`\bar h_1 = q_1 - q_{min,1}`, ...,
:math:`\bar h_4 = q_{max,2} - q_2`, and five obstacles
:math:`\bar h_{4+k} = \|p(q) - c_k\|^2 - r^2`. The default barrier lifts each by the HOCBF
:math:`h_j = \nabla\bar h_j^\top\omega + \gamma\bar h_j` and aggregates by log-sum-exp with
:math:`\rho`. The boundary layer :math:`dI/d\tau = -R\tilde I` has
:math:`U = |\tilde I|^2/2`, :math:`b_1 = b_2 = 1/2`, :math:`b_3 = R`, :math:`b_4 = 1`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from sp_gym._fastmath import sincos
from sp_gym._jit import njit, njit_alloc, njit_inline
from sp_gym.errors import InvalidParameterError
from sp_gym.safety.barriers import hocbf_lift, soft_min_update
from sp_gym.systems.base import (
    SlowFastSystem,
    SystemKernels,
    check_finite_positive,
    check_float_array,
)

DEG = math.pi / 180.0

_OBSTACLES: tuple[tuple[float, float], ...] = (
    (1.1, -1.7), (2.2, 0.0), (1.9, 0.6), (1.3, 1.7), (-0.4, 2.1),
)

#: Slots of the packed parameter vector ``p`` (:meth:`ArmParams.pack`), shared with the
#: lane-parallel stepper (:mod:`sp_gym._arm_lanes`).
P_M, P_L, P_LC, P_J, P_G, P_B, P_R, P_KI, P_KW = 0, 1, 2, 3, 4, 5, 6, 7, 8
P_QMIN1, P_QMIN2, P_QMAX1, P_QMAX2, P_GAMMA, P_RHO, P_RADIUS, P_NOBS, P_C0 = (
    9, 10, 11, 12, 13, 14, 15, 16, 17,
)


@dataclass(frozen=True)
class ArmParams:
    """Physical and barrier parameters of the arm (defaults: paper Table I, DESIGN 4.2).

    Attributes:
        m: link mass (kg). l: link length (m). lc: distance of the centre of mass from the joint
        (m). J: link inertia about its centre of mass (kg m^2). g: gravity (m/s^2).
        b: joint viscous damping (N m s/rad). R: motor resistance (Ohm). K_I: torque constant
        (N m/A). K_w: back-EMF constant (V s/rad).
        q_min, q_max: joint limits (rad). obstacle_centres: workspace centres (m).
        obstacle_radius: (m). hocbf_gamma: :math:`\\gamma` of the HOCBF lift (1/s).
        rho: log-sum-exp sharpness.
    """

    m: float = 0.5
    l: float = 1.0
    lc: float = 0.5
    J: float = 0.167
    g: float = 9.81
    b: float = 0.5
    R: float = 0.6
    K_I: float = 0.4
    K_w: float = 0.4
    q_min: tuple[float, float] = (0.0, -80.0 * DEG)
    q_max: tuple[float, float] = (185.0 * DEG, 80.0 * DEG)
    obstacle_centres: tuple[tuple[float, float], ...] = field(default=_OBSTACLES)
    obstacle_radius: float = 0.3
    hocbf_gamma: float = 10.0
    rho: float = 50.0

    def __post_init__(self) -> None:
        for name in ("m", "l", "lc", "J", "R", "K_I", "K_w", "obstacle_radius", "hocbf_gamma",
                     "rho"):
            check_finite_positive(name, getattr(self, name))
        for name in ("g", "b"):
            check_finite_positive(name, getattr(self, name), allow_zero=True)
        qmin = check_float_array("q_min", self.q_min, (2,), "two finite angles (rad)")
        qmax = check_float_array("q_max", self.q_max, (2,), "two finite angles (rad)")
        if not np.all(qmin < qmax):
            raise InvalidParameterError(
                "q_min and q_max must be pairs (rad) with q_min < q_max, "
                f"got {self.q_min}, {self.q_max}"
            )
        try:
            c = np.asarray(self.obstacle_centres, float)
        except (TypeError, ValueError):
            c = np.zeros(0)
        if c.ndim != 2 or c.shape[1] != 2 or not np.all(np.isfinite(c)):
            raise InvalidParameterError(
                "obstacle_centres must be a sequence of finite (x, y) pairs, "
                f"got {self.obstacle_centres}"
            )

    def pack(self) -> np.ndarray:
        c = np.asarray(self.obstacle_centres, float).reshape(-1)
        head = [self.m, self.l, self.lc, self.J, self.g, self.b, self.R, self.K_I, self.K_w,
                self.q_min[0], self.q_min[1], self.q_max[0], self.q_max[1],
                self.hocbf_gamma, self.rho, self.obstacle_radius, len(self.obstacle_centres)]
        return np.concatenate([np.asarray(head, float), c])


@njit_inline
def angles(q1, q2):
    """``(sin q1, cos q1, sin q2, cos q2, sin(q1+q2), cos(q1+q2))`` from two :func:`sincos`.

    Every arm kernel takes its trigonometry from here: two shared argument reductions instead of
    up to six C-library calls (the sum angle by the addition theorem, within 3e-16).
    """
    s1, c1 = sincos(q1)
    s2, c2 = sincos(q2)
    return s1, c1, s2, c2, s1 * c2 + c1 * s2, c1 * c2 - s1 * s2


@njit_inline
def _mass(c2, p):
    m, l, lc, J = p[P_M], p[P_L], p[P_LC], p[P_J]
    m22 = J + m * lc * lc
    m12 = m22 + m * l * lc * c2
    m11 = 2.0 * J + m * (2.0 * lc * lc + l * l + 2.0 * l * lc * c2)
    return m11, m12, m22


@njit_inline
def _gravity(s1, s12, p):
    m, l, lc, g = p[P_M], p[P_L], p[P_LC], p[P_G]
    return m * g * ((lc + l) * s1 + lc * s12), m * g * lc * s12


@njit_inline
def mass_matrix(q2, p):
    """Entries ``(M11, M12, M22)`` of :math:`M(q)` (depends on :math:`q_2` only)."""
    return _mass(sincos(q2)[1], p)


@njit_inline
def gravity(q1, q2, p):
    """:math:`G(q)`, the gradient of the potential energy."""
    s1, _, _, _, s12, _ = angles(q1, q2)
    return _gravity(s1, s12, p)


@njit_inline
def accel_scalars(w1, w2, tau1, tau2, s1, s2, c2, s12, p):
    r""":math:`\dot\omega = M^{-1}(\tau - C\omega - G)` on scalars, given the angles' sines and
    cosines: ``(dw1, dw2, m11, m12, m22, det M)``.

    The one copy of the arm's rigid-body dynamics: the array kernels below and the lane-parallel
    stepper (:mod:`sp_gym._arm_lanes`) both call it.
    """
    m11, m12, m22 = _mass(c2, p)
    hc = -p[P_M] * p[P_L] * p[P_LC] * s2
    g1, g2 = _gravity(s1, s12, p)
    r1 = tau1 - hc * (2.0 * w1 * w2 + w2 * w2) - g1
    r2 = tau2 + hc * w1 * w1 - g2
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det, m11, m12, m22, det


@njit_inline
def _accel_trig(x, tau1, tau2, s1, s2, c2, s12, p, out):
    """``out = (w, M^{-1}(tau - C w - G))`` for external torques ``tau`` (damping included),
    given the angles' sines and cosines; returns ``(m11, m12, m22, det M)`` for reuse."""
    w1, w2 = x[2], x[3]
    dw1, dw2, m11, m12, m22, det = accel_scalars(w1, w2, tau1, tau2, s1, s2, c2, s12, p)
    out[0] = w1
    out[1] = w2
    out[2] = dw1
    out[3] = dw2
    return m11, m12, m22, det


@njit_inline
def _accel(x, tau1, tau2, p, out):
    """:func:`_accel_trig` at the angles of ``x``."""
    s1, _, s2, c2, s12, _ = angles(x[0], x[1])
    return _accel_trig(x, tau1, tau2, s1, s2, c2, s12, p, out)


@njit_inline
def motor_torque(ki, b, i, w):
    r"""The net joint torque :math:`K_I I - B\omega` of one motor-driven joint.

    The one copy of the motor's mechanical side: ``slow``, ``slow_constraints`` and the lane
    stepper (:mod:`sp_gym._arm_lanes`) call it.
    """
    return ki * i - b * w


@njit_inline
def motor_voltage_balance(u, i, w, r, kw):
    r"""The motor's electrical equation :math:`L\dot I = V - R I - K_\omega\omega` (its right
    side) for one joint: the one copy, called by ``fast`` and the lane stepper."""
    return u - r * i - kw * w


@njit_inline
def motor_current_eq(u, w, r, kw):
    r""":math:`I_{eq} = R^{-1}(V - K_\omega\omega)`, the zero of :func:`motor_voltage_balance`."""
    return (u - kw * w) / r


@njit_inline
def input_gain(k, m11, m12, m22):
    r"""The velocity rows ``(B20, B21, B30, B31)`` of ``k adj(M)``: with :math:`k = K_I/\det M`
    the input matrix :math:`B = \partial f/\partial I = K_I M^{-1}` (with
    :math:`k = K_I/(R\det M)` the reduced model's :math:`G = \partial f/\partial V`).

    The one copy of ``B``: :func:`slow_jac_z`, the fused kernels and the lane stepper call it.
    """
    return k * m22, -k * m12, -k * m12, k * m11


@njit
def slow(x, z, u, p, out):
    b, ki = p[P_B], p[P_KI]
    _accel(x, motor_torque(ki, b, z[0], x[2]), motor_torque(ki, b, z[1], x[3]), p, out)


@njit
def fast(z, x, u, p, out):
    r, kw = p[P_R], p[P_KW]
    out[0] = motor_voltage_balance(u[0], z[0], x[2], r, kw)
    out[1] = motor_voltage_balance(u[1], z[1], x[3], r, kw)


@njit
def z_eq(x, u, p, out):
    r, kw = p[P_R], p[P_KW]
    out[0] = motor_current_eq(u[0], x[2], r, kw)
    out[1] = motor_current_eq(u[1], x[3], r, kw)


@njit_inline
def _input_block(k, m11, m12, m22, out):
    """``out = [[0, 0], [0, 0], k adj(M)]`` (:func:`input_gain` in the velocity rows), the
    shape of both ``B = df/dI`` and the reduced model's ``G = df/dV``."""
    out[0, 0] = 0.0
    out[0, 1] = 0.0
    out[1, 0] = 0.0
    out[1, 1] = 0.0
    out[2, 0], out[2, 1], out[3, 0], out[3, 1] = input_gain(k, m11, m12, m22)


@njit
def slow_jac_z(x, p, B):
    m11, m12, m22 = mass_matrix(x[1], p)
    _input_block(p[P_KI] / (m11 * m22 - m12 * m12), m11, m12, m22, B)


@njit
def reduced_affine(x, p, f0, G):
    bf = p[P_B] + p[P_KI] * p[P_KW] / p[P_R]
    m11, m12, m22, det = _accel(x, -bf * x[2], -bf * x[3], p, f0)
    # G = (df/dI) dI_eq/dV = B R^-1, B = slow_jac_z
    _input_block(p[P_KI] / (p[P_R] * det), m11, m12, m22, G)


@njit_inline
def end_effector(q1, q2, p):
    """:math:`p(q)` in metres."""
    s1, c1, _, _, s12, c12 = angles(q1, q2)
    return end_effector_trig(s1, c1, s12, c12, p)


@njit
def n_constraints(p):
    return 4 + int(p[P_NOBS])


@njit_inline
def end_effector_trig(s1, c1, s12, c12, p):
    """:func:`end_effector` given the angles' sines and cosines."""
    l = p[P_L]
    return l * (s1 + s12), -l * (c1 + c12)


@njit_inline
def obstacle_distance(px, py, cx, cy, r2):
    r""":math:`\|p - c\|^2 - r^2` for the end-effector position ``p`` and an obstacle at ``c``."""
    dx = px - cx
    dy = py - cy
    return dx * dx + dy * dy - r2


@njit_inline
def obstacle_value(px, py, k, p):
    r""":math:`\bar h_{4+k} = \|p - c_k\|^2 - r^2` at the end-effector position ``(px, py)``."""
    return obstacle_distance(px, py, p[P_C0 + 2 * k], p[P_C0 + 2 * k + 1],
                             p[P_RADIUS] * p[P_RADIUS])


@njit_inline
def joint_limit_values(q1, q2, p):
    r"""The four joint-limit constraints :math:`\bar h_1, \ldots, \bar h_4`.

    The one encoding of the joint limits: constraint ``j`` is affine in ``q``, with gradient
    ``JOINT_LIMIT_SIGN[j]`` along the axis ``JOINT_LIMIT_AXIS[j]`` and zero Hessian
    (``constraints_q``, the barrier and the lane stepper all take them from here).
    """
    return q1 - p[P_QMIN1], p[P_QMAX1] - q1, q2 - p[P_QMIN2], p[P_QMAX2] - q2


#: The joint each limit constrains and the sign of its gradient (see :func:`joint_limit_values`).
JOINT_LIMIT_AXIS = (0, 0, 1, 1)
JOINT_LIMIT_SIGN = (1.0, -1.0, 1.0, -1.0)


@njit_inline
def end_effector_jets(s1, c1, s12, c12, l):
    """The end effector :math:`p(q)`, its Jacobian and second derivatives given the angles'
    sines and cosines: ``(px, py, j00, j01, j10, j11, hx00, hx01, hx11, hy00, hy01, hy11)``
    (``j_ka = dp_k/dq_a``, ``hx_ab = d2 px/dq_a dq_b``, ``hy_ab`` likewise)."""
    px, py = l * (s1 + s12), -l * (c1 + c12)
    j00, j01 = l * (c1 + c12), l * c12
    j10, j11 = l * (s1 + s12), l * s12
    hx00, hx01, hx11 = -l * (s1 + s12), -l * s12, -l * s12
    hy00, hy01, hy11 = l * (c1 + c12), l * c12, l * c12
    return px, py, j00, j01, j10, j11, hx00, hx01, hx11, hy00, hy01, hy11


@njit_inline
def obstacle_gradient(dx, dy, j00, j01, j10, j11):
    r"""The gradient in :math:`q` of :math:`\|p - c\|^2 - r^2`, ``d = p - c`` (the one copy:
    ``constraints_q`` and the barrier)."""
    return 2.0 * (j00 * dx + j10 * dy), 2.0 * (j01 * dx + j11 * dy)


@njit_inline
def obstacle_hessian(dx, dy, j00, j01, j10, j11, hx00, hx01, hx11, hy00, hy01, hy11):
    r"""The Hessian ``(H00, H01, H11)`` in :math:`q` of :math:`\|p - c\|^2 - r^2`."""
    return (2.0 * (j00 * j00 + j10 * j10 + dx * hx00 + dy * hy00),
            2.0 * (j00 * j01 + j10 * j11 + dx * hx01 + dy * hy01),
            2.0 * (j01 * j01 + j11 * j11 + dx * hx11 + dy * hy11))


@njit_inline
def _constraint_values_trig(q1, q2, s1, c1, s12, c12, p, out):
    out[0], out[1], out[2], out[3] = joint_limit_values(q1, q2, p)
    px, py = end_effector_trig(s1, c1, s12, c12, p)
    for k in range(int(p[P_NOBS])):
        out[4 + k] = obstacle_value(px, py, k, p)


@njit
def constraint_values(x, p, out):
    s1, c1, _, _, s12, c12 = angles(x[0], x[1])
    _constraint_values_trig(x[0], x[1], s1, c1, s12, c12, p, out)


@njit_inline
def _slow_and_constraints(x, z, p, out, cval):
    """``slow`` into ``out`` and ``constraint_values`` into ``cval`` from one evaluation of the
    angles; returns ``(m11, m12, m22, det M)``."""
    s1, c1, s2, c2, s12, c12 = angles(x[0], x[1])
    b, ki = p[P_B], p[P_KI]
    mass = _accel_trig(x, motor_torque(ki, b, z[0], x[2]), motor_torque(ki, b, z[1], x[3]),
                       s1, s2, c2, s12, p, out)
    _constraint_values_trig(x[0], x[1], s1, c1, s12, c12, p, cval)
    return mass


@njit_inline
def slow_constraints(x, z, u, p, out, cval):
    """``slow`` and ``constraint_values`` at ``x`` from one evaluation of the angles."""
    _slow_and_constraints(x, z, p, out, cval)


@njit_inline
def slow_constraints_jac(x, z, u, p, out, cval, B):
    """:func:`slow_constraints` and :func:`slow_jac_z` at ``x`` from one mass matrix."""
    m11, m12, m22, det = _slow_and_constraints(x, z, p, out, cval)
    _input_block(p[P_KI] / det, m11, m12, m22, B)


@njit
def constraints_q(q1, q2, p, val, grad, hess):
    """Values, gradients ``(N_c, 2)`` and Hessians ``(N_c, 2, 2)`` of :math:`\\bar h_j` in q."""
    s1, c1, _, _, s12, c12 = angles(q1, q2)
    (px, py, j00, j01, j10, j11, hx00, hx01, hx11, hy00, hy01,
     hy11) = end_effector_jets(s1, c1, s12, c12, p[P_L])
    lim = joint_limit_values(q1, q2, p)
    for j in range(4):
        axis, sign = JOINT_LIMIT_AXIS[j], JOINT_LIMIT_SIGN[j]
        val[j] = lim[j]
        grad[j, 0] = sign if axis == 0 else 0.0
        grad[j, 1] = sign if axis == 1 else 0.0
        hess[j, 0, 0] = 0.0
        hess[j, 0, 1] = 0.0
        hess[j, 1, 0] = 0.0
        hess[j, 1, 1] = 0.0
    r2 = p[P_RADIUS] * p[P_RADIUS]
    for k in range(int(p[P_NOBS])):
        j = 4 + k
        cx, cy = p[P_C0 + 2 * k], p[P_C0 + 2 * k + 1]
        dx = px - cx
        dy = py - cy
        val[j] = obstacle_distance(px, py, cx, cy, r2)
        grad[j, 0], grad[j, 1] = obstacle_gradient(dx, dy, j00, j01, j10, j11)
        hess[j, 0, 0], hess[j, 0, 1], hess[j, 1, 1] = obstacle_hessian(
            dx, dy, j00, j01, j10, j11, hx00, hx01, hx11, hy00, hy01, hy11)
        hess[j, 1, 0] = hess[j, 0, 1]


@njit_alloc
def constraints(x, p, out, grad):
    n_c = n_constraints(p)
    g2 = np.empty((n_c, 2))
    h2 = np.empty((n_c, 2, 2))
    constraints_q(x[0], x[1], p, out, g2, h2)
    for j in range(n_c):
        grad[j, 0] = g2[j, 0]
        grad[j, 1] = g2[j, 1]
        grad[j, 2] = 0.0
        grad[j, 3] = 0.0


@njit_alloc
def hocbf_values(x, p, h_out, grad_out):
    """The lifted constraints :math:`h_j(q, \\omega)` ``(N_c,)`` and gradients ``(N_c, 4)``."""
    n_c = n_constraints(p)
    val = np.empty(n_c)
    g2 = np.empty((n_c, 2))
    h2 = np.empty((n_c, 2, 2))
    constraints_q(x[0], x[1], p, val, g2, h2)
    hocbf_lift(val, g2, h2, x[2:4], p[P_GAMMA], h_out, grad_out)


@njit
def barrier(x, p, grad):
    """HOCBF-lifted, log-sum-exp-aggregated barrier :math:`h(q, \\omega)` and its gradient.

    Fused and allocation-free (streaming soft minimum); equal to
    ``soft_min(hocbf_values(x))``, which the tests check.
    """
    s1, c1, _, _, s12, c12 = angles(x[0], x[1])
    return _barrier_trig(x, p, grad, s1, c1, s12, c12)


@njit
def reduced_affine_barrier(x, p, f0, G, grad):
    """:func:`reduced_affine` and :func:`barrier` at ``x`` from one evaluation of the angles,
    bit-identical to the two calls (the CBF filter evaluates both at every stage)."""
    s1, c1, s2, c2, s12, c12 = angles(x[0], x[1])
    bf = p[P_B] + p[P_KI] * p[P_KW] / p[P_R]
    m11, m12, m22, det = _accel_trig(x, -bf * x[2], -bf * x[3], s1, s2, c2, s12, p, f0)
    _input_block(p[P_KI] / (p[P_R] * det), m11, m12, m22, G)
    return _barrier_trig(x, p, grad, s1, c1, s12, c12)


@njit_inline
def _barrier_trig(x, p, grad, s1, c1, s12, c12):
    """:func:`barrier` given the angles' sines and cosines."""
    return _barrier_core(x[0], x[1], x[2], x[3], p, grad, s1, c1, s12, c12, True)


@njit_inline
def barrier_value_trig(q1, q2, w1, w2, p, s1, c1, s12, c12, scratch):
    """The value of :func:`barrier` alone (bit-identical to it), given the angles' sines and
    cosines; ``scratch`` ``(4,)`` is not written (the gradient's slot)."""
    return _barrier_core(q1, q2, w1, w2, p, scratch, s1, c1, s12, c12, False)


@njit_inline
def _barrier_core(q1, q2, w1, w2, p, grad, s1, c1, s12, c12, with_grad):
    """The barrier's soft minimum, and with ``with_grad`` (a constant at each call site) its
    gradient into ``grad``: the value does not depend on it."""
    gamma, rho = p[P_GAMMA], p[P_RHO]
    m = math.inf
    s = 0.0
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    g3 = 0.0
    # joint limits: gradient sign * e_axis, zero Hessian (see joint_limit_values)
    lim = joint_limit_values(q1, q2, p)
    for j in range(4):
        sign, v = JOINT_LIMIT_SIGN[j], lim[j]
        if JOINT_LIMIT_AXIS[j] == 0:
            hj = sign * w1 + gamma * v
            d0, d1, d2, d3 = gamma * sign, 0.0, sign, 0.0
        else:
            hj = sign * w2 + gamma * v
            d0, d1, d2, d3 = 0.0, gamma * sign, 0.0, sign
        m, s, a, b = soft_min_update(m, s, hj, rho)
        if with_grad:
            g0 = a * g0 + b * d0
            g1 = a * g1 + b * d1
            g2 = a * g2 + b * d2
            g3 = a * g3 + b * d3
    (px, py, j00, j01, j10, j11, hx00, hx01, hx11, hy00, hy01,
     hy11) = end_effector_jets(s1, c1, s12, c12, p[P_L])
    r2 = p[P_RADIUS] * p[P_RADIUS]
    for k in range(int(p[P_NOBS])):
        cx, cy = p[P_C0 + 2 * k], p[P_C0 + 2 * k + 1]
        dx = px - cx
        dy = py - cy
        v = obstacle_distance(px, py, cx, cy, r2)
        ga, gb = obstacle_gradient(dx, dy, j00, j01, j10, j11)
        hj = ga * w1 + gb * w2 + gamma * v
        m, s, a, b = soft_min_update(m, s, hj, rho)
        if not with_grad:
            continue
        if a != 1.0:
            g0 *= a
            g1 *= a
            g2 *= a
            g3 *= a
        if b != 0.0:  # the Hessian only for terms with weight (usually one or two of nine)
            haa, hab, hbb = obstacle_hessian(dx, dy, j00, j01, j10, j11, hx00, hx01, hx11,
                                             hy00, hy01, hy11)
            g0 += b * (haa * w1 + hab * w2 + gamma * ga)
            g1 += b * (hab * w1 + hbb * w2 + gamma * gb)
            g2 += b * ga
            g3 += b * gb
    if with_grad:
        grad[0] = g0 / s
        grad[1] = g1 / s
        grad[2] = g2 / s
        grad[3] = g3 / s
    return m - math.log(s) / rho


@njit
def fast_in_mode(z, x, u, p, z_ref, out):
    fast(z, x, u, p, out)


@njit_inline
def _pd_voltages(x, kp, kd, qt1, qt2, p):
    """The PD-with-gravity-compensation voltages of :func:`pd_voltage` (the one copy, also
    behind :func:`pd_nominal`)."""
    s1, _, _, _, s12, _ = angles(x[0], x[1])
    g1, g2 = _gravity(s1, s12, p)
    s = p[P_R] / p[P_KI]
    return (s * (kp * (qt1 - x[0]) - kd * x[2] + g1) + p[P_KW] * x[2],
            s * (kp * (qt2 - x[1]) - kd * x[3] + g2) + p[P_KW] * x[3])


@njit
def pd_voltage(x, q_target, kp, kd, p, out):
    """The paper's nominal: PD with gravity compensation mapped to voltage through the reduced
    model.

    :math:`V = R K_I^{-1}(K_p(q_t - q) - K_d\\omega + G(q)) + K_\\omega\\omega`.
    """
    out[0], out[1] = _pd_voltages(x, kp, kd, q_target[0], q_target[1], p)


@njit
def pd_nominal(x, a, p, nom, out):
    """Filter nominal: the paper's PD voltage plus the action as a residual voltage.

    ``nom = (Kp, Kd, q_target_1, q_target_2)``; ``u_des = pd_voltage(x) + a``.
    """
    v1, v2 = _pd_voltages(x, nom[0], nom[1], nom[2], nom[3], p)
    out[0] = v1 + a[0]
    out[1] = v2 + a[1]


@njit
def energy(x, p):
    """Mechanical energy :math:`\\tfrac12\\omega^\\top M\\omega + P(q)` (J), zero of P at q = 0."""
    m11, m12, m22 = mass_matrix(x[1], p)
    w1, w2 = x[2], x[3]
    kin = 0.5 * (m11 * w1 * w1 + 2.0 * m12 * w1 * w2 + m22 * w2 * w2)
    m, l, lc, g = p[P_M], p[P_L], p[P_LC], p[P_G]
    _, c1, _, _, _, c12 = angles(x[0], x[1])
    pot = m * g * (-lc * c1) + m * g * (-l * c1 - lc * c12) + m * g * (lc + l + lc)
    return kin + pot


class ArmSystem(SlowFastSystem):
    """2-DoF arm + DC motors; ``eps`` is the motor inductance :math:`L` (H)."""

    name: ClassVar[str] = "arm"
    n_x: ClassVar[int] = 4
    n_z: ClassVar[int] = 2
    n_u: ClassVar[int] = 2
    #: the seven primitives and five overrides that share the arm's trigonometry and mass
    #: matrix (``project_fast``/``switch_function`` are the defaults: one smooth mode)
    kernels: ClassVar[SystemKernels] = SystemKernels(
        slow=slow, fast=fast, z_eq=z_eq, reduced_affine=reduced_affine,
        constraints=constraints, barrier=barrier, slow_jac_z=slow_jac_z,
        constraint_values=constraint_values, reduced_affine_barrier=reduced_affine_barrier,
        fast_in_mode=fast_in_mode, slow_constraints=slow_constraints,
        slow_constraints_jac=slow_constraints_jac,
    )
    default_alpha: ClassVar[float] = 10.0
    default_eta: ClassVar[float] = 0.1
    hold_lane_module: ClassVar[str | None] = "sp_gym._arm_lanes"

    def __init__(self, params: ArmParams | None = None) -> None:
        super().__init__(params if params is not None else ArmParams())
        n_obs = len(self.params.obstacle_centres)
        self._names = ("q1>=q1_min", "q1<=q1_max", "q2>=q2_min", "q2<=q2_max") + tuple(
            f"obstacle_{k + 1}" for k in range(n_obs)
        )

    @property
    def constraint_names(self) -> tuple[str, ...]:  # type: ignore[override]
        return self._names

    @property
    def lyapunov_P(self) -> np.ndarray:
        """:math:`U(\\tilde I) = \\tilde I^\\top P \\tilde I` with :math:`P = I/2`."""
        return 0.5 * np.eye(2)

    @property
    def fast_diag(self) -> np.ndarray:
        return np.full(2, -self.params.R)

    @property
    def stiff_substep_factor(self) -> float:
        """Twice the sub-steps where ``h R / eps > 1.25`` (the default ratio): there ETDRK4's
        order reduction left up to 3e-6 relative error after 1 s at 4 or 5 sub-steps
        (1e-4 <= eps <= 6e-4; 20 input sequences against a 300-sub-step solution,
        ``benchmarks/substep_accuracy.py``), at most 5.1e-7 with 10; at eps = 1e-3 (ratio 1.2)
        5 sub-steps leave 4.1e-7."""
        return 2.0

    def barrier_components(self, x: Any) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[override]
        """The 9 HOCBFs :math:`h_j = \\nabla\\bar h_j^\\top\\omega + \\gamma\\bar h_j` and
        their gradients."""
        h = np.empty(self.n_constraints)
        g = np.empty((self.n_constraints, 4))
        hocbf_values(self._vec(x, 4, "x"), self.p_kernel, h, g)
        return h, g

    def end_effector(self, q: np.ndarray) -> np.ndarray:
        return np.array(end_effector(float(q[0]), float(q[1]), self.p_kernel))

    def energy(self, x: np.ndarray) -> float:
        return float(energy(np.asarray(x, float), self.p_kernel))

    def pd_voltage(self, x: np.ndarray, q_target: np.ndarray, kp: float = 10.0,
                   kd: float = 4.0) -> np.ndarray:
        out = np.empty(2)
        pd_voltage(np.asarray(x, float), np.asarray(q_target, float), kp, kd, self.p_kernel, out)
        return out
