"""Accuracy of the filtered arm at the env's adaptive tolerances, against a converged solution.

Run from a checkout: ``python benchmarks/filtered_accuracy.py`` (about 5 s with a warm kernel
cache; deterministic).

``ArmMotor-v0`` under ``CBFSafetyFilter(method, rate="stage")`` for 3 s (300 steps) from the
paper's start (``y = 0``, on ``q1 = q1_min``), with two nominals held over each step: the paper's
PD (``Kp = 10``, ``Kd = 4``, computed from the state at the start of each step) and seeded random
voltages ``U[-60, 60]``. Each run at the env's default adaptive tolerance (``rtol = 1e-6``) and at
``rtol = 1e-8`` is compared with the same run at ``rtol = 1e-11, atol = 1e-13`` (which agrees with
a run started 1e-9 away to about 6e-6 at worst here, so the closed loop amplifies perturbations
only mildly, and with fixed 2000 sub-steps per step to 2e-5 in the state and 3e-6 in the
margins at eps = 1e-2 and 1e-3: it is the converged limit to that level).

Printed per run: stage evaluations per step, the largest error of the slow state relative to
``1 + |x|`` over the run, the largest error of the per-step minimum margin, and the run's
minimum margin (violation depth) against the reference's. The experiments of ``sp-gym
reproduce`` integrate at ``rtol = 1e-10`` (``sp_gym.experiments.RTOL``) and are not affected.
"""

from __future__ import annotations

import argparse
import math

import gymnasium as gym
import numpy as np

import sp_gym  # noqa: F401
from sp_gym.systems.arm import pd_voltage
from sp_gym.wrappers import CBFSafetyFilter

REFERENCE_RTOL, REFERENCE_ATOL = 1e-11, 1e-13
STEPS = 300
TARGET = np.array([math.pi, 0.0])


def rollout(eps: float, method: str, nominal: str, rtol: float | None,
            atol: float | None = None) -> dict[str, np.ndarray]:
    """One filtered run; ``rtol=None`` keeps the env's default tolerances."""
    env = CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0", eps=eps, max_episode_steps=10 * STEPS),
                          method=method)
    base = env.unwrapped
    if rtol is not None:
        base.set_tolerances(rtol, atol)
    env.reset(seed=0, options={"state": np.zeros(6)})
    it, p = base.integrator, base.system.p
    rng = np.random.default_rng(1)
    u = np.empty(2)
    xs, margins, evals = [], [], []
    for _ in range(STEPS):
        if nominal == "pd":
            pd_voltage(it.x, TARGET, 10.0, 4.0, p, u)
        else:
            u = rng.uniform(-60.0, 60.0, 2)
        _, _, _, _, info = env.step(u)
        xs.append(it.x.copy())
        margins.append(info["min_margin"])
        evals.append(info["filter/evals"])
    env.close()
    return {"x": np.array(xs), "margin": np.array(margins), "evals": np.array(evals)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--eps", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4])
    parser.add_argument("--methods", nargs="+", default=["qp", "half_sontag"])
    args = parser.parse_args()
    print(f"{'eps':>7} {'method':<12} {'nominal':<7} {'rtol':>6} {'evals/step':>10} "
          f"{'x error':>9} {'margin err':>10} {'min margin':>10} {'(ref)':>8}")
    for eps in args.eps:
        for method in args.methods:
            for nominal in ("pd", "random"):
                ref = rollout(eps, method, nominal, REFERENCE_RTOL, REFERENCE_ATOL)
                for label, rtol in (("1e-6", None), ("1e-8", 1e-8)):
                    run = rollout(eps, method, nominal, rtol)
                    x_err = np.max(np.abs(run["x"] - ref["x"]) / (1.0 + np.abs(ref["x"])))
                    m_err = np.max(np.abs(run["margin"] - ref["margin"]))
                    print(f"{eps:>7g} {method:<12} {nominal:<7} {label:>6} "
                          f"{run['evals'].mean():>10.1f} {x_err:>9.1e} {m_err:>10.1e} "
                          f"{run['margin'].min():>10.4f} {ref['margin'].min():>8.4f}")


if __name__ == "__main__":
    main()
