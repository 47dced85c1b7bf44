"""Native vector environments: N slow-fast envs stepped in one compiled call, per-env ``eps``.

``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point", eps=...)`` builds a
:class:`SlowFastVectorEnv` around the same system kernels and the same generated stepper as the
single env (its batched entry point), so there is no second copy of the physics. ``eps`` may be
a scalar or one value per env, so one vector env runs a whole ``eps`` sweep. Autoreset follows
gymnasium's ``NEXT_STEP`` mode by default, or ``SAME_STEP`` with ``autoreset_mode="same_step"``
(what stable-baselines3 expects; see :class:`SlowFastVectorEnv`); ``info`` holds arrays with
the single env's keys, built by the same :class:`sp_gym.envs.info.InfoBuilder`, and ``_key``
masks as gymnasium's vector envs have them (a key every env reports gets the shared read-only
all-``True`` :func:`~sp_gym.envs.info.full_mask`: copy it before changing it).

Held-input steps of a system with a lane-parallel stepper (the arm: ``hold_lane_module``) run
through it instead: the same scheme and operations on the same physics kernels, with the loop
across envs innermost so that the compiler vectorises it; results are bit-identical to the
generic stepper (``tests/test_arm_lanes.py``) and it is 3-4x cheaper per env. Envs outside its
domain are handed back to the generic stepper in the same step. ``use_lanes = False`` turns it
off.

With ``workers > 1`` an interrupted step (``KeyboardInterrupt``, any exception while the workers
step, a worker timeout) leaves the envs' states undefined: ``step`` then raises
:class:`~sp_gym.errors.ResetNeededError` until ``reset``, which first resynchronises the worker
processes, so that the results after it equal the one-process env's bit for bit (see
:mod:`sp_gym.envs._parallel`). Such an env cannot be copied or pickled
(:class:`~sp_gym.errors.NotCopyableError`); build a new one with the same arguments.
"""

from __future__ import annotations

import math
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sp_gym import _codegen
from sp_gym._jit import is_compiled
from sp_gym.envs._parallel import ProcessBatchStepper, check_timeout
from sp_gym.envs.base import SlowFastEnv
from sp_gym.envs.info import INFO_KEYS, RESET_INFO_KEYS, full_mask
from sp_gym.errors import (
    InvalidActionError,
    InvalidParameterError,
    NotCopyableError,
    ResetNeededError,
    UnknownArgumentError,
)
from sp_gym.integrate import (
    ADAPT_H_LAST,
    HOLD,
    N_STATS,
    OUT_FINITE,
    OUT_STATS,
    OUT_U,
    Feedback,
    Layout,
    get_stepper,
    n_substeps,
)
from sp_gym.systems.base import check_eps, check_finite_positive

#: The ``_key`` masks of :data:`~sp_gym.envs.info.INFO_KEYS` (every env reports each).
_INFO_MASK_KEYS = tuple("_" + k for k in INFO_KEYS)


class SlowFastVectorEnv(VectorEnv):
    """``num_envs`` copies of one sp_gym env, stepped together; ``eps`` per env.

    Args:
        env_cls: the single env class (e.g. :class:`sp_gym.envs.ArmMotorEnv`).
        num_envs: number of envs.
        max_episode_steps: truncation horizon (from the registration by default).
        eps: a scalar or ``num_envs`` values (``None``: the env's default).
        autoreset_mode: ``"next_step"`` (default; gymnasium's ``NEXT_STEP``: an env that ended
            returns its final observation and is reset by the next :meth:`step`, whose action
            for it is ignored) or ``"same_step"`` (an env that ended is reset within the same
            :meth:`step`: the returned observation is the new episode's first, and ``info``
            adds ``final_obs`` (the terminal observations) and ``reset_min_margin`` /
            ``reset_min_margin_constraint`` (the new initial state's margin), each with its
            ``_key`` mask = the envs that ended; the other ``info`` keys describe the step that
            ended the episode, unlike gymnasium's ``SAME_STEP``, which moves them into
            ``final_info``). Either mode also takes the :class:`gymnasium.vector.AutoresetMode`.
        workers: processes that step the batch (default 1: in this process). With ``k > 1``
            the envs are split into ``k`` contiguous slices stepped in parallel, the first by
            this process and the others by ``k - 1`` worker processes over shared memory
            (:mod:`sp_gym.envs._parallel`), with identical results; the kernels themselves stay
            single-threaded. One per core is the sensible maximum. Call :meth:`close` to stop
            the workers.
        worker_timeout: with ``workers > 1``, seconds to wait for a worker's reply before
            :class:`~sp_gym.errors.WorkerTimeoutError` (default: the environment variable
            ``SP_GYM_WORKER_TIMEOUT``, else 60; ``math.inf``: no limit), so that a stopped or
            hung worker cannot hang ``step`` for ever. Ignored (but checked) with one worker.
        **kwargs: the single env's keyword arguments (validated by it).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, env_cls: type[SlowFastEnv], num_envs: int = 1,
                 max_episode_steps: int | None = None, eps: Any = None, workers: int = 1,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 worker_timeout: float | None = None, **kwargs: Any) -> None:
        modes = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP}
        mode = autoreset_mode if autoreset_mode in modes.values() else modes.get(
            autoreset_mode if isinstance(autoreset_mode, str) else "")
        if mode is None:
            raise InvalidParameterError(
                f"autoreset_mode must be one of {list(modes)} (or the AutoresetMode members "
                f"NEXT_STEP, SAME_STEP), got {autoreset_mode!r}")
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self._same_step = mode is AutoresetMode.SAME_STEP
        if (isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer))
                or num_envs < 1):
            raise InvalidParameterError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise InvalidParameterError(f"workers must be an integer >= 1, got {workers!r}")
        if worker_timeout is not None:
            worker_timeout = check_timeout(worker_timeout)
        if workers > num_envs:
            raise InvalidParameterError(
                f"workers={workers} exceeds num_envs={num_envs}; use at most one worker per env")
        if kwargs.get("render_mode") is not None:
            raise InvalidParameterError("the native vector envs do not render; use a single env")
        self.num_envs = int(num_envs)
        proto: SlowFastEnv
        if eps is None:
            proto = env_cls(**kwargs)
            eps_arr = np.full(self.num_envs, proto.eps)
        else:
            e = np.asarray(eps, dtype=np.float64).reshape(-1)
            if e.size == 1:
                e = np.full(self.num_envs, e[0])
            if e.shape != (self.num_envs,):
                raise InvalidParameterError(
                    f"eps must be a scalar or {self.num_envs} values (one per env), "
                    f"got shape {np.shape(eps)}")
            eps_arr = np.array([check_eps(v) for v in e])
            proto = env_cls(eps=float(eps_arr[0]), **kwargs)
        self._proto = proto
        for v in eps_arr:
            proto.check_eps_allowed(float(v))
        self.system = proto.system
        self.eps = eps_arr
        self.dt = proto.dt
        self.max_episode_steps = max_episode_steps
        self.single_action_space = proto.action_space
        self.single_observation_space = proto.observation_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.constraint_names = proto.constraint_names
        n_y = self.system.n_x + self.system.n_z
        self.workers = int(workers)
        self._pool: ProcessBatchStepper | None = None
        self._pool_bound = False
        #: why the envs' states are undefined (an interrupted pooled step) until reset, or None
        self._needs_reset: str | None = None
        if self.workers > 1:
            self._pool = ProcessBatchStepper(self.workers, self.num_envs, timeout=worker_timeout)
            self.Y = self._pool.array("Y", (self.num_envs, n_y))
            self._A = self._pool.array("A", (self.num_envs, self.system.n_u))
            self._active = self._pool.array("active", (self.num_envs,), np.bool_)
        else:
            self.Y = np.zeros((self.num_envs, n_y))
        self._Y_prev = np.zeros_like(self.Y)
        # the env's compiled batch reward runs beside the stepper, in the workers too
        self._reward = proto.reward_kernel()
        self._R: np.ndarray | None = None
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)
        #: the stepper's ``active`` mask under SAME_STEP (every env; private and never written)
        self._every = np.ones(self.num_envs, dtype=bool)
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        # the single env's adaptive tolerances (its rtol/atol arguments) for every env
        self._rtol, self._atol = proto.tolerances
        self.set_feedback(None)

    # -- feedback / contexts ---------------------------------------------------------------------
    def set_feedback(self, feedback: Feedback | None) -> None:
        """Install a stage feedback law (e.g. a compiled CBF filter) in every env."""
        feedback = HOLD if feedback is None else feedback
        if not isinstance(feedback, Feedback):
            raise TypeError("set_feedback expects an sp_gym.integrate.Feedback or None, "
                            f"got {type(feedback)!r}")
        _, batch = get_stepper(self.system, feedback)
        if batch is None:
            raise TypeError("the vector env needs a compiled feedback law (numba); "
                            f"{feedback.name!r} is plain Python")
        self.feedback = feedback
        self._step_batch = batch
        lanes = self._lane_kernels(feedback)
        layout = Layout(self.system, feedback.params.shape[0])
        rtol = 0.0 if feedback is HOLD else self._rtol
        ctx = np.stack([
            layout.new(self.system, float(e), self.dt,
                       n_substeps(self.system, float(e), self.dt, self._proto.substeps),
                       feedback.params, rtol, self._atol)
            for e in self.eps])
        n_out = OUT_U + self.system.n_u
        out_rows = np.zeros((self.num_envs, n_out))
        self._lanes = None
        if lanes is not None:
            lane_ok = lanes[1](ctx)
            fallback = np.zeros(self.num_envs, dtype=bool)
            if self._pool is not None:  # the same masks in shared memory
                ok = lane_ok
                lane_ok = self._pool.array("lane_ok", ok.shape, np.bool_)
                lane_ok[:] = ok
                fallback = self._pool.array("fallback", fallback.shape, np.bool_)
            self._lanes = (lanes[0], lane_ok, fallback)
        if self._pool is not None:
            self._pool_bound = False
            ref = _codegen.portable_reference(batch)
            if ref is None:
                gym.logger.warn(
                    f"SlowFastVectorEnv: the stepper for feedback {feedback.name!r} is not in the "
                    "kernel cache or uses a kernel defined in __main__ or in a function (or the "
                    "cache directory is unwritable), so worker processes cannot import it: this "
                    "feedback runs in this process")
            else:
                shared = self._pool.array("CTX", ctx.shape)
                shared[:] = ctx
                ctx = shared
                out_rows = self._pool.array("OUT", out_rows.shape)
                calls: list[tuple[str, Any, tuple[str, ...]]] = [
                    (ref, batch, ("Y", "A", "CTX", "active", "OUT"))]
                if lanes is not None:  # the lane-parallel path, then the generic one for the rest
                    calls = [(lanes[2], lanes[0],
                              ("Y", "A", "CTX", "active", "OUT", "lane_ok", "fallback")),
                             (ref, batch, ("Y", "A", "CTX", "fallback", "OUT"))]
                self._R = None
                rk = self._reward
                rk_ref = _codegen.portable_reference(rk[0])
                if rk_ref is not None:
                    params = self._pool.array("reward_params", rk[1].shape, whole=True)
                    params[:] = rk[1]
                    self._R = self._pool.array("R", (self.num_envs,))
                    calls.append((rk_ref, rk[0], ("Y", "A", "reward_params", "R")))
                self._pool.bind(calls)
                self._pool_bound = True
        self.CTX = ctx
        #: every env's output block after its last step (the stepper copies it here)
        self._out = out_rows

    #: Whether held-input steps use the system's lane-parallel stepper where it has one (same
    #: results as the generic stepper, 3-4x cheaper for the arm; see :mod:`sp_gym._arm_lanes`).
    #: Set before :meth:`set_feedback` (e.g. ``False`` to time or debug the generic path).
    use_lanes: bool = True

    def _lane_kernels(self, feedback: Feedback) -> tuple[Any, Any, str] | None:
        """``(step_batch_hold, lane_params_ok, reference)`` of the system's lane-parallel
        stepper if it applies (held inputs, compiled kernels), else ``None``."""
        module = type(self.system).hold_lane_module
        if feedback is not HOLD or module is None or not self.use_lanes:
            return None
        kernel = _codegen.resolve(f"{module}:step_batch_hold")
        if not is_compiled(kernel):
            return None
        return kernel, _codegen.resolve(f"{module}:lane_params_ok"), f"{module}:step_batch_hold"

    @property
    def prototype(self) -> SlowFastEnv:
        """A single env built with the same arguments (first ``eps``): what every env shares, its
        system, spaces, input bounds and ``supports_cbf_filter``. It is never stepped."""
        return self._proto

    @property
    def pool(self) -> ProcessBatchStepper | None:
        """The worker processes' stepper with ``workers > 1`` (until :meth:`close`), else
        ``None``."""
        return self._pool

    @property
    def steps_in_workers(self) -> bool:
        """Whether :meth:`step` runs in the worker processes (``workers > 1`` and the installed
        feedback's stepper importable by them, see :meth:`set_feedback`)."""
        return self._pool_bound

    @property
    def rewards_in_workers(self) -> bool:
        """Whether the workers also compute the rewards (the env's reward kernel is
        importable by them)."""
        return self._pool_bound and self._R is not None

    @property
    def stepper(self) -> Any:
        """The compiled generic batch stepper of the installed feedback law."""
        return self._step_batch

    @property
    def lane_envs(self) -> np.ndarray | None:
        """With the lane-parallel stepper in use (:attr:`use_lanes`, held inputs, a system that
        has one): the mask of the envs it steps (a copy; the generic stepper takes the others);
        else ``None``."""
        return None if self._lanes is None else self._lanes[1].copy()

    @property
    def output(self) -> np.ndarray:
        """``(num_envs, n_out)`` output rows of the last step (``sp_gym.integrate.OUT_*``), a
        read-only view of what the stepper wrote."""
        view = self._out.view()
        view.flags.writeable = False
        return view

    @property
    def tolerances(self) -> tuple[float, float]:
        """``(rtol, atol)`` of the adaptive sub-steps under a feedback law (the single env's
        arguments; :meth:`set_tolerances`)."""
        return self._rtol, self._atol

    @property
    def feedback_stats(self) -> np.ndarray:
        """``(num_envs, N_STATS)`` statistics of the feedback law over the last step."""
        return self._out[:, OUT_STATS:OUT_STATS + N_STATS].copy()

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env; ``options={"state": Y}`` sets ``(num_envs, n_x + n_z)`` states.

        ``seed``: an integer (env ``i`` gets ``seed + i``) or one seed per env; a ``None`` entry
        keeps that env's generator (as ``reset(seed=None)`` of a single env does).

        With ``workers > 1`` this first waits until no worker is still busy with an interrupted
        step (:meth:`ProcessBatchStepper.sync`), so that none writes a state after it.
        """
        if self._pool is not None:
            self._pool.sync()
        if seed is not None:
            seeds = ([seed + i for i in range(self.num_envs)] if isinstance(seed, int)
                     else list(seed))
            if len(seeds) != self.num_envs:
                raise InvalidParameterError(f"need {self.num_envs} seeds, got {len(seeds)}")
            self._rngs = [self._rngs[i] if s is None else seeding.np_random(s)[0]
                          for i, s in enumerate(seeds)]
        options = dict(options or {})
        state = options.pop("state", None)
        if options:
            raise UnknownArgumentError(
                f"SlowFastVectorEnv.reset got unknown option(s) {sorted(options)}; "
                "the only option is 'state'")
        if state is not None:
            st = np.asarray(state, dtype=np.float64)
            if st.shape != self.Y.shape or not np.all(np.isfinite(st)):
                raise InvalidParameterError(
                    f"options['state'] must be finite with shape {self.Y.shape}")
            for i in range(self.num_envs):
                self.Y[i] = self._proto.prepare_state(st[i], float(self.eps[i]))
        else:
            for i in range(self.num_envs):
                self._reset_one(i)
        self.CTX[:, ADAPT_H_LAST] = 0.0
        self._steps[:] = 0
        self._prev_done[:] = False
        self._needs_reset = None
        info = self._reset_info(np.ones(self.num_envs, dtype=bool))
        every = full_mask(self.num_envs)
        for k in RESET_INFO_KEYS:
            info["_" + k] = every
        return self.Y.astype(np.float32), info

    def _reset_one(self, i: int) -> None:
        self.Y[i] = self._proto.prepare_state(self._proto.initial_state(self._rngs[i]),
                                               float(self.eps[i]))
        self.CTX[i, ADAPT_H_LAST] = 0.0

    def _reset_info(self, mask: np.ndarray) -> dict[str, Any]:
        return self._proto.info_builder.reset_batch(self.eps, self.Y[:, : self.system.n_x], mask)

    def step(self, actions: Any
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._needs_reset is not None:
            self._refuse_step()
        # C-contiguous: a transposed or strided batch would be a new argument type of the
        # batch stepper, compiled afresh
        A = np.ascontiguousarray(actions, dtype=np.float64)
        shape = (self.num_envs, self.system.n_u)
        if A.shape != shape:
            if self.system.n_u == 1 and A.shape == (self.num_envs,):
                A = A.reshape(shape)
            else:
                raise InvalidActionError(
                    f"actions must have shape {shape} (num_envs, action dim), "
                    f"got {np.shape(actions)}")
        # a finite sum means finite entries (NaN and inf propagate); an overflowing sum of
        # finite values falls through to the exact test
        if not math.isfinite(float(A.sum())) and not np.all(np.isfinite(A)):
            bad = np.flatnonzero(~np.all(np.isfinite(A), axis=1))
            raise InvalidActionError(
                f"actions must be finite; envs {bad.tolist()} got {A[bad].tolist()}")
        resetting: np.ndarray | None
        if self._same_step:  # (nothing waits for a reset: the envs that ended were reset)
            resetting = None
            active = self._every
        else:
            resetting = self._prev_done.copy()
            active = ~resetting
        self._Y_prev[:] = self.Y
        if self._pool_bound:
            assert self._pool is not None
            self._A[:] = A
            self._active[:] = active
            try:
                self._pool.step()
            except BaseException as exc:  # the step is half done: undefined until reset
                if not self._pool.stopped:  # (a stopped pool says so itself, for good)
                    self._needs_reset = f"{type(exc).__name__} while the workers stepped"
                raise
        elif self._lanes is not None:
            kernel, lane_ok, fallback = self._lanes
            kernel(self.Y, A, self.CTX, active, self._out, lane_ok, fallback)
            if np.count_nonzero(fallback):
                self._step_batch(self.Y, A, self.CTX, fallback, self._out)
        else:
            self._step_batch(self.Y, A, self.CTX, active, self._out)
        nonfinite = active & ~(self._out[:, OUT_FINITE] > 0.5)  # (a NaN flag counts too)
        if np.count_nonzero(nonfinite):
            self.Y[nonfinite] = self._Y_prev[nonfinite]
        if self._pool_bound and self._R is not None:
            rewards = self._R.copy()  # computed by the workers (before the restore above)
        else:
            rewards = np.empty(self.num_envs)
            self._reward[0](self.Y, A, self._reward[1], rewards)
        self._steps += active
        terminated = nonfinite.copy()
        truncated = np.zeros(self.num_envs, dtype=bool)
        if self.max_episode_steps is not None:  # as TimeLimit: also when terminated
            truncated = active & (self._steps >= self.max_episode_steps)
        # as the single env: a non-finite step keeps the last finite state, reward 0
        info = self._proto.info_builder.step_batch(self.eps, self._out, nonfinite)
        if np.count_nonzero(nonfinite):
            rewards[nonfinite] = 0.0
        if resetting is not None and np.count_nonzero(resetting):
            for i in np.flatnonzero(resetting):
                self._reset_one(int(i))
            self._steps[resetting] = 0
            rinfo = self._reset_info(resetting)
            rewards[resetting] = 0.0
            for k in ("min_margin", "min_margin_constraint", "h"):
                info[k][resetting] = rinfo[k][resetting]
            info["cost"][resetting] = 0.0
            info["V"][resetting] = np.nan
        every = full_mask(self.num_envs)
        for k in _INFO_MASK_KEYS:
            info[k] = every
        done = terminated | truncated
        if not self._same_step:
            self._prev_done = done
            return self.Y.astype(np.float32), rewards, terminated, truncated, info
        obs = self.Y.astype(np.float32)
        if np.count_nonzero(done):  # SAME_STEP: reset the envs that ended now
            info["final_obs"] = obs.copy()
            for i in np.flatnonzero(done):
                self._reset_one(int(i))
            self._steps[done] = 0
            rinfo = self._reset_info(done)
            info["reset_min_margin"] = rinfo["min_margin"]
            info["reset_min_margin_constraint"] = rinfo["min_margin_constraint"]
            for k in ("final_obs", "reset_min_margin", "reset_min_margin_constraint"):
                info[f"_{k}"] = done.copy()
            obs[done] = self.Y[done].astype(np.float32)
        return obs, rewards, terminated, truncated, info

    def _refuse_step(self) -> NoReturn:
        """Raise :class:`ResetNeededError`: the last step was interrupted."""
        raise ResetNeededError(
            f"SlowFastVectorEnv.step after an interrupted step ({self._needs_reset}): the envs' "
            "states are undefined; call reset() first (it resynchronises the worker processes)")

    def __reduce_ex__(self, protocol: Any) -> Any:
        """Refuse ``copy``, ``deepcopy`` and ``pickle`` while worker processes run; else as any
        object. A copy would share (and, failing or collected, close) the original's sockets
        and shared memory."""
        if self._pool is not None:
            raise NotCopyableError(
                f"a SlowFastVectorEnv with workers={self.workers} cannot be copied or pickled: "
                "its worker processes, sockets and shared memory belong to this object. Build a "
                "new env with the same arguments (e.g. gym.make_vec(id, num_envs=..., "
                f"vectorization_mode='vector_entry_point', workers={self.workers}, ...)), or "
                "close() this one first to copy it as a one-process env")
        return super().__reduce_ex__(protocol)

    def __setstate__(self, state: dict[str, Any]) -> None:
        # (an env pickled by an earlier version lacks the masks added since)
        self.__dict__.update(state)
        if "_every" not in state:
            self._every = np.ones(self.num_envs, dtype=bool)

    def success(self) -> np.ndarray:
        """Per-env task success at the current states (as the single env's ``is_success``)."""
        return self._proto.success_batch(self.Y)

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the worker processes (if any); the env keeps working in this process after."""
        if self._pool is not None:
            # private copies first, so that no array views keep the shared blocks mapped
            self.Y = self.Y.copy()
            self.CTX = self.CTX.copy()
            self._out = self._out.copy()
            self._A = self._active = self._R = None  # type: ignore[assignment]
            self._pool.close()
            self._pool = None
            self._pool_bound = False

    def set_tolerances(self, rtol: float, atol: float | None = None) -> None:
        """Adaptive sub-step tolerances under a feedback law (as ``SlowFastEnv.set_tolerances``)."""
        self._rtol = check_finite_positive("rtol", rtol, allow_zero=True)
        if atol is not None:
            self._atol = check_finite_positive("atol", atol)
        self.set_feedback(self.feedback)


def make_vector(env_cls: type[SlowFastEnv] | str, num_envs: int = 1,
                max_episode_steps: int | None = None, **kwargs: Any) -> SlowFastVectorEnv:
    """The native vector env of any sp_gym env class (or its ``"module:Class"``).

    Every registered id's vector entry point is a :class:`sp_gym.registry.VectorEntryPoint`,
    which calls this; nothing here is per env.
    """
    from sp_gym.registry import load

    return SlowFastVectorEnv(load(env_cls), num_envs=num_envs,
                             max_episode_steps=max_episode_steps, **kwargs)


_ = gym  # the module documents gym.make_vec usage
