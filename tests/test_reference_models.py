"""Self-checks of the independent reference models in ``tests/reference_models.py``.

These test the reference itself (not sp_gym): equilibria, the Lagrangian structure of the arm,
energy conservation, solver cross-checks, the singular-perturbation limit, the plant's
event-based hybrid integration against a brute-force fixed-step scheme, and the closed-form QP.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

try:
    from tests import reference_models as rm
except ImportError:  # pragma: no cover - depends on how pytest puts tests/ on sys.path
    import reference_models as rm

RNG = np.random.default_rng(12345)


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _random_arm_state(rng):
    return np.concatenate(
        [rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)]
    )


# ------------------------------------------------------------------------------------------
# equilibria
# ------------------------------------------------------------------------------------------


def test_arm_i_eq_is_fast_equilibrium_and_reduced_matches_full():
    for _ in range(20):
        y = _random_arm_state(RNG)
        V = RNG.uniform(-40, 40, 2)
        x = y[:4]
        I_eq = rm.arm_i_eq(x, V)
        for eps in (1e-3, 0.3):
            f = rm.arm_rhs(np.concatenate([x, I_eq]), V, eps)
            assert np.max(np.abs(f[4:])) * eps < 1e-12 * (1.0 + np.abs(V).max())
            np.testing.assert_allclose(f[:4], rm.arm_reduced_rhs(x, V), rtol=1e-13, atol=1e-12)
        # I away from I_eq is not an equilibrium
        f = rm.arm_rhs(np.concatenate([x, I_eq + 0.1]), V, 0.1)
        assert np.max(np.abs(f[4:])) > 0.1


def test_toy_z_eq_is_fast_equilibrium():
    for _ in range(20):
        x, u = RNG.uniform(-2, 2, 2)
        z = rm.toy_z_eq(x, u)
        f = rm.toy_rhs([x, z], u, 0.05)
        assert abs(f[1]) < 1e-12
        assert f[0] == pytest.approx(rm.toy_reduced_rhs(x, u)[0], abs=1e-14)
        assert rm.toy_reduced_rhs(x, u)[0] == pytest.approx(u)
        assert abs(rm.toy_rhs([x, z + 0.2], u, 0.05)[1]) > 1.0


@pytest.mark.parametrize("pi_des", [-3.0, -1.0, 0.5, 3.0])
def test_plant_z_eq_is_fast_equilibrium(pi_des):
    n_active = 0
    for x in np.linspace(0.02, 9.98, 57):
        u, lam = rm.plant_exact_qp(x, pi_des)
        n_active += lam > 0
        f = rm.plant_rhs([x, u, lam], pi_des, 0.01)
        assert abs(f[1]) < 1e-10 and abs(f[2]) < 1e-10
        assert f[0] == pytest.approx(rm.plant_reduced_rhs(x, pi_des)[0])
        np.testing.assert_allclose(rm.plant_z_eq(x, pi_des), [u, lam])
        # a perturbed point is not an equilibrium
        g = rm.plant_rhs([x, u + 0.1, lam], pi_des, 0.01)
        assert abs(g[1]) > 1.0
    if abs(pi_des) >= 3.0:
        assert n_active > 0  # both KKT branches were exercised


# ------------------------------------------------------------------------------------------
# the arm's Lagrangian structure
# ------------------------------------------------------------------------------------------


def _com_positions(q, l=1.0, lc=0.5):
    q1, q2 = q
    return np.array(
        [
            [lc * math.sin(q1), -lc * math.cos(q1)],
            [l * math.sin(q1) + lc * math.sin(q1 + q2), -l * math.cos(q1) - lc * math.cos(q1 + q2)],
        ]
    )


def test_arm_mass_matrix_from_kinetic_energy():
    """M(q) must reproduce T = sum 1/2 m |v_c|^2 + 1/2 J omega^2 computed from COM Jacobians."""
    m, J = 0.5, 0.167
    for _ in range(10):
        q = RNG.uniform(-math.pi, math.pi, 2)
        w = RNG.uniform(-3, 3, 2)
        d = 1e-6
        Jc = np.stack(
            [(_com_positions(q + d * e) - _com_positions(q - d * e)) / (2 * d) for e in np.eye(2)],
            axis=-1,
        )  # (link, xy, joint)
        v = Jc @ w
        T = 0.5 * m * np.sum(v**2) + 0.5 * J * (w[0] ** 2 + (w[0] + w[1]) ** 2)
        M = rm.arm_mass_matrix(q)
        assert 0.5 * w @ M @ w == pytest.approx(T, rel=1e-8)
        assert np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(M) > 0)


def test_arm_gravity_is_potential_gradient_and_coriolis_skew():
    for _ in range(10):
        q = RNG.uniform(-math.pi, math.pi, 2)
        w = RNG.uniform(-3, 3, 2)
        d = 1e-6
        grad = [
            (rm.arm_potential(q + d * e) - rm.arm_potential(q - d * e)) / (2 * d) for e in np.eye(2)
        ]
        np.testing.assert_allclose(rm.arm_gravity(q), grad, rtol=1e-7, atol=1e-7)
        # potential from the COM heights
        y_com = _com_positions(q)[:, 1]
        assert rm.arm_potential(q) == pytest.approx(0.5 * 9.81 * y_com.sum(), rel=1e-12, abs=1e-12)
        # Mdot - 2C skew-symmetric, Mdot = dM/dq2 * w2
        Mdot = (rm.arm_mass_matrix(q + [0, d]) - rm.arm_mass_matrix(q - [0, d])) / (2 * d) * w[1]
        S = Mdot - 2 * rm.arm_coriolis(q, w)
        np.testing.assert_allclose(S, -S.T, atol=1e-7)


def test_arm_power_balance():
    """dE/dt along arm_rhs equals the mechanical power w . (K_I I - B w)."""
    for _ in range(10):
        y = _random_arm_state(RNG)
        V = RNG.uniform(-20, 20, 2)
        f = rm.arm_rhs(y, V, 0.05)
        d = 1e-6
        dE = (rm.arm_energy(y + d * f) - rm.arm_energy(y - d * f)) / (2 * d)
        w, I = y[2:4], y[4:6]
        assert dE == pytest.approx(w @ (0.4 * I - 0.5 * w), rel=1e-6, abs=1e-7)


def test_arm_jacobian_matches_finite_differences():
    for _ in range(5):
        y = _random_arm_state(RNG)
        V = RNG.uniform(-20, 20, 2)
        J = rm.arm_jac(y, V, 0.1)
        Jn = np.zeros((6, 6))
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            Jn[:, i] = (rm.arm_rhs(y + e, V, 0.1) - rm.arm_rhs(y - e, V, 0.1)) / 2e-6
        np.testing.assert_allclose(J, Jn, atol=1e-6 * max(1.0, np.abs(Jn).max()))


def test_arm_kinematics_and_constraints():
    np.testing.assert_allclose(rm.arm_end_effector([0, 0]), [0, -2], atol=1e-15)
    np.testing.assert_allclose(rm.arm_end_effector([math.pi / 2, 0]), [2, 0], atol=1e-15)
    np.testing.assert_allclose(rm.arm_end_effector([math.pi, 0]), [0, 2], atol=1e-15)
    np.testing.assert_allclose(rm.arm_end_effector([math.pi / 2, math.pi / 2]), [1, 1], atol=1e-15)
    h = rm.arm_constraints([0.0, 0.0])
    assert h.shape == (9,)
    assert h[0] == 0.0  # starts exactly on q1 = q_min1
    assert h[1] == pytest.approx(math.radians(185))
    assert h[2] == pytest.approx(math.radians(80)) and h[3] == pytest.approx(math.radians(80))
    # end effector at (0, -2): distance^2 to c1 = (1.1)^2 + (0.3)^2
    assert h[4] == pytest.approx(1.1**2 + 0.3**2 - 0.09)
    # q placing the end effector on an obstacle centre gives -r^2
    c = np.array([1.9, 0.6])
    r = np.linalg.norm(c)
    q2 = 2 * math.acos(r / 2)
    q1 = math.atan2(c[0], -c[1]) - q2 / 2
    np.testing.assert_allclose(rm.arm_end_effector([q1, q2]), c, atol=1e-12)
    assert rm.arm_constraints([q1, q2])[6] == pytest.approx(-0.09)


def test_arm_pd_voltage_gives_pd_closed_loop_on_reduced_model():
    for _ in range(10):
        x = np.concatenate([RNG.uniform(-3, 3, 2), RNG.uniform(-2, 2, 2)])
        q, w = x[:2], x[2:]
        V = rm.arm_pd_voltage(x)
        acc = rm.arm_reduced_rhs(x, V)[2:]
        tau = 10 * (np.array([math.pi, 0]) - q) - 4 * w - 0.5 * w - rm.arm_coriolis(q, w) @ w
        np.testing.assert_allclose(acc, np.linalg.solve(rm.arm_mass_matrix(q), tau), atol=1e-10)
    # at rest at the target the nominal holds the arm (only gravity compensation, G=0 there)
    V = rm.arm_pd_voltage([math.pi, 0, 0, 0])
    np.testing.assert_allclose(V, [0.0, 0.0], atol=1e-12)


# ------------------------------------------------------------------------------------------
# integrators
# ------------------------------------------------------------------------------------------


def test_rollout_shapes_and_step_boundaries():
    Y = rm.rollout("toy", [0.5, 0.0], [1.0, -1.0, 0.5], 0.1, 0.1)
    assert Y.shape == (4, 2) and Y[0, 0] == 0.5
    Y0 = rm.rollout("toy", [0.5], [1.0, -1.0, 0.5], 0.1, 0.0)
    assert Y0.shape == (4, 2)
    # reduced toy is x' = u: exact
    np.testing.assert_allclose(Y0[:, 0], [0.5, 0.6, 0.5, 0.55], atol=1e-12)
    # z_eq with the left-limit convention
    np.testing.assert_allclose(Y0[:, 1], [1.5, 1.6, -0.5, 1.05], atol=1e-12)
    # toy with eps > 0 is linear: compare with the matrix exponential
    from scipy.linalg import expm

    eps, dt = 0.1, 0.1
    # augmented [y; u] with u' = 0 (A itself is singular: x + eps z - u t is conserved)
    Aa = np.zeros((3, 3))
    Aa[:2, :2] = [[-1.0, 1.0], [1.0 / eps, -1.0 / eps]]
    Aa[1, 2] = 1.0 / eps
    y = np.array([0.5, 0.0])
    for k, u in enumerate([1.0, -1.0, 0.5]):
        y = (expm(Aa * dt) @ np.r_[y, u])[:2]
        np.testing.assert_allclose(Y[k + 1], y, rtol=1e-9, atol=1e-10)
    with pytest.raises(TypeError):
        rm.rollout("arm", np.zeros(6), np.zeros((1, 2)), 0.1, 0.1, params={"kI": 1.0})


def test_arm_energy_conserved_without_damping_and_torque():
    y0 = [1.0, 0.5, 1.0, -1.0, 0.0, 0.0]
    params = {"b": 0.0, "K_I": 0.0}
    Y = rm.rollout("arm", y0, np.zeros((20, 2)), 0.1, 1.0, params=params)
    E = np.array([rm.arm_energy(y) for y in Y])
    scale = abs(E[0])
    assert scale > 1.0
    assert np.max(np.abs(E - E[0])) / scale < 1e-8
    # the motion is non-trivial (energy exchange between kinetic and potential)
    KE = E - np.array([rm.arm_potential(y[:2]) for y in Y])
    assert KE.max() - KE.min() > 0.5
    # and with damping the energy decreases
    Yd = rm.rollout("arm", y0, np.zeros((5, 2)), 0.1, 1.0, params={"K_I": 0.0})
    Ed = np.array([rm.arm_energy(y) for y in Yd])
    assert np.all(np.diff(Ed) < 0)


_U_ARM = np.array([[6.0 + 3.0 * math.sin(k), 2.0 * math.cos(0.7 * k)] for k in range(10)])
_U_PLANT = np.r_[[-3.0] * 3, [2.0] * 2, [-3.0] * 2, [2.0] * 3]


@pytest.mark.parametrize(
    "system,y0,inputs",
    [
        ("arm", [0.2, -0.3, 0.5, 0.0, 0.1, -0.2], _U_ARM),
        ("toy", [0.5, 2.3625], np.sin(np.arange(10.0))),
        ("plant", [1.0, 0.0, 0.0], _U_PLANT),
    ],
)
def test_radau_matches_dop853_non_stiff(system, y0, inputs):
    Yr = rm.rollout(system, y0, inputs, 0.1, 0.5, method="Radau")  # rollout's default: LSODA
    Yd = rm.rollout(system, y0, inputs, 0.1, 0.5, method="DOP853", rtol=1e-12, atol=1e-14)
    assert _rel(Yr, Yd) < 1e-8
    assert np.max(np.abs(Yr[-1] - Yr[0])) > 0.1  # something happened


@pytest.mark.parametrize(("name", "eps"), [("arm", 1e-4), ("toy", 1e-4), ("plant", 1e-3)])
def test_lsoda_rollout_matches_radau_where_stiff(name, eps, cases):
    """``rollout``'s default stiff method (LSODA) against Radau, both at rtol 1e-10, from an
    accuracy case's start with its kind of input (here 10 pieces of 20 ms, a stiff transient at
    every jump) at a small eps: the agreement is far inside the tests' 1e-6 acceptance."""
    case = cases[name]
    inputs = case.pieces(seed=3, n=10)
    Yl = rm.rollout(name, case.y0, inputs, 0.02, eps)
    Yr = rm.rollout(name, case.y0, inputs, 0.02, eps, method="Radau")
    assert _rel(Yl, Yr) < 1e-8
    assert np.max(np.abs(Yl[-1] - Yl[0])) > 1e-2  # something happened


def test_arm_full_approaches_reduced_as_eps_to_zero():
    y0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    U = _U_ARM[:6]
    Yred = rm.rollout("arm", y0[:4], U, 0.1, 0.0)
    errs = []
    for eps in (1e-2, 1e-3):
        Y = rm.rollout("arm", y0, U, 0.1, eps)
        errs.append(np.max(np.abs(Y[1:, :4] - Yred[1:, :4])))
    assert errs[1] < errs[0] / 5  # O(eps) convergence
    assert errs[1] < 1e-2
    assert np.max(np.abs(Yred[-1, :4])) > 0.1


def test_toy_full_approaches_reduced_as_eps_to_zero():
    u = np.sin(np.arange(10.0))
    Yred = rm.rollout("toy", [0.3], u, 0.1, 0.0)
    errs = [
        np.max(np.abs(rm.rollout("toy", [0.3, 0.3], u, 0.1, e)[:, 0] - Yred[:, 0]))
        for e in (1e-2, 1e-3, 1e-4)
    ]
    assert errs[1] < errs[0] / 5 and errs[2] < errs[1] / 5 and errs[2] < 2e-4


def _rk4_projected_plant(y0, inputs, dt, eps, n_sub, rho=50.0, gamma=2.0, eta=0.1, xm=10.0):
    """Brute force: fixed-step RK4 on the projected field, lam clipped at 0 after each step.
    Written independently of reference_models (plain math) for speed and independence."""
    x, u, lam = (float(v) for v in y0)
    h = dt / n_sub
    out = [(x, u, lam)]
    tanh, log1p, exp = math.tanh, math.log1p, math.exp
    n_act = 0
    was_active = lam > 0

    def f(x, u, lam, pi):
        a = tanh(0.5 * rho * (xm - 2 * x))
        h1, h2 = x, xm - x
        hh = min(h1, h2) - log1p(exp(-rho * abs(h1 - h2))) / rho
        ng = -(a * u + gamma * hh - eta)
        if lam <= 0.0:
            lam = 0.0
            ng = max(ng, 0.0)
        return u, (-2 * (u - pi) + lam * a) / eps, ng / eps

    switches = 0
    for pi in inputs:
        for _ in range(n_sub):
            k1 = f(x, u, lam, pi)
            k2 = f(x + 0.5 * h * k1[0], u + 0.5 * h * k1[1], lam + 0.5 * h * k1[2], pi)
            k3 = f(x + 0.5 * h * k2[0], u + 0.5 * h * k2[1], lam + 0.5 * h * k2[2], pi)
            k4 = f(x + h * k3[0], u + h * k3[1], lam + h * k3[2], pi)
            x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            u += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            lam += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            lam = max(lam, 0.0)
            active = lam > 0
            if active != was_active:
                switches += 1
                n_act += active
            was_active = active
        out.append((x, u, lam))
    return np.array(out), switches


def test_plant_events_match_fine_projected_rk4():
    eps, dt = 0.01, 0.1
    y0 = [1.0, 0.0, 0.0]
    Y, sw = rm.rollout("plant", y0, _U_PLANT, dt, eps, return_switches=True)
    kinds = [(a, b) for _, a, b in sw]
    assert kinds.count(("active", "inactive")) >= 2
    assert kinds.count(("inactive", "active")) >= 2
    # switches happen strictly inside the intervals (not only at input changes)
    ts = np.array([t for t, _, _ in sw])
    assert np.all(np.abs(ts / dt - np.round(ts / dt)) > 1e-3)
    Yc, _ = _rk4_projected_plant(y0, _U_PLANT, dt, eps, 1000)  # 1e4 steps
    Yf, n_sw_fine = _rk4_projected_plant(y0, _U_PLANT, dt, eps, 10000)  # 1e5 steps over 1 s
    assert n_sw_fine == len(sw)
    err_f = np.max(np.abs(Yf - Y))
    err_c = np.max(np.abs(Yc - Y))
    assert err_f < 1e-6
    assert err_f < err_c  # the brute-force scheme converges towards the event solution
    # lam is really exercised: large while active, exactly zero at the end (inactive)
    assert Y[:, 2].max() > 1.0 and Y[-1, 2] == 0.0


def test_plant_reduced_rollout_is_exact_qp_flow_and_safe():
    Y = rm.rollout("plant", [4.0], np.full(10, -3.0), 1.0, 0.0)
    h = np.array([rm.plant_h(x) for x in Y[:, 0]])
    assert np.all(h >= 0.0)
    # converges to where gamma h = eta  (h -> 0.05)
    assert h[-1] == pytest.approx(0.05, abs=1e-4)
    for x, u, lam in Y:
        np.testing.assert_allclose([u, lam], rm.plant_exact_qp(x, -3.0))
    # same with a fine Radau on the kinked field, reference solution x' = u*(x): compare with
    # RK4 on u* directly
    x, n, T = 4.0, 20000, 10.0
    hstep = T / n
    f = lambda xx: rm.plant_exact_qp_u(xx, -3.0)
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * hstep * k1)
        k3 = f(x + 0.5 * hstep * k2)
        k4 = f(x + hstep * k3)
        x += hstep / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert Y[-1, 0] == pytest.approx(x, abs=1e-8)


def test_plant_full_approaches_reduced_as_eps_to_zero():
    Yred = rm.rollout("plant", [4.0], np.full(5, -3.0), 1.0, 0.0)
    errs = []
    for eps in (0.03, 0.003):
        Y = rm.rollout("plant", [4.0, -3.0, 0.0], np.full(5, -3.0), 1.0, eps)
        errs.append(np.max(np.abs(Y[:, 0] - Yred[:, 0])))
    assert errs[1] < errs[0] / 3 and errs[1] < 2e-2


# ------------------------------------------------------------------------------------------
# the plant's barrier and QP
# ------------------------------------------------------------------------------------------


def test_plant_barrier_stable_and_derivatives():
    for x in np.linspace(-3, 13, 41):
        naive = -math.log(math.exp(-50 * x) + math.exp(-50 * (10 - x))) / 50
        assert rm.plant_h(x) == pytest.approx(naive, rel=1e-12, abs=1e-12)
        d = 1e-6
        num = (rm.plant_h(x + d) - rm.plant_h(x - d)) / (2 * d)
        assert rm.plant_dh(x) == pytest.approx(num, abs=1e-6)
        num2 = (rm.plant_dh(x + d) - rm.plant_dh(x - d)) / (2 * d)
        assert rm.plant_d2h(x) == pytest.approx(num2, abs=1e-4)
    assert math.isfinite(rm.plant_h(1e6)) and rm.plant_h(1e6) == pytest.approx(10 - 1e6)
    assert rm.plant_h(5.0) == pytest.approx(5 - math.log(2) / 50)


def test_plant_exact_qp():
    rng = np.random.default_rng(7)
    for _ in range(200):
        x = rng.uniform(-0.5, 10.5)
        pi = rng.uniform(-10, 10)
        u, lam = rm.plant_exact_qp(x, pi)
        g = rm.plant_g(u, x)
        assert g >= -1e-12 * max(1.0, abs(u))
        assert lam >= 0.0
        if rm.plant_g(pi, x) >= 0:
            assert u == pi and lam == 0.0
        else:
            assert abs(g) < 1e-10 and lam > 0  # active constraint
            # KKT stationarity  2 (u - pi) - lam h'(x) = 0
            assert 2 * (u - pi) - lam * rm.plant_dh(x) == pytest.approx(0.0, abs=1e-9)
        # optimality against feasible samples
        cand = rng.uniform(-30, 30, 200)
        feas = cand[[rm.plant_g(c, x) >= 0 for c in cand]]
        if feas.size:
            assert np.all((feas - pi) ** 2 >= (u - pi) ** 2 - 1e-12)
    assert rm.plant_exact_qp_u(5.0, 2.0) == 2.0
    assert rm.plant_exact_qp_u(4.0, -3.0) == -3.0  # safe far from the boundary
    assert rm.plant_exact_qp_u(0.5, -3.0) > -3.0  # unsafe near x = 0: pushed up


# ------------------------------------------------------------------------------------------
# closed loop
# ------------------------------------------------------------------------------------------


def test_closed_loop_constant_feedback_matches_rollout():
    for system, y0, u in [
        ("toy", [0.5, 2.3625], 0.7),
        ("arm", [0.2, -0.3, 0.5, 0.0, 0.1, -0.2], np.array([5.0, -2.0])),
        ("plant", [1.0, 0.0, 0.0], -3.0),
    ]:
        for eps in (0.05, 0.0):
            t, Y, yT = rm.closed_loop(system, y0, lambda x, z, c=u: c, 0.4, eps)
            Yr = rm.rollout(system, y0, np.array([u]), 0.4, eps)
            assert t[0] == 0.0 and t[-1] == pytest.approx(0.4)
            assert Y.shape == (len(t), len(Yr[0]))
            np.testing.assert_allclose(yT, Yr[-1], rtol=1e-7, atol=1e-8)
            np.testing.assert_allclose(Y[-1], yT)


def test_closed_loop_toy_linear_feedback_exact():
    """u = -k x on the toy is linear: compare with the matrix exponential."""
    from scipy.linalg import expm

    k, eps, T = 2.0, 0.1, 1.5
    A = np.array([[-1.0, 1.0], [(1.0 - k) / eps, -1.0 / eps]])
    _, _, yT = rm.closed_loop("toy", [0.5, 2.3625], lambda x, z: -k * x[0], T, eps)
    np.testing.assert_allclose(yT, expm(A * T) @ [0.5, 2.3625], rtol=1e-8, atol=1e-9)
    # reduced: x' = -k x
    _, _, yT = rm.closed_loop("toy", [0.5], lambda x, z: -k * x[0], T, 0.0)
    assert yT[0] == pytest.approx(0.5 * math.exp(-k * T), rel=1e-8)
    assert yT[1] == pytest.approx((1 - k) * yT[0], rel=1e-8)


def test_closed_loop_plant_feedback_switches_and_stays_consistent():
    """State-dependent pi_des (drives x towards -1, outside the safe set): the closed loop
    switches mode inside the run; with eps small it stays close to the reduced CBF-QP loop."""
    fb = lambda x, z: -4.0 * (x[0] + 1.0)
    t, Y, yT, sw = rm.closed_loop("plant", [8.0, 0.0, 0.0], fb, 5.0, 0.01, return_switches=True)
    assert len(sw) >= 1
    assert np.all(Y[:, 2] >= 0.0)
    assert np.all(np.diff(t) > 0)
    _, Y0, yT0, sw0 = rm.closed_loop("plant", [8.0], fb, 5.0, 0.0, return_switches=True)
    assert [(a, b) for _, a, b in sw0] == [("free", "constrained")]
    assert abs(yT[0] - yT0[0]) < 0.02
    # reduced CBF-QP loop: h decays towards eta / gamma = 0.05 from above, never below
    h0 = np.array([rm.plant_h(x) for x in Y0[:, 0]])
    assert np.all(h0 >= 0.05 - 1e-9) and h0[-1] < 0.0505
    np.testing.assert_allclose(
        Y0[:, 1], [rm.plant_exact_qp_u(x, fb([x], None)) for x in Y0[:, 0]], rtol=1e-12
    )
