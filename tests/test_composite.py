"""Tests of the composite CBF and the boundary-layer constants (``sp_gym.safety.composite``).

* ``solve_lyapunov`` against ``scipy.linalg.solve_continuous_lyapunov`` on random Hurwitz
  matrices, and its errors;
* ``boundary_layer_bounds``: the constants of Assumption 4 derived by hand for the toy and the
  arm (and checked as inequalities along the systems' own boundary-layer dynamics);
* ``composite_barrier`` against :math:`V = h - U` written out by hand, the paper's toy start
  near the edge of :math:`V \\ge 0`, and the env's ``info["V"]``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

import sp_gym  # noqa: F401  (registers the envs)
from sp_gym.errors import InvalidParameterError
from sp_gym.safety.composite import (
    barrier_values,
    boundary_layer_bounds,
    composite_barrier,
    estimate_constants,
    feedback_policy,
    quadratic_bounds,
    solve_lyapunov,
)
from sp_gym.safety.filters import CBFFilter
from sp_gym.systems import ArmParams, ArmSystem, PlantOptimizerSystem, ToyParams, ToySystem
from sp_gym.wrappers import CBFSafetyFilter

# ---------------------------------------------------------------------------------------------
# solve_lyapunov
# ---------------------------------------------------------------------------------------------


def random_hurwitz(rng: np.random.Generator, n: int) -> np.ndarray:
    m = rng.normal(size=(n, n)) * 2.0
    shift = max(np.linalg.eigvals(m).real) + rng.uniform(0.1, 2.0)
    return m - shift * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_solve_lyapunov_matches_scipy(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(10):
        a = random_hurwitz(rng, n)
        assert np.max(np.linalg.eigvals(a).real) < 0
        l_ = rng.normal(size=(n, n))
        q = l_ @ l_.T + 0.1 * np.eye(n)  # symmetric positive definite
        p = solve_lyapunov(a, q)
        # scipy solves A X + X A^H = Q, i.e. with A -> A^T, Q -> -Q: A^T P + P A = -Q
        ref = scipy.linalg.solve_continuous_lyapunov(a.T, -q)
        np.testing.assert_allclose(p, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
        np.testing.assert_allclose(a.T @ p + p @ a, -q, atol=1e-9 * np.abs(q).max())
        np.testing.assert_array_equal(p, p.T)
        assert np.linalg.eigvalsh(p).min() > 0  # Hurwitz A, Q > 0  =>  P > 0


def test_solve_lyapunov_scalar_by_hand() -> None:
    # 2 a p = -q  =>  p = -q / (2 a)
    assert solve_lyapunov(-3.0, 1.2)[0, 0] == pytest.approx(0.2)
    assert solve_lyapunov([[-1.0]], [[1.0]])[0, 0] == pytest.approx(0.5)


def test_solve_lyapunov_errors() -> None:
    with pytest.raises(InvalidParameterError, match="Hurwitz"):
        solve_lyapunov(np.diag([-1.0, 0.5]), np.eye(2))
    with pytest.raises(InvalidParameterError, match="Hurwitz"):
        solve_lyapunov(np.array([[0.0, 1.0], [-1.0, 0.0]]), np.eye(2))  # marginal
    with pytest.raises(InvalidParameterError, match="square"):
        solve_lyapunov(-np.eye(2), np.eye(3))


# ---------------------------------------------------------------------------------------------
# boundary-layer constants (Assumption 4): b1 |zt|^2 <= U <= b2 |zt|^2,
# dU/dtau <= -b3 |zt|^2 along the boundary layer, |dU/dzt| <= b4 |zt|
# ---------------------------------------------------------------------------------------------


def test_toy_bounds_by_hand() -> None:
    """Toy: g(z, x, u) = u + x - z, z_eq = u + x, so the boundary layer in zt = z - z_eq is
    d zt / d tau = -zt. With U = zt^2 / 2: U is exactly |zt|^2 / 2 (b1 = b2 = 1/2),
    dU/dtau = zt * (-zt) = -|zt|^2 (b3 = 1) and |dU/dzt| = |zt| (b4 = 1)."""
    bl = boundary_layer_bounds(ToySystem())
    assert (bl.b1, bl.b2, bl.b3, bl.b4) == pytest.approx((0.5, 0.5, 1.0, 1.0), abs=1e-14)
    _check_bounds_along_boundary_layer(ToySystem(), bl, tight=True)


@pytest.mark.parametrize("r", [0.6, 1.3])
def test_arm_bounds_by_hand(r: float) -> None:
    """Arm: eps I' = V - R I - K_w w, I_eq = (V - K_w w) / R, so dIt/dtau = -R It. With
    U = |It|^2 / 2: b1 = b2 = 1/2, dU/dtau = -R |It|^2 (b3 = R), |dU/dIt| = |It| (b4 = 1)."""
    system = ArmSystem(ArmParams(R=r))
    bl = boundary_layer_bounds(system)
    assert (bl.b1, bl.b2, bl.b3, bl.b4) == pytest.approx((0.5, 0.5, r, 1.0), abs=1e-14)
    _check_bounds_along_boundary_layer(system, bl, tight=True)


def _check_bounds_along_boundary_layer(system, bl, tight: bool) -> None:
    """The four inequalities on random (x, u, zt), using the system's own fast field g."""
    rng = np.random.default_rng(0)
    p = np.asarray(bl.P)
    for _ in range(50):
        x = rng.normal(size=system.n_x)
        u = rng.normal(size=system.n_u) * 5
        zt = rng.normal(size=system.n_z)
        z = system.z_eq(x, u) + zt
        n2 = zt @ zt
        u_val = zt @ p @ zt
        grad = 2 * p @ zt
        du = grad @ system.fast(z, x, u)  # dU/dtau along eps z' = g
        assert bl.b1 * n2 - 1e-12 <= u_val <= bl.b2 * n2 + 1e-12
        assert du <= -bl.b3 * n2 + 1e-9 * (1 + n2)
        assert np.linalg.norm(grad) <= bl.b4 * math.sqrt(n2) + 1e-12
        if tight:  # for these diagonal systems every bound holds with equality
            assert u_val == pytest.approx(bl.b1 * n2)
            assert du == pytest.approx(-bl.b3 * n2)
            assert np.linalg.norm(grad) == pytest.approx(bl.b4 * math.sqrt(n2))


def test_quadratic_bounds_general() -> None:
    """b1..b4 of a non-diagonal P for a boundary layer A: eigenvalue formulas by hand."""
    a = np.array([[-2.0, 1.0], [0.0, -1.0]])
    q = np.eye(2)
    p = solve_lyapunov(a, q)
    bl = quadratic_bounds(p, a)
    ev = np.linalg.eigvalsh(p)
    assert bl.b1 == pytest.approx(ev[0]) and bl.b2 == pytest.approx(ev[1])
    assert bl.b3 == pytest.approx(1.0)  # -(A^T P + P A) = Q = I
    assert bl.b4 == pytest.approx(2 * ev[1])
    # worst case over several Jacobians
    bl2 = quadratic_bounds(p, [a, 2 * a])
    assert bl2.b3 == pytest.approx(1.0)  # 2a gives Q = 2 I: the minimum is still 1


# ---------------------------------------------------------------------------------------------
# composite barrier V = h - U(z - z_eq(x, pi(x)))
# ---------------------------------------------------------------------------------------------


def test_toy_composite_barrier_by_hand() -> None:
    rng = np.random.default_rng(1)
    for beta in (1.0, 0.7):
        system = ToySystem(ToyParams(beta=beta))
        for _ in range(20):
            x, z, k = rng.uniform(-2, 2, 3)

            def policy(xx, k=k):
                return [k * math.sin(xx[0])]

            zt = z - (k * math.sin(x) + x)  # z_eq = u + x
            expected = beta**2 - x**2 - 0.5 * zt**2
            assert composite_barrier(system, [x], [z], policy) == pytest.approx(expected, rel=1e-13,
                                                                              abs=1e-13)


def test_arm_composite_barrier_by_hand() -> None:
    rng = np.random.default_rng(2)
    system = ArmSystem()
    r, kw = 0.6, 0.4
    for _ in range(10):
        x = np.concatenate([rng.uniform(0.1, 3.0, 2), rng.normal(size=2)])
        z = rng.normal(size=2) * 3
        v = rng.uniform(-20, 20, 2)
        i_eq = (v - kw * x[2:]) / r
        expected = system.barrier(x)[0] - 0.5 * np.sum((z - i_eq) ** 2)
        assert composite_barrier(system, x, z, lambda xx, v=v: v) == pytest.approx(expected,
                                                                                  rel=1e-13)
        # a custom barrier replaces h
        got = composite_barrier(system, x, z, lambda xx, v=v: v, barrier=lambda xx: (2.0, None))
        assert got == pytest.approx(2.0 - 0.5 * np.sum((z - i_eq) ** 2), rel=1e-13)


def test_paper_toy_start_is_near_the_edge_of_the_composite_set() -> None:
    """DESIGN 4.1: the start (0.5, 2.3625) under the QP-filtered nominal 2 sin x lies just
    inside V >= 0. By hand: h = 1 - 0.25 = 0.75; u_des = 2 sin 0.5 = 0.9589 violates
    u <= (h - eta)/(2x) = 0.65, so u = 0.65, z_eq = 1.15, zt = 1.2125, V = 0.75 - zt^2/2."""
    system = ToySystem()
    qp = CBFFilter(system, "qp", alpha=1.0, eta=0.1)

    def policy(x):
        return qp(x, [2.0 * math.sin(x[0])]).u

    v = composite_barrier(system, [0.5], [2.3625], policy)
    assert v == pytest.approx(0.75 - 0.5 * 1.2125**2, rel=1e-12)
    assert 0 < v < 0.02
    # and the mirrored start (-0.8, -1.8025): h = 0.36, u = -(0.36 - 0.1)/1.6 = -0.1625
    v2 = composite_barrier(system, [-0.8], [-1.8025], policy)
    assert v2 == pytest.approx(0.36 - 0.5 * (-1.8025 + 0.8 + 0.1625) ** 2, rel=1e-12)
    assert 0 < v2 < 0.02


@pytest.mark.parametrize("env_id, filtered", [
    ("sp_gym/Toy-v0", False), ("sp_gym/Toy-v0", True),
    ("sp_gym/ArmMotor-v0", False), ("sp_gym/ArmMotor-v0", True),
])
def test_env_info_v_equals_composite_barrier(env_id: str, filtered: bool) -> None:
    """info["V"] = composite_barrier(x, z, policy = the applied input) at the end of each step."""
    env = gym.make(env_id, eps=0.05)
    if filtered:
        env = CBFSafetyFilter(env, method="half_sontag")
    env.reset(seed=3)
    base = env.unwrapped
    rng = np.random.default_rng(4)
    for _ in range(5):
        a = env.action_space.sample() if not filtered else rng.uniform(-1, 1, base.system.n_u) * (
            env.action_space.high)
        _, _, _, _, info = env.step(a)
        x, z = base.x, base.z
        v = composite_barrier(base.system, x, z, policy=lambda xx, u=info["u"]: u)
        assert info["V"] == pytest.approx(v, rel=1e-12, abs=1e-12)
        assert info["h"] == pytest.approx(base.system.barrier(x)[0], rel=1e-12, abs=1e-12)
        if not filtered:
            np.testing.assert_array_equal(info["u"], np.asarray(a, dtype=np.float64))
        else:  # the policy of Theorem 1 is the filter itself: pi(x) = filter(x, a)
            alpha, eta = (1.0, 0.1) if env_id == "sp_gym/Toy-v0" else (10.0, 0.1)
            flt = CBFFilter(base.system, "half_sontag", alpha, eta, 0.1)
            v_pi = composite_barrier(base.system, x, z, policy=lambda xx, a=a, f=flt: f(xx, a).u)
            assert info["V"] == pytest.approx(v_pi, rel=1e-10, abs=1e-10)
        # the fast state is off the slow manifold (eps > 0): U > 0, so V < h
        assert info["V"] < info["h"]
    env.close()


def _reference_constants(system, policy, samples, fd_step=1e-6):
    """Theorem 1's sampled suprema by the allocating wrappers, one sample at a time."""
    n_x = system.n_x
    lf, lh, lrs, lzeq = [], [], [], []
    for x in samples:
        bmat = np.empty((n_x, system.n_z))
        system.kernels.slow_jac_z(x, system.p_kernel, bmat)
        lf.append(np.linalg.norm(bmat, 2))
        lh.append(np.linalg.norm(system.barrier(x)[1]))
        lrs.append(np.linalg.norm(system.reduced(x, policy(x))))
        jac = np.empty((system.n_z, n_x))
        for i in range(n_x):
            e = np.zeros(n_x)
            e[i] = fd_step
            jac[:, i] = (system.z_eq(x + e, policy(x + e))
                         - system.z_eq(x - e, policy(x - e))) / (2 * fd_step)
        lzeq.append(np.linalg.norm(jac, 2))
    return max(lf), max(lh), max(lrs), max(lzeq)


def test_estimate_constants_matches_per_sample_reference_and_the_compiled_policy() -> None:
    from sp_gym import experiments as ex

    arm = ArmSystem()
    samples = ex.sample_arm_safe_set(200, seed=3)
    assert all(arm.barrier(x)[0] >= 0.0 for x in samples)
    flt = CBFFilter(arm, "half_sontag", sigma=0.1)
    target = np.array([math.pi, 0.0])

    def policy(x):
        return flt(x, arm.pd_voltage(x, target, 10.0, 4.0)).u

    ref = _reference_constants(arm, policy, samples)
    by_callable = estimate_constants(arm, policy, samples, arm.default_alpha, arm.default_eta)
    assert (by_callable.L_f, by_callable.L_h, by_callable.L_rs, by_callable.L_zeq) == ref
    # the same law as a compiled Feedback (the kernel the integrator runs): same to rounding
    fb = ex.arm_feedback("half_sontag", 0.1, 10.0, 4.0)
    by_kernel = estimate_constants(arm, fb, samples, arm.default_alpha, arm.default_eta)
    assert (by_kernel.L_f, by_kernel.L_h) == ref[:2]
    assert by_kernel.L_rs == pytest.approx(ref[2], rel=1e-12)
    assert by_kernel.L_zeq == pytest.approx(ref[3], rel=1e-8)  # central differences of 1e-6
    u = feedback_policy(arm, fb)(samples[0])
    assert np.allclose(u, policy(samples[0]), rtol=1e-12, atol=1e-12)
    # refinement only raises the sampled suprema, and stays inside C
    refined = estimate_constants(arm, fb, samples, arm.default_alpha, arm.default_eta,
                                 refine=1, in_set=lambda x: arm.barrier(x)[0] >= 0.0)
    assert refined.L_h >= by_kernel.L_h and refined.L_zeq >= by_kernel.L_zeq


def test_estimate_constants_of_a_compiled_law_is_its_per_sample_loop_bit_for_bit() -> None:
    # the compiled loops over the samples (sp_gym.safety._rows_template and
    # _closed_loop_template) call the same kernels in the same order as one Python call per
    # sample through feedback_policy: the same suprema, to the last bit
    from sp_gym import experiments as ex

    arm = ArmSystem()
    samples = ex.sample_arm_safe_set(300, seed=5)
    fb = ex.arm_feedback("half_sontag", 0.1, 10.0, 4.0)
    ref = _reference_constants(arm, feedback_policy(arm, fb), samples)
    got = estimate_constants(arm, fb, samples, arm.default_alpha, arm.default_eta)
    assert (got.L_f, got.L_h, got.L_rs, got.L_zeq) == ref
    # and the qp filter (the filter kernel's other branch: the QP with input bounds)
    fb_qp = ex.arm_feedback("qp", 0.1, 10.0, 4.0)
    ref_qp = _reference_constants(arm, feedback_policy(arm, fb_qp), samples)
    got_qp = estimate_constants(arm, fb_qp, samples, arm.default_alpha, arm.default_eta)
    assert (got_qp.L_f, got_qp.L_h, got_qp.L_rs, got_qp.L_zeq) == ref_qp


@pytest.mark.parametrize("system", [ArmSystem(), ToySystem(), PlantOptimizerSystem()],
                         ids=lambda s: type(s).__name__)
def test_barrier_values_is_the_barrier_row_by_row(system) -> None:
    rng = np.random.default_rng(11)
    xs = rng.normal(size=(50, system.n_x)) * 2.0
    h, grads = barrier_values(system, xs)
    assert h.shape == (50,) and grads.shape == xs.shape
    for x, hi, gi in zip(xs, h, grads):
        h_ref, g_ref = system.barrier(x)
        assert hi == h_ref and np.array_equal(gi, g_ref)
    wrong = rf"samples must have shape \(n, {system.n_x}\)"
    with pytest.raises(InvalidParameterError, match=wrong):
        barrier_values(system, np.zeros((3, system.n_x + 1)))


def test_sample_arm_safe_set_keeps_the_first_accepted_draws_in_order() -> None:
    # the rejection sampler, one candidate at a time (the loop that the batched barrier replaced)
    from sp_gym import experiments as ex

    arm = ArmSystem()
    prm, n, g = arm.params, 500, arm.params.hocbf_gamma
    rng = np.random.default_rng(7)
    out: list[np.ndarray] = []
    while len(out) < n:
        q1 = rng.uniform(prm.q_min[0], prm.q_max[0], 4 * n)
        q2 = rng.uniform(prm.q_min[1], prm.q_max[1], 4 * n)
        w1 = rng.uniform(-g * (q1 - prm.q_min[0]), g * (prm.q_max[0] - q1))
        w2 = rng.uniform(-g * (q2 - prm.q_min[1]), g * (prm.q_max[1] - q2))
        for x in np.column_stack([q1, q2, w1, w2]):
            if arm.barrier(x)[0] >= 0.0:
                out.append(x)
                if len(out) == n:
                    break
    got = ex.sample_arm_safe_set(n, seed=7)
    assert np.array_equal(got, np.array(out))
    assert np.all(barrier_values(arm, got)[0] >= 0.0)


def test_estimate_constants_rejects_samples_of_the_wrong_width() -> None:
    arm = ArmSystem()
    with pytest.raises(InvalidParameterError, match=r"samples must have shape \(n, 4\)"):
        estimate_constants(arm, lambda x: np.zeros(2), np.zeros((5, 3)), 1.0, 0.1)


def test_estimate_constants_names_a_policy_of_the_wrong_size() -> None:
    arm = ArmSystem()
    with pytest.raises(InvalidParameterError, match=r"policy\(x\) must return 2 inputs"):
        estimate_constants(arm, lambda x: np.zeros(3), np.zeros((2, 4)), 1.0, 0.1)
