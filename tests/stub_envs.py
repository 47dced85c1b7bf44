"""Stub slow-fast envs for the wrapper tests: they record what reaches them.

* :class:`RecordingToyEnv` -- the toy env recording every action passed to ``step``;
* :class:`RecordingSystemEnv` -- a toy whose dynamics kernels are plain Python functions that
  record every ``(x, u)`` the integrator evaluates them at (the stepper then runs uncompiled);
* :class:`KeyClashToyEnv` -- the toy env whose ``info`` already holds a wrapper's key;
* :class:`ScriptedCostEnv` -- a plain gymnasium env replaying scripted rewards and costs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sp_gym.envs.base import SlowFastEnv
from sp_gym.envs.toy import ToyEnv
from sp_gym.systems.base import SystemKernels
from sp_gym.systems.toy import ToySystem


class RecordingToyEnv(ToyEnv):
    """``sp_gym/Toy-v0`` that records every action reaching its ``step``."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.received: list[np.ndarray] = []

    def step(self, action: Any):
        self.received.append(np.array(action, dtype=np.float64, copy=True).reshape(-1))
        return super().step(action)


class KeyClashToyEnv(ToyEnv):
    """A toy env that (wrongly) reports a key that a wrapper would add."""

    def __init__(self, key: str, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.key = key

    def step(self, action: Any):
        obs, r, term, trunc, info = super().step(action)
        info[self.key] = "set by the env"
        return obs, r, term, trunc, info


#: ``(kernel name, x, u)`` of every call of the recording kernels (cleared by the tests).
CALLS: list[tuple[str, np.ndarray, np.ndarray]] = []


def _rec_slow(x, z, u, p, out):
    CALLS.append(("slow", x.copy(), u.copy()))
    out[0] = z[0] - x[0]


def _rec_fast(z, x, u, p, out):
    CALLS.append(("fast", x.copy(), u.copy()))
    out[0] = u[0] + x[0] - z[0]


def _rec_fast_in_mode(z, x, u, p, z_ref, out):
    # the toy has no modes: the stepper integrates a smooth start with this one
    _rec_fast(z, x, u, p, out)


def _rec_z_eq(x, u, p, out):
    CALLS.append(("z_eq", x.copy(), u.copy()))
    out[0] = u[0] + x[0]


class RecordingToySystem(ToySystem):
    """The toy system with Python dynamics kernels that record their inputs."""

    name: ClassVar[str] = "recording-toy"
    # the toy's kernels with those that see the input replaced (the others stay compiled)
    kernels: ClassVar[SystemKernels] = dataclasses.replace(
        ToySystem.kernels, slow=_rec_slow, fast=_rec_fast, fast_in_mode=_rec_fast_in_mode,
        z_eq=_rec_z_eq)


class RecordingSystemEnv(SlowFastEnv):
    """A minimal :class:`SlowFastEnv` around :class:`RecordingToySystem`."""

    def __init__(self, eps: float = 0.0, dt: float = 0.01, substeps: int = 2) -> None:
        super().__init__(RecordingToySystem(), eps=eps, dt=dt, substeps=substeps,
                         violation_tol=1e-6, render_mode=None)
        self.action_space = spaces.Box(-5.0, 5.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([0.5, 0.5])

    def _reward(self, a: np.ndarray) -> float:
        return 0.0


class ScriptedCostEnv(gym.Env):
    """Replays ``rewards[t]`` and ``info["cost"] = costs[t]`` at step ``t`` of every episode;
    the episode ends after ``len(rewards)`` steps (terminated, or truncated with
    ``truncate=True``). ``with_cost=False`` leaves ``"cost"`` out of ``info``."""

    observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def __init__(self, rewards: list[float], costs: list[float], truncate: bool = False,
                 with_cost: bool = True) -> None:
        assert len(rewards) == len(costs)
        self.rewards, self.costs = list(rewards), list(costs)
        self.truncate, self.with_cost = truncate, with_cost
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action: Any):
        r, c = self.rewards[self.t], self.costs[self.t]
        self.t += 1
        end = self.t == len(self.rewards)
        info = {"cost": c} if self.with_cost else {}
        obs = np.full(1, self.t, dtype=np.float32)
        return obs, r, end and not self.truncate, end and self.truncate, info
