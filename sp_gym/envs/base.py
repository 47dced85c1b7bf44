"""The thin gymnasium adapter shared by every slow-fast environment.

Subclasses provide the system, the spaces, the initial-state distribution, the reward and the
picture; this class owns validation, the integrator, the stage feedback law, safety accounting in
``info`` and non-finite handling. It never truncates (``max_episode_steps`` at registration does).

What a subclass writes (see ``docs/custom_system.md``):

=========================== ==================================================================
``__init__``                build the system, call ``super().__init__``, set the two spaces
``initial_state(rng)``     a start ``y = (x, z)`` drawn with ``rng``
``reward_kernel()``        ``(kernel, params)``: the reward, written once for a batch
                            (``kernel(Y, A, params, out)``); the single env calls it with
                            ``N = 1``, the vector env with ``N = num_envs``
``success_batch(Y)``       task success of each row of ``Y`` (``bool`` array); the single
                            env's :meth:`SlowFastEnv.is_success` is its ``N = 1`` case
``_draw(surface)``          optional: the picture (``render``)
``supports_cbf_filter``     optional class attribute (default ``True``)
=========================== ==================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np

from sp_gym._jit import compile_subject, njit
from sp_gym.envs.info import INFO_KEYS, InfoBuilder, state_safety
from sp_gym.errors import InvalidActionError, InvalidParameterError, UnknownArgumentError
from sp_gym.integrate import (
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    HOLD,
    Feedback,
    Integrator,
)
from sp_gym.systems.base import SlowFastSystem, check_eps, check_finite_positive

__all__ = ["INFO_KEYS", "MAX_SUBSTEPS", "SlowFastEnv", "quadratic_reward_kernel", "state_safety"]

#: States beyond this magnitude cannot be observed in float32; they end the episode like NaN.
_OBS_LIMIT = float(np.finfo(np.float32).max)

@njit
def quadratic_reward_kernel(y, a, prm, out):
    """``-(w_e e^2 + w_a a_0^2)`` with ``e = y_0 - target`` for each row of ``y`` ``(N, n_y)``
    and ``a`` ``(N, n_u)``: the reward of the toy and the plant (their
    :meth:`SlowFastEnv.reward_kernel`). ``prm = (target, w_e, w_a)``.
    """
    target, w_e, w_a = prm[0], prm[1], prm[2]
    for i in range(y.shape[0]):
        e = y[i, 0] - target
        out[i] = -(w_e * e * e + w_a * a[i, 0] * a[i, 0])


#: The largest ``substeps`` accepted: 10 000 ETDRK4 sub-steps per control period is already
#: far finer than any accuracy needs (the defaults are 5-10; smaller ``eps`` raises the count
#: by itself), and a larger one would make every step take seconds to hours.
MAX_SUBSTEPS = 10_000


def check_substeps(substeps: Any) -> int:
    """Validate a sub-step count: an integer in ``[1, MAX_SUBSTEPS]``."""
    if (isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer))
            or not 1 <= substeps <= MAX_SUBSTEPS):
        raise InvalidParameterError(
            f"substeps must be an integer from 1 to {MAX_SUBSTEPS} (the minimum number of "
            f"sub-steps per control period; defaults are 5-10), got {substeps!r}")
    return int(substeps)


class SlowFastEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class: a full slow-fast system stepped over control periods ``dt``.

    ``info`` of every step (see :data:`INFO_KEYS`):

    ========================= ===============================================================
    ``eps``                   the timescale parameter of this env (float)
    ``min_margin``            :math:`\\min_j \\bar h_j` over every integrator stage of the step
    ``min_margin_constraint`` index ``j`` attaining it (names: ``env.constraint_names``)
    ``cost``                  ``1.0`` if ``min_margin < -violation_tol`` else ``0.0``
    ``h``                     the default barrier :math:`h(x)` at the end of the step
    ``V``                     composite barrier :math:`h(x) - U(z - z^{eq}(x, u))` at the end,
                              with ``u`` the applied input there
    ``u``                     the input applied at the end of the step (float64 array)
    ``nonfinite``             ``True`` if the state became non-finite or left the float32
                              range of the observation (the episode then terminates and the
                              observation is the last finite state)
    ========================= ===============================================================
    """

    metadata: ClassVar[dict[str, Any]] = {  # type: ignore[misc]
        "render_modes": ["human", "rgb_array"], "render_fps": 50}
    #: Whether :class:`sp_gym.wrappers.CBFSafetyFilter` applies: the action is the input of the
    #: reduced model (``False`` where the env's fast system is itself the filter, as for
    #: ``PlantOptimizer-v0``, whose action is the optimiser's desired input).
    supports_cbf_filter: ClassVar[bool] = True

    def __init__(
        self,
        system: SlowFastSystem,
        *,
        eps: float,
        dt: float,
        substeps: int,
        violation_tol: float,
        render_mode: str | None,
        rtol: float = DEFAULT_RTOL,
        atol: float = DEFAULT_ATOL,
    ) -> None:
        compile_subject(type(self).__name__.removesuffix("Env"))  # named if kernels compile
        self.system = system
        self.eps = check_eps(eps)
        self.dt = check_finite_positive("dt", dt)
        self.substeps = check_substeps(substeps)
        #: Builds this env's ``info`` (:mod:`sp_gym.envs.info`; the vector env shares it).
        self.info_builder = InfoBuilder(
            system, check_finite_positive("violation_tol", violation_tol, allow_zero=True))
        rtol = check_finite_positive("rtol", rtol, allow_zero=True)
        atol = check_finite_positive("atol", atol)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidParameterError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.metadata = dict(self.metadata,  # type: ignore[misc]
                             render_fps=max(1, round(1.0 / self.dt)))
        self._integrator = Integrator(system, self.eps, self.dt, self.substeps, rtol=rtol,
                                      atol=atol)
        self._y_prev = np.zeros_like(self._integrator.y)
        self._action_shape: tuple[int, ...] = (system.n_u,)
        self._renderer: Any = None
        self._last_info: dict[str, Any] = {}
        self._action_filter: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
        #: The last validated action that reached :meth:`step` (float64, env units).
        self.last_action = np.zeros(system.n_u)
        #: Steps taken since construction (a wrapper sees whether its inner env stepped).
        self.n_steps_taken = 0
        #: ``(kernel, state row, params, out)`` of the batch reward, read at the first step after
        #: each reset (see :meth:`_reward`)
        self._reward_call: tuple[Callable[..., None], np.ndarray, np.ndarray, np.ndarray] | None
        self._reward_call = None

    # -- public attributes ---------------------------------------------------------------------
    @property
    def violation_tol(self) -> float:
        """A state violates where :math:`\\min_j \\bar h_j < -` ``violation_tol`` (read-only:
        set it with the constructor argument)."""
        return self.info_builder.violation_tol

    @property
    def constraint_names(self) -> tuple[str, ...]:
        """Names of the constraints :math:`\\bar h_j`, indexed by
        ``info["min_margin_constraint"]``."""
        return tuple(self.system.constraint_names)

    @property
    def x(self) -> np.ndarray:
        """The slow state (a copy)."""
        return self._integrator.x.copy()

    @property
    def z(self) -> np.ndarray:
        """The fast state (a copy)."""
        return self._integrator.z.copy()

    @property
    def feedback(self) -> Feedback:
        """The stage feedback law (default: hold the action, ``u = a``)."""
        return self._integrator.feedback

    @property
    def feedback_stats(self) -> np.ndarray:
        """Statistics the installed feedback law accumulated over its last step
        (``integrate.STAT_*``). Each law keeps its own: after a filter wrapper's step (which
        installs its law only for that step) read them from its ``info``, not here."""
        return self._integrator.stats.copy()

    def set_feedback(self, feedback: Feedback | None) -> None:
        """Install a state-feedback law ``u = k(x, z, a)`` evaluated at every integrator stage.

        ``None`` restores the default (the action is the input). The safety-filter wrapper uses
        this to re-evaluate the filter on the current slow state inside the step.
        """
        if feedback is None:
            feedback = HOLD
        if not isinstance(feedback, Feedback):
            raise TypeError(
                "set_feedback expects an sp_gym.integrate.Feedback or None, "
                f"got {type(feedback)!r};"
                " wrap a Python callable with sp_gym.integrate.python_feedback"
            )
        self._integrator.set_feedback(feedback)

    @property
    def action_filter(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
        """The per-step action filter (see :meth:`set_action_filter`), or ``None``."""
        return self._action_filter

    def set_action_filter(self, fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None) -> None:
        """Install a function ``u = fn(x, a)`` applied once per step to the validated action
        ``a`` (env units) at the slow state ``x`` of the step's start; ``u`` is then held for the
        step (sample-and-hold). ``None`` removes it. The safety-filter wrapper's ``rate="step"``
        installs one for the duration of its own ``step``. The reward is computed on ``a``.
        """
        if fn is not None and not callable(fn):
            raise TypeError(f"set_action_filter expects a callable (x, a) -> u or None, got {fn!r}")
        self._action_filter = fn

    def set_eps(self, eps: float) -> None:
        """Change the timescale parameter (e.g. per episode); the state and feedback law stay."""
        eps = check_eps(eps)
        self.check_eps_allowed(eps)
        y = self._integrator.y.copy()
        it = self._integrator
        self._integrator = Integrator(self.system, eps, self.dt, self.substeps, it.feedback,
                                      rtol=it.rtol, atol=it.atol)
        self._integrator.y[:] = y
        self.eps = eps

    def set_tolerances(self, rtol: float, atol: float | None = None) -> None:
        """Tolerances of the adaptive sub-stepping under a feedback law (``rtol=0``: fixed)."""
        it = self._integrator
        rtol = check_finite_positive("rtol", rtol, allow_zero=True)
        atol = it.atol if atol is None else check_finite_positive("atol", atol)
        it.set_tolerances(rtol, atol)

    @property
    def integrator(self) -> Integrator:
        """The env's :class:`sp_gym.integrate.Integrator`: its full state ``y``, the installed
        feedback law and step statistics. Read it freely; set a state with
        ``reset(options={"state": y})`` and a law with :meth:`set_feedback`."""
        return self._integrator

    @property
    def tolerances(self) -> tuple[float, float]:
        """``(rtol, atol)`` of the adaptive sub-steps under a feedback law
        (:meth:`set_tolerances`)."""
        return self._integrator.rtol, self._integrator.atol

    def check_eps_allowed(self, eps: float) -> None:
        """Hook: subclasses may restrict ``eps`` (e.g. the exact-QP plant needs ``eps = 0``)."""

    def is_success(self) -> bool:
        """Task success at the current state (env-specific; see each env's docstring): the
        ``N = 1`` case of :meth:`success_batch`."""
        return bool(self.success_batch(self._integrator.y.reshape(1, -1))[0])

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset; ``options={"state": y}`` sets the exact initial state ``y = (x, z)``.

        Unknown option keys raise. Without ``"state"`` the initial state is drawn from the
        env's seeded initial-state distribution.
        """
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        state = options.pop("state", None)
        if options:
            raise UnknownArgumentError(
                f"{type(self).__name__}.reset got unknown option(s) {sorted(options)}; "
                "the only option is 'state'"
            )
        if state is None:
            y = self.initial_state(self.np_random)
        else:
            y = np.asarray(state, dtype=np.float64).reshape(-1)
            n = self._integrator.y.shape[0]
            if y.shape != (n,) or not np.all(np.abs(y) < _OBS_LIMIT):
                raise InvalidParameterError(
                    f"options['state'] must be {n} finite numbers (x then z) within the float32 "
                    f"range of the observation, got {state!r}"
                )
        self._integrator.y[:] = self.prepare_state(y, self.eps)
        self._integrator.reset_adaptation()
        self._reward_call = None  # reward parameters are read again at the next step
        info = self.info_builder.reset(self.eps, self._integrator.x)
        return self._observation(), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        a = self._check_action(action)
        it = self._integrator
        self._y_prev[:] = it.y
        self.last_action = a.copy()
        self.n_steps_taken += 1
        u = a if self._action_filter is None else self._action_filter(it.x, a)
        finite = it.step(u)  # False also beyond float32's range (see the stepper)
        if not finite:
            it.y[:] = self._y_prev
            info = self.info_builder.nonfinite_step(self.eps, it.u)
            self._last_info = info
            return self._observation(), 0.0, True, False, info
        info = self.info_builder.step(self.eps, it.out)
        self._last_info = info
        reward = self._reward(a)
        if self.render_mode == "human":
            self.render()
        return self._observation(), reward, False, False, info

    def _env_name(self) -> str:
        return self.spec.id if self.spec else type(self).__name__

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                f'Set render_mode at initialization, e.g. gym.make("{self._env_name()}", '
                'render_mode="rgb_array")'
            )
            return None
        from sp_gym.envs.rendering import PygameRenderer

        if self._renderer is None:
            self._renderer = PygameRenderer(self.render_mode, fps=self.metadata["render_fps"])
        return self._renderer.render(self._draw)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        state["_reward_call"] = None  # rebuilt at the next step
        return state

    # -- helpers -------------------------------------------------------------------------------
    def _check_action(self, action: Any) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidActionError(
                f"{type(self).__name__}: action must be numeric with shape {self._action_shape}, "
                f"got {action!r}"
            ) from None
        if a.shape != self._action_shape:
            if a.size == self._action_shape[0] and a.ndim <= 1:
                a = a.reshape(self._action_shape)
            else:
                raise InvalidActionError(
                    f"{type(self).__name__}: action must have shape {self._action_shape}, got "
                    f"shape {a.shape} ({action!r}); a batch of actions needs the vector env"
                )
        if not all(map(math.isfinite, a.tolist())):
            raise InvalidActionError(
                f"{type(self).__name__}: action must be finite, got {action!r}"
            )
        # contiguous: a strided action (a column of a batch) would be a new argument type of the
        # stepper, compiled afresh (the arm's: half a minute)
        return np.ascontiguousarray(a)

    def prepare_state(self, y: np.ndarray, eps: float) -> np.ndarray:
        """Hook: adjust a reset state (e.g. the reduced model making ``z`` algebraic)."""
        return y

    def _observation(self) -> np.ndarray:
        return self._integrator.y.astype(np.float32)

    def _reward(self, a: np.ndarray) -> float:
        """The reward of the step just taken under action ``a``: the ``N = 1`` case of
        :meth:`reward_kernel` (so the single and the vector env agree bit for bit).

        The kernel's parameters are read at the first step after each :meth:`reset`, so an
        attribute the reward depends on (e.g. a target) may be changed between episodes.
        """
        call = self._reward_call
        if call is None:
            kernel, params = self.reward_kernel()
            # (the state's row view is made once: the integrator updates its y in place)
            call = self._reward_call = (kernel, self._integrator.y.reshape(1, -1),
                                        np.ascontiguousarray(params, np.float64), np.empty(1))
        kernel, y_row, params, out = call
        kernel(y_row, a.reshape(1, -1), params, out)
        return float(out[0])

    # -- to implement ----------------------------------------------------------------------------
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """A start state ``y = (x, z)`` ``(n_x + n_z,)`` drawn with ``rng`` (the env's seeded
        generator)."""
        raise NotImplementedError(f"{type(self).__name__} must implement initial_state(rng)")

    def reward_kernel(self) -> tuple[Callable[..., None], np.ndarray]:
        """The reward, written once for a batch: ``(kernel, params)``.

        ``kernel(Y, A, params, out)`` writes the reward of each row of ``Y`` ``(N, n_x + n_z)``
        (the states after the step) and ``A`` ``(N, n_u)`` (the actions, env units) into
        ``out`` ``(N,)``; ``params`` is a float64 vector of the env's reward parameters. A
        module-level compiled kernel (``@sp_gym._jit.njit``) also runs in the vector env's
        worker processes beside the stepper. The single env calls it with ``N = 1``.
        """
        raise NotImplementedError(
            f"{type(self).__name__} must implement reward_kernel() -> (kernel, params): the "
            "batch reward kernel(Y, A, params, out) (see SlowFastEnv.reward_kernel)")

    def success_batch(self, y: np.ndarray) -> np.ndarray:
        """Task success (``bool`` array ``(N,)``) of each row of ``y`` ``(N, n_x + n_z)``."""
        raise NotImplementedError(
            f"{type(self).__name__} must implement success_batch(Y) -> bool array (N,)")

    def _draw(self, surface: Any) -> None:
        raise NotImplementedError
