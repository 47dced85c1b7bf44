"""The vector-env throughput target alone: ArmMotor-v0 at eps = 1e-3, N = 4096, ``workers=2``.

    python benchmarks/vector_target.py [--repeats 7] [--num-envs 4096]

Interleaves (round robin, medians) three loops: gymnasium's ``SyncVectorEnv`` of 16 arm envs
(the baseline), the native vector env with two processes, and the same with the lane-parallel
stepper switched off (``SlowFastVectorEnv.use_lanes = False``). Unlike ``benchmarks/run.py``,
which keeps every configuration alive at once, only these two two-process vector envs exist, so
their worker processes' polling between steps (``SP_GYM_WORKER_SPIN``) does not take the second
core from the other configurations' steps. Random actions over the whole action space, seeded.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import time_interleaved  # noqa: E402

import sp_gym  # noqa: E402,F401
from sp_gym.envs.vector import SlowFastVectorEnv  # noqa: E402

ENV_ID, EPS = "sp_gym/ArmMotor-v0", 1e-3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--num-envs", type=int, default=4096)
    args = ap.parse_args()
    n = args.num_envs
    rng = np.random.default_rng(0)
    sync = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID, eps=EPS) for _ in range(16)])
    sync.reset(seed=0)
    space = sync.single_action_space
    sync_acts = rng.uniform(space.low, space.high, (16, 2)).astype(np.float32)
    venvs = {}
    for lanes in (True, False):
        SlowFastVectorEnv.use_lanes = lanes
        try:
            venvs[lanes] = gym.make_vec(ENV_ID, num_envs=n, workers=2, eps=EPS,
                                        vectorization_mode="vector_entry_point")
        finally:
            SlowFastVectorEnv.use_lanes = True
        venvs[lanes].reset(seed=0)
    acts = rng.uniform(space.low, space.high, (n, 2))
    for v in venvs.values():
        for _ in range(5):
            v.step(acts)
    steps = max(5, 200_000 // n)
    t = time_interleaved({
        "sync": (lambda i: sync.step(sync_acts), 200),
        "lanes": (lambda i: venvs[True].step(acts), steps),
        "generic": (lambda i: venvs[False].step(acts), max(3, steps // 3)),
    }, args.repeats)
    sync_rate, fast, slow = 16 / t["sync"], n / t["lanes"], n / t["generic"]
    print(f"SyncVectorEnv(16 x ArmMotor-v0), eps={EPS:g}: {sync_rate:,.0f} env-steps/s (baseline)")
    print(f"native vector env, N={n}, workers=2: {fast:,.0f} env-steps/s, "
          f"{fast / sync_rate:.1f}x SyncVectorEnv(16)")
    print(f"  the same with use_lanes=False (generic stepper): {slow:,.0f} env-steps/s, "
          f"{slow / sync_rate:.1f}x; lane-parallel stepper {fast / slow:.2f}x faster")
    for v in venvs.values():
        v.close()
    sync.close()


if __name__ == "__main__":
    main()
