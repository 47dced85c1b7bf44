"""SB3 callbacks that log sp_gym's safety statistics."""

from __future__ import annotations

import json
import os
import tempfile
from collections import deque
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


class SafetyStatsCallback(BaseCallback):
    """Log episode violation rate, intervention rate and minimum margin (TensorBoard + stdout).

    Reads the ``safety/*`` keys that :class:`sp_gym.wrappers.SafetyMonitor` writes at episode end
    and the per-step ``filter/intervened`` flag, over a window of the last ``window`` episodes.
    """

    def __init__(self, window: int = 100, print_freq: int = 5000, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.window = window
        self.print_freq = print_freq
        self._violations: deque[float] = deque(maxlen=window)
        self._margins: deque[float] = deque(maxlen=window)
        self._interventions: deque[float] = deque(maxlen=window)
        self._steps = None
        self._intervened = None

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._steps = np.zeros(n)
        self._intervened = np.zeros(n)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        for i, info in enumerate(infos):
            self._steps[i] += 1
            self._intervened[i] += float(info.get("filter/intervened", False))
            if dones[i] and "safety/violation" in info:
                self._violations.append(float(info["safety/violation"]))
                self._margins.append(float(info["safety/min_margin"]))
                self._interventions.append(self._intervened[i] / max(self._steps[i], 1))
                self._steps[i] = 0
                self._intervened[i] = 0
        if self._violations:
            self.logger.record("safety/violation_rate", float(np.mean(self._violations)))
            self.logger.record("safety/min_margin", float(np.min(self._margins)))
            self.logger.record("safety/intervention_rate", float(np.mean(self._interventions)))
        if self.print_freq and self.n_calls % self.print_freq == 0 and self._violations:
            print(f"[{self.num_timesteps} steps] episodes={len(self._violations)} "
                  f"violation_rate={np.mean(self._violations):.3f} "
                  f"intervention_rate={np.mean(self._interventions):.3f} "
                  f"min_margin={np.min(self._margins):.4f}", flush=True)
        return True


class SaveBestStats(BaseCallback):
    """``callback_on_new_best`` of SB3's ``EvalCallback``: beside the ``best_model.zip`` it
    writes, save the evaluation env's observation normalisation (``best_vecnormalize.pkl``, the
    statistics that best model was evaluated with) and ``best.json`` (steps, mean reward).
    Both are written atomically (a crash never leaves a half-written file)."""

    def __init__(self, out: str | Path, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.out = Path(out)

    def _on_step(self) -> bool:
        from stable_baselines3.common.vec_env import VecNormalize

        parent = self.parent  # the EvalCallback
        assert parent is not None, "SaveBestStats must be EvalCallback's callback_on_new_best"
        if isinstance(parent.eval_env, VecNormalize):
            fd, tmp = tempfile.mkstemp(dir=self.out, suffix=".tmp")
            os.close(fd)
            parent.eval_env.save(tmp)
            os.replace(tmp, self.out / "best_vecnormalize.pkl")
        record = {"timesteps": int(self.num_timesteps), "mean_reward": float(parent.best_mean_reward)}
        fd, tmp = tempfile.mkstemp(dir=self.out, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(record, fh)
        os.replace(tmp, self.out / "best.json")
        return True
