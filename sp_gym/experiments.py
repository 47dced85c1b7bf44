"""The paper's three experiments as functions that return data (plotting is separate).

Each experiment sweeps ``eps`` over the paper's grid, runs the closed loop of the *full*
slow-fast system with the nominal and the filter evaluated at every integrator stage, and
returns per-``eps`` safety numbers, the critical ``eps`` (bisection to a relative tolerance
``1e-3``) and Theorem 1's certified ``eps_bar``. Everything is deterministic.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sp_gym.evaluation import CriticalEps, Trajectory, critical_eps, simulate
from sp_gym.integrate import HOLD
from sp_gym.safety.composite import (
    TheoremConstants,
    barrier_values,
    boundary_layer_bounds,
    eps_bar_from_constants,
    estimate_constants,
    quadratic_bounds,
)
from sp_gym.safety.filters import CBFFilter, filter_feedback
from sp_gym.systems.arm import ArmSystem, pd_nominal
from sp_gym.systems.optimizer import PlantOptimizerSystem
from sp_gym.systems.toy import ToySystem, sine_nominal

Progress = Callable[[str], None]
#: One closed-loop run of a sweep at ``eps``: ``run(eps, stop_below)``, where ``stop_below``
#: (``None``: the whole horizon) is :func:`simulate`'s: the bisections only ask whether a run
#: violates, and stop at its first violating step.
Run = Callable[[float, float | None], Trajectory]

#: Tolerances of the adaptive sub-steps for the experiments. The filtered closed loops are stiff
#: and sensitive where constraints compete; at these tolerances the trajectories agree with
#: scipy's BDF/Radau reference to ~5e-7 (the critical eps was the same at the env default
#: 1e-6 before the midpoint defect check, with per-eps margins moved by up to ~2e-4; see the
#: README's "Accuracy of the filtered loop" for the default's error now).
RTOL, ATOL = 1e-10, 1e-12


@dataclass
class SweepResult:
    """One ``eps`` sweep of one scenario.

    Attributes:
        name: experiment (and start) name.
        eps: the swept values. runs: one :class:`Trajectory` per ``eps``.
        baseline: the ``eps -> 0`` run (reduced model / exact CBF-QP).
        critical: the critical ``eps`` by bisection.
        eps_bar: Theorem 1's certified bound (``0``: no certificate), with its constants.
        V0: the composite barrier at the initial state (the theorem needs ``V0 >= 0``).
        params: the parameters used.
        extra: per-run extra columns (name -> list).
    """

    name: str
    eps: list[float]
    runs: list[Trajectory]
    baseline: Trajectory
    critical: CriticalEps
    eps_bar: float
    constants: TheoremConstants | None
    V0: float
    params: dict[str, Any]
    constraint_names: tuple[str, ...]
    extra: dict[str, list[Any]] = field(default_factory=dict)
    tol: float = 1e-6

    @property
    def safe(self) -> list[bool]:
        return [r.safe(self.tol) for r in self.runs]

    @property
    def min_margin(self) -> list[float]:
        return [r.min_margin for r in self.runs]

    @property
    def min_h(self) -> list[float]:
        return [float(np.min(r.h)) for r in self.runs]

    @property
    def min_V(self) -> list[float]:
        return [float(np.min(r.V)) for r in self.runs]

    def rows(self) -> list[dict[str, Any]]:
        """One CSV row per ``eps``."""
        out = []
        for i, (e, r) in enumerate(zip(self.eps, self.runs)):
            row = {
                "eps": e, "safe": r.safe(self.tol),
                "certified": bool(e < self.eps_bar) if math.isfinite(self.eps_bar) else "",
                "min_margin": r.min_margin,
                "min_margin_constraint": self.constraint_names[r.min_margin_index]
                if r.min_margin_index >= 0 else "",
                "min_margin_time": r.min_margin_time, "min_h": float(np.min(r.h)),
                "min_V": float(np.min(r.V)),
            }
            for k, v in self.extra.items():
                row[k] = v[i]
            out.append(row)
        return out


def _noop(_: str) -> None:
    pass


def _sweep(name: str, eps_grid: Iterable[float], run: Run, progress: Progress, rtol: float,
           tol: float
           ) -> tuple[list[float], list[Trajectory], CriticalEps]:
    eps = [float(e) for e in eps_grid]
    runs = []
    for e in eps:
        progress(f"{name} eps={e:.4g}")
        runs.append(run(e, None))
    flags = [not r.safe(tol) for r in runs]

    def violates(e: float) -> bool:
        progress(f"{name} bisection eps={e:.5g}")
        return not run(e, -tol).safe(tol)

    return eps, runs, critical_eps(violates, eps, flags, rtol=rtol)


# ---------------------------------------------------------------------------------------------
# Robot arm with joint motors
# ---------------------------------------------------------------------------------------------

ARM_EPS = tuple(float(e) for e in np.linspace(0.001, 0.035, 10))


def arm_experiment(method: str = "half_sontag", sigma: float = 0.1,
                   eps_grid: Iterable[float] = ARM_EPS, horizon: float = 10.0,
                   kp: float = 10.0, kd: float = 4.0, rtol: float = 1e-3, tol: float = 1e-6,
                   n_samples: int = 20000, seed: int = 0, certify: bool = True,
                   progress: Progress = _noop) -> SweepResult:
    """The arm: PD + smooth filter designed on the reduced model, applied to the full arm.

    Starts at rest at ``q = 0`` with ``I = 0``; 10 s; the paper's 10 ``eps`` in
    ``[0.001, 0.035]``. ``eps_bar`` uses constants estimated by sampling ``n_samples`` points of
    :math:`C = \\{h \\ge 0\\}` (seeded) plus local maximisation.
    """
    arm = ArmSystem()
    target = (math.pi, 0.0)
    fb = arm_feedback(method, sigma, kp, kd)
    y0 = np.zeros(6)

    def run(e: float, stop_below: float | None) -> Trajectory:
        return simulate(arm, e, fb, y0, horizon, substeps=6, rtol=RTOL, atol=ATOL,
                        stop_below=stop_below)

    eps, runs, crit = _sweep(f"arm/{method}", eps_grid, run, progress, rtol, tol)
    progress("arm: reduced model")
    base = simulate(arm, 0.0, fb, y0, horizon, substeps=6, rtol=RTOL, atol=ATOL)
    dist = [float(math.hypot(r.y[-1, 0] - target[0], r.y[-1, 1] - target[1])) for r in runs]
    res = SweepResult(
        name="arm", eps=eps, runs=runs, baseline=base, critical=crit, eps_bar=float("nan"),
        constants=None, V0=float(runs[0].V[0]) if runs else float(base.V[0]),
        params=dict(method=method, sigma=sigma, alpha=arm.default_alpha, eta=arm.default_eta,
                    hocbf_gamma=arm.params.hocbf_gamma, rho=arm.params.rho, kp=kp, kd=kd,
                    q_target=list(target), horizon=horizon, dt=0.01, nu=float("nan"),
                    constants_exact=False, n_samples=n_samples, seed=seed),
        constraint_names=arm.constraint_names,
        extra={"final_distance_to_target": dist}, tol=tol)
    if not certify:
        return res
    progress("arm: Theorem 1 constants (sampling C)")
    return certified(res, arm_constants(method, sigma, kp, kd, n_samples, seed))


def certified(res: SweepResult, constants: TheoremConstants) -> SweepResult:
    """``res`` with Theorem 1's ``eps_bar`` (and its ``nu``) from ``constants``, which must be
    those of ``res``'s closed loop (e.g. :func:`arm_constants` with its method and gains): lets
    the sampling of the constants run apart from the sweep."""
    eps_bar, nu = eps_bar_from_constants(constants)
    return dataclasses.replace(res, eps_bar=eps_bar, constants=constants,
                               params={**res.params, "nu": nu})


def arm_feedback(method: str = "half_sontag", sigma: float = 0.1, kp: float = 10.0,
                 kd: float = 4.0):
    """The arm's closed loop at every stage: the paper's PD nominal through the filter."""
    return filter_feedback(ArmSystem(), method, sigma=sigma, nominal=pd_nominal,
                           nominal_params=(kp, kd, math.pi, 0.0))


def arm_policy(method: str, sigma: float, kp: float,
               kd: float) -> Callable[[np.ndarray], np.ndarray]:
    """The arm's closed-loop input :math:`\\pi(x)`: PD nominal through the filter."""
    arm = ArmSystem()
    flt = CBFFilter(arm, method, sigma=sigma)
    target = np.array([math.pi, 0.0])
    return lambda x: flt(x, arm.pd_voltage(x, target, kp, kd)).u


def sample_arm_safe_set(n: int, seed: int) -> np.ndarray:
    """``n`` uniform samples of :math:`C = \\{h \\ge 0\\}` of the arm by rejection."""
    arm = ArmSystem()
    prm = arm.params
    rng = np.random.default_rng(seed)
    g = prm.hocbf_gamma
    chunks: list[np.ndarray] = []
    found = 0
    while found < n:
        q1 = rng.uniform(prm.q_min[0], prm.q_max[0], 4 * n)
        q2 = rng.uniform(prm.q_min[1], prm.q_max[1], 4 * n)
        # joint-limit HOCBFs bound the velocities: -g (q - q_min) <= w <= g (q_max - q)
        w1 = rng.uniform(-g * (q1 - prm.q_min[0]), g * (prm.q_max[0] - q1))
        w2 = rng.uniform(-g * (q2 - prm.q_min[1]), g * (prm.q_max[1] - q2))
        candidates = np.column_stack([q1, q2, w1, w2])
        h, _ = barrier_values(arm, candidates)  # arm.barrier at every row, one compiled loop
        chunks.append(candidates[h >= 0.0][: n - found])  # the first accepted, in draw order
        found += chunks[-1].shape[0]
    return np.concatenate(chunks)


def arm_constants(method: str = "half_sontag", sigma: float = 0.1, kp: float = 10.0,
                  kd: float = 4.0, n_samples: int = 20000, seed: int = 0,
                  refine: int = 3) -> TheoremConstants:
    """Theorem 1's constants for the arm, estimated over samples of :math:`C`."""
    arm = ArmSystem()
    samples = sample_arm_safe_set(n_samples, seed)
    barrier, p, grad = arm.kernels.barrier, arm.p_kernel, np.empty(arm.n_x)

    def in_set(x: np.ndarray) -> bool:  # arm.barrier(x)[0] >= 0, without its checks
        return bool(barrier(x, p, grad) >= 0.0)

    # the closed loop's own compiled kernel (arm_policy's law, the one simulate() runs)
    return estimate_constants(arm, arm_feedback(method, sigma, kp, kd), samples,
                              arm.default_alpha, arm.default_eta, refine=refine,
                              in_set=in_set)


# ---------------------------------------------------------------------------------------------
# Plant driven by the primal-dual optimiser
# ---------------------------------------------------------------------------------------------

OPTIMIZER_EPS = tuple(float(e) for e in np.linspace(0.01, 0.3, 20))


def optimizer_experiment(eps_grid: Iterable[float] = OPTIMIZER_EPS, horizon: float = 10.0,
                         pi_des: float = -3.0, x0: float = 4.0, rtol: float = 1e-3,
                         tol: float = 1e-6, progress: Progress = _noop) -> SweepResult:
    """The plant + primal-dual flow vs the exact CBF-QP (the ``eps -> 0`` baseline)."""
    plant = PlantOptimizerSystem()
    y0 = np.array([x0, pi_des, 0.0])
    a = np.array([pi_des])

    def run(e: float, stop_below: float | None) -> Trajectory:
        return simulate(plant, e, HOLD, y0, horizon, substeps=2, action=a,
                        stop_below=stop_below)

    eps, runs, crit = _sweep("optimizer", eps_grid, run, progress, rtol, tol)
    progress("optimizer: exact CBF-QP")
    base = simulate(plant, 0.0, HOLD, y0, horizon, substeps=2, action=a)
    consts = optimizer_constants(pi_des)
    eps_bar, nu = eps_bar_from_constants(consts)
    return SweepResult(
        name="optimizer", eps=eps, runs=runs, baseline=base, critical=crit, eps_bar=eps_bar,
        constants=consts, V0=float(runs[0].V[0]) if runs else float(base.V[0]),
        params=dict(gamma=plant.params.gamma, eta=plant.params.eta, rho=plant.params.rho,
                    pi_des=pi_des, x0=x0, z0=[pi_des, 0.0], horizon=horizon, dt=0.01, nu=nu,
                    constants_exact=True,
                    certificate_note="the projected primal-dual boundary layer is not uniformly "
                    "exponentially stable on C (h'(x) = 0 at x = 5 decouples lambda), so b3 <= 0 "
                    "and Theorem 1 gives no eps_bar"),
        constraint_names=plant.constraint_names, tol=tol)


def optimizer_constants(pi_des: float = -3.0, n_grid: int = 4001) -> TheoremConstants:
    """Theorem 1's constants for the plant on a grid of :math:`C = \\{h \\ge 0\\}`.

    ``b3`` is the worst case over the active-mode boundary-layer Jacobians
    :math:`[[-2, h'(x)], [-h'(x), 0]]` on :math:`C`.
    """
    plant = PlantOptimizerSystem()
    xs = np.linspace(plant.params.x_lo, plant.params.x_hi, n_grid)
    xs = xs[[plant.barrier([x])[0] >= 0.0 for x in xs]]
    hps = [plant.barrier([x])[1][0] for x in xs]
    jacs = [plant.boundary_layer_jacobian(hp) for hp in hps[:: max(1, len(hps) // 400)]]
    jacs.append(plant.boundary_layer_jacobian(0.0))  # h' vanishes inside C (x = 5)
    bounds = quadratic_bounds(plant.lyapunov_P, jacs)
    a = np.array([pi_des])
    return estimate_constants(plant, lambda x: a, xs[:, None], plant.params.gamma,
                              plant.params.eta, bounds=bounds, exact=True)


# ---------------------------------------------------------------------------------------------
# The 2-D toy
# ---------------------------------------------------------------------------------------------

TOY_EPS = (0.01, 0.1, 0.3, 0.6, 1.0, 3.0)
TOY_STARTS = ((0.5, 2.3625), (-0.8, -1.8025))


def toy_feedback(alpha: float = 1.0, eta: float = 0.1, k: float = 2.0):
    """The toy's closed loop: :math:`\\pi_{des} = k\\sin x` through the CBF-QP (reduced model)."""
    return filter_feedback(ToySystem(), "qp", alpha=alpha, eta=eta, nominal=sine_nominal,
                           nominal_params=(k,))


def toy_experiment(eps_grid: Iterable[float] = TOY_EPS,
                   starts: Iterable[tuple[float, float]] = TOY_STARTS, horizon: float = 20.0,
                   rtol: float = 1e-3, tol: float = 1e-6, bisect_max: float = 10.0,
                   progress: Progress = _noop) -> list[SweepResult]:
    """The toy from both starts; one :class:`SweepResult` per start.

    Where no grid ``eps`` violates, the bisection bracket is extended by doubling up to
    ``bisect_max``.
    """
    toy = ToySystem()
    fb = toy_feedback()
    consts = toy_constants()
    eps_bar, nu = eps_bar_from_constants(consts)
    results = []
    for i, (x0, z0) in enumerate(starts):
        y0 = np.array([x0, z0])

        def run(e: float, stop_below: float | None, y0: np.ndarray = y0) -> Trajectory:
            return simulate(toy, e, fb, y0, horizon, substeps=2, rtol=RTOL, atol=ATOL,
                            stop_below=stop_below)

        grid = [float(e) for e in eps_grid]
        eps, runs, crit = _sweep(f"toy/start{i}", grid, run, progress, rtol, tol)
        if crit.value is None:  # extend upwards by doubling
            e = grid[-1]
            while e < bisect_max and crit.value is None:
                e *= 2.0
                r = run(e, -tol)
                if not r.safe(tol):
                    def violates(v: float, run: Run = run) -> bool:
                        return not run(v, -tol).safe(tol)
                    crit = critical_eps(violates, [e / 2.0, e], [False, True], rtol=rtol)
        base = simulate(toy, 0.0, fb, y0, horizon, substeps=2, rtol=RTOL, atol=ATOL)
        results.append(SweepResult(
            name=f"toy/start{i}", eps=eps, runs=runs, baseline=base, critical=crit,
            eps_bar=eps_bar, constants=consts, V0=float(runs[0].V[0]),
            params=dict(start=[x0, z0], beta=toy.params.beta, alpha=1.0, eta=0.1, k=2.0,
                        horizon=horizon, dt=0.01, nu=nu, constants_exact=True),
            constraint_names=toy.constraint_names, tol=tol))
    return results


def toy_constants(n_grid: int = 20001) -> TheoremConstants:
    """Theorem 1's constants for the toy, exact to a grid of :math:`C = [-\\beta, \\beta]`."""
    toy = ToySystem()
    beta = toy.params.beta
    xs = np.linspace(-beta, beta, n_grid)[:, None]
    # pi(x) = CBF-QP of 2 sin x: the closed loop's own compiled kernel (toy_feedback)
    return estimate_constants(toy, toy_feedback(alpha=1.0, eta=0.1, k=2.0), xs, 1.0, 0.1,
                              bounds=boundary_layer_bounds(toy), exact=True)
