"""Per-step Python cost of the training stack's SB3-side pieces, old against new, in one run.

    python benchmarks/vec_normalize.py

Prints microseconds per step (best of 5 repeats of 5000 steps) and the ratio for:

1. SB3's ``VecNormalize`` against :class:`sp_gym.sb3.LeanVecNormalize` (the same numbers bit
   for bit, ``tests/test_sb3.py``; a training step is one compiled call) over a stub ``VecEnv``
   of 4 and 16 envs that returns fixed arrays (so only the normaliser is timed);
2. ``SafetyStatsCallback.on_step`` as it was (three logger records over the 100-episode window
   every step, ``sp_gym/training/callbacks.py`` before 2026-12-18) against the current one
   (records once per rollout), on 4 envs with no episode ending.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sp_gym.sb3 import lean_vec_normalize
from sp_gym.training.callbacks import SafetyStatsCallback


class Stub(VecEnv):
    """Fixed observations (dim 6, as the arm's), rewards and no episode end."""

    def __init__(self, n: int) -> None:
        super().__init__(n, gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
                         gym.spaces.Box(-1, 1, (2,), np.float32))
        self.obs = np.random.default_rng(0).normal(size=(n, 6)).astype(np.float32)
        self.rew = np.ones(n, np.float32)
        self.dones = np.zeros(n, bool)
        self.infos: list[dict[str, Any]] = [{} for _ in range(n)]

    def reset(self) -> np.ndarray:
        return self.obs

    def step_async(self, actions: np.ndarray) -> None:
        pass

    def step_wait(self) -> Any:
        return self.obs, self.rew, self.dones, self.infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [None] * self.num_envs

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        pass

    def env_method(self, *args: Any, **kwargs: Any) -> list[Any]:
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * self.num_envs


class PerStepRecords(SafetyStatsCallback):
    """The callback as it was: the window's statistics recorded on every step."""

    def _on_step(self) -> bool:
        super()._on_step()
        self._on_rollout_end()
        return True


def best_us(fn: Callable[[], Any], steps: int = 5000, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(steps):
            fn()
        best = min(best, (time.perf_counter() - t) / steps)
    return best * 1e6


def callback(cls: type) -> Callable[[], Any]:
    model = SimpleNamespace(get_env=lambda: SimpleNamespace(num_envs=4),
                            logger=Logger(folder=None, output_formats=[]), num_timesteps=0)
    cb = cls(print_freq=0)
    cb.init_callback(model)
    cb.on_training_start({}, {})
    cb._violations = deque([0.0] * 100, maxlen=100)  # a full window, as in training
    cb._margins = deque([0.1] * 100, maxlen=100)
    cb._interventions = deque([0.2] * 100, maxlen=100)
    infos = [{"filter/intervened": True} for _ in range(4)]
    cb.update_locals({"infos": infos, "dones": np.zeros(4, bool)})
    return cb.on_step


def main() -> None:
    print(f"{'piece':44s} {'old us':>8s} {'new us':>8s} {'new/old':>8s}")
    for n in (4, 16):
        old, new = VecNormalize(Stub(n), gamma=0.99), lean_vec_normalize(
            VecNormalize(Stub(n), gamma=0.99))
        old.reset()
        new.reset()
        a = np.zeros((n, 2), np.float32)
        t_old, t_new = best_us(lambda v=old: v.step(a)), best_us(lambda v=new: v.step(a))
        print(f"{f'VecNormalize.step, {n} envs':44s} {t_old:8.1f} {t_new:8.1f} "
              f"{t_new / t_old:8.2f}")
    t_old, t_new = best_us(callback(PerStepRecords)), best_us(callback(SafetyStatsCallback))
    print(f"{'SafetyStatsCallback.on_step, 4 envs':44s} {t_old:8.1f} {t_new:8.1f} "
          f"{t_new / t_old:8.2f}")


if __name__ == "__main__":
    main()
