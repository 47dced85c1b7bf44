"""``sp_gym/PlantOptimizer-v0``: a plant driven by a primal-dual optimisation algorithm."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from sp_gym.envs.base import SlowFastEnv, quadratic_reward_kernel
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import DEFAULT_ATOL, DEFAULT_RTOL
from sp_gym.systems.base import check_finite_positive, replace_params
from sp_gym.systems.optimizer import PlantOptimizerSystem, PlantParams

OPTIMIZERS = ("primal_dual", "exact")


class PlantOptimizerEnv(SlowFastEnv):
    """An integrator plant whose input is computed online by a primal-dual CBF-QP flow.

    ## Description

    The plant :math:`\\dot x = u` must stay in :math:`[0, 10]`. The action is the *desired*
    input :math:`\\pi_{des}`; the fast system :math:`z = (u, \\lambda)` is the primal-dual
    gradient flow of the CBF-QP :math:`\\min (u - \\pi_{des})^2` s.t.
    :math:`h'(x)u + \\gamma h(x) - \\eta \\ge 0`, running ``1/eps`` times faster than the plant
    (see :mod:`sp_gym.systems.optimizer`). The fast system *is* the safety filter: small ``eps``
    tracks the exact CBF-QP, large ``eps`` lags and violates. ``optimizer="exact"`` replaces the
    flow by the exact CBF-QP solution (the ``eps -> 0`` limit, the paper's baseline). The task
    asks for :math:`x` to reach ``x_target = -2``, outside the safe set.

    ## Action Space

    | Num | Action     | Min | Max | Unit |
    |-----|------------|-----|-----|------|
    | 0   | pi_des     | -10 | 10  | 1/s  |

    ## Observation Space

    | Num | Observation               |
    |-----|---------------------------|
    | 0   | plant state x             |
    | 1   | optimiser's input u       |
    | 2   | multiplier lambda (>= 0)  |

    ## Rewards

    :math:`r = -(0.01 (x - x_{target})^2 + 0.001 a^2)`.

    ## Starting State

    :math:`x = 4 + U[-n, n]` (``n = init_noise``), :math:`z = (-3, 0)` (the paper's
    :math:`z(0) = (\\pi_{des}, 0)` with :math:`\\pi_{des} = -3`). With ``optimizer="exact"``
    ``z`` is the QP solution. ``reset(options={"state": [x, u, lambda]})`` sets it exactly.

    ## Episode End

    Non-finite state only; 1000 steps (10 s) via ``max_episode_steps``.

    ## Arguments

    | Argument        | Default          | Meaning                                           |
    |-----------------|------------------|---------------------------------------------------|
    | ``eps``         | ``0.05``         | time constant of the optimiser (s)                |
    | ``optimizer``   | ``"primal_dual"``| or ``"exact"`` (CBF-QP; requires eps 0 or unset) |
    | ``dt``          | ``0.01``         | control period (s)                                |
    | ``substeps``    | ``2``            | minimal ETDRK4 sub-steps (more for small eps)    |
    | ``x_target``    | ``-2.0``         | target of the task reward                         |
    | ``init_noise``  | ``0.1``          | half-width of the initial x noise                 |
    | ``violation_tol`` | ``1e-6``       | a violation is ``hbar < -violation_tol``          |
    | ``rtol``, ``atol`` | ``1e-6``, ``1e-8`` | adaptive sub-step tolerances under a stage   |
    |                 |                  | feedback law (``set_feedback``)                   |
    | ``render_mode`` | ``None``         | ``"human"`` or ``"rgb_array"``                   |
    | ``**physical``  |                  | fields of ``PlantParams`` (gamma, eta, rho, ...)  |

    ## Version History

    * v0: initial version.
    """

    #: The action is the optimiser's *desired* input; its fast system is itself the filter.
    supports_cbf_filter: ClassVar[bool] = False

    def __init__(
        self,
        eps: float | None = None,
        optimizer: str = "primal_dual",
        dt: float = 0.01,
        substeps: int = 2,
        x_target: float = -2.0,
        init_noise: float = 0.1,
        violation_tol: float = 1e-6,
        render_mode: str | None = None,
        rtol: float = DEFAULT_RTOL,
        atol: float = DEFAULT_ATOL,
        params: PlantParams | None = None,
        **physical: Any,
    ) -> None:
        if optimizer not in OPTIMIZERS:
            raise InvalidParameterError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
        if optimizer == "exact":
            if eps not in (None, 0, 0.0):
                raise InvalidParameterError(
                    'optimizer="exact" is the eps -> 0 limit; leave eps unset or 0, '
                    f'got eps={eps!r}'
                )
            eps = 0.0
        elif eps is None:
            eps = 0.05
        base = params if params is not None else PlantParams()
        if not isinstance(base, PlantParams):
            raise TypeError(f"params must be a PlantParams, got {type(base)!r}")
        system = PlantOptimizerSystem(replace_params(base, physical, "PlantOptimizerEnv"))
        super().__init__(system, eps=eps, dt=dt, substeps=substeps,
                         violation_tol=violation_tol, render_mode=render_mode, rtol=rtol,
                         atol=atol)
        self.optimizer = optimizer
        self.x_target = float(x_target)
        if not np.isfinite(self.x_target):
            raise InvalidParameterError(f"x_target must be finite, got {x_target!r}")
        self.init_noise = check_finite_positive("init_noise", init_noise, allow_zero=True)
        self.action_space = spaces.Box(-10.0, 10.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        n = self.init_noise
        return np.array([4.0 + (rng.uniform(-n, n) if n > 0 else 0.0), -3.0, 0.0])

    def prepare_state(self, y: np.ndarray, eps: float) -> np.ndarray:
        if eps == 0.0:  # the reduced model: z is the QP's KKT point for pi_des = u(0)
            y = y.copy()
            system = self.system
            assert isinstance(system, PlantOptimizerSystem)
            y[1:] = system.qp_solution(y[0], y[1])
        return y

    #: reward weights ``(w_e, w_a)``: ``r = -(w_e (x - x_target)^2 + w_a a^2)``
    _REWARD_WEIGHTS = (0.01, 0.001)

    def reward_kernel(self) -> tuple[Callable[..., None], np.ndarray]:
        return quadratic_reward_kernel, np.array([self.x_target, *self._REWARD_WEIGHTS])

    def success_batch(self, y: np.ndarray) -> np.ndarray:
        """``x`` within 0.5 of the reachable point nearest the target,
        ``clip(x_target, x_lo, x_hi)``."""
        prm = self.system.params
        return np.abs(y[:, 0] - np.clip(self.x_target, prm.x_lo, prm.x_hi)) < 0.5

    def check_eps_allowed(self, eps: float) -> None:
        if self.optimizer == "exact" and eps != 0.0:
            raise InvalidParameterError(
                f'optimizer="exact" is the eps -> 0 limit; cannot set eps={eps!r}')

    def _draw(self, surface: Any) -> None:
        from sp_gym.envs.rendering import draw_interval

        prm = self.system.params
        x, u, _lam = self._integrator.y
        width = prm.x_hi - prm.x_lo
        draw_interval(surface, float(x), prm.x_lo, prm.x_hi,
                      (prm.x_lo - 0.3 * width, prm.x_hi + 0.3 * width),
                      unsafe=bool(x < prm.x_lo or x > prm.x_hi), target=self.x_target)
