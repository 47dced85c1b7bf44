"""SB3's PPO against :class:`sp_gym.training.lean_ppo.LeanPPO`, the same training in one process.

    PYTHONPATH=. python benchmarks/lean_ppo.py [--timesteps 16384] [--rounds 3]

Per round, alternating, ``model.learn`` steps/s (torch on 1 thread; batch 256, 10 epochs,
``[64, 64]``) of both classes on: the arm's native training stack (``make_sb3_vec_env``, ``qp``
at eps 0.005, the yaml's penalties, ``VecNormalize``) with 4 envs x 256 steps and with 16 x 128,
and SB3's ``Pendulum-v1`` with 4 envs x 256 steps. Prints each run, the per-round ratio
LeanPPO / PPO, and whether the two trained policies are the same bits (they must be).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch

ARM = "sp_gym/ArmMotor-v0"


def make_env(case: str) -> Any:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.sb3 import lean_vec_normalize, make_sb3_vec_env

    if case == "pendulum_4":
        return make_vec_env("Pendulum-v1", n_envs=4, seed=0)
    n = int(case.split("_")[1])
    venv = make_sb3_vec_env(ARM, n_envs=n, eps=0.005, filter="qp", intervention_penalty=1.0,
                            violation_penalty=100.0, seed=0)
    return lean_vec_normalize(VecNormalize(venv, gamma=0.99))


def learn(cls: type, case: str, timesteps: int) -> tuple[float, Any]:
    n_steps = 128 if case == "arm_16" else 256
    model = cls("MlpPolicy", make_env(case), seed=0, verbose=0, n_steps=n_steps, batch_size=256,
                n_epochs=10, policy_kwargs={"net_arch": [64, 64]}, device="cpu")
    t0 = time.perf_counter()
    model.learn(timesteps)
    sps = timesteps / (time.perf_counter() - t0)
    model.get_env().close()
    return sps, model


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timesteps", type=int, default=16_384)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    import stable_baselines3 as sb3

    from sp_gym.training.lean_ppo import LeanPPO

    learn(LeanPPO, "arm_4", 1024)  # warm-up: imports and the compiled kernels
    print("case        round   PPO steps/s  LeanPPO steps/s  ratio  same policy")
    ratios: dict[str, list[float]] = {}
    for r in range(1, args.rounds + 1):
        for case in ("arm_4", "arm_16", "pendulum_4"):
            order = (sb3.PPO, LeanPPO) if r % 2 else (LeanPPO, sb3.PPO)
            res = {cls: learn(cls, case, args.timesteps) for cls in order}
            (a, ma), (b, mb) = res[sb3.PPO], res[LeanPPO]
            same = all(torch.equal(x, y) for x, y in zip(ma.policy.state_dict().values(),
                                                         mb.policy.state_dict().values()))
            ratios.setdefault(case, []).append(b / a)
            print(f"{case:11s} {r:5d} {a:13.0f} {b:16.0f} {b / a:6.2f}x  {same}")
    for case, rs in ratios.items():
        print(f"{case}: LeanPPO / PPO median {np.median(rs):.2f}x (range {min(rs):.2f}-"
              f"{max(rs):.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
