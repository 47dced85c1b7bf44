"""Tests of the experiment layer (``sp_gym.experiments``, ``sp_gym.evaluation``) and of Theorem 1's
certified ``eps_bar`` (``sp_gym.safety.composite.eps_bar_from_constants``).

* each experiment's closed loop against an independent solution of the same closed loop
  (``tests/reference_models.closed_loop``: ``solve_ivp`` with a stiff method and tight
  tolerances, the plant's projection handled by events); the toy's feedback is the CBF-QP of
  ``2 sin x`` written in closed form here, the arm's is the PD nominal of the reference models
  through the half-Sontag filter;
* the monotone trend of violations in ``eps`` on the paper's grids and the critical ``eps``
  confirmed on both sides (for the plant and the toy by the reference itself);
* ``critical_eps`` (bisection) on functions with a known root, ``wilson_interval`` against the
  textbook formula, hand values and scipy;
* Theorem 1's constants for the toy and the plant derived by hand, and ``eps_bar`` in closed form.
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.stats import binomtest

from sp_gym import experiments as ex
from sp_gym.errors import InvalidParameterError
from sp_gym.evaluation import critical_eps, simulate, wilson_interval
from sp_gym.experiments import SweepResult
from sp_gym.safety.composite import TheoremConstants, eps_bar_from_constants
from sp_gym.safety.filters import CBFFilter, filter_feedback
from sp_gym.systems import ArmSystem, ToySystem
from sp_gym.systems.arm import pd_nominal

TOL = 1e-6  # violation tolerance of DESIGN 4.4 (the experiments' default)

# The paper's settings (DESIGN 4), written out here rather than read from the package.
TOY_STARTS = [(0.5, 2.3625), (-0.8, -1.8025)]
TOY_GRID = [0.01, 0.1, 0.3, 0.6, 1.0, 3.0]
ARM_GRID = list(np.linspace(0.001, 0.035, 10))
OPT_GRID = list(np.linspace(0.01, 0.3, 20))
ALPHA, ETA, BETA = 1.0, 0.1, 1.0  # toy filter: alpha(h) = h, eta = 0.1, |x| <= 1


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def toy_qp(x: float) -> float:
    """The toy's CBF-QP of ``u_des = 2 sin x`` on the reduced model ``x' = u``, in closed form.

    The condition is ``-2 x u + alpha (beta^2 - x^2) - eta >= 0``. For ``x > 0`` it reads
    ``u <= (alpha (beta^2 - x^2) - eta) / (2x)``, for ``x < 0`` it reads ``u >= ...``, at ``x = 0``
    it holds for every ``u`` (``alpha beta^2 - eta > 0``); the QP projects ``u_des`` onto it.
    """
    u_des = 2.0 * math.sin(x)
    if x == 0.0:
        return u_des
    bound = (ALPHA * (BETA**2 - x * x) - ETA) / (2.0 * x)
    return min(u_des, bound) if x > 0.0 else max(u_des, bound)


def sampled_min(t: np.ndarray, v: np.ndarray) -> float:
    """Minimum of a smooth signal sampled at ``t``, refined by the parabola through the
    smallest sample and its neighbours (the reference's samples are its solver steps)."""
    k = int(np.argmin(v))
    best = float(v[k])
    if 0 < k < len(v) - 1:
        s = t[k - 1: k + 2] - t[k]
        a, b, c = np.polyfit(s, v[k - 1: k + 2], 2)
        if a > 0 and s[0] <= -b / (2 * a) <= s[2]:
            best = min(best, float(c - b * b / (4 * a)))
    return best


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def is_prefix_true_then_false(flags: list[bool]) -> bool:
    k = flags.index(False) if False in flags else len(flags)
    return all(flags[:k]) and not any(flags[k:])


def check_sweep_trend(res: SweepResult) -> None:
    """Safe flags: True...True False...False; the minimum margin non-increasing from the first
    violation on; critical eps bracketed by the last safe and the first violating grid value."""
    safe = res.safe
    assert safe == [m >= -res.tol for m in res.min_margin]
    assert is_prefix_true_then_false(safe), (res.name, safe)
    assert res.critical.monotone
    if all(safe):
        assert res.critical.value is None
        return
    k = safe.index(False)
    after = res.min_margin[k:]
    assert all(b <= a for a, b in zip(after, after[1:])), (res.name, after)
    lo, hi = res.critical.lower, res.critical.value
    assert hi is not None and lo is not None
    assert hi <= res.eps[k]
    assert lo >= (res.eps[k - 1] if k > 0 else 0.0)
    assert 0.0 < hi - lo <= 1e-3 * hi


# ---------------------------------------------------------------------------------------------
# toy: the experiment's closed loop against the reference
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def toy_results() -> list[SweepResult]:
    """The toy experiment as the paper runs it (both starts, 20 s, the paper's grid)."""
    return ex.toy_experiment(eps_grid=TOY_GRID, starts=TOY_STARTS, horizon=20.0)


@pytest.fixture(scope="module")
def toy_reference(rm: ModuleType):
    cache: dict[tuple[int, float, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def get(start: int, eps: float, horizon: float):
        key = (start, eps, horizon)
        if key not in cache:
            cache[key] = rm.closed_loop("toy", TOY_STARTS[start], lambda x, z: toy_qp(float(x[0])),
                                        horizon, eps, max_step=0.01, method="Radau",
                                        rtol=1e-10, atol=1e-12)
        return cache[key]

    return get


def test_toy_feedback_is_the_closed_form_qp() -> None:
    toy = ToySystem()
    fb = ex.toy_feedback()
    u = np.empty(1)
    for x in np.concatenate([np.linspace(-1.2, 1.2, 49), [0.0, 0.4297, -0.4297, 0.9 ** 0.5]]):
        fb.kernel(np.array([x]), np.zeros(1), np.zeros(1), toy.p_kernel, fb.params.copy(), u,
                  np.zeros(8))
        assert u[0] == pytest.approx(toy_qp(float(x)), abs=1e-12), x


@pytest.mark.parametrize("start", [0, 1])
@pytest.mark.parametrize("eps", [0.1, 0.6])
def test_toy_simulation_matches_reference(toy_reference, toy_results, start: int,
                                          eps: float) -> None:
    t, Y, yT = toy_reference(start, eps, 5.0)
    # at the experiments' tolerances, so that its run below is this very trajectory
    tr = simulate(ToySystem(), eps, ex.toy_feedback(), TOY_STARTS[start], 5.0, substeps=2,
                  rtol=ex.RTOL, atol=ex.ATOL)
    assert tr.finite and tr.t[-1] == pytest.approx(5.0)
    assert rel(tr.y[-1], yT) < 1e-6
    h_ref = sampled_min(t, BETA**2 - Y[:, 0] ** 2)
    assert tr.min_margin == pytest.approx(h_ref, abs=1e-5)
    assert float(tr.h.min()) == pytest.approx(h_ref, abs=1e-5)
    # the experiment's own 20 s run passes through the same state at t = 5 s
    run = toy_results[start].runs[TOY_GRID.index(eps)]
    assert run.t[500] == pytest.approx(5.0)
    np.testing.assert_allclose(run.y[500], tr.y[-1], rtol=1e-12, atol=1e-14)
    assert float(run.margin[:500].min()) == pytest.approx(h_ref, abs=1e-5)


@pytest.mark.parametrize("start", [0, 1])
def test_toy_critical_eps_confirmed_by_reference(toy_reference, toy_results, start: int) -> None:
    """1 % below the bisected critical eps the reference stays safe for 20 s, 1 % above it
    violates (the margin moves by ~4e-3 there, far above both solvers' errors)."""
    crit = toy_results[start].critical
    assert crit.value is not None
    for factor, expect_safe in ((0.99, True), (1.01, False)):
        _, Y, _ = toy_reference(start, factor * crit.value, 20.0)
        margin = float(np.min(BETA**2 - Y[:, 0] ** 2))
        assert (margin >= -TOL) == expect_safe, (factor, margin)


def test_toy_sweep_trend_and_baseline(toy_results) -> None:
    assert len(toy_results) == 2
    for res, start in zip(toy_results, TOY_STARTS):
        assert res.eps == TOY_GRID
        assert res.params["start"] == list(start)
        check_sweep_trend(res)
        # the smallest eps is safe, the largest is not (the paper's figure)
        assert res.safe[0] and not res.safe[-1]
        # eps -> 0: the reduced model under the QP is safe (Assumption 3)
        assert res.baseline.safe(TOL)
        # the bisection's end points behave as reported (re-simulated)
        for e, expect_safe in ((res.critical.lower, True), (res.critical.value, False)):
            tr = simulate(ToySystem(), e, ex.toy_feedback(), start, 20.0, substeps=2)
            assert tr.safe(TOL) == expect_safe


@pytest.mark.parametrize("eps", [0.01, 3.0])  # safe, violating (from start 0)
def test_stop_below_ends_a_violating_run_at_its_first_violation(eps: float) -> None:
    """The bisections' early stop: the same answer to "does it violate?" as the whole run, the
    same samples up to the first violating step, nothing after it."""
    args = (ToySystem(), eps, ex.toy_feedback(), TOY_STARTS[0], 20.0)
    full = simulate(*args, substeps=2)
    cut = simulate(*args, substeps=2, stop_below=-TOL)
    assert cut.safe(TOL) == full.safe(TOL) == (eps == 0.01)
    bad = np.flatnonzero(full.margin < -TOL)
    k = len(full.margin) if bad.size == 0 else int(bad[0]) + 1  # steps until the stop
    assert len(cut.margin) == k and len(cut.t) == k + 1
    assert (eps == 3.0) == (k < len(full.margin))
    for field in ("t", "y", "u", "margin", "argmin", "h", "V"):
        np.testing.assert_array_equal(getattr(cut, field), getattr(full, field)[: len(
            getattr(cut, field))])
    with pytest.raises(ValueError, match="stop_below must be finite"):
        simulate(*args, stop_below=float("nan"))


def test_toy_bracket_extended_by_doubling(toy_results) -> None:
    """No grid value violates: the bracket is doubled upwards from the last grid value (0.1 ->
    0.2 safe -> 0.4 violating) and bisected; it finds the same critical eps as the paper's grid."""
    (res,) = ex.toy_experiment(eps_grid=(0.01, 0.1), starts=[TOY_STARTS[0]], horizon=20.0)
    assert res.safe == [True, True]
    crit, ref = res.critical, toy_results[0].critical
    assert crit.value is not None and 0.2 <= crit.lower < crit.value <= 0.4
    assert crit.value - crit.lower <= 1e-3 * crit.value
    assert crit.value == pytest.approx(ref.value, rel=2e-3)


def test_toy_V0_by_hand(toy_results) -> None:
    """V(x0, z0) = beta^2 - x0^2 - (z0 - x0 - pi(x0))^2 / 2 >= 0 at both paper starts."""
    for res, (x0, z0) in zip(toy_results, TOY_STARTS):
        v0 = BETA**2 - x0 * x0 - 0.5 * (z0 - x0 - toy_qp(x0)) ** 2
        assert v0 > 0.0
        assert res.V0 == pytest.approx(v0, abs=1e-12)
        assert res.runs[0].V[0] == pytest.approx(v0, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# arm: the experiment's closed loop against the reference (stiff: BDF, rtol 1e-10)
# ---------------------------------------------------------------------------------------------

ARM_EPS, ARM_T = 0.01, 1.5


@pytest.fixture(scope="module")
def arm_reference(rm: ModuleType):
    """PD nominal of the reference models through the half-Sontag filter, continuous feedback."""
    arm = ArmSystem()
    flt = CBFFilter(arm, "half_sontag", sigma=0.1)
    assert flt.alpha == 10.0 and flt.eta == 0.1

    def feedback(x: np.ndarray, z: np.ndarray | None) -> np.ndarray:
        return flt(x, rm.arm_pd_voltage(x, Kp=10.0, Kd=4.0, q_target=(math.pi, 0.0))).u

    t, Y, yT = rm.closed_loop("arm", np.zeros(6), feedback, ARM_T, ARM_EPS, max_step=1e-3,
                              method="BDF", rtol=1e-10, atol=1e-12)
    margins = np.array([rm.arm_constraints(y[:2]) for y in Y]).min(axis=1)
    return t, Y, yT, margins


def _late_min(t: np.ndarray, margins: np.ndarray, t0: float = 0.2) -> float:
    """Minimum margin after the arm has left the joint limit it starts on (q1(0) = q1_min)."""
    sel = t >= t0
    return sampled_min(t[sel], margins[sel])


@pytest.fixture(scope="module")
def arm_run():
    res = ex.arm_experiment(eps_grid=(ARM_EPS,), horizon=ARM_T, certify=False)
    assert res.eps == [ARM_EPS]
    return res.runs[0]


def _pkg_late_min(tr, t0: float = 0.2) -> float:
    k = int(round(t0 / 0.01))
    return float(tr.margin[k:].min())


def test_arm_reference_is_the_converged_limit(arm_reference) -> None:
    """With many sub-steps the package's integrator converges to the reference: the model, the
    nominal and the filter agree, so the reference is the right yardstick."""
    t, _, yT, margins = arm_reference
    arm = ArmSystem()
    fb = filter_feedback(arm, "half_sontag", sigma=0.1, nominal=pd_nominal,
                         nominal_params=(10.0, 4.0, math.pi, 0.0))
    tr = simulate(arm, ARM_EPS, fb, np.zeros(6), ARM_T, substeps=256)
    assert rel(tr.y[-1], yT) < 2e-5
    assert _pkg_late_min(tr) == pytest.approx(_late_min(t, margins), abs=1e-5)
    # the same with the experiment's sub-steps and a tight adaptive tolerance
    tr = simulate(arm, ARM_EPS, fb, np.zeros(6), ARM_T, substeps=6, rtol=1e-10, atol=1e-12)
    assert rel(tr.y[-1], yT) < 1e-5
    assert _pkg_late_min(tr) == pytest.approx(_late_min(t, margins), abs=1e-5)
    # starts on q1 = q1_min and never goes below it by more than round-off
    assert tr.min_margin == pytest.approx(0.0, abs=1e-9)
    assert margins.min() == pytest.approx(0.0, abs=1e-9)


def test_arm_experiment_final_state_matches_reference(arm_reference, arm_run) -> None:
    _, _, yT, _ = arm_reference
    assert rel(arm_run.y[-1], yT) < 1e-5


def test_arm_experiment_min_margin_matches_reference(arm_reference, arm_run) -> None:
    t, _, _, margins = arm_reference
    assert _pkg_late_min(arm_run) == pytest.approx(_late_min(t, margins), abs=1e-4)


def test_arm_experiment_run_is_plausible(arm_reference, arm_run) -> None:
    """Weaker, always-required properties of the experiment's run (the start on the boundary,
    the margin near 0.83 s, the direction of travel) within a few per cent of the reference."""
    t, Y, yT, margins = arm_reference
    assert arm_run.finite
    assert arm_run.min_margin == pytest.approx(0.0, abs=1e-9)  # q1(0) = q1_min exactly
    assert arm_run.safe(TOL)
    assert rel(arm_run.y[-1], yT) < 5e-2
    assert _pkg_late_min(arm_run) == pytest.approx(_late_min(t, margins), rel=5e-2)


def test_arm_sweep_trend_on_paper_grid() -> None:
    res = ex.arm_experiment(eps_grid=ARM_GRID, certify=False)
    assert res.eps == pytest.approx(ARM_GRID)
    check_sweep_trend(res)
    # safe for small eps (the theorem), violated for large eps (the paper's figure)
    assert res.safe[0] and not res.safe[-1]
    assert res.baseline.safe(TOL)
    assert math.isnan(res.eps_bar) and res.constants is None
    # the bisection's end points behave as reported when the experiment runs them
    ends = ex.arm_experiment(eps_grid=(res.critical.lower, res.critical.value), certify=False)
    assert ends.safe == [True, False]
    # the start: at rest, I(0) = 0 far from I_eq(0, pi(0)) -> V(x0, z0) < 0
    assert res.V0 < 0.0


def test_arm_V0_by_hand(rm: ModuleType) -> None:
    """V(x0, z0) = h(0) - |I(0) - I_eq(0, pi(0))|^2 / 2 with I(0) = 0, I_eq = pi(0) / R."""
    arm = ArmSystem()
    flt = CBFFilter(arm, "half_sontag", sigma=0.1)
    x0 = np.zeros(4)
    v_des = rm.arm_pd_voltage(x0)
    # hanging down at rest G(0) = 0: V_des = R / K_I * Kp * (pi, 0)
    np.testing.assert_allclose(v_des, [0.6 / 0.4 * 10.0 * math.pi, 0.0], atol=1e-12)
    u0 = flt(x0, v_des).u
    i_eq = u0 / 0.6
    h0 = arm.barrier(x0)[0]
    # h <= min_j h_j and h_1(0) = grad hbar_1 . w + gamma hbar_1 = 0 at rest on q1 = q1_min
    assert h0 <= 1e-12
    v0 = h0 - 0.5 * float(i_eq @ i_eq)
    assert v0 < -100.0
    res = ex.arm_experiment(eps_grid=(0.001,), horizon=0.05, certify=False)
    assert res.V0 == pytest.approx(v0, rel=1e-9)


# ---------------------------------------------------------------------------------------------
# plant + primal-dual optimiser against the event-based reference
# ---------------------------------------------------------------------------------------------

OPT_Y0 = [4.0, -3.0, 0.0]


def _opt_reference(rm: ModuleType, eps: float):
    return rm.closed_loop("plant", OPT_Y0, lambda x, z: -3.0, 10.0, eps, max_step=0.01,
                          rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def opt_small() -> SweepResult:
    return ex.optimizer_experiment(eps_grid=(0.05, 0.2), horizon=10.0)


@pytest.mark.parametrize("i, eps", [(0, 0.05), (1, 0.2)])
def test_optimizer_experiment_matches_reference(rm, opt_small, i: int, eps: float) -> None:
    t, Y, yT = _opt_reference(rm, eps)
    tr = opt_small.runs[i]
    assert opt_small.eps[i] == eps
    assert tr.finite and tr.t[-1] == pytest.approx(10.0)
    np.testing.assert_allclose(tr.y[-1], yT, rtol=1e-6, atol=1e-8)
    x_min = sampled_min(t, Y[:, 0])
    h_min = sampled_min(t, np.array([rm.plant_h(x) for x in Y[:, 0]]))
    assert tr.min_margin == pytest.approx(x_min, abs=1e-5)  # hbar_1 = x binds (x starts at 4)
    assert float(tr.h.min()) == pytest.approx(h_min, abs=1e-5)
    # eps = 0.05 is safe, eps = 0.2 is not -- in the reference as in the package
    assert tr.safe(TOL) == (x_min >= -TOL) == (eps == 0.05)


def test_optimizer_baseline_is_the_exact_qp(rm, opt_small) -> None:
    t, Y, yT = _opt_reference(rm, 0.0)
    base = opt_small.baseline
    np.testing.assert_allclose(base.y[-1, 0], yT[0], rtol=1e-6, atol=1e-8)
    assert base.safe(TOL)
    assert float(base.h.min()) == pytest.approx(sampled_min(t, np.array(
        [rm.plant_h(x) for x in Y[:, 0]])), abs=1e-5)
    # the QP keeps the CBF condition: h converges to eta / gamma from above
    assert float(base.h.min()) >= 0.1 / 2.0 - 1e-6


def test_optimizer_critical_eps_confirmed_by_reference(rm) -> None:
    res = ex.optimizer_experiment()
    assert res.eps == pytest.approx(OPT_GRID)
    check_sweep_trend(res)
    assert res.safe[0] and not res.safe[-1]
    crit = res.critical
    for factor, expect_safe in ((0.99, True), (1.01, False)):
        _, Y, _ = _opt_reference(rm, factor * crit.value)
        assert (float(Y[:, 0].min()) >= -TOL) == expect_safe, factor
    ends = ex.optimizer_experiment(eps_grid=(crit.lower, crit.value))
    assert ends.safe == [True, False]
    # z(0) = (pi_des, 0) is the QP's KKT point at x0 = 4 (constraint inactive) -> V0 = h(4)
    assert res.V0 == pytest.approx(rm.plant_h(4.0), abs=1e-12)
    assert res.eps_bar == 0.0


# ---------------------------------------------------------------------------------------------
# critical_eps: bisection on known roots
# ---------------------------------------------------------------------------------------------


class Threshold:
    """``violates(e) = e > root`` recording its calls."""

    def __init__(self, root: float, strict: bool = True) -> None:
        self.root, self.strict, self.calls = root, strict, []

    def __call__(self, e: float) -> bool:
        self.calls.append(e)
        return e > self.root if self.strict else e >= self.root


@pytest.mark.parametrize("rtol", [1e-3, 1e-6, 1e-10])
def test_critical_eps_known_root(rtol: float) -> None:
    grid = [0.05, 0.1, 0.15, 0.2]
    f = Threshold(0.1234)
    res = critical_eps(f, grid, rtol=rtol)
    assert f.calls[:4] == grid  # the grid is evaluated first
    assert res.evaluations == len(f.calls) - 4
    assert res.monotone
    assert res.value is not None and res.lower is not None
    assert res.lower <= 0.1234 < res.value
    assert res.value - res.lower <= rtol * res.value
    assert 0.1 <= res.lower and res.value <= 0.15
    # halving a width 0.05 down to rtol * ~0.1234 takes about log2(0.05 / (rtol * 0.1234)) steps
    n = math.log2(0.05 / (rtol * 0.1234))
    assert math.floor(n) - 1 <= res.evaluations <= math.ceil(n) + 1
    assert res.value == pytest.approx(0.1234, rel=rtol)


def test_critical_eps_uses_given_grid_results() -> None:
    grid = [0.05, 0.1, 0.15, 0.2]
    f = Threshold(0.1234)
    res = critical_eps(f, grid, grid_violates=[False, False, True, True])
    assert len(f.calls) == res.evaluations > 0
    assert all(0.1 < e < 0.15 for e in f.calls)
    assert res.lower <= 0.1234 < res.value


@pytest.mark.parametrize("lower", [0.0, 0.1])
def test_critical_eps_first_grid_value_violates(lower: float) -> None:
    f = Threshold(0.1234)
    res = critical_eps(f, [0.2, 0.5], rtol=1e-4, lower=lower)
    assert lower <= res.lower <= 0.1234 < res.value <= 0.2
    assert res.value - res.lower <= 1e-4 * res.value
    assert all(lower < e < 0.2 for e in f.calls[2:])


def test_critical_eps_root_on_a_bisection_point() -> None:
    # violates(e) = e >= 0.125, and 0.125 is the first midpoint of [0.1, 0.15]: it violates, every
    # later midpoint lies below it and is safe, so the critical value is 0.125 itself.
    f = Threshold(0.125, strict=False)
    res = critical_eps(f, [0.1, 0.15], rtol=1e-6)
    assert res.lower < 0.125 <= res.value
    assert res.value == 0.125


def test_critical_eps_none_violates() -> None:
    f = Threshold(10.0)
    res = critical_eps(f, [0.1, 0.2, 0.3])
    assert res.value is None
    assert res.lower == 0.3
    assert res.evaluations == 0
    assert f.calls == [0.1, 0.2, 0.3]
    assert res.monotone


def test_critical_eps_non_monotone_grid_is_reported() -> None:
    f = Threshold(0.1234)
    res = critical_eps(f, [0.1, 0.2, 0.3, 0.4], grid_violates=[False, True, False, True])
    assert not res.monotone
    assert 0.1 <= res.lower <= 0.1234 < res.value <= 0.2  # bracket at the first violation


def test_critical_eps_max_iter() -> None:
    f = Threshold(0.1234)
    res = critical_eps(f, [0.1, 0.2], rtol=1e-12, max_iter=3)
    assert res.evaluations == 3 == len(f.calls) - 2
    assert res.value - res.lower == pytest.approx(0.1 / 8)


@pytest.mark.parametrize("grid", [[0.1, 0.1, 0.2], [0.2, 0.1], [0.1, 0.3, 0.2]])
def test_critical_eps_bad_grid_raises(grid: list[float]) -> None:
    f = Threshold(0.15)
    with pytest.raises(InvalidParameterError, match="increasing"):
        critical_eps(f, grid)
    assert f.calls == []  # validated before any simulation


@pytest.mark.parametrize("rtol", [0.0, 1.0, -0.1, 2.0])
def test_critical_eps_bad_rtol_raises(rtol: float) -> None:
    with pytest.raises(InvalidParameterError, match="rtol"):
        critical_eps(Threshold(0.15), [0.1, 0.2], rtol=rtol)


# ---------------------------------------------------------------------------------------------
# wilson_interval
# ---------------------------------------------------------------------------------------------

Z95 = 1.959963984540054  # Phi^-1(0.975)


def wilson_textbook(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson (1927): (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)."""
    p = k / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    d = 1 + z * z / n
    return (centre - half) / d, (centre + half) / d


def test_wilson_hand_values() -> None:
    z2 = Z95**2
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0
    assert hi == pytest.approx(z2 / (10 + z2), rel=1e-12)  # p = 0: upper = z^2 / (n + z^2)
    assert hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0, abs=1e-15)
    assert lo == pytest.approx(10 / (10 + z2), rel=1e-12)
    lo, hi = wilson_interval(5, 10)
    assert lo + hi == pytest.approx(1.0, abs=1e-14)  # symmetric about p = 1/2
    assert (lo, hi) == pytest.approx((0.2366, 0.7634), abs=1e-4)


def test_wilson_contains_the_point_estimate_at_the_edges() -> None:
    for n in range(1, 101):
        assert wilson_interval(0, n)[0] == 0.0, n
        assert wilson_interval(n, n)[1] == 1.0, n


@pytest.mark.parametrize("k, n", [(0, 10), (5, 10), (1, 3), (7, 20), (0, 1), (99, 100), (3, 1000)])
def test_wilson_against_textbook_and_scipy(k: int, n: int) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx(wilson_textbook(k, n), abs=1e-12)
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert got == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert 0.0 <= got[0] <= k / n <= got[1] <= 1.0


def test_wilson_other_z_and_edge_cases() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)  # no trials: no information
    assert wilson_interval(3, 0) == (0.0, 1.0)
    assert wilson_interval(3, 10, z=0.0) == pytest.approx((0.3, 0.3))  # z = 0: the point estimate
    z90 = 1.6448536269514722
    assert wilson_interval(3, 10, z=z90) == pytest.approx(wilson_textbook(3, 10, z90), abs=1e-12)
    w95, w90 = wilson_interval(3, 10), wilson_interval(3, 10, z=z90)
    assert w95[0] < w90[0] < w90[1] < w95[1]
    # more trials at the same proportion: narrower
    a, b = wilson_interval(5, 10), wilson_interval(50, 100)
    assert b[1] - b[0] < a[1] - a[0]
    # mirror symmetry k <-> n - k
    lo, hi = wilson_interval(2, 9)
    lo2, hi2 = wilson_interval(7, 9)
    assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2), abs=1e-14)


# ---------------------------------------------------------------------------------------------
# Theorem 1: constants and eps_bar
# ---------------------------------------------------------------------------------------------


def eps_bar_closed_form(c: TheoremConstants) -> tuple[float, float]:
    """max over nu in (0, 1) of min{nu b3/K2, 4 eta nu b3/(K1^2 + 4 eta K2), (1-nu) b3/(L_a b2)}.

    The first two terms are ``nu * c`` with ``c = min(b3/K2, 4 eta b3/(K1^2 + 4 eta K2))``, the
    third is ``(1 - nu) d`` with ``d = b3/(L_alpha b2)``: the maximum of the minimum of an
    increasing and a decreasing line is where they cross, ``nu* = d/(c+d)``,
    ``eps_bar = c d/(c+d)``.
    """
    k1 = c.L_h * c.L_f + c.b4 * c.L_zeq * c.L_rs
    k2 = c.b4 * c.L_zeq * c.L_f
    t1 = c.b3 / k2 if k2 > 0 else math.inf
    t2 = 4 * c.eta * c.b3 / (k1 * k1 + 4 * c.eta * k2)
    cc = min(t1, t2)
    d = c.b3 / (c.L_alpha * c.b2)
    return cc * d / (cc + d), d / (cc + d)


def toy_hand_constants() -> tuple[TheoremConstants, float]:
    """C = [-1, 1]; f = z - x: L_f = 1; grad h = -2x: L_h = 2 beta = 2; alpha(h) = h: L_alpha = 1;
    U = zt^2/2 with the boundary layer zt' = -zt: b1 = b2 = 1/2, b3 = 1, b4 = 1;
    z_eq(x, pi(x)) = x + pi(x): L_zeq = sup |pi' + 1| = 2 cos 0 + 1 = 3 (elsewhere smaller: on the
    constrained part pi' + 1 = 1/2 - 0.45/x^2 in [-1.94, 0.05]); L_rs = sup |pi| = 2 sin x* at the
    corner x*, where 2 sin x = (0.9 - x^2)/(2x), i.e. 4 x sin x = 0.9 - x^2."""
    xs = brentq(lambda x: 4 * x * math.sin(x) - (0.9 - x * x), 0.1, 0.9, xtol=1e-15)
    l_rs = 2 * math.sin(xs)
    c = TheoremConstants(L_f=1.0, L_h=2.0, L_rs=l_rs, L_zeq=3.0, L_alpha=1.0, b1=0.5, b2=0.5,
                         b3=1.0, b4=1.0, eta=0.1, exact=True)
    return c, xs


def test_toy_constants_by_hand(toy_results) -> None:
    hand, xs = toy_hand_constants()
    assert 0.42 < xs < 0.44 and toy_qp(xs) == pytest.approx(2 * math.sin(xs), abs=1e-12)
    got = toy_results[0].constants
    assert got is not None and got == toy_results[1].constants
    assert got.exact
    for name in ("L_f", "L_h", "L_alpha", "b1", "b2", "b3", "b4", "eta"):
        assert getattr(got, name) == pytest.approx(getattr(hand, name), rel=1e-12), name
    assert got.L_zeq == pytest.approx(3.0, rel=1e-8)
    # L_rs is a maximum over a grid of spacing 1e-4 of a corner with slopes <= 3: a lower bound
    # within 3 * 0.5e-4 of the true supremum
    assert hand.L_rs - 1.5e-4 <= got.L_rs <= hand.L_rs + 1e-12
    assert got.K1 == pytest.approx(2.0 + 3.0 * hand.L_rs, abs=5e-4)
    assert got.K2 == pytest.approx(3.0, rel=1e-8)
    # eps_bar of the experiment against the closed form from the hand constants
    e_hand, nu_hand = eps_bar_closed_form(hand)
    for res in toy_results:
        assert res.eps_bar == pytest.approx(e_hand, rel=1e-3)
        assert res.params["nu"] == pytest.approx(nu_hand, rel=1e-3)
        # rows: certified iff eps < eps_bar
        assert [r["certified"] for r in res.rows()] == [e < res.eps_bar for e in res.eps]
    # the certified bound is small against the measured critical eps (a sufficient condition)
    assert all(0.0 < r.eps_bar < r.critical.value for r in toy_results)


def test_toy_constants_direct_call_matches_hand() -> None:
    hand, _ = toy_hand_constants()
    got = ex.toy_constants(n_grid=2001)  # coarser grid: spacing 1e-3
    assert hand.L_rs - 1.5e-3 <= got.L_rs <= hand.L_rs + 1e-12
    assert got.L_zeq == pytest.approx(3.0, rel=1e-8)
    assert eps_bar_from_constants(got)[0] == pytest.approx(eps_bar_closed_form(hand)[0], rel=1e-2)


def test_eps_bar_closed_form_on_hand_constants() -> None:
    hand, _ = toy_hand_constants()
    e, nu = eps_bar_from_constants(hand)
    e_ref, nu_ref = eps_bar_closed_form(hand)
    assert e == pytest.approx(e_ref, rel=1e-9)
    assert nu == pytest.approx(nu_ref, rel=1e-6)
    # by hand: K1 = 2 + 3 L_rs, K2 = 3; c = 0.4/(K1^2 + 1.2) (< 1/3), d = 2
    k1 = 2 + 3 * hand.L_rs
    c = 0.4 / (k1 * k1 + 1.2)
    assert c < 1 / 3
    assert e == pytest.approx(2 * c / (2 + c), rel=1e-9)
    # brute force over nu
    nus = np.linspace(1e-6, 1 - 1e-6, 200001)
    vals = np.minimum(np.minimum(nus / 3, 4 * 0.1 * nus / (k1**2 + 1.2)), 2 * (1 - nus))
    assert e == pytest.approx(vals.max(), rel=1e-5)
    assert e >= vals.max() * (1 - 1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_eps_bar_closed_form_random_constants(seed: int) -> None:
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.1, 5.0, size=9)
    b1 = v[5]
    c = TheoremConstants(L_f=v[0], L_h=v[1], L_rs=v[2], L_zeq=v[3], L_alpha=v[4], b1=b1,
                         b2=b1 + v[6], b3=v[7], b4=v[8], eta=rng.uniform(0.01, 2.0))
    e, nu = eps_bar_from_constants(c)
    e_ref, nu_ref = eps_bar_closed_form(c)
    assert e == pytest.approx(e_ref, rel=1e-8)
    assert nu == pytest.approx(nu_ref, rel=1e-5)
    assert 0.0 < nu < 1.0


def test_eps_bar_without_coupling() -> None:
    """L_f = 0 (the slow system ignores z): K2 = 0, the nu b3/K2 term is void."""
    c = TheoremConstants(L_f=0.0, L_h=2.0, L_rs=1.0, L_zeq=3.0, L_alpha=1.0, b1=0.5, b2=0.5,
                         b3=1.0, b4=1.0, eta=0.1)
    # K1 = 3, c = 4 * 0.1 / 9, d = 2
    cc = 0.4 / 9.0
    assert eps_bar_from_constants(c)[0] == pytest.approx(cc * 2 / (cc + 2), rel=1e-9)


@pytest.mark.parametrize("b3, eta", [(0.0, 0.1), (-1.8, 0.1), (1.0, 0.0), (1.0, -0.1)])
def test_eps_bar_zero_without_certificate(b3: float, eta: float) -> None:
    c = TheoremConstants(L_f=1.0, L_h=1.0, L_rs=3.0, L_zeq=4.0, L_alpha=2.0, b1=0.3, b2=1.7,
                         b3=b3, b4=3.4, eta=eta)
    e, nu = eps_bar_from_constants(c)
    assert e == 0.0
    assert math.isnan(nu)


def test_optimizer_constants_by_hand() -> None:
    """U = zt' P zt with P = [[1/2, -1/2], [-1/2, 3/2]]: eigenvalues 1 -+ 1/sqrt 2 (b1, b2),
    b4 = 2 b2. Active boundary layer A(s) = [[-2, s], [-s, 0]], s = h'(x) in (-1, 1] on C:
    -(A'P + PA) = [[2 - s, s - 1], [s - 1, s]] with smallest eigenvalue 1 - sqrt2 |1 - s|, worst
    at s -> -1: b3 = 1 - 2 sqrt 2 < 0, so no certificate. f = u: L_f = 1; L_h = sup |h'| = 1;
    alpha = 2 h: L_alpha = 2; pi_des = -3: L_rs = sup |u*| = 3 (inactive); where the constraint
    binds (x < 1.55) u* = 0.1 - 2x, lambda* = 2 (3.1 - 2x): L_zeq = |(-2, -4)| = sqrt 20."""
    got = ex.optimizer_constants()
    r2 = math.sqrt(2.0)
    assert got.b1 == pytest.approx(1 - 1 / r2, rel=1e-12)
    assert got.b2 == pytest.approx(1 + 1 / r2, rel=1e-12)
    assert got.b4 == pytest.approx(2 + r2, rel=1e-12)
    assert got.b3 == pytest.approx(1 - 2 * r2, rel=1e-6)
    assert got.L_f == pytest.approx(1.0, rel=1e-12)
    assert got.L_h == pytest.approx(1.0, rel=1e-9)
    assert got.L_alpha == 2.0 and got.eta == 0.1
    assert got.L_rs == pytest.approx(3.0, rel=1e-9)
    assert got.L_zeq == pytest.approx(math.sqrt(20.0), rel=1e-6)
    e, nu = eps_bar_from_constants(got)
    assert e == 0.0 and math.isnan(nu)
