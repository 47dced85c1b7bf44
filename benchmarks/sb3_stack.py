"""Per-step cost of ``sp-gym train``'s native training stack, for comparing two source trees.

    for i in 1 2 3; do
        PYTHONPATH=/path/new python benchmarks/sb3_stack.py new
        PYTHONPATH=/path/old python benchmarks/sb3_stack.py old
    done

Steps :func:`sp_gym.sb3.make_sb3_vec_env` (``ArmMotor-v0``, 4 envs, eps 0.005, the ``qp`` filter,
the yaml's safety penalties; SB3's ``VecEnv.step``, ``infos`` split per env) with fixed
pseudo-random actions in ``[-0.3, 0.3]`` (rescaled units), and, in the same process, the
compiled stepper alone on the same batch, so that the Python overhead of the stack is the
difference. Prints ``LABEL stack_us stepper_us overhead_us``, each the best of 5 repeats of
2000 steps (these machines are noisy: alternate trees in fresh processes and repeat).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from sp_gym.sb3 import make_sb3_vec_env


def main() -> None:
    label = sys.argv[1] if len(sys.argv) > 1 else "tree"
    venv = make_sb3_vec_env("sp_gym/ArmMotor-v0", n_envs=4, eps=0.005, filter="qp",
                            intervention_penalty=1.0, violation_penalty=100.0, seed=0)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (2000, 4, 2)).astype(np.float32)
    best = float("inf")
    for _ in range(5):
        venv.reset()
        t = time.perf_counter()
        for a in actions:
            venv.step(a)
        best = min(best, (time.perf_counter() - t) / len(actions))
    base = venv.unwrapped_vector_env
    high = base.single_action_space.high
    volts = actions.astype(np.float64) * high  # what the rescaling hands the filter
    active = np.ones(base.num_envs, dtype=bool)
    # (public since the seams refactor; the private names let the script time older trees)
    step_batch = base.stepper if hasattr(base, "stepper") else base._step_batch
    out = np.zeros((base.output if hasattr(base, "output") else base._out).shape)
    stepper = best_stepper = float("inf")
    for _ in range(5):
        base.reset(seed=0)
        t = time.perf_counter()
        for a in volts:
            step_batch(base.Y, a, base.CTX, active, out)
        stepper = (time.perf_counter() - t) / len(volts)
        best_stepper = min(best_stepper, stepper)
    venv.close()
    print(f"{label} stack_us {best * 1e6:.1f} stepper_us {best_stepper * 1e6:.1f} "
          f"overhead_us {(best - best_stepper) * 1e6:.1f}")


if __name__ == "__main__":
    main()
