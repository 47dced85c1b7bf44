"""Accuracy of sp_gym.integrate against the independent reference (DESIGN 3).

The key acceptance: after 1 s of a fixed piecewise-constant input sequence, the package's
``Integrator`` with the env defaults (dt = 0.01; minimal sub-steps arm 5, toy 2, plant 2, raised
by ``n_substeps`` for small eps) agrees with ``reference_models.rollout`` (LSODA, rtol 1e-10,
atol 1e-12, cross-checked against Radau in ``test_reference_models.py``; the plant's projected
flow and the reduced plant's QP switch integrated mode by mode with events) to 1e-6 relative,
for every system and eps in {1e-4, 1e-3, 1e-2, 1e-1}, and for eps = 0 (the reduced model).

The input pieces last 50 ms (the env steps at its default dt = 0.01 with each piece repeated
five times): the reference's cost is dominated by the stiff transient after each input jump, so
this keeps the suite fast while the integrator runs exactly as in the env. The reference runs
once per case (session cache in conftest).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.linalg import expm

import sp_gym  # noqa: F401  (registers the envs)
from sp_gym.integrate import HOLD, Integrator, n_substeps, python_feedback
from sp_gym.systems import ArmSystem, PlantOptimizerSystem, ToySystem

EPS_FULL = [1e-4, 1e-3, 1e-2, 1e-1]
SYSTEMS = ["arm", "toy", "plant"]
TOL = 1e-6


def _run_integrator(case, eps, actions, substeps=None):
    it = Integrator(case.system(), eps, 0.01, case.substeps if substeps is None else substeps)
    it.y[:] = case.y0
    boundary = [it.y.copy()]
    for a in actions:
        assert it.step(np.ascontiguousarray(a, dtype=np.float64))
        boundary.append(it.y.copy())
    return it, np.array(boundary)


@pytest.mark.parametrize("eps", EPS_FULL)
@pytest.mark.parametrize("name", SYSTEMS)
def test_integrator_matches_reference_after_one_second(name, eps, cases, reference, relerr):
    case = cases[name]
    ref, switches = reference(case, eps)
    it, _ = _run_integrator(case, eps, case.actions())
    err = relerr(it.y, ref[-1])
    assert err <= TOL, f"{name} eps={eps}: relative error {err:.3e} > {TOL}"
    # the test is not vacuous: the state moved far from where it started
    assert relerr(np.array(case.y0), ref[-1]) > 0.05
    if name == "plant" and eps <= 1e-2:
        # the multiplier really switched between active and inactive inside the pieces
        kinds = {(a, b) for _, a, b in switches}
        assert len(switches) >= 6 and kinds == {("active", "inactive"), ("inactive", "active")}


@pytest.mark.parametrize("name", SYSTEMS)
def test_reduced_model_matches_reference(name, cases, reference, relerr):
    case = cases[name]
    ref, _ = reference(case, 0.0)
    it, _ = _run_integrator(case, 0.0, case.actions())
    err = relerr(it.y, ref[-1])
    assert err <= TOL, f"{name} eps=0: relative error {err:.3e}"
    # with eps = 0 the fast state is algebraic: z = z_eq(x, u) with the last input
    np.testing.assert_allclose(it.z, case.system().z_eq(it.x, case.actions()[-1]),
                               rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize(("name", "eps"), [("arm", 1e-3), ("plant", 1e-2), ("toy", 0.0)])
def test_env_steps_match_reference_and_bare_integrator(name, eps, cases, reference, relerr):
    case = cases[name]
    ref, _ = reference(case, eps)
    env = gym.make(case.env_id, eps=eps)
    obs, _ = env.reset(seed=0, options={"state": np.array(case.y0)})
    for a in case.actions():
        obs, _, terminated, truncated, info = env.step(a)
        assert not terminated and not truncated and not info["nonfinite"]
    y = np.concatenate([env.unwrapped.x, env.unwrapped.z])
    assert relerr(y, ref[-1]) <= TOL
    np.testing.assert_array_equal(obs, y.astype(np.float32))
    # the env is a thin adapter: the same numbers as the bare integrator
    it, _ = _run_integrator(case, eps, case.actions())
    np.testing.assert_allclose(y, it.y, rtol=1e-13, atol=1e-13)
    env.close()


def test_plant_multiplier_stays_nonnegative_and_eps0_plant_tracks_qp(cases):
    case = cases["plant"]
    system = case.system()
    it = Integrator(system, 1e-2, 0.01, 2)
    it.y[:] = case.y0
    lam_positive = 0
    for a in case.actions():
        it.step(np.ascontiguousarray(a))
        assert it.z[1] >= 0.0
        lam_positive += it.z[1] > 0.0
    assert 0 < lam_positive < len(case.actions())  # both modes occurred at step ends
    it0 = Integrator(system, 0.0, 0.01, 2)
    it0.y[:] = case.y0
    for a in case.actions():
        it0.step(np.ascontiguousarray(a))
        np.testing.assert_allclose(it0.z, system.qp_solution(it0.x[0], a[0]), rtol=0, atol=1e-14)


# --------------------------------------------------------------------------------------------
# feedback inside the step
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("eps", [0.0, 1e-3, 0.1])
def test_stage_feedback_matches_exact_linear_closed_loop(eps):
    """Toy with u = -k x + a: a linear ODE whose exact solution is a matrix exponential.

    A law held for dt (sample-and-hold) is O(dt) off; re-evaluated at the stages it is exact to
    the integrator's accuracy.
    """
    k, a, dt, n = 2.0, 0.3, 0.01, 100
    system = ToySystem()
    fb = python_feedback(lambda x, z, act: -k * x + act, 1)
    it = Integrator(system, eps, dt, 2, fb)
    y0 = np.array([0.4, -0.2])
    it.y[:] = y0
    for _ in range(n):
        it.step(np.array([a]))
    t = n * dt
    if eps > 0:
        # y' = A y + c, with x' = z - x, eps z' = (1 - k) x - z + a
        mat = np.array([[-1.0, 1.0], [(1.0 - k) / eps, -1.0 / eps]])
        c = np.array([0.0, a / eps])
        aug = np.zeros((3, 3))
        aug[:2, :2], aug[:2, 2] = mat, c
        exact = (expm(aug * t) @ np.append(y0, 1.0))[:2]
    else:  # reduced: x' = -k x + a, z = z_eq = u + x = (1 - k) x + a
        x_t = a / k + (y0[0] - a / k) * math.exp(-k * t)
        exact = np.array([x_t, (1.0 - k) * x_t + a])
    np.testing.assert_allclose(it.y, exact, rtol=TOL, atol=1e-8)
    # sample-and-hold of the same law over each dt is visibly worse
    held = Integrator(system, eps, dt, 2, HOLD)
    held.y[:] = y0
    for _ in range(n):
        held.step(np.array([-k * held.x[0] + a]))
    assert np.max(np.abs(held.y - exact)) > 100 * np.max(np.abs(it.y - exact))


def test_python_feedback_hold_matches_compiled_hold(cases, reference, relerr):
    """The uncompiled stepper (a Python law) agrees with the reference like the compiled one."""
    case = cases["arm"]
    ref, _ = reference(case, 1e-3)
    fb = python_feedback(lambda x, z, act: act, 2)
    it = Integrator(case.system(), 1e-3, 0.01, case.substeps, fb)
    it.y[:] = case.y0
    for a in case.actions():
        it.step(np.ascontiguousarray(a))
    assert relerr(it.y, ref[-1]) <= TOL


def test_step_reports_nonfinite_state():
    it = Integrator(ToySystem(), 0.1, 0.01, 2)
    it.y[:] = [0.0, 0.0]
    assert it.step(np.array([1.0]))
    assert not it.step(np.array([1e308]))  # u / eps overflows


def test_integrator_is_deterministic(cases):
    case = cases["arm"]
    _, traj_a = _run_integrator(case, 1e-4, case.actions())
    _, traj_b = _run_integrator(case, 1e-4, case.actions())
    np.testing.assert_array_equal(traj_a, traj_b)


# --------------------------------------------------------------------------------------------
# regressions: a kink located inside one step; further input sequences of the acceptance
# --------------------------------------------------------------------------------------------


def test_plant_kink_in_one_step_is_located_accurately(rm, relerr):
    system = PlantOptimizerSystem()
    y0 = np.array([0.2, 2.0, 0.3])  # lambda > 0 and falling: it reaches 0 within the step
    pi = np.array([1.5])
    ref, switches = rm.rollout("plant", y0, pi[None], 0.01, 1e-2, return_switches=True)
    assert [s[1:] for s in switches] == [("active", "inactive")]
    it = Integrator(system, 1e-2, 0.01, 2)
    it.y[:] = y0
    it.step(pi)
    assert relerr(it.y, ref[-1]) <= TOL


@pytest.mark.parametrize(
    ("name", "eps", "seed", "hold"),
    [("arm", 1e-4, 2, 10), ("plant", 1e-2, 11, 10), ("plant", 1e-2, 13, 2)],
)
def test_other_sequences_after_one_second(name, eps, seed, hold, cases, reference, relerr):
    """The acceptance on further sequences of the same distribution (100 or 20 ms pieces).

    The plant's seed 13 is a regression: its multiplier reaches 0 inside a sub-step at t = 0.12 s
    and, while the sub-step projected every stage, the kink went undetected (2.7e-6 after 1 s)."""
    case = cases[name]
    ref, switches = reference(case, eps, seed=seed, hold=hold)
    it, _ = _run_integrator(case, eps, case.actions(seed=seed, hold=hold))
    assert relerr(it.y, ref[-1]) <= TOL
    if name == "plant":
        assert len(switches) >= 4


# --------------------------------------------------------------------------------------------
# ETDRK4's order reduction where the fast time constant is a few times shorter than the sub-step
# --------------------------------------------------------------------------------------------


class _ArmWithoutRaise(ArmSystem):
    stiff_substep_factor = 1.0  # type: ignore[assignment]


class _ToyWithoutRaise(ToySystem):
    stiff_substep_factor = 1.0  # type: ignore[assignment]


def test_substeps_are_doubled_where_the_fast_part_is_stiff_on_the_substep_scale():
    arm, toy, plant = ArmSystem(), ToySystem(), PlantOptimizerSystem()
    # arm: h R / eps > 1.25 with h = 0.01 / 5, i.e. eps < 9.6e-4
    assert [n_substeps(arm, e, 0.01, 5) for e in (0.0, 1.0, 5e-3, 1e-3, 9.7e-4)] == [5] * 5
    assert [n_substeps(arm, e, 0.01, 5) for e in (9.5e-4, 1e-4, 1e-6)] == [10] * 3
    assert n_substeps(arm, 1e-4, 0.01, 8) == 16  # the factor applies to the caller's minimum
    assert n_substeps(arm, 1e-4, 0.02, 5) == 10
    # toy: h / eps > 0.5 with h = 0.01 / 2, i.e. eps < 1e-2
    assert [n_substeps(toy, e, 0.01, 2) for e in (0.1, 1e-2, 9e-3, 1e-4)] == [2, 2, 4, 4]
    # plant: no order-reduction raise (factor 1); its explicit-rate raise is unchanged
    for e in (1.0, 1e-1, 1e-3):
        assert n_substeps(plant, e, 0.01, 2) == max(
            2, math.ceil(0.01 * plant.explicit_rate * 20.0 / e - 1e-9))
    # the single env and the vector env use the rule
    assert gym.make("sp_gym/ArmMotor-v0", eps=1e-4).unwrapped.integrator.n_sub == 10
    assert gym.make("sp_gym/ArmMotor-v0", eps=1e-3).unwrapped.integrator.n_sub == 5


@pytest.mark.parametrize(
    ("name", "eps", "seed", "hold"),
    [("arm", 1e-4, 1, 2), ("arm", 3e-4, 13, 2), ("arm", 1e-3, 13, 2), ("toy", 5e-3, 8, 1)],
)
def test_order_reduction_band_after_one_second(name, eps, seed, hold, cases, reference, relerr):
    """The acceptance where ETDRK4 loses order, on the worst of 20 sequences found (20 ms pieces
    for the arm, a jump every step for the toy), and the raise is what makes it pass."""
    case = cases[name]
    ref, _ = reference(case, eps, seed=seed, hold=hold)
    actions = case.actions(seed=seed, hold=hold)
    it, _ = _run_integrator(case, eps, actions)
    assert relerr(it.y, ref[-1]) <= TOL
    if it.n_sub > case.substeps:
        # without the raise the same sequence misses the acceptance
        bare = Integrator({"arm": _ArmWithoutRaise, "toy": _ToyWithoutRaise}[name](), eps, 0.01,
                          case.substeps)
        assert bare.n_sub == case.substeps
        bare.y[:] = case.y0
        for a in actions:
            assert bare.step(np.ascontiguousarray(a, dtype=np.float64))
        assert relerr(bare.y, ref[-1]) > TOL
