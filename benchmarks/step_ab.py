"""Best-of-repeats single-env step and integrator step of Toy-v0 and ArmMotor-v0, for comparing
two source trees in alternating fresh processes (these machines are noisy; alternate and repeat):

    for i in 1 2 3; do
        PYTHONPATH=/path/new python benchmarks/step_ab.py new
        PYTHONPATH=/path/old python benchmarks/step_ab.py old
    done

Prints ``LABEL {env id: (env step us, integrator step us)}``, each the best of 7 repeats.
"""

import sys
import time

import gymnasium as gym
import numpy as np

import sp_gym  # noqa: F401  (registers the envs)


def main() -> None:
    label = sys.argv[1] if len(sys.argv) > 1 else "tree"
    res = {}
    for env_id, eps in (("sp_gym/Toy-v0", 0.1), ("sp_gym/ArmMotor-v0", 1e-3)):
        env = gym.make(env_id, eps=eps).unwrapped
        a = np.zeros(env.action_space.shape)
        # the integrator: public since the seams refactor, private before
        it = env.integrator if hasattr(env, "integrator") else env._integrator
        best_env = best_it = float("inf")
        for _ in range(7):
            env.reset(seed=0)
            t = time.perf_counter()
            for _ in range(300):
                env.step(a)
            best_env = min(best_env, (time.perf_counter() - t) / 300)
            env.reset(seed=0)
            t = time.perf_counter()
            for _ in range(2000):
                it.step(a)
            best_it = min(best_it, (time.perf_counter() - t) / 2000)
        res[env_id] = (round(best_env * 1e6, 2), round(best_it * 1e6, 2))
    print(label, res)


if __name__ == "__main__":
    main()
