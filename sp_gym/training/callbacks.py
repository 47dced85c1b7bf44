"""SB3 callbacks that log sp_gym's safety statistics."""

from __future__ import annotations

import io
import os
import pickle
import select
import signal
import sys
import tempfile
import traceback
import warnings
from collections import deque
from copy import deepcopy
from pathlib import Path
from typing import Any, Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sp_gym.training.common import write_json


class SafetyStatsCallback(BaseCallback):
    """Log episode violation rate, intervention rate and minimum margin (TensorBoard + stdout).

    Reads the ``safety/*`` keys that :class:`sp_gym.wrappers.SafetyMonitor` writes at episode end
    (the intervention rate is ``safety/interventions / safety/episode_steps``; an env whose
    episode ends lack those keys has the per-step ``filter/intervened`` flags counted instead),
    over a window of the last ``window`` episodes; records them to the logger at the end of
    each rollout (SB3 dumps its logger after one) and prints them every ``print_freq`` calls.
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
        # whether the episode ends carry the monitor's counts (then nothing is counted per
        # step: reading every env's info on every step cost ~20 us of a 4-env step)
        self._episode_counts = False

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._steps = np.zeros(n)
        self._intervened = np.zeros(n)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        if not self._episode_counts:
            self._steps += 1
            self._intervened += [bool(info.get("filter/intervened", False)) for info in infos]
        if np.count_nonzero(dones):  # (ndarray.any costs 1.2 us a step, this 0.35)
            for i in np.flatnonzero(dones):
                info = infos[i]
                if "safety/violation" in info:
                    self._violations.append(float(info["safety/violation"]))
                    self._margins.append(float(info["safety/min_margin"]))
                    if "safety/interventions" in info and "safety/episode_steps" in info:
                        self._episode_counts = True
                        rate = info["safety/interventions"] / max(info["safety/episode_steps"], 1)
                    else:
                        rate = self._intervened[i] / max(self._steps[i], 1)
                    self._interventions.append(float(rate))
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
        # an evaluation worker's result arrives steps after the evaluation: its step and its
        # evaluation env's statistics come from the callback (ResumableEvalCallback)
        steps = getattr(parent, "last_eval_timesteps", None)
        state = getattr(parent, "last_eval_vecnormalize", None)
        if isinstance(parent.eval_env, VecNormalize):
            fd, tmp = tempfile.mkstemp(dir=self.out, suffix=".tmp")
            os.close(fd)
            if state is not None:
                Path(tmp).write_bytes(state)
            else:
                parent.eval_env.save(tmp)
            os.replace(tmp, self.out / "best_vecnormalize.pkl")
        write_json(self.out / "best.json", {
            "timesteps": int(self.num_timesteps if steps is None else steps),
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
    Attributes other than ``predict`` are the model's, so the object stands in for the model.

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


def _vec_normalizes(env: Any) -> list[Any]:
    """The ``VecNormalize`` layers of a VecEnv stack, from the outermost in."""
    from stable_baselines3.common.vec_env import VecEnvWrapper, VecNormalize

    layers = []
    while isinstance(env, VecEnvWrapper):
        if isinstance(env, VecNormalize):
            layers.append(env)
        env = env.venv
    return layers


def eval_worker_available() -> tuple[bool, str]:
    """Whether ``sp-gym train --eval-worker auto`` evaluates in a worker process, and if not,
    why: the worker is *forked* (it inherits the evaluation env and the model as they are, so
    its evaluations are the in-process ones bit for bit), which needs ``fork``, a second CPU to
    run on, torch on one thread (forking after OpenMP started its threads can hang the child)
    and no Ray in the process (a Ray worker's threads do not survive a fork; a study already
    gives every CPU a trial), on Linux (macOS's system libraries are not fork-safe)."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        return False, "this platform cannot fork"
    if not sys.platform.startswith("linux"):
        # macOS lists fork, but its system libraries are not fork-safe (Python's default
        # there is spawn, which would have to rebuild the env and the model)
        return False, f"fork is not safe on {sys.platform}"
    try:
        n_cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n_cpus = os.cpu_count() or 1
    if n_cpus < 2:
        return False, f"only {n_cpus} CPU available"
    import torch

    if torch.get_num_threads() != 1:
        return False, f"torch uses {torch.get_num_threads()} threads"
    ray = sys.modules.get("ray")
    if ray is not None and getattr(ray, "is_initialized", lambda: False)():
        return False, "running inside Ray"
    if mp.current_process().daemon:
        return False, "a daemonic process (e.g. a multiprocessing pool's) cannot start one"
    return True, "forked evaluation worker"


def _serve_evaluations(cb: ResumableEvalCallback, conn: Any) -> None:
    """The evaluation worker's loop (in the forked child): evaluate each snapshot that arrives
    on ``conn``, in order, on the child's copy of the evaluation env; ``None`` ends it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        seq, params, stats = msg
        try:
            reply = (seq, "ok", cb._evaluate_snapshot(params, stats))
        except BaseException:  # noqa: BLE001 (reported to the parent, which falls back)
            reply = (seq, "error", traceback.format_exc())
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):  # the parent is gone
            return
        if reply[1] != "ok":
            return


class _PolicyModel:
    """A model's stand-in for :class:`DeterministicPredictor` and ``evaluate_policy``: a policy
    and its ``predict`` (which SB3's algorithms' ``predict`` calls)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        return self.policy.predict(observation, state, episode_start, deterministic)


class ResumableEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` whose ``evaluations.npz`` survives ``--resume`` and crashes, whose
    deterministic evaluation predicts through :class:`DeterministicPredictor` (the same actions
    as ``model.predict``, bit for bit, at less than half its cost per step), and which can run
    its evaluations in a worker process while training goes on.

    With ``resume=True`` the evaluations already in ``log_path/evaluations.npz`` are loaded and
    the new ones appended (SB3's own callback starts an empty history and overwrites the file),
    and every write goes to a temporary file first, replaced atomically (a crash never leaves
    a half-written file).

    **Evaluation worker** (``worker=True``). At the start of training the process forks a child
    that holds the evaluation env and a copy of the model. At each evaluation step the parent
    sends it the policy's parameters and the training env's normalisation statistics, keeps the
    model as it is then (``model.save`` into memory: ``best_model.zip`` if that evaluation turns
    out best) and trains on; the child evaluates (the same ``evaluate_policy`` on its copy of the
    evaluation env, which only it steps) and sends the episode returns and lengths back. The
    parent records them when they arrive (polled at every step, one ``poll`` call), under the
    evaluation's own step: ``evaluations.npz``, ``best_model.zip``, ``best_vecnormalize.pkl``,
    ``best.json`` and the ``eval/*`` logger keys are those of the in-process evaluation, bit for
    bit, and the training itself is the same. Evaluations run one after another; with two
    pending the parent waits for them before it sends the next. At the end of training it waits
    for all.

    If the worker fails (an exception, or it dies), a ``RuntimeWarning`` says so and the
    evaluations go on in this process: the pending ones from their kept snapshots, on this
    process's evaluation env, which starts from its first reset (so from the first evaluation
    that ran here on, the episodes are not those of a run without the failure). Nothing is lost.
    """

    #: Evaluations sent to the worker and not yet recorded at which the parent, before it
    #: sends the next, waits for them (so the worker is never more than one behind).
    MAX_PENDING = 2
    #: Seconds the parent waits for a reply it needs before it declares the worker failed.
    WORKER_TIMEOUT = 600.0

    def __init__(self, *args, resume: bool = False, worker: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._final_npz = None
        self.worker = bool(worker)
        #: step and pickled evaluation-env normalisation of the latest recorded evaluation
        #: (read by SaveBestStats; the latter only for an evaluation from the worker)
        self.last_eval_timesteps: int | None = None
        self.last_eval_vecnormalize: bytes | None = None
        self._conn: Any = None
        self._proc: Any = None
        self._poller: Any = None
        self._seq = 0
        # seq -> (timesteps, model zip bytes, policy parameters, normalisation statistics) of
        # an evaluation sent to the worker
        self._pending: dict[int, tuple[int, bytes, dict[str, np.ndarray], list[Any]]] = {}
        self._continue = True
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
        if self.worker and self.eval_freq > 0 and self._conn is None:
            try:
                self._start_worker()
            except Exception as exc:  # noqa: BLE001 (e.g. no fork here): evaluate in process
                warnings.warn(f"sp_gym: could not start the evaluation worker ({exc!r}); "
                              "evaluating in this process", RuntimeWarning, stacklevel=2)
                self._stop_worker(wait=False)

    # -- the worker ----------------------------------------------------------------------------
    def _start_worker(self) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        parent, child = ctx.Pipe()
        sys.stdout.flush()  # else the child flushes a copy of what is buffered at its exit
        sys.stderr.flush()
        proc = ctx.Process(target=_serve_evaluations, args=(self, child), daemon=True,
                           name="sp_gym-eval")
        proc.start()
        child.close()
        self._conn, self._proc = parent, proc
        self._poller = select.poll()
        self._poller.register(parent.fileno(), select.POLLIN)

    def _evaluate_snapshot(self, params: dict[str, np.ndarray], stats: list[Any]) -> Any:
        """(In the worker.) :meth:`_evaluate_params` on the worker's copy of the policy."""
        return self._evaluate_params(self.model.policy, params, stats)

    def _evaluate_params(self, policy: Any, params: dict[str, np.ndarray],
                         stats: list[Any]) -> Any:
        """Load a snapshot's parameters into ``policy`` and its statistics into the evaluation
        env, evaluate; return the episode returns, lengths, successes and the pickled
        evaluation env (``VecNormalize.save``'s bytes) or ``None``."""
        import torch as th

        policy.load_state_dict({k: th.from_numpy(v) for k, v in params.items()})
        for layer, (obs_rms, ret_rms) in zip(_vec_normalizes(self.eval_env), stats):
            layer.obs_rms, layer.ret_rms = obs_rms, ret_rms
        return (*self._run_evaluation(_PolicyModel(policy)), self._eval_env_state())

    def _eval_env_state(self) -> bytes | None:
        """The evaluation env as ``VecNormalize.save`` pickles it (``best_vecnormalize.pkl``),
        or ``None`` without normalisation."""
        from stable_baselines3.common.vec_env import VecNormalize

        return pickle.dumps(self.eval_env) if isinstance(self.eval_env, VecNormalize) else None

    def _run_evaluation(self, model: Any) -> tuple[list[float], list[int], list[bool]]:
        """``EvalCallback``'s ``evaluate_policy`` call, through the lean predictor."""
        from stable_baselines3.common.evaluation import evaluate_policy

        predictor = DeterministicPredictor(model)
        predictor.eval_mode()
        self._is_success_buffer = []
        rewards, lengths = evaluate_policy(
            predictor, self.eval_env, n_eval_episodes=self.n_eval_episodes, render=self.render,
            deterministic=self.deterministic, return_episode_rewards=True, warn=self.warn,
            callback=self._log_success_callback)
        assert isinstance(rewards, list) and isinstance(lengths, list)
        return rewards, lengths, list(self._is_success_buffer)

    def _sync_normalization(self) -> None:
        """``EvalCallback``'s copy of the training env's statistics into the evaluation env
        (deep copies: later syncs replace them, never change them)."""
        from stable_baselines3.common.vec_env import sync_envs_normalization

        if self.model.get_vec_normalize_env() is not None:
            sync_envs_normalization(self.training_env, self.eval_env)

    def _model_zip(self) -> bytes:
        """``model.save``'s file, in memory."""
        buf = io.BytesIO()
        self.model.save(buf)
        return buf.getvalue()

    def _evaluate_here(self) -> None:
        """Evaluate the model now, in this process, and record the result."""
        self._sync_normalization()
        result = (*self._run_evaluation(self.model), self._eval_env_state())
        self._record(int(self.num_timesteps), result, self._model_zip)

    def _submit(self) -> None:
        """Send the current policy to the worker and keep what recording its result needs."""
        self._sync_normalization()  # this process's copy of the evaluation env
        stats = [(v.obs_rms, v.ret_rms) for v in _vec_normalizes(self.eval_env)]
        params = {k: v.detach().cpu().numpy().copy()
                  for k, v in self.model.policy.state_dict().items()}
        self._seq += 1
        # the model as evaluated: best_model.zip if this evaluation turns out best
        self._pending[self._seq] = (int(self.num_timesteps), self._model_zip(), params, stats)
        try:
            self._conn.send((self._seq, params, stats))
        except (BrokenPipeError, OSError) as exc:
            self._worker_failed(f"sending to it failed ({exc!r})")

    def _collect(self, block: bool) -> None:
        """Record the worker's replies that have arrived (``block``: all pending ones)."""
        while self._pending and self._conn is not None:
            if not self._poller.poll(0):
                if not block:
                    return
                if not self._conn.poll(self.WORKER_TIMEOUT):
                    self._worker_failed(f"no reply in {self.WORKER_TIMEOUT:.0f} s")
                    return
            try:
                seq, status, payload = self._conn.recv()
            except (EOFError, OSError):
                code = self._proc.exitcode if self._proc is not None else None
                self._worker_failed(f"it exited (exit code {code})")
                return
            if status != "ok":
                self._worker_failed(f"it raised:\n{payload}")
                return
            first = next(iter(self._pending))
            assert seq == first, f"evaluation reply {seq} out of order (expected {first})"
            timesteps, zipped, _, _ = self._pending.pop(seq)
            self._record(timesteps, payload, zipped)

    def _worker_failed(self, why: str) -> None:
        """Stop the worker, warn, and run the pending evaluations in this process."""
        steps = [t for t, _, _, _ in self._pending.values()]
        warnings.warn(
            f"sp_gym: the evaluation worker failed: {why}. Evaluating in this process from "
            f"now on (pending evaluations at steps {steps} included); this process's "
            "evaluation env starts from its first reset, so these evaluations' episodes differ "
            "from those of a run without the failure. Pass --eval-worker off to evaluate in "
            "this process from the start.", RuntimeWarning, stacklevel=2)
        self._stop_worker(wait=False)
        pending, self._pending = self._pending, {}
        for timesteps, zipped, params, stats in pending.values():
            # into a copy of the policy (loading the zip would build a policy, whose
            # initialisation draws from torch's global generator, and so change the training's
            # next actions)
            result = self._evaluate_params(deepcopy(self.model.policy), params, stats)
            self._record(timesteps, result, zipped)

    def _stop_worker(self, wait: bool = True) -> None:
        """End the worker: ask it to exit and wait for it (``wait``), else terminate it."""
        conn, proc = self._conn, self._proc
        self._conn = self._proc = self._poller = None
        if conn is not None:
            if wait:
                try:
                    conn.send(None)
                except (BrokenPipeError, OSError):
                    pass
            conn.close()
        if proc is not None:
            if wait:
                proc.join(timeout=10.0)
            if proc.is_alive():
                proc.terminate()
            proc.join(timeout=10.0)

    def close(self) -> None:
        """Stop the worker (without waiting for its pending evaluations); idempotent. Called
        by ``sp-gym train`` when training stops on an exception."""
        self._pending.clear()
        self._stop_worker(wait=False)

    def _record(self, timesteps: int, result: Any,
                model_zip: bytes | Callable[[], bytes]) -> None:
        """What ``EvalCallback._on_step`` does with an evaluation's ``result`` (returns,
        lengths, successes, pickled evaluation env: :meth:`_evaluate_params`), under the step
        ``timesteps`` at which it was taken (SB3 2.x's order and keys); ``model_zip`` is the model
        as it was then, or makes it (called only for a new best)."""
        rewards, lengths, successes, state = result
        if self.log_path is not None:
            self.evaluations_timesteps.append(timesteps)
            self.evaluations_results.append(rewards)
            self.evaluations_length.append(lengths)
            kwargs = {}
            if successes:
                self.evaluations_successes.append(successes)
                kwargs = {"successes": self.evaluations_successes}
            np.savez(self.log_path, timesteps=self.evaluations_timesteps,
                     results=self.evaluations_results, ep_lengths=self.evaluations_length,
                     **kwargs)  # type: ignore[arg-type]
            self._publish_npz()
        mean_reward = float(np.mean(rewards))
        self.last_mean_reward = mean_reward
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", np.mean(lengths))
        if successes:
            self.logger.record("eval/success_rate", np.mean(successes))
        self.logger.record("time/total_timesteps", timesteps, exclude="tensorboard")
        self.logger.dump(timesteps)
        self.last_eval_timesteps, self.last_eval_vecnormalize = timesteps, state
        if mean_reward > self.best_mean_reward:
            if self.best_model_save_path is not None:
                path = Path(self.best_model_save_path) / "best_model.zip"
                fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
                with os.fdopen(fd, "wb") as fh:
                    fh.write(model_zip if isinstance(model_zip, bytes) else model_zip())
                os.replace(tmp, path)
            self.best_mean_reward = mean_reward
            if self.callback_on_new_best is not None:
                self._continue = self.callback_on_new_best.on_step() and self._continue
        if self.callback is not None:
            self._continue = self._on_event() and self._continue

    def _publish_npz(self) -> None:
        if self._final_npz is not None and self.log_path is not None:
            partial = Path(self.log_path + ".npz")
            if partial.exists():
                os.replace(partial, self._final_npz)

    # -- the callback --------------------------------------------------------------------------
    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if self._conn is not None:
            self._collect(block=False)
            if evaluating:
                if len(self._pending) >= self.MAX_PENDING:
                    self._collect(block=True)  # the worker fell behind: let it catch up
                if self._conn is not None:
                    self._submit()
                    return self._continue
        if evaluating:
            # (EvalCallback._on_step does nothing else: its whole body is this evaluation)
            self._evaluate_here()
        return self._continue

    def _on_training_end(self) -> None:
        if self._conn is not None:
            self._collect(block=True)
        self._stop_worker()
