"""The pure slow-fast systems (sp_gym.systems) and the barrier math (sp_gym.safety.barriers).

Checked against the independent reference models (tests/reference_models.py) and against finite
differences: the dynamics, equilibria, reduced models, constraint / barrier gradients, the
soft minimum and the HOCBF lift, energy balance of the arm, and the singular-perturbation limit.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import Integrator, python_feedback
from sp_gym.safety import barriers
from sp_gym.systems import (
    ArmParams,
    ArmSystem,
    PlantOptimizerSystem,
    PlantParams,
    ToyParams,
    ToySystem,
)
from sp_gym.systems import arm as arm_mod

RNG_SEED = 20240611

#: A non-default arm, to catch parameters read from the wrong slot of the packed vector.
ODD_ARM = {"m": 0.7, "l": 1.3, "lc": 0.45, "J": 0.11, "g": 9.2, "b": 0.35, "R": 0.8,
           "K_I": 0.55, "K_w": 0.3}
ODD_PLANT = {"gamma": 1.5, "eta": 0.2, "rho": 30.0, "x_hi": 8.0}


def _systems() -> list:
    return [ToySystem(), ArmSystem(), PlantOptimizerSystem(),
            ArmSystem(ArmParams(**ODD_ARM)), PlantOptimizerSystem(PlantParams(**ODD_PLANT))]


SYSTEM_IDS = ["toy", "arm", "plant", "arm-odd", "plant-odd"]


def _random_x(system, rng: np.random.Generator) -> np.ndarray:
    if isinstance(system, ArmSystem):
        return np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3.0, 3.0, 2)])
    if isinstance(system, PlantOptimizerSystem):
        prm = system.params
        return rng.uniform(prm.x_lo - 1.0, prm.x_hi + 1.0, 1)
    return rng.uniform(-2.0, 2.0, 1)


def _random_z(system, rng: np.random.Generator) -> np.ndarray:
    if isinstance(system, ArmSystem):
        return rng.uniform(-5.0, 5.0, 2)
    if isinstance(system, PlantOptimizerSystem):
        return np.array([rng.uniform(-5.0, 5.0), rng.choice([0.0, rng.uniform(0.0, 3.0)])])
    return rng.uniform(-2.0, 2.0, 1)


def _random_u(system, rng: np.random.Generator) -> np.ndarray:
    if isinstance(system, ArmSystem):
        return rng.uniform(-40.0, 40.0, 2)
    if isinstance(system, PlantOptimizerSystem):
        return rng.uniform(-8.0, 8.0, 1)
    return rng.uniform(-2.0, 2.0, 1)


def _fd_jac(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian of ``f: R^n -> R^m`` (m may be 0-d), shape ``(m, n)``."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        step = h * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += step
        xm[i] -= step
        cols.append((np.atleast_1d(f(xp)) - np.atleast_1d(f(xm))) / (2.0 * step))
    return np.stack(cols, axis=-1)


def _ref_arm_params(prm: ArmParams) -> dict:
    return {k: getattr(prm, k) for k in ("m", "l", "lc", "J", "g", "b", "R", "K_I", "K_w")}


def _ref_plant_params(prm: PlantParams) -> dict:
    assert prm.x_lo == 0.0  # the reference's interval is [0, x_max]
    return {"rho": prm.rho, "gamma": prm.gamma, "eta": prm.eta, "x_max": prm.x_hi}


# --------------------------------------------------------------------------------------------
# the dynamics against the independent reference (exact to round-off)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("params", [{}, ODD_ARM], ids=["default", "odd"])
def test_arm_matches_reference_rhs(rm, params):
    system = ArmSystem(ArmParams(**params))
    ref = dict(params)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(50):
        x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
        m11, m12, m22 = arm_mod.mass_matrix(x[1], system.p_kernel)
        np.testing.assert_allclose([[m11, m12], [m12, m22]], rm.arm_mass_matrix(x[:2], **ref),
                                   rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(arm_mod.gravity(x[0], x[1], system.p_kernel),
                                   rm.arm_gravity(x[:2], **ref), rtol=1e-12, atol=1e-12)
        eps = 1.0
        f_ref = rm.arm_rhs(np.concatenate([x, z]), u, eps, **ref)
        scale = 1.0 + np.abs(f_ref).max()
        np.testing.assert_allclose(system.slow(x, z, u), f_ref[:4], rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(system.fast(z, x, u), eps * f_ref[4:], rtol=0,
                                   atol=1e-12 * scale)
        np.testing.assert_allclose(system.z_eq(x, u), rm.arm_i_eq(x, u, R=system.params.R,
                                                                  K_w=system.params.K_w),
                                   rtol=1e-13, atol=1e-12)
        f_red = rm.arm_reduced_rhs(x, u, **ref)
        np.testing.assert_allclose(system.reduced(x, u), f_red, rtol=0,
                                   atol=1e-12 * (1.0 + np.abs(f_red).max()))


def test_arm_slow_jac_z_matches_reference_jacobian(rm):
    system = ArmSystem()
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(20):
        x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
        b = np.empty((4, 2))
        system.kernels.slow_jac_z(x, system.p_kernel, b)
        jac = rm.arm_jac(np.concatenate([x, z]), u, 0.1)
        np.testing.assert_allclose(b, jac[:4, 4:], rtol=1e-12, atol=1e-14)


def test_arm_constraints_end_effector_and_energy_match_reference(rm):
    system = ArmSystem()
    rng = np.random.default_rng(RNG_SEED + 2)
    prm = system.params
    # the package's potential is zero at q = 0, the reference's at the pivot height: the two
    # energies differ by the constant m g (2 lc + l)
    offset = prm.m * prm.g * (2.0 * prm.lc + prm.l)
    for _ in range(50):
        x = _random_x(system, rng)
        vals, _ = system.constraints(x)
        np.testing.assert_allclose(vals, rm.arm_constraints(x[:2]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(system.end_effector(x[:2]), rm.arm_end_effector(x[:2]),
                                   rtol=0, atol=1e-14)
        assert system.energy(x) == pytest.approx(rm.arm_energy(x) + offset, rel=0, abs=1e-12)
    assert system.n_constraints == 9
    assert len(system.constraint_names) == 9


def test_toy_matches_reference_rhs(rm):
    system = ToySystem()
    rng = np.random.default_rng(RNG_SEED + 3)
    for _ in range(20):
        x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
        eps = 0.37
        f_ref = rm.toy_rhs(np.concatenate([x, z]), u, eps)
        np.testing.assert_allclose(system.slow(x, z, u), f_ref[:1], rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(system.fast(z, x, u), eps * f_ref[1:], rtol=1e-13, atol=1e-14)
        assert system.z_eq(x, u)[0] == pytest.approx(rm.toy_z_eq(x, u), abs=1e-15)


@pytest.mark.parametrize("params", [{}, ODD_PLANT], ids=["default", "odd"])
def test_plant_matches_reference_rhs_barrier_and_qp(rm, params):
    system = PlantOptimizerSystem(PlantParams(**params))
    ref = _ref_plant_params(system.params)
    rng = np.random.default_rng(RNG_SEED + 4)
    n_active = n_projected = 0
    for _ in range(200):
        x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
        eps = 1.0
        f_ref = rm.plant_rhs(np.concatenate([x, z]), u, eps, **ref)
        np.testing.assert_allclose(system.slow(x, z, u), f_ref[:1], rtol=1e-14, atol=0)
        np.testing.assert_allclose(system.fast(z, x, u), f_ref[1:], rtol=1e-12, atol=1e-12)
        n_active += z[1] > 0
        n_projected += z[1] == 0.0 and f_ref[2] == 0.0
        h, grad = system.barrier(x)
        assert h == pytest.approx(rm.plant_h(x, **ref), rel=1e-13, abs=1e-13)
        assert grad[0] == pytest.approx(rm.plant_dh(x, **ref), rel=1e-12, abs=1e-12)
        try:
            qp = rm.plant_exact_qp(x, u, **ref)
        except ValueError:  # infeasible QP (only where h' = 0)
            continue
        np.testing.assert_allclose(system.z_eq(x, u), qp, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(system.qp_solution(x[0], u[0]), qp, rtol=1e-11, atol=1e-11)
    # both branches of the projected multiplier flow were exercised
    assert n_active > 20 and n_projected > 10


# --------------------------------------------------------------------------------------------
# equilibria and reduced models
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("system", _systems(), ids=SYSTEM_IDS)
def test_z_eq_is_an_equilibrium_of_fast(system):
    rng = np.random.default_rng(RNG_SEED + 5)
    for _ in range(100):
        x, u = _random_x(system, rng), _random_u(system, rng)
        z = system.z_eq(x, u)
        if not np.all(np.isfinite(z)):  # the plant's QP is infeasible only where h'(x) = 0
            assert isinstance(system, PlantOptimizerSystem)
            continue
        g = system.fast(z, x, u)
        assert np.max(np.abs(g)) <= 1e-12 * (1.0 + np.max(np.abs(u)) + np.max(np.abs(x))), (x, u, g)
        # and z_eq is the *unique* rest point nearby: a perturbed z is not at rest
        assert np.max(np.abs(system.fast(z + 0.1, x, u))) > 1e-3


@pytest.mark.parametrize("params", [{}, ODD_PLANT], ids=["default", "odd"])
def test_plant_z_eq_both_multiplier_branches(params):
    system = PlantOptimizerSystem(PlantParams(**params))
    rng = np.random.default_rng(RNG_SEED + 6)
    # constraint active: desired input drives x hard towards the nearer bound
    for _ in range(50):
        x = rng.uniform(0.005, 0.2) * system.params.x_hi
        pi = rng.uniform(-9.0, -6.0)
        u_star, lam = system.z_eq([x], [pi])
        assert lam > 0.0 and u_star > pi
        np.testing.assert_allclose(system.fast([u_star, lam], [x], [pi]), 0.0, atol=1e-12)
        # on the constraint: h'(x) u* + gamma h(x) - eta = 0
        h, grad = system.barrier([x])
        prm = system.params
        assert grad[0] * u_star + prm.gamma * h - prm.eta == pytest.approx(0.0, abs=1e-12)
    # constraint inactive: the nominal is kept with lambda = 0
    for _ in range(50):
        x = rng.uniform(0.2, 0.45) * system.params.x_hi
        pi = rng.uniform(0.0, 3.0)
        u_star, lam = system.z_eq([x], [pi])
        assert lam == 0.0 and u_star == pi
        np.testing.assert_array_equal(system.fast([u_star, lam], [x], [pi]), 0.0)


@pytest.mark.parametrize("system",
                         [s for s in _systems() if not isinstance(s, PlantOptimizerSystem)],
                         ids=["toy", "arm", "arm-odd"])
def test_reduced_affine_matches_reduced(system):
    rng = np.random.default_rng(RNG_SEED + 7)
    for _ in range(100):
        x, u = _random_x(system, rng), _random_u(system, rng)
        f0, g = system.reduced_affine(x)
        assert g.shape == (system.n_x, system.n_u)
        fr = system.reduced(x, u)
        np.testing.assert_allclose(f0 + g @ u, fr, rtol=0, atol=1e-12 * (1.0 + np.abs(fr).max()))
    # the input really enters (G is not trivially zero), and only through the velocities (arm)
    if isinstance(system, ArmSystem):
        _, g = system.reduced_affine(_random_x(system, rng))
        np.testing.assert_array_equal(g[:2], 0.0)
        assert np.linalg.matrix_rank(g[2:]) == 2


@pytest.mark.parametrize("params", [{}, ODD_PLANT], ids=["default", "odd"])
def test_plant_reduced_is_the_exact_qp(rm, params):
    system = PlantOptimizerSystem(PlantParams(**params))
    ref = _ref_plant_params(system.params)
    rng = np.random.default_rng(RNG_SEED + 8)
    n_clipped = 0
    for _ in range(100):
        x = rng.uniform(0.01, system.params.x_hi - 0.01, 1)
        pi = rng.uniform(-8.0, 8.0, 1)
        # reduced_affine is the physical plant x' = u in its own input
        f0, g = system.reduced_affine(x)
        np.testing.assert_array_equal(f0, [0.0])
        np.testing.assert_array_equal(g, [[1.0]])
        u_star = rm.plant_exact_qp_u(x, pi, **ref)
        assert system.reduced(x, pi)[0] == pytest.approx(u_star, rel=1e-11, abs=1e-11)
        n_clipped += u_star != pi[0]
    assert n_clipped > 10  # the QP really was active in part of the samples


# --------------------------------------------------------------------------------------------
# gradients against finite differences
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("system", _systems(), ids=SYSTEM_IDS)
def test_constraint_gradients(system):
    rng = np.random.default_rng(RNG_SEED + 9)
    for _ in range(30):
        x = _random_x(system, rng)
        vals, grad = system.constraints(x)
        assert vals.shape == (system.n_constraints,)
        assert grad.shape == (system.n_constraints, system.n_x)
        fd = _fd_jac(lambda xx: system.constraints(xx)[0], x)
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)
        cv = np.empty(system.n_constraints)
        system.kernels.constraint_values(x, system.p_kernel, cv)  # the value-only kernel agrees
        np.testing.assert_array_equal(cv, vals)


def _arm_barrier_points(rng: np.random.Generator) -> list[np.ndarray]:
    pts = [np.concatenate([rng.uniform(0.0, math.pi, 1), rng.uniform(-1.3, 1.3, 1),
                           rng.uniform(-2.0, 2.0, 2)]) for _ in range(30)]
    # near-ties of several lifted constraints, where the soft minimum really mixes them
    pts.append(np.array([0.05, -80.0 * arm_mod.DEG + 0.05, 0.0, 0.0]))
    pts.append(np.array([0.0, 0.0, 0.0, 0.0]))  # the paper's start, on q1 = q1_min
    pts.append(np.array([math.pi, 0.0, 0.0, 0.0]))  # the target
    return pts


@pytest.mark.parametrize("system", _systems(), ids=SYSTEM_IDS)
def test_barrier_gradient(system):
    rng = np.random.default_rng(RNG_SEED + 10)
    if isinstance(system, ArmSystem):
        points = _arm_barrier_points(rng)
    else:
        points = [_random_x(system, rng) for _ in range(30)]
    for x in points:
        h, grad = system.barrier(x)
        assert np.isfinite(h) and grad.shape == (system.n_x,)
        fd = _fd_jac(lambda xx: system.barrier(xx)[0], x, h=1e-7)[0]
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * (1.0 + np.abs(fd).max()))


def test_arm_fused_barrier_equals_soft_min_of_hocbf_values():
    system = ArmSystem()
    rng = np.random.default_rng(RNG_SEED + 11)
    n_c = system.n_constraints
    for x in _arm_barrier_points(rng):
        hj = np.empty(n_c)
        gj = np.empty((n_c, 4))
        arm_mod.hocbf_values(x, system.p_kernel, hj, gj)
        g_ref = np.empty(4)
        h_ref = barriers.soft_min(hj, gj, system.params.rho, g_ref)
        h, grad = system.barrier(x)
        assert h == pytest.approx(h_ref, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(grad, g_ref, rtol=1e-11, atol=1e-11)
        # the HOCBF lift of the constraints themselves: h_j = grad hbar_j . w + gamma hbar_j
        vals, grads = system.constraints(x)
        np.testing.assert_allclose(hj, grads[:, :2] @ x[2:] + system.params.hocbf_gamma * vals,
                                   rtol=1e-12, atol=1e-12)
        # the aggregate is a lower bound, within ln(N)/rho of the smallest lifted constraint
        assert hj.min() - math.log(n_c) / system.params.rho - 1e-12 <= h <= hj.min() + 1e-12


def test_arm_hocbf_values_gradient_and_constraint_hessians():
    system = ArmSystem()
    rng = np.random.default_rng(RNG_SEED + 12)
    n_c = system.n_constraints

    def lifted(xx):
        hj = np.empty(n_c)
        arm_mod.hocbf_values(xx, system.p_kernel, hj, np.empty((n_c, 4)))
        return hj

    def grad_q(qq):
        val, g2, h2 = np.empty(n_c), np.empty((n_c, 2)), np.empty((n_c, 2, 2))
        arm_mod.constraints_q(qq[0], qq[1], system.p_kernel, val, g2, h2)
        return g2

    for x in _arm_barrier_points(rng)[:15]:
        hj, gj = np.empty(n_c), np.empty((n_c, 4))
        arm_mod.hocbf_values(x, system.p_kernel, hj, gj)
        np.testing.assert_allclose(gj, _fd_jac(lifted, x), rtol=1e-6, atol=1e-6)
        val, g2, h2 = np.empty(n_c), np.empty((n_c, 2)), np.empty((n_c, 2, 2))
        arm_mod.constraints_q(x[0], x[1], system.p_kernel, val, g2, h2)
        fd_h = _fd_jac(lambda qq: grad_q(qq).ravel(), x[:2]).reshape(n_c, 2, 2)
        np.testing.assert_allclose(h2, fd_h, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(h2, np.swapaxes(h2, 1, 2), rtol=0, atol=1e-14)


@pytest.mark.parametrize("system", _systems(), ids=SYSTEM_IDS)
def test_slow_jac_z_matches_finite_differences(system):
    rng = np.random.default_rng(RNG_SEED + 13)
    for _ in range(20):
        x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
        b = np.empty((system.n_x, system.n_z))
        system.kernels.slow_jac_z(x, system.p_kernel, b)
        fd = _fd_jac(lambda zz, x=x, u=u: system.slow(x, zz, u), z)
        np.testing.assert_allclose(b, fd, rtol=1e-7, atol=1e-8)
        # f is affine in z: f(x, z, u) - B z does not depend on z
        z2 = _random_z(system, rng)
        np.testing.assert_allclose(system.slow(x, z, u) - b @ z, system.slow(x, z2, u) - b @ z2,
                                   rtol=0, atol=1e-11 * (1.0 + np.abs(system.slow(x, z, u)).max()))


# --------------------------------------------------------------------------------------------
# sp_gym.safety.barriers
# --------------------------------------------------------------------------------------------


def test_soft_min_gradient_bounds_and_value_only_variant():
    rng = np.random.default_rng(RNG_SEED + 14)
    a = rng.normal(size=(6, 3))

    def values(xx):
        return a @ xx + np.sin(xx).sum() * np.arange(6) * 0.1

    def grads(xx):
        return a + np.outer(np.arange(6) * 0.1, np.cos(xx))

    for rho in (1.0, 10.0, 50.0):
        for _ in range(20):
            x = rng.normal(scale=0.3, size=3)
            g = np.empty(3)
            s = barriers.soft_min(values(x), grads(x), rho, g)
            assert s == pytest.approx(barriers.soft_min_value(values(x), rho), abs=1e-14)
            fd = _fd_jac(lambda xx, r=rho: barriers.soft_min_value(values(xx), r), x)[0]
            np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
            v = values(x)
            assert v.min() - math.log(v.size) / rho - 1e-12 <= s <= v.min() + 1e-12
            # and it is the textbook formula where that is representable
            assert s == pytest.approx(-math.log(np.exp(-rho * v).sum()) / rho, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("shift", [1e3, -1e3, 1e6, -1e6, 1e300, -1e300])
def test_soft_min_is_stable_for_huge_arguments(shift):
    """rho * h far beyond exp's range: no overflow / NaN, and the log-sum-exp bounds hold."""
    rho = 50.0
    if abs(shift) < 1e100:
        values = shift + np.array([0.0, 1e-3, 0.02, 5.0, 1e3])
    else:
        values = np.array([shift, 0.5 * shift, 0.0])
    grads = np.eye(values.size)  # so the gradient is the vector of softmax weights
    g = np.empty(values.size)
    with np.errstate(all="raise"):  # effective where the kernels run uncompiled
        s = barriers.soft_min(values, grads, rho, g)
        s_val = barriers.soft_min_value(values, rho)
    assert np.isfinite(s) and np.all(np.isfinite(g)) and s == s_val
    m = values.min()
    slack = 1e-12 * abs(m)  # round-off of m itself
    assert m - math.log(values.size) / rho - slack <= s <= m + slack
    assert np.all(g >= 0.0) and abs(g.sum() - 1.0) < 1e-12
    assert g[np.argmin(values)] == g.max()


def test_soft_min_update_streams_to_soft_min():
    rng = np.random.default_rng(RNG_SEED + 15)
    for rho in (2.0, 50.0):
        for _ in range(20):
            v = rng.normal(scale=0.2, size=7)
            gv = rng.normal(size=(7, 4))
            g_ref = np.empty(4)
            s_ref = barriers.soft_min(v, gv, rho, g_ref)
            m, s, acc = math.inf, 0.0, np.zeros(4)
            for j in rng.permutation(7):
                m, s, fa, fb = barriers.soft_min_update(m, s, v[j], rho)
                acc = fa * acc + fb * gv[j]
            assert m - math.log(s) / rho == pytest.approx(s_ref, rel=1e-12, abs=1e-13)
            np.testing.assert_allclose(acc / s, g_ref, rtol=1e-11, atol=1e-12)


def test_hocbf_lift_gradient_on_quadratic_constraints():
    rng = np.random.default_rng(RNG_SEED + 16)
    n_c, n_q, gamma = 4, 3, 7.0
    mats = rng.normal(size=(n_c, n_q, n_q))
    mats = mats + np.swapaxes(mats, 1, 2)
    lin = rng.normal(size=(n_c, n_q))

    def pieces(q):
        hbar = np.einsum("jab,a,b->j", mats, q, q) + lin @ q + 0.3
        grad = 2.0 * np.einsum("jab,b->ja", mats, q) + lin
        hess = 2.0 * mats
        return hbar, grad, hess

    def lifted(y):
        hbar, grad, hess = pieces(y[:n_q])
        h, g = np.empty(n_c), np.empty((n_c, 2 * n_q))
        barriers.hocbf_lift(hbar, grad, np.ascontiguousarray(hess), y[n_q:], gamma, h, g)
        return h, g

    for _ in range(10):
        y = rng.normal(size=2 * n_q)
        h, g = lifted(y)
        hbar, grad, _ = pieces(y[:n_q])
        np.testing.assert_allclose(h, grad @ y[n_q:] + gamma * hbar, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(g, _fd_jac(lambda yy: lifted(yy)[0], y), rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------------------------
# physics: energy of the arm
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("params", [{}, ODD_ARM], ids=["default", "odd"])
def test_arm_power_balance(rm, params):
    """dE/dt along the package's slow dynamics equals the power w . (K_I I - b w) fed in."""
    system = ArmSystem(ArmParams(**params))
    prm = system.params
    ref = _ref_arm_params(prm)
    rng = np.random.default_rng(RNG_SEED + 17)
    for _ in range(30):
        x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
        f = system.slow(x, z, u)
        d = 1e-6 / max(1.0, np.linalg.norm(f))
        de_dt = (rm.arm_energy(x + d * f, **ref) - rm.arm_energy(x - d * f, **ref)) / (2 * d)
        power = float(x[2:] @ (prm.K_I * z - prm.b * x[2:]))
        assert de_dt == pytest.approx(power, rel=1e-6, abs=1e-6 * (1.0 + abs(power)))


def test_arm_energy_conserved_without_damping_or_torque(rm):
    """b = 0 and V = K_w w (so that I stays 0): the arm is a conservative double pendulum."""
    system = ArmSystem(ArmParams(b=0.0))
    kw = system.params.K_w
    fb = python_feedback(lambda x, z, a: kw * x[2:4], 2)
    it = Integrator(system, 1e-3, 0.01, 4, fb)
    it.y[:] = [0.5, -0.3, 2.0, -3.0, 0.0, 0.0]
    e0 = rm.arm_energy(it.y)
    energies, travelled = [], 0.0
    for _ in range(150):
        q_old = it.y[:2].copy()
        it.step(np.zeros(2))
        travelled += np.abs(it.y[:2] - q_old).sum()
        energies.append(rm.arm_energy(it.y))
    np.testing.assert_array_equal(it.z, 0.0)  # no current, no torque
    assert travelled > 3.0  # it really swung
    drift = np.max(np.abs(np.array(energies) - e0))
    assert drift <= 1e-6 * (abs(e0) + 1.0), drift


def test_arm_damping_dissipates_the_right_power(rm):
    """b > 0, no torque: E(T) - E(0) = -int b |w|^2 dt (trapezoid on a fine output grid)."""
    system = ArmSystem(ArmParams(b=0.2))
    kw = system.params.K_w
    fb = python_feedback(lambda x, z, a: kw * x[2:4], 2)
    it = Integrator(system, 1e-3, 0.002, 1, fb)
    it.y[:] = [1.0, 0.4, -1.0, 2.0, 0.0, 0.0]
    e = [rm.arm_energy(it.y)]
    w2 = [float(it.y[2:4] @ it.y[2:4])]
    for _ in range(250):
        it.step(np.zeros(2))
        e.append(rm.arm_energy(it.y))
        w2.append(float(it.y[2:4] @ it.y[2:4]))
    assert np.all(np.diff(e) <= 1e-12)  # monotone decrease
    dissipated = 0.2 * np.trapezoid(w2, dx=0.002)
    assert e[0] - e[-1] == pytest.approx(dissipated, rel=2e-4)
    assert e[0] - e[-1] > 0.1  # a real loss, not round-off


# --------------------------------------------------------------------------------------------
# the singular-perturbation limit
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["toy", "arm"])
def test_full_model_converges_linearly_in_eps(name):
    if name == "arm":
        system, x0, sub = ArmSystem(), np.array([0.3, 0.1, 0.0, 0.0]), 4
        pieces = np.random.default_rng(3).uniform(-10.0, 10.0, (20, 2))
    else:
        system, x0, sub = ToySystem(), np.array([0.2]), 2
        pieces = np.random.default_rng(3).uniform(-1.0, 1.0, (20, 1))
    actions = np.repeat(pieces, 5, axis=0)

    def final_x(eps):
        it = Integrator(system, eps, 0.01, sub)
        it.x[:] = x0
        it.z[:] = system.z_eq(x0, actions[0])  # start on the slow manifold
        for a in actions:
            it.step(np.ascontiguousarray(a))
        return it.x.copy()

    x_red = final_x(0.0)
    errs = {eps: np.linalg.norm(final_x(eps) - x_red) for eps in (1e-2, 1e-3, 1e-4)}
    assert 5.0 <= errs[1e-2] / errs[1e-3] <= 20.0, errs
    assert 5.0 <= errs[1e-3] / errs[1e-4] <= 20.0, errs
    assert errs[1e-4] < 1e-2 * (1.0 + np.linalg.norm(x_red))


# --------------------------------------------------------------------------------------------
# parameters, shapes, pickling
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("factory", "kwargs", "match"),
    [
        (ArmParams, {"m": -1.0}, "m"),
        (ArmParams, {"R": 0.0}, "R"),
        (ArmParams, {"K_I": math.nan}, "K_I"),
        (ArmParams, {"b": -0.1}, "b"),
        (ArmParams, {"q_min": (1.0, 0.0), "q_max": (0.5, 1.0)}, "q_min"),
        (ArmParams, {"obstacle_centres": ((1.0, math.inf),)}, "obstacle_centres"),
        (ToyParams, {"beta": 0.0}, "beta"),
        (PlantParams, {"gamma": -1.0}, "gamma"),
        (PlantParams, {"x_lo": 5.0, "x_hi": 5.0}, "x_lo"),
        (PlantParams, {"rho": math.inf}, "rho"),
    ],
)
def test_invalid_parameters_raise(factory, kwargs, match):
    with pytest.raises(InvalidParameterError, match=match):
        factory(**kwargs)


@pytest.mark.parametrize("system", _systems()[:3], ids=SYSTEM_IDS[:3])
def test_wrong_shapes_raise_and_systems_pickle(system):
    with pytest.raises(InvalidParameterError, match="shape"):
        system.slow(np.zeros(system.n_x + 1), np.zeros(system.n_z), np.zeros(system.n_u))
    with pytest.raises(InvalidParameterError, match="u must have shape"):
        system.z_eq(np.zeros(system.n_x), np.zeros(system.n_u + 2))
    clone = pickle.loads(pickle.dumps(system))
    assert clone == system and hash(clone) == hash(system)
    rng = np.random.default_rng(0)
    x, z, u = _random_x(system, rng), _random_z(system, rng), _random_u(system, rng)
    np.testing.assert_array_equal(clone.slow(x, z, u), system.slow(x, z, u))
    assert system != type(system)(type(system.params)(**{
        "toy": {"beta": 2.0}, "arm": {"m": 0.6}, "optimizer": {"gamma": 3.0}}[system.name]))


def test_the_system_wrappers_pass_a_strided_state_on_contiguous() -> None:
    # a column of a batch of states is a strided view: passed on as it is, it would be a new
    # argument type of every kernel it reaches, compiled afresh
    arm = ArmSystem()
    states = np.array([[0.3, 1.0], [0.2, 0.5], [0.1, -0.2], [0.0, 0.4]])
    x = states[:, 0]
    assert not x.flags.c_contiguous
    h_ref, g_ref = arm.barrier(np.ascontiguousarray(x))
    known = list(arm.kernels.barrier.signatures)
    h, g = arm.barrier(x)
    assert list(arm.kernels.barrier.signatures) == known
    assert h == h_ref and np.array_equal(g, g_ref)
