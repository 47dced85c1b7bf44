"""SB3 callbacks that log sp_gym's safety statistics."""

from __future__ import annotations

import os
import tempfile
import warnings
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sp_gym.training.common import write_json


class SafetyStatsCallback(BaseCallback):
    """Log episode violation rate, intervention rate and minimum margin (TensorBoard + stdout).

    Reads the ``safety/*`` keys that :class:`sp_gym.wrappers.SafetyMonitor` writes at episode end
    and the per-step ``filter/intervened`` flag, over a window of the last ``window`` episodes;
    records them to the logger at the end of each rollout (SB3 dumps its logger after one) and
    prints them every ``print_freq`` calls.
    """

    def __init__(self, window: int = 100, print_freq: int = 5000, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.window = window
        self.print_freq = print_freq
        self._violations: deque[float] = deque(maxlen=window)
        self._margins: deque[float] = deque(maxlen=window)
        self._interventions: deque[float] = deque(maxlen=window)
        self._steps = np.zeros(0)  # per env, sized at the start of training
        self._intervened = np.zeros(0)

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._steps = np.zeros(n)
        self._intervened = np.zeros(n)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        self._steps += 1
        self._intervened += [bool(info.get("filter/intervened", False)) for info in infos]
        if dones.any():
            for i in np.flatnonzero(dones):
                info = infos[i]
                if "safety/violation" in info:
                    self._violations.append(float(info["safety/violation"]))
                    self._margins.append(float(info["safety/min_margin"]))
                    self._interventions.append(self._intervened[i] / max(self._steps[i], 1))
                    self._steps[i] = 0
                    self._intervened[i] = 0
        if self.print_freq and self.n_calls % self.print_freq == 0 and self._violations:
            print(f"[{self.num_timesteps} steps] episodes={len(self._violations)} "
                  f"violation_rate={np.mean(self._violations):.3f} "
                  f"intervention_rate={np.mean(self._interventions):.3f} "
                  f"min_margin={np.min(self._margins):.4f}", flush=True)
        return True

    def _on_rollout_end(self) -> None:
        # Recorded once per rollout, not per step: SB3's logger keeps only the last value of a
        # key until it dumps, which it does after a rollout, so per-step records (three
        # reductions over the window each, 110-160 us of a 4-env PPO step of ~3.7 ms) were
        # all but the last overwritten unseen.
        if self._violations:
            self.logger.record("safety/violation_rate", float(np.mean(self._violations)))
            self.logger.record("safety/min_margin", float(np.min(self._margins)))
            self.logger.record("safety/intervention_rate", float(np.mean(self._interventions)))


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
        assert isinstance(parent, EvalCallback), (
            "SaveBestStats must be EvalCallback's callback_on_new_best")
        if isinstance(parent.eval_env, VecNormalize):
            fd, tmp = tempfile.mkstemp(dir=self.out, suffix=".tmp")
            os.close(fd)
            parent.eval_env.save(tmp)
            os.replace(tmp, self.out / "best_vecnormalize.pkl")
        write_json(self.out / "best.json", {"timesteps": int(self.num_timesteps),
                                            "mean_reward": float(parent.best_mean_reward)})
        return True


class DeterministicPredictor:
    """``model.predict(obs, deterministic=True)``, the same actions bit for bit, with less torch
    per call: for evaluation loops that call it once per step (SB3's ``evaluate_policy``).

    SB3's ``predict`` switches the policy to eval mode on every call (a walk over its modules),
    checks the observation's shape and builds the action distribution only to take its mean.
    For an ``ActorCriticPolicy`` with a diagonal Gaussian (PPO, A2C; Box observations and
    actions, no squashing) this computes ``action_net(mlp_extractor.forward_actor(features))``
    and clips it to the action space, which is what ``predict`` returns
    (``benchmarks/eval_speed.py``: 260-360 against 770-860 us a call on one observation here).
    Everything else, and stochastic actions, goes to the model's own ``predict``.
    Attributes other than ``predict`` are the model's, so the object stands in for the model
    (``EvalCallback`` also saves it and reads its normalisation env through it).

    Call :meth:`eval_mode` before a loop (the model's training switches the mode back).
    """

    def __init__(self, model: Any) -> None:
        from gymnasium import spaces
        from stable_baselines3.common.distributions import DiagGaussianDistribution
        from stable_baselines3.common.policies import ActorCriticPolicy

        self.model = model
        policy = model.policy
        self._lean = (isinstance(policy, ActorCriticPolicy)
                      and type(policy.action_dist) is DiagGaussianDistribution
                      and not policy.squash_output
                      and isinstance(policy.observation_space, spaces.Box)
                      and isinstance(policy.action_space, spaces.Box))
        self._obs_shape = tuple(policy.observation_space.shape)

    def __getattr__(self, name: str) -> Any:
        if name == "model":  # not set yet (e.g. in copy.copy): no recursion through self.model
            raise AttributeError(name)
        return getattr(self.model, name)

    def eval_mode(self) -> None:
        """The policy's eval mode (batch norm, dropout), once, as ``predict`` sets it."""
        self.model.policy.set_training_mode(False)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        if not (deterministic and self._lean and isinstance(observation, np.ndarray)
                and observation.shape[1:] == self._obs_shape):
            return self.model.predict(observation, state=state, episode_start=episode_start,
                                      deterministic=deterministic)
        import torch as th

        policy = self.model.policy
        with th.no_grad():
            obs = th.as_tensor(observation, device=policy.device)
            features = policy.extract_features(obs, policy.pi_features_extractor)
            mean = policy.action_net(policy.mlp_extractor.forward_actor(features))
        actions = mean.cpu().numpy().reshape((-1, *policy.action_space.shape))
        return np.clip(actions, policy.action_space.low, policy.action_space.high), state


class ResumableEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` whose ``evaluations.npz`` survives ``--resume`` and crashes, and
    whose deterministic evaluation predicts through :class:`DeterministicPredictor` (the same
    actions as ``model.predict``, bit for bit, at less than half its cost per step).

    With ``resume=True`` the evaluations already in ``log_path/evaluations.npz`` are loaded and
    the new ones appended (SB3's own callback starts an empty history and overwrites the file),
    and every write goes to a temporary file first, replaced atomically (a crash never leaves
    a half-written file).
    """

    def __init__(self, *args, resume: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._final_npz = None
        if self.log_path is not None:
            self._final_npz = Path(self.log_path + ".npz")
            if resume and self._final_npz.exists():
                with np.load(self._final_npz) as old:
                    self.evaluations_timesteps = [int(t) for t in old["timesteps"]]
                    self.evaluations_results = [list(r) for r in old["results"]]
                    self.evaluations_length = [list(n) for n in old["ep_lengths"]]
                    if "successes" in old:
                        self.evaluations_successes = [list(x) for x in old["successes"]]
            self.log_path = str(self._final_npz.with_name("evaluations.partial"))

    def _init_callback(self) -> None:
        # train.py evaluates on a DummyVecEnv of one env whatever the training env (the same
        # transitions, faster for one env): SB3's warning that the types differ is expected
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Training and eval env are not of the "
                                    "same type", category=UserWarning)
            super()._init_callback()

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            model = self.model
            predictor = DeterministicPredictor(model)
            predictor.eval_mode()
            # the predictor stands in for the model during SB3's evaluation (evaluate_policy,
            # model.save, get_vec_normalize_env, the logger), then the model is put back
            self.model = predictor  # type: ignore[assignment]
            try:
                result = super()._on_step()
            finally:
                self.model = model
        else:
            result = super()._on_step()
        if self._final_npz is not None and self.log_path is not None:
            partial = Path(self.log_path + ".npz")
            if partial.exists():
                os.replace(partial, self._final_npz)
        return result
