"""Tests of the CBF safety filters (``sp_gym.safety.filters``).

* ``apply_filter`` (the compiled closed-form kernel) on random affine conditions: the exact
  ``qp`` against SLSQP and an exact active-set enumeration, feasibility of every method, the
  untouched safe nominal, ``b = 0`` and non-finite inputs;
* the smooth filters (``half_sontag``, ``softplus``): convergence to ``qp`` as ``sigma -> 0``
  (monotone) and continuous differentiability in ``u_des`` across ``psi = 0``;
* ``CBFFilter`` on the arm: its condition ``a + b.u`` against an independent finite-difference
  evaluation of :math:`\\dot h + \\alpha h - \\eta` built from ``tests/reference_models.py``;
  ``qp`` against ``OSQPFilter(components=False)`` and brute force;
* ``OSQPFilter``: all 9 HOCBF rows + the input box, the least-violating input of an infeasible
  problem, non-finite inputs, ``b = 0``;
* construction errors.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.optimize import minimize

try:
    from tests import reference_models as rm
except ImportError:  # pragma: no cover - depends on how pytest puts tests/ on sys.path
    import reference_models as rm

from sp_gym.errors import InvalidParameterError
from sp_gym.safety.filters import (
    METHODS,
    CBFFilter,
    FilterResult,
    FilterStatus,
    OSQPFilter,
    apply_filter,
    filter_feedback,
)
from sp_gym.systems import ArmSystem, ToyParams, ToySystem

CODE = {m: i for i, m in enumerate(METHODS)}
SMOOTH = ("half_sontag", "softplus")
ARM_ALPHA, ARM_ETA = 10.0, 0.1  # DESIGN 4.2: gamma = 10, eta = 0.1
ARM_GAMMA, ARM_RHO = 10.0, 50.0


@pytest.fixture(scope="module")
def arm() -> ArmSystem:
    return ArmSystem()


def random_arm_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """Slow states ``(q1, q2, w1, w2)`` inside the joint box, with sizeable velocities."""
    q1 = rng.uniform(0.02, math.radians(183.0), n)
    q2 = rng.uniform(math.radians(-78.0), math.radians(78.0), n)
    w = rng.uniform(-4.0, 4.0, (n, 2))
    return np.column_stack([q1, q2, w])


def filt(a: float, b, u_des, method: str, sigma: float = 0.1) -> tuple[np.ndarray, int, float]:
    """``apply_filter`` with allocation; returns ``(u, status, correction)``."""
    b = np.asarray(b, dtype=np.float64)
    ud = np.asarray(u_des, dtype=np.float64)
    u = np.empty_like(ud)
    status, corr = apply_filter(float(a), b, ud, CODE[method], sigma, u)
    return u, int(status), float(corr)


# ---------------------------------------------------------------------------------------------
# brute-force references
# ---------------------------------------------------------------------------------------------


def enum_qp(g: np.ndarray, c: np.ndarray, ud: np.ndarray, tol: float = 1e-9) -> np.ndarray | None:
    """Exact ``argmin ||u - ud||`` s.t. ``g u >= c`` by active-set enumeration (any n_u, few rows).

    The strictly convex QP's minimiser is the projection of ``ud`` onto the affine set of some
    linearly independent active subset of at most ``n_u`` rows; every such candidate is
    computed, the feasible ones are kept and the closest one returned (``None``: infeasible).
    """
    g = np.atleast_2d(np.asarray(g, float))
    c = np.asarray(c, float).reshape(-1)
    n = ud.shape[0]
    scale = 1.0 + np.abs(c) + np.abs(g) @ np.abs(ud)
    best, best_d = None, math.inf
    for k in range(n + 1):
        for rows in itertools.combinations(range(g.shape[0]), k):
            if k == 0:
                u = ud.copy()
            else:
                gs = g[list(rows)]
                gram = gs @ gs.T
                if np.linalg.cond(gram) > 1e12:
                    continue
                u = ud + gs.T @ np.linalg.solve(gram, c[list(rows)] - gs @ ud)
            if np.all(g @ u - c >= -tol * scale):
                d = float(np.linalg.norm(u - ud))
                if d < best_d:
                    best, best_d = u, d
    return best


def slsqp_qp(a: float, b: np.ndarray, ud: np.ndarray) -> np.ndarray:
    """``argmin ||u - ud||^2`` s.t. ``a + b.u >= 0`` by scipy's SLSQP."""
    nb = float(np.linalg.norm(b))
    an, bn = a / nb, b / nb  # the same constraint, normalised (better conditioned)
    res = minimize(lambda u: float((u - ud) @ (u - ud)), ud + 1.0,
                   jac=lambda u: 2.0 * (u - ud), method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda u: an + bn @ u,
                                 "jac": lambda u: bn}],
                   options={"ftol": 1e-12, "maxiter": 500})
    # status 8 ("positive directional derivative") is SLSQP stopping at round-off level
    assert res.success or res.status == 8, res.message
    return res.x


def box_rows(u_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``|u_i| <= u_max_i`` as rows ``g u >= c``."""
    n = u_max.shape[0]
    return np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([-u_max, -u_max])


def least_violation_brute(a: np.ndarray, bmat: np.ndarray, u_max: np.ndarray) -> tuple[float, list]:
    """Minimum over the box of the total violation ``sum_j max(0, -(a_j + b_j.u))`` (n_u = 2).

    The objective is convex piecewise linear, so its minimum over the box is attained at a
    vertex of the arrangement formed by the lines ``a_j + b_j.u = 0`` and the box edges: every
    pairwise intersection inside the box (box corners included) is evaluated.
    Returns ``(min violation, minimising candidates)``.
    """
    lines = [(bmat[j], -a[j]) for j in range(a.shape[0])]  # b.u = -a
    for i in range(2):
        e = np.eye(2)[i]
        lines += [(e, u_max[i]), (e, -u_max[i])]
    cands = []
    for (g1, c1), (g2, c2) in itertools.combinations(lines, 2):
        m = np.array([g1, g2])
        if abs(np.linalg.det(m)) < 1e-12 * (1 + np.abs(m).max() ** 2):
            continue
        u = np.linalg.solve(m, [c1, c2])
        if np.all(np.abs(u) <= u_max * (1 + 1e-12)):
            cands.append(np.clip(u, -u_max, u_max))
    viol = [float(np.sum(np.maximum(0.0, -(a + bmat @ u)))) for u in cands]
    best = min(viol)
    return best, [u for u, v in zip(cands, viol) if v <= best + 1e-9 * (1 + best)]


# ---------------------------------------------------------------------------------------------
# an independent evaluation of the arm's CBF condition (reference physics + finite differences)
# ---------------------------------------------------------------------------------------------


def _ref_grad_hbar(q: np.ndarray, d: float = 1e-3) -> np.ndarray:
    """Gradient ``(9, 2)`` of the reference constraints by a 4th-order central difference."""
    out = np.empty((9, 2))
    for i in range(2):
        e = np.zeros(2)
        e[i] = d
        f = [rm.arm_constraints(q + k * e) for k in (-2, -1, 1, 2)]
        out[:, i] = (f[0] - 8 * f[1] + 8 * f[2] - f[3]) / (12 * d)
    return out


def ref_arm_h(x: np.ndarray) -> float:
    """HOCBF lift + log-sum-exp (paper eqs.), from ``reference_models.arm_constraints``."""
    q, w = x[:2], x[2:]
    hj = _ref_grad_hbar(q) @ w + ARM_GAMMA * rm.arm_constraints(q)
    m = hj.min()
    return float(m - math.log(np.sum(np.exp(-ARM_RHO * (hj - m)))) / ARM_RHO)


def ref_arm_condition(x: np.ndarray, u: np.ndarray, tau: float = 1e-5) -> float:
    """:math:`\\dot h + \\alpha h - \\eta` along the reference reduced model with input ``u``."""
    f = rm.arm_reduced_rhs(x, u)
    hdot = (ref_arm_h(x + tau * f) - ref_arm_h(x - tau * f)) / (2 * tau)
    return hdot + ARM_ALPHA * ref_arm_h(x) - ARM_ETA


# ---------------------------------------------------------------------------------------------
# apply_filter: closed form on random affine conditions
# ---------------------------------------------------------------------------------------------


def _random_condition(rng: np.random.Generator, n_u: int) -> tuple[float, np.ndarray, np.ndarray]:
    b = rng.normal(size=n_u) * 10.0 ** rng.uniform(-2, 2)
    return float(rng.normal() * 10.0), b, rng.normal(size=n_u) * 5.0


@pytest.mark.parametrize("n_u", [1, 2, 3])
def test_qp_kernel_equals_slsqp_and_enumeration(n_u: int) -> None:
    rng = np.random.default_rng(100 + n_u)
    n_active = 0
    for _ in range(60):
        a, b, ud = _random_condition(rng, n_u)
        u, status, corr = filt(a, b, ud, "qp")
        ref = enum_qp(b[None, :], np.array([-a]), ud)
        np.testing.assert_allclose(u, ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(u, slsqp_qp(a, b, ud), rtol=1e-5, atol=1e-6 * (1 + abs(a)))
        assert corr == pytest.approx(np.linalg.norm(u - ud), rel=1e-12, abs=1e-14)
        psi = a + b @ ud
        assert status == (FilterStatus.INTERVENED if psi < 0 else FilterStatus.SOLVED)
        n_active += psi < 0
    assert 10 < n_active < 50  # both branches exercised


@pytest.mark.parametrize("method", METHODS)
def test_every_method_satisfies_the_condition(method: str) -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        a, b, ud = _random_condition(rng, 2)
        for sigma in (1e-3, 0.1, 10.0):
            u, status, _ = filt(a, b, ud, method, sigma)
            resid = a + b @ u
            scale = abs(a) + np.abs(b) @ np.abs(u)
            assert resid >= -1e-12 * scale
            if method != "qp":  # smooth filters satisfy the condition strictly: exact margin
                psi, bb = a + b @ ud, b @ b
                # a + b.u = psi + lambda |b|^2, written without cancellation
                if method == "half_sontag":
                    r = math.hypot(psi, math.sqrt(sigma) * bb)
                    margin = 0.5 * (psi + r) if psi > 0 else sigma * bb * bb / (2 * (r - psi))
                else:
                    margin = sigma * bb * float(np.logaddexp(0.0, psi / (sigma * bb)))
                if margin > 1e-9 * scale:  # above round-off (softplus's may underflow)
                    assert resid > 0.0
                    assert resid == pytest.approx(margin, rel=1e-6)
            assert status in (FilterStatus.SOLVED, FilterStatus.INTERVENED)
            # u = u_des + lambda b with lambda >= 0 (always pushes along b)
            lam = (u - ud) @ b / (b @ b)
            assert lam >= 0.0
            np.testing.assert_allclose(u, ud + lam * b, rtol=1e-12, atol=1e-12 * np.abs(ud).max())


def test_smooth_formulas_match_the_paper() -> None:
    """The multipliers of DESIGN 4.4, written out here independently."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        a, b, ud = _random_condition(rng, 2)
        sigma = 10.0 ** rng.uniform(-3, 0)
        psi, bb = a + b @ ud, b @ b
        lam_hs = (-psi + math.sqrt(psi * psi + sigma * bb * bb)) / (2 * bb)
        lam_sp = sigma * float(np.logaddexp(0.0, -psi / (sigma * bb)))  # ln(1 + e^t), stably
        for method, lam in (("half_sontag", lam_hs), ("softplus", lam_sp)):
            u, _, _ = filt(a, b, ud, method, sigma)
            np.testing.assert_allclose(u, ud + lam * b, rtol=1e-7, atol=1e-9)


def test_qp_leaves_a_safe_nominal_untouched() -> None:
    rng = np.random.default_rng(11)
    for _ in range(50):
        a, b, ud = _random_condition(rng, 2)
        a = abs(a) - b @ ud  # psi = |a| >= 0
        u, status, corr = filt(a, b, ud, "qp")
        assert status == FilterStatus.SOLVED
        assert np.array_equal(u, ud)
        assert corr == 0.0


def test_zero_b_is_infeasible_or_solved() -> None:
    ud = np.array([1.5, -2.0])
    for method in METHODS:
        u, status, corr = filt(-0.3, [0.0, 0.0], ud, method)
        assert status == FilterStatus.INFEASIBLE and corr == 0.0
        assert np.array_equal(u, ud)  # every input violates equally: nominal kept
        u, status, _ = filt(0.3, [0.0, 0.0], ud, method)
        assert status == FilterStatus.SOLVED
        assert np.array_equal(u, ud)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("bad", ["a", "b", "u_des", "b_inf"])
def test_non_finite_inputs_fall_back(method: str, bad: str) -> None:
    a, b, ud = -1.0, np.array([1.0, 2.0]), np.array([0.5, 0.5])
    if bad == "a":
        a = math.nan
    elif bad == "b":
        b = np.array([math.nan, 1.0])
    elif bad == "b_inf":
        b = np.array([math.inf, 1.0])
    else:
        ud = np.array([math.nan, 0.5])
    u, status, _ = filt(a, b, ud, method)
    assert status == FilterStatus.FALLBACK
    np.testing.assert_array_equal(u, ud)  # the nominal is returned (nan == nan here)


# ---------------------------------------------------------------------------------------------
# smooth filters: sigma -> 0 and C^1 in u_des
# ---------------------------------------------------------------------------------------------

SIGMAS = [10.0 ** -k for k in range(1, 6)]  # 1e-1 ... 1e-5


@pytest.mark.parametrize("method", SMOOTH)
def test_smooth_filters_converge_to_qp_monotonically(arm: ArmSystem, method: str) -> None:
    rng = np.random.default_rng(21)
    qp = CBFFilter(arm, "qp", ARM_ALPHA, ARM_ETA)
    n_active = 0
    for x in random_arm_states(rng, 15):
        a, b = qp.condition(x)
        # nominals on both sides of the boundary and on it (psi = 0)
        u0 = rng.uniform(-30, 30, 2)
        for psi in (-5.0, -0.1, 0.0, 0.1, 5.0):
            ud = u0 + (psi - a - b @ u0) / (b @ b) * b
            ref = qp(x, ud).u
            errs = [np.linalg.norm(CBFFilter(arm, method, ARM_ALPHA, ARM_ETA, s)(x, ud).u - ref)
                    for s in SIGMAS]
            n_active += psi < 0
            for e0, e1 in itertools.pairwise(errs):
                # strictly decreasing until the error reaches round-off
                assert e1 < e0 or e1 <= 1e-12 * (1 + np.linalg.norm(ref))
            assert errs[-1] <= 1e-2 * max(errs[0], 1e-300) + 1e-12 * (1 + np.linalg.norm(ref))
            if psi == 0.0:  # on the boundary the error is ~sqrt(sigma) or sigma: clearly nonzero
                assert errs[0] > 1e-6
    assert n_active > 0


def _direction_derivatives(u_of, ud0: np.ndarray, d: np.ndarray, h: float):
    """Left and right difference quotients of ``u(ud0 + t d)`` at ``t = 0``."""
    u0 = u_of(ud0)
    return (u0 - u_of(ud0 - h * d)) / h, (u_of(ud0 + h * d) - u0) / h


@pytest.mark.parametrize("method", SMOOTH)
def test_smooth_filters_are_c1_across_psi_zero(arm: ArmSystem, method: str) -> None:
    rng = np.random.default_rng(5)
    sigma = 0.1
    flt = CBFFilter(arm, method, ARM_ALPHA, ARM_ETA, sigma)
    qp = CBFFilter(arm, "qp", ARM_ALPHA, ARM_ETA)
    for x in random_arm_states(rng, 10):
        a, b = flt.condition(x)
        bb = b @ b
        u_star = rng.uniform(-30, 30, 2)
        ud0 = u_star - (a + b @ u_star) / bb * b  # psi(ud0) = 0
        assert abs(a + b @ ud0) < 1e-9 * (1 + abs(a))
        d = b / np.sqrt(bb) + 0.3 * rng.normal(size=2)  # crosses psi = 0 transversally
        h = 1e-6 * (1 + np.abs(ud0).max())
        left, right = _direction_derivatives(lambda v, x=x: flt(x, v).u, ud0, d, h)
        # both quotients approximate the derivative: the second derivative is bounded by
        # ~(b.d)^2 |b| / (sigma^(1/2) bb^2) near psi = 0, so they agree to O(h)
        np.testing.assert_allclose(left, right, rtol=1e-4, atol=1e-5 * np.abs(d).max())
        # and equal the analytic derivative at psi = 0: lambda'(0) = -1/(2 |b|^2) for both
        expected = d - (b @ d) / (2 * bb) * b
        np.testing.assert_allclose(left, expected, rtol=1e-4, atol=1e-5 * np.abs(d).max())
        # negative control: the exact QP is not C^1 there; its quotients differ by
        # -|b.d| b / |b|^2 (one side keeps u_des, the other projects)
        ql, qr = _direction_derivatives(lambda v, x=x: qp(x, v).u, ud0, d, h)
        np.testing.assert_allclose(ql - qr, -abs(b @ d) / bb * b, rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# CBFFilter on the arm
# ---------------------------------------------------------------------------------------------


def test_arm_condition_matches_independent_finite_differences(arm: ArmSystem) -> None:
    """``a + b.u`` equals dh/dt + alpha h - eta of the reference model, for any u."""
    rng = np.random.default_rng(9)
    flt = CBFFilter(arm, "qp", ARM_ALPHA, ARM_ETA)
    for x in random_arm_states(rng, 12):
        a, b = flt.condition(x)
        for u in (np.zeros(2), rng.uniform(-50, 50, 2)):
            ref = ref_arm_condition(x, u)
            assert a + b @ u == pytest.approx(ref, rel=1e-5, abs=1e-4)


@pytest.mark.parametrize("method", METHODS)
def test_arm_filters_satisfy_the_condition(arm: ArmSystem, method: str) -> None:
    """Every filtered input satisfies the condition, checked on the package's and on the
    independent evaluation of the residual."""
    rng = np.random.default_rng(31)
    flt = CBFFilter(arm, method, ARM_ALPHA, ARM_ETA, 0.1)
    n_corrected = 0
    for x in random_arm_states(rng, 25):
        ud = rng.uniform(-60, 60, 2)
        r = flt(x, ud)
        assert isinstance(r, FilterResult)
        a, b = flt.condition(x)
        assert r.residual == pytest.approx(a + b @ r.u, rel=1e-12, abs=1e-12)
        assert r.residual >= -1e-9 * (1 + abs(a))
        assert ref_arm_condition(x, r.u) >= -1e-4 * (1 + abs(a))
        assert r.found
        assert r.correction == pytest.approx(np.linalg.norm(r.u - ud), rel=1e-9, abs=1e-12)
        if a + b @ ud < 0:  # the nominal violated: corrected
            assert r.status == FilterStatus.INTERVENED and r.intervened
            n_corrected += 1
    assert n_corrected >= 3


def test_arm_qp_equals_osqp_aggregated_and_brute_force(arm: ArmSystem) -> None:
    rng = np.random.default_rng(41)
    qp = CBFFilter(arm, "qp", ARM_ALPHA, ARM_ETA)
    osqp_f = OSQPFilter(arm, ARM_ALPHA, ARM_ETA, components=False)
    n_active = 0
    for x in random_arm_states(rng, 30):
        ud = rng.uniform(-60, 60, 2)
        r = qp(x, ud)
        r2 = osqp_f(x, ud)
        a, b = qp.condition(x)
        a2, b2 = osqp_f.conditions(x)
        np.testing.assert_allclose(a2, [a], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b2, b[None, :], rtol=1e-12, atol=1e-12)
        scale = 1.0 + np.abs(ud).max()
        np.testing.assert_allclose(r2.u, r.u, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(r.u, slsqp_qp(a, b, ud), rtol=0, atol=1e-5 * scale)
        np.testing.assert_allclose(r.u, enum_qp(b[None, :], np.array([-a]), ud), atol=1e-9 * scale)
        assert r2.residual >= -1e-7
        assert r2.status == r.status
        n_active += r.status == FilterStatus.INTERVENED
    assert n_active >= 5


def test_arm_qp_keeps_a_safe_nominal_exactly(arm: ArmSystem) -> None:
    rng = np.random.default_rng(2)
    qp = CBFFilter(arm, "qp", ARM_ALPHA, ARM_ETA)
    for x in random_arm_states(rng, 20):
        a, b = qp.condition(x)
        ud = qp(x, rng.uniform(-60, 60, 2)).u + rng.uniform(0.01, 1.0) * b  # psi > 0
        assert a + b @ ud > 0
        r = qp(x, ud)
        assert r.status == FilterStatus.SOLVED and not r.intervened
        assert np.array_equal(r.u, ud)
        assert r.correction == 0.0


def test_cbf_filter_non_finite_gives_fallback(arm: ArmSystem) -> None:
    for method in METHODS:
        flt = CBFFilter(arm, method)
        r = flt([math.nan, 0.0, 0.0, 0.0], [1.0, 2.0])
        assert r.status == FilterStatus.FALLBACK and not r.found
        np.testing.assert_array_equal(r.u, [1.0, 2.0])
        r = flt([0.1, 0.0, 0.0, 0.0], [math.inf, 2.0])
        assert r.status == FilterStatus.FALLBACK


def test_cbf_filter_zero_gradient_is_infeasible() -> None:
    """Toy at x = 0: grad h = 0, so b = 0; with beta^2 < eta / alpha the condition a >= 0 fails."""
    beta = 0.2  # a = alpha h - eta = 0.04 - 0.1 < 0
    flt = CBFFilter(ToySystem(ToyParams(beta=beta)), "qp", alpha=1.0, eta=0.1)
    a, b = flt.condition([0.0])
    assert a == pytest.approx(beta**2 - 0.1) and np.all(b == 0)
    for method in METHODS:
        r = CBFFilter(ToySystem(ToyParams(beta=beta)), method, 1.0, 0.1)([0.0], [0.7])
        assert r.status == FilterStatus.INFEASIBLE and not r.found
        assert r.u[0] == 0.7
        assert r.residual == pytest.approx(beta**2 - 0.1)
    # with beta^2 > eta / alpha it is satisfied by any input
    r = CBFFilter(ToySystem(), "qp", 1.0, 0.1)([0.0], [0.7])
    assert r.status == FilterStatus.SOLVED and r.u[0] == 0.7


def test_cbf_filter_toy_by_hand() -> None:
    """Toy, x' = u, h = 1 - x^2: the QP is u <= (1 - x^2 - 0.1) / (2 x) for x > 0."""
    flt = CBFFilter(ToySystem(), "qp", alpha=1.0, eta=0.1)
    for x in (0.3, 0.9, 0.99):
        bound = (1 - x * x - 0.1) / (2 * x)
        r = flt([x], [bound + 1.0])
        assert r.u[0] == pytest.approx(bound, rel=1e-13)
        r = flt([-x], [-bound - 1.0])
        assert r.u[0] == pytest.approx(-bound, rel=1e-13)
        r = flt([x], [bound - 1.0])
        assert r.u[0] == bound - 1.0


def test_custom_python_barrier(arm: ArmSystem) -> None:
    """A Python barrier equal to the default one gives the default filter's output."""
    rng = np.random.default_rng(8)
    default = CBFFilter(arm, "half_sontag", ARM_ALPHA, ARM_ETA)
    custom = CBFFilter(arm, "half_sontag", ARM_ALPHA, ARM_ETA, barrier=arm.barrier)
    for x in random_arm_states(rng, 5):
        ud = rng.uniform(-60, 60, 2)
        np.testing.assert_allclose(custom(x, ud).u, default(x, ud).u, rtol=1e-14)
    # a different barrier changes the result: |q - q0|-ball of radius 1 around q0 = (1, 0)
    ball = CBFFilter(arm, "qp", 1.0, 0.0, barrier=lambda x: (
        1.0 - (x[0] - 1.0) ** 2 - x[1] ** 2 - x[2] ** 2 - x[3] ** 2,
        -2.0 * np.array([x[0] - 1.0, x[1], x[2], x[3]])))
    x = np.array([1.5, 0.0, 0.5, 0.0])
    r = ball(x, [0.0, 0.0])
    assert r.residual >= -1e-12


# ---------------------------------------------------------------------------------------------
# OSQPFilter: 9 HOCBF rows + input box
# ---------------------------------------------------------------------------------------------


def test_osqp_components_match_independent_hocbfs(arm: ArmSystem) -> None:
    """The 9 rows are the HOCBFs h_j = grad hbar_j . w + gamma hbar_j (checked by FD)."""
    rng = np.random.default_rng(12)
    flt = OSQPFilter(arm, ARM_ALPHA, ARM_ETA, u_max=60.0)
    assert flt.n_c == 9
    tau = 1e-5
    for x in random_arm_states(rng, 4):
        a, bmat = flt.conditions(x)
        u = rng.uniform(-50, 50, 2)

        def hj(xx):
            return _ref_grad_hbar(xx[:2]) @ xx[2:] + ARM_GAMMA * rm.arm_constraints(xx[:2])

        f = rm.arm_reduced_rhs(x, u)
        ref = (hj(x + tau * f) - hj(x - tau * f)) / (2 * tau) + ARM_ALPHA * hj(x) - ARM_ETA
        np.testing.assert_allclose(a + bmat @ u, ref, rtol=1e-5, atol=1e-4)


def test_osqp_components_and_box_equal_brute_force(arm: ArmSystem) -> None:
    rng = np.random.default_rng(13)
    u_max = np.array([60.0, 45.0])
    flt = OSQPFilter(arm, ARM_ALPHA, ARM_ETA, u_max=u_max, components=True)
    gbox, cbox = box_rows(u_max)
    n = {s: 0 for s in FilterStatus}
    for x in random_arm_states(rng, 60):
        ud = rng.uniform(-90, 90, 2)  # often outside the box
        r = flt(x, ud)
        a, bmat = flt.conditions(x)
        ref = enum_qp(np.vstack([bmat, gbox]), np.concatenate([-a, cbox]), ud)
        n[r.status] += 1
        if ref is None:  # infeasible: handled by the test below
            assert r.status == FilterStatus.INFEASIBLE
            continue
        assert r.status in (FilterStatus.SOLVED, FilterStatus.INTERVENED)
        # all 9 rows and the box hold
        assert np.all(a + bmat @ r.u >= -1e-7 * (1 + np.abs(a)))
        assert r.residual == pytest.approx(float(np.min(a + bmat @ r.u)), abs=1e-12)
        assert r.residual >= -1e-7
        assert np.all(np.abs(r.u) <= u_max + 1e-7)
        np.testing.assert_allclose(r.u, ref, rtol=0, atol=1e-5)
        if r.status == FilterStatus.SOLVED:
            assert np.array_equal(r.u, ud)
    assert n[FilterStatus.INTERVENED] >= 10 and n[FilterStatus.SOLVED] >= 1


def test_osqp_without_box_equals_brute_force(arm: ArmSystem) -> None:
    rng = np.random.default_rng(14)
    flt = OSQPFilter(arm, ARM_ALPHA, ARM_ETA)
    n_active = 0
    for x in random_arm_states(rng, 25):
        ud = rng.uniform(-60, 60, 2)
        r = flt(x, ud)
        a, bmat = flt.conditions(x)
        ref = enum_qp(bmat, -a, ud)
        assert ref is not None
        assert r.residual >= -1e-7
        np.testing.assert_allclose(r.u, ref, rtol=0, atol=1e-5 * (1 + np.abs(ref).max()))
        n_active += r.status == FilterStatus.INTERVENED
    assert n_active >= 5


def test_osqp_infeasible_returns_least_violating_input(arm: ArmSystem) -> None:
    """q1 = 0.05 rad from the joint limit, moving towards it at 3 rad/s: the HOCBF condition of
    h_1 = w1 + 10 (q1 - 0) needs a large positive acceleration, which a 1 mV box cannot give."""
    u_max = np.array([1e-3, 1e-3])
    flt = OSQPFilter(arm, ARM_ALPHA, ARM_ETA, u_max=u_max)
    for x in (np.array([0.05, 0.0, -3.0, 0.0]), np.array([0.05, 0.3, -2.0, 1.0]),
              np.array([3.2, 0.0, 3.0, 0.0])):
        a, bmat = flt.conditions(x)
        gbox, cbox = box_rows(u_max)
        assert enum_qp(np.vstack([bmat, gbox]), np.concatenate([-a, cbox]), np.zeros(2)) is None
        for ud in (np.zeros(2), np.array([30.0, -10.0])):
            r = flt(x, ud)  # never raises
            assert r.status == FilterStatus.INFEASIBLE and not r.found
            assert np.all(np.abs(r.u) <= u_max * (1 + 1e-6))
            viol = float(np.sum(np.maximum(0.0, -(a + bmat @ r.u))))
            best, argmins = least_violation_brute(a, bmat, u_max)
            assert viol == pytest.approx(best, rel=1e-7, abs=1e-9)
            if len({tuple(np.round(u, 9)) for u in argmins}) == 1:  # unique minimiser
                np.testing.assert_allclose(r.u, argmins[0], atol=1e-7)
            assert r.residual == pytest.approx(float(np.min(a + bmat @ r.u)))
            assert r.residual < 0


def test_osqp_random_box_feasible_or_least_violating(arm: ArmSystem) -> None:
    """A 5 V box on random states: feasible problems give the exact QP solution, infeasible ones
    the least-violating input (often on a box edge, not a corner)."""
    rng = np.random.default_rng(0)
    u_max = np.array([5.0, 5.0])
    flt = OSQPFilter(arm, ARM_ALPHA, ARM_ETA, u_max=u_max)
    gbox, cbox = box_rows(u_max)
    n_infeasible = n_edge = 0
    for x in random_arm_states(rng, 150):
        ud = rng.uniform(-8, 8, 2)
        r = flt(x, ud)
        a, bmat = flt.conditions(x)
        ref = enum_qp(np.vstack([bmat, gbox]), np.concatenate([-a, cbox]), ud)
        assert np.all(np.abs(r.u) <= u_max + 1e-7)
        if ref is not None:
            assert r.found
            np.testing.assert_allclose(r.u, ref, atol=1e-5)
            continue
        n_infeasible += 1
        assert r.status == FilterStatus.INFEASIBLE
        best, argmins = least_violation_brute(a, bmat, u_max)
        viol = float(np.sum(np.maximum(0.0, -(a + bmat @ r.u))))
        assert viol == pytest.approx(best, rel=1e-7, abs=1e-8)
        if len({tuple(np.round(u, 8)) for u in argmins}) == 1:
            np.testing.assert_allclose(r.u, argmins[0], atol=1e-6)
            n_edge += not np.all(np.isclose(np.abs(argmins[0]), u_max))
    assert n_infeasible >= 5 and n_edge >= 2


def test_osqp_non_finite_inputs_fall_back(arm: ArmSystem) -> None:
    flt = OSQPFilter(arm, u_max=60.0)
    r = flt([math.nan, 0.0, 0.0, 0.0], [1.0, 2.0])
    assert r.status == FilterStatus.FALLBACK
    np.testing.assert_array_equal(r.u, [1.0, 2.0])
    for ud in ([math.nan, 0.0], [math.inf, 0.0]):
        r = flt([0.3, 0.0, -1.0, 0.0], ud)
        assert r.status == FilterStatus.FALLBACK
    assert flt.n_failed == 3


def test_osqp_zero_gradient_is_infeasible() -> None:
    flt = OSQPFilter(ToySystem(ToyParams(beta=0.2)), alpha=1.0, eta=0.1)
    r = flt([0.0], [0.7])
    assert r.status == FilterStatus.INFEASIBLE
    assert r.u[0] == pytest.approx(0.7)


def test_osqp_zero_gradient_with_box_is_least_violating() -> None:
    """With a box the same problem is reported infeasible; the violation is independent of u."""
    flt = OSQPFilter(ToySystem(ToyParams(beta=0.2)), alpha=1.0, eta=0.1, u_max=1.0)
    r = flt([0.0], [-2.0])
    assert r.status == FilterStatus.INFEASIBLE
    assert abs(r.u[0]) <= 1.0 + 1e-9
    assert r.residual == pytest.approx(0.2**2 - 0.1)


# ---------------------------------------------------------------------------------------------
# construction errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", [
    lambda s, **kw: CBFFilter(s, **kw),
    lambda s, **kw: filter_feedback(s, **kw),
])
def test_bad_filter_arguments(arm: ArmSystem, make) -> None:
    with pytest.raises(InvalidParameterError, match="bogus"):
        make(arm, method="bogus")
    with pytest.raises(InvalidParameterError, match="sigma"):
        make(arm, method="half_sontag", sigma=0.0)
    with pytest.raises(InvalidParameterError, match="sigma"):
        make(arm, method="softplus", sigma=-1.0)
    with pytest.raises(InvalidParameterError, match="sigma"):
        make(arm, method="softplus", sigma=math.nan)
    with pytest.raises(InvalidParameterError, match="eta"):
        make(arm, method="qp", eta=-0.1)
    with pytest.raises(InvalidParameterError, match="alpha"):
        make(arm, method="qp", alpha=0.0)
    with pytest.raises(ValueError):  # InvalidParameterError is a ValueError
        make(arm, method="qp", eta=-1.0)
    make(arm, method="qp", eta=0.0)  # eta = 0 is allowed


def test_bad_custom_barrier(arm: ArmSystem) -> None:
    with pytest.raises(InvalidParameterError, match=r"shape"):
        CBFFilter(arm, "qp", barrier=lambda x: (1.0, np.zeros(3)))
    with pytest.raises(InvalidParameterError, match=r"\(4,\)"):
        CBFFilter(arm, "qp", barrier=lambda x: (1.0, np.zeros((4, 1))))
    with pytest.raises(InvalidParameterError, match="barrier"):
        CBFFilter(arm, "qp", barrier=lambda x: 1.0)  # not a pair


def test_bad_u_des_shape(arm: ArmSystem) -> None:
    with pytest.raises(InvalidParameterError, match="u_des"):
        CBFFilter(arm, "qp")(np.zeros(4), [1.0, 2.0, 3.0])
    with pytest.raises(InvalidParameterError, match="u_des"):
        OSQPFilter(arm)(np.zeros(4), [1.0])


def test_bad_osqp_arguments(arm: ArmSystem) -> None:
    for bad in (0.0, -1.0, [1.0, -1.0], math.inf):
        with pytest.raises(InvalidParameterError, match="u_max"):
            OSQPFilter(arm, u_max=bad)
    with pytest.raises(InvalidParameterError, match="eta"):
        OSQPFilter(arm, eta=-0.5)


# -- the arm's fused reduced model + barrier kernel -----------------------------------------------

def test_arm_reduced_affine_barrier_is_bit_identical_to_the_two_kernels():
    from sp_gym.systems import arm as arm_module

    p = ArmSystem().p
    rng = np.random.default_rng(11)
    xs = np.column_stack([rng.uniform(-4, 4, 500), rng.uniform(-4, 4, 500),
                          rng.normal(0, 3, 500), rng.normal(0, 3, 500)])
    f0, g, grad = np.zeros(4), np.zeros((4, 2)), np.zeros(4)
    f0_ref, g_ref, grad_ref = np.zeros(4), np.zeros((4, 2)), np.zeros(4)
    for x in xs:
        h = arm_module.reduced_affine_barrier(x, p, f0, g, grad)
        arm_module.reduced_affine(x, p, f0_ref, g_ref)
        assert h == arm_module.barrier(x, p, grad_ref)
        np.testing.assert_array_equal(f0, f0_ref)
        np.testing.assert_array_equal(g, g_ref)
        np.testing.assert_array_equal(grad, grad_ref)


@pytest.mark.parametrize("method", ["qp", "half_sontag", "softplus"])
def test_fused_filter_feedback_equals_the_unfused_one(method):
    from sp_gym.safety.filters import _build_filter_kernel, action_nominal

    arm = ArmSystem()
    fb = filter_feedback(arm, method)
    unfused = _build_filter_kernel(ArmSystem, ArmSystem.kernels.barrier, action_nominal,
                                   fused=False)
    assert fb.kernel is _build_filter_kernel(ArmSystem, ArmSystem.kernels.barrier,
                                             action_nominal)  # the default is the fused one
    assert fb.kernel is not unfused
    rng = np.random.default_rng(12)
    fp1, fp2 = fb.params.copy(), fb.params.copy()
    u1, u2, s1, s2, z = np.zeros(2), np.zeros(2), np.zeros(5), np.zeros(5), np.zeros(2)
    for _ in range(300):
        x = np.array([rng.uniform(0, 3), rng.uniform(-1.5, 1.5), *rng.normal(0, 2, 2)])
        a = rng.uniform(-60, 60, 2)
        fb.kernel(x, z, a, arm.p_kernel, fp1, u1, s1)
        unfused(x, z, a, arm.p_kernel, fp2, u2, s2)
        np.testing.assert_array_equal(u1, u2)
    np.testing.assert_array_equal(s1, s2)
    assert s1[1] > 0  # some evaluations intervened
