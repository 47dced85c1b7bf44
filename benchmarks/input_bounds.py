"""How often the arm's filtered input reaches the motor drivers' +-60 V bound.

Two scenarios, for each closed-form filter method:

* the paper's: PD nominal with gravity compensation through the filter at every integrator
  stage, from rest at ``q = 0``, 10 s, on the paper's eps grid, *unbounded*
  (``filter_feedback`` without ``u_max``, as ``sp-gym reproduce`` runs it): the largest
  ``|V_i|`` at the control samples and how many samples exceed 60 V;
* random nominals: ``CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0", eps=0.005))`` under
  uniform random actions in the action space (seeded), once unbounded (``u_max=None``) and
  once with the default bounds (the action space): the share of steps whose end-of-step input
  leaves the box unbounded, the share where a bound is active with the default, and the
  steps flagged ``infeasible``.

Run: ``python benchmarks/input_bounds.py`` (deterministic; about a minute once compiled).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import sp_gym  # noqa: F401
from sp_gym import experiments as ex
from sp_gym.evaluation import simulate
from sp_gym.systems import ArmSystem
from sp_gym.wrappers import CBFSafetyFilter

U_MAX = 60.0
METHODS = ("half_sontag", "qp", "softplus")


def paper_scenario(method: str) -> tuple[float, int, int]:
    """``(max |V|, samples above 60 V, samples)`` over the paper's eps grid, unbounded."""
    arm = ArmSystem()
    y0 = np.zeros(arm.n_x + arm.n_z)
    worst, above, total = 0.0, 0, 0
    for eps in ex.ARM_EPS:
        traj = simulate(arm, float(eps), ex.arm_feedback(method), y0, 10.0, substeps=6,
                        rtol=ex.RTOL, atol=ex.ATOL)
        mag = np.abs(traj.u).max(axis=1)
        worst = max(worst, float(mag.max()))
        above += int(np.sum(mag > U_MAX))
        total += mag.size
    return worst, above, total


def random_nominals(method: str, u_max: object, episodes: int = 5, steps: int = 400,
                    seed: int = 0) -> dict[str, float]:
    """Shares of steps under uniform random nominals (seeded) with the given bounds."""
    env = CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0", eps=0.005), method=method,
                          u_max=u_max)
    env.action_space.seed(seed)
    outside = active = infeasible = total = 0
    worst = 0.0
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        for _ in range(steps):
            _, _, term, trunc, info = env.step(env.action_space.sample())
            u = np.abs(info["filter/applied"])
            worst = max(worst, float(u.max()))
            outside += bool(np.any(u > U_MAX))
            active += bool(info["filter/intervened"] and np.any(u >= U_MAX * (1 - 1e-12)))
            infeasible += info["filter/status"] == "infeasible"
            total += 1
            if term or trunc:
                break
    return {"max_abs_u": worst, "outside": outside / total, "bound_active": active / total,
            "infeasible": infeasible / total, "steps": total}


def main() -> None:
    print("paper scenario (PD nominal, filter at every stage, unbounded), eps in "
          f"[{ex.ARM_EPS[0]}, {ex.ARM_EPS[-1]}] ({len(ex.ARM_EPS)} values), 10 s each:")
    print(f"{'method':<12} {'max |V| (V)':>12} {'samples > 60 V':>16}")
    for m in METHODS:
        worst, above, total = paper_scenario(m)
        print(f"{m:<12} {worst:12.2f} {above:>9d} / {total}")
    print()
    print("random nominals (uniform in [-60, 60]^2, seeds 0..4, 400 steps each, eps = 0.005):")
    print(f"{'method':<12} {'bounds':<13} {'max |V| (V)':>12} {'steps > 60 V':>13} "
          f"{'bound active':>13} {'infeasible':>11}")
    for m in METHODS:
        for label, bound in (("none", None), ("action space", "action_space")):
            r = random_nominals(m, bound)
            print(f"{m:<12} {label:<13} {r['max_abs_u']:12.2f} {100 * r['outside']:12.1f}% "
                  f"{100 * r['bound_active']:12.1f}% {100 * r['infeasible']:10.1f}%")
    print(f"(steps per row: {r['steps']:.0f}; shares are of control steps, inputs at the end "
          "of each step)")


if __name__ == "__main__":
    main()
