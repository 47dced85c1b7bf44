"""Timed eps sweep of the arm on the vector path (issue: 10 eps x 100 episodes of 10 s, filter).

    python benchmarks/sweep.py [--episodes 100] [--filter qp] [--workers 1]

The policy is a smooth clipped PD law in the agent's rescaled action space,
``a = clip(0.3 (q_target - q) - 0.1 w, -1, 1)`` (about ``18 V/rad`` and ``6 V s/rad``), i.e. a
smooth nominal of the kind Theorem 1's continuous feedback assumes. Prints the violation rate,
success rate and intervention rate per eps and the wall time.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from sp_gym.evaluation import violation_rates


class SmoothPD:
    """Batched ``predict`` for ``violation_rates``: the clipped PD law above."""

    target = np.array([math.pi, 0.0])

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        obs = np.atleast_2d(obs)
        return np.clip(0.3 * (self.target - obs[:, :2]) - 0.1 * obs[:, 2:4], -1.0, 1.0), None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--filter", default="qp")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1,
                        help="processes stepping the vector env (identical numbers)")
    args = parser.parse_args()
    grid = [float(e) for e in np.linspace(0.001, 0.035, 10)]
    t = time.perf_counter()
    rows = violation_rates(SmoothPD(), "sp_gym/ArmMotor-v0", grid, args.episodes, args.seed,
                           filter=args.filter, workers=args.workers)
    dt = time.perf_counter() - t
    print("| eps | violation rate [95% CI] | success | interventions |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['eps']:.4g} | {r['violation_rate']:.2f} "
              f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] "
              f"| {r['success_rate']:.2f} | {r['intervention_rate']:.3f} |")
    print(f"{len(grid)} eps x {args.episodes} episodes x 10 s, filter={args.filter}, "
          f"workers={args.workers}: {dt:.1f} s")


if __name__ == "__main__":
    main()
