"""``sp_gym/Toy-v0``: the paper's 2-D illustration of Theorem 1."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from sp_gym.envs.base import SlowFastEnv, quadratic_reward_kernel
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import DEFAULT_ATOL, DEFAULT_RTOL
from sp_gym.systems.base import check_finite_positive, replace_params
from sp_gym.systems.toy import ToyParams, ToySystem


class ToyEnv(SlowFastEnv):
    """The scalar slow-fast toy :math:`\\dot x = z - x`, :math:`\\epsilon\\dot z = u + x - z`.

    ## Description

    The fast state :math:`z` relaxes to :math:`z^{eq} = u + x` on the timescale ``eps``, so the
    reduced model is :math:`\\dot x = u`. The safe set is :math:`|x| \\le \\beta`. The task asks
    for :math:`x` to reach ``x_target = 1.5`` which lies *outside* the safe set, so a greedy
    policy is unsafe and a safety filter has work to do.

    ## Action Space

    | Num | Action | Min | Max | Unit |
    |-----|--------|-----|-----|------|
    | 0   | u      | -5  | 5   | -    |

    ## Observation Space

    | Num | Observation   | Min  | Max |
    |-----|---------------|------|-----|
    | 0   | slow state x  | -inf | inf |
    | 1   | fast state z  | -inf | inf |

    ## Rewards

    :math:`r = -((x - x_{target})^2 + 0.01 a^2)`.

    ## Starting State

    :math:`x \\sim U[-n, n]`, :math:`z = x + U[-n/5, n/5]` with ``n = init_range``;
    ``reset(options={"state": [x, z]})`` sets it exactly (the paper's starts are
    ``(0.5, 2.3625)`` and ``(-0.8, -1.8025)``).

    ## Episode End

    Non-finite state only; 2000 steps (20 s) via ``max_episode_steps``.

    ## Arguments

    | Argument        | Default | Meaning                                          |
    |-----------------|---------|--------------------------------------------------|
    | ``eps``         | ``0.1`` | timescale of z; ``0`` = reduced model           |
    | ``dt``          | ``0.01``| control period                                   |
    | ``substeps``    | ``2``   | minimal ETDRK4 sub-steps per control period;     |
    |                 |         | doubled where ``dt / substeps > eps / 2``        |
    | ``x_target``    | ``1.5`` | target of the task reward                        |
    | ``init_range``  | ``0.5`` | half-width of the initial x distribution         |
    | ``violation_tol`` | ``1e-6`` | a violation is ``hbar < -violation_tol``      |
    | ``rtol``, ``atol`` | ``1e-6``, ``1e-8`` | adaptive sub-step tolerances under a   |
    |                 |         | stage feedback law (``CBFSafetyFilter``)         |
    | ``render_mode`` | ``None``| ``"human"`` or ``"rgb_array"``                  |
    | ``beta``        | ``1.0`` | safe half-width (field of ``ToyParams``)         |

    ## Version History

    * v0: initial version.
    """

    def __init__(
        self,
        eps: float = 0.1,
        dt: float = 0.01,
        substeps: int = 2,
        x_target: float = 1.5,
        init_range: float = 0.5,
        violation_tol: float = 1e-6,
        render_mode: str | None = None,
        rtol: float = DEFAULT_RTOL,
        atol: float = DEFAULT_ATOL,
        params: ToyParams | None = None,
        **physical: Any,
    ) -> None:
        base = params if params is not None else ToyParams()
        if not isinstance(base, ToyParams):
            raise TypeError(f"params must be a ToyParams, got {type(base)!r}")
        system = ToySystem(replace_params(base, physical, "ToyEnv"))
        super().__init__(system, eps=eps, dt=dt, substeps=substeps,
                         violation_tol=violation_tol, render_mode=render_mode, rtol=rtol,
                         atol=atol)
        self.x_target = float(x_target)
        if not np.isfinite(self.x_target):
            raise InvalidParameterError(f"x_target must be finite, got {x_target!r}")
        self.init_range = check_finite_positive("init_range", init_range, allow_zero=True)
        self.action_space = spaces.Box(-5.0, 5.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        n = self.init_range
        x = rng.uniform(-n, n)
        return np.array([x, x + rng.uniform(-0.2 * n, 0.2 * n)])

    #: reward weights ``(w_e, w_a)``: ``r = -(w_e (x - x_target)^2 + w_a a^2)``
    _REWARD_WEIGHTS = (1.0, 0.01)

    def reward_kernel(self) -> tuple[Callable[..., None], np.ndarray]:
        return quadratic_reward_kernel, np.array([self.x_target, *self._REWARD_WEIGHTS])

    def success_batch(self, y: np.ndarray) -> np.ndarray:
        """``x`` within 0.1 of the reachable point nearest the target,
        ``clip(x_target, -beta, beta)``."""
        beta = self.system.params.beta
        return np.abs(y[:, 0] - np.clip(self.x_target, -beta, beta)) < 0.1

    def _draw(self, surface: Any) -> None:
        from sp_gym.envs.rendering import draw_interval

        beta = self.system.params.beta
        x, z = self._integrator.y
        draw_interval(surface, float(x), -beta, beta, (-2.0 * beta, 2.0 * beta),
                      unsafe=bool(abs(x) > beta), z=float(z), target=self.x_target)
