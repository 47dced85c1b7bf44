"""``sp_gym/ArmMotor-v0``: the 2-DoF arm with DC-motor dynamics (``eps`` = inductance)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from sp_gym._jit import njit
from sp_gym.envs.base import SlowFastEnv
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import DEFAULT_ATOL, DEFAULT_RTOL
from sp_gym.systems.arm import ArmParams, ArmSystem
from sp_gym.systems.base import check_finite_positive, check_float_array, replace_params

#: Redraws of an unsafe start before :meth:`ArmMotorEnv.reset` gives up.
_MAX_START_DRAWS = 1000


@njit
def _reward_batch_kernel(y, a, prm, out):
    """The arm's reward (see :class:`ArmMotorEnv`, Rewards) of each row of ``y`` ``(N, 6)`` and
    ``a`` ``(N, 2)`` into ``out`` ``(N,)``; the single env calls it with ``N = 1``.

    ``prm = (q_target_1, q_target_2, target_bonus, 1 / (2 sigma^2), w_omega, w_action)``.
    """
    qt0, qt1, bonus, inv_2sigma_sq = prm[0], prm[1], prm[2], prm[3]
    w_omega, w_action = prm[4], prm[5]
    for i in range(y.shape[0]):
        e1, e2 = y[i, 0] - qt0, y[i, 1] - qt1
        e_sq = e1 * e1 + e2 * e2
        out[i] = (bonus * math.exp(-e_sq * inv_2sigma_sq)
                  - (e_sq + w_omega * (y[i, 2] * y[i, 2] + y[i, 3] * y[i, 3])
                     + w_action * (a[i, 0] * a[i, 0] + a[i, 1] * a[i, 1])))


def _start_widths(name: str, value: Any) -> tuple[float, float]:
    """``value`` (a number or two numbers, rad, each finite and >= 0) as ``(n1, n2)``;
    :class:`InvalidParameterError` naming ``name`` otherwise."""
    widths = [value, value] if np.ndim(value) == 0 else list(np.ravel(value))
    if len(widths) != 2:
        raise InvalidParameterError(f"{name} must be a number or two numbers (rad), got {value!r}")
    n1, n2 = (check_finite_positive(name, v, allow_zero=True) for v in widths)
    return n1, n2


class ArmMotorEnv(SlowFastEnv):
    """A planar two-link arm in the vertical plane whose joints are driven by DC motors.

    ## Description

    The mechanical part (slow, :math:`x = (q, \\omega)`) is the standard two-link arm with
    gravity and joint damping; each joint is driven by a DC motor whose current (fast,
    :math:`z = I`) obeys :math:`L\\dot I = V - RI - K_\\omega\\omega`. The inductance
    :math:`L = \\epsilon` sets the timescale separation: as ``eps -> 0`` the currents follow
    :math:`I_{eq} = R^{-1}(V - K_\\omega\\omega)` instantly and the arm obeys the reduced model of
    the paper's eq. (9). ``eps = 0`` *is* that reduced model. The workspace holds five circular
    obstacles and the joints have limits; the task is to swing from hanging at rest
    (:math:`q = 0`) to :math:`q_{target} = (180^\\circ, 0)` without touching either. Parameters
    are the paper's Table I (see :class:`sp_gym.systems.arm.ArmParams`).

    ## Action Space

    ``Box(-60, 60, (2,), float32)``: the motor voltages.

    | Num | Action        | Min | Max | Unit |
    |-----|---------------|-----|-----|------|
    | 0   | voltage V1    | -60 | 60  | V    |
    | 1   | voltage V2    | -60 | 60  | V    |

    The action is applied as given (not clipped; SB3 clips to the box). Under a stage feedback
    law (e.g. the safety filter) the action is the law's nominal input.

    ## Observation Space

    ``Box(-inf, inf, (6,), float32)``:

    | Num | Observation             | Unit  |
    |-----|-------------------------|-------|
    | 0   | joint angle q1          | rad   |
    | 1   | joint angle q2          | rad   |
    | 2   | joint velocity w1       | rad/s |
    | 3   | joint velocity w2       | rad/s |
    | 4   | motor current I1        | A     |
    | 5   | motor current I2        | A     |

    With ``eps = 0`` the currents are the algebraic :math:`I_{eq}(x, V)`.

    ## Rewards

    :math:`r = -(\\|q - q_{target}\\|^2 + w_\\omega\\|\\omega\\|^2 + w_a\\|a\\|^2)
    + c\\,\\exp(-\\|q - q_{target}\\|^2 / 2\\sigma^2)` per step, with
    :math:`(w_\\omega, w_a) =` ``reward_weights`` (default ``(0.5, 1e-3)``, :math:`a` in volts),
    :math:`c =` ``target_bonus`` (default 2) and :math:`\\sigma =` ``bonus_width`` (default
    :math:`10^\\circ`). The bonus makes the last few degrees worth something: with the quadratic
    term alone, resting 10 degrees off the target costs only 0.03 per step, and PPO policies
    learn to balance there (or to lean on the joint limit) instead of at the target.
    Safety is not in the reward: ``info["cost"]`` flags violations (safety-gymnasium
    convention) and the safety wrappers handle the rest.

    ## Starting State

    At rest, :math:`q_1 \\sim U[0, n_1]`, :math:`q_2 \\sim U[-n_2, n_2]` with
    ``init_noise = n`` or ``(n1, n2)`` (rad; :math:`q_1 \\ge 0` keeps the start inside the joint
    limit), :math:`\\omega = 0`, :math:`I = 0`. Draws that violate a constraint (a wide
    ``init_noise`` reaches the obstacles and the joint limits) are redrawn, so every start is
    safe; e.g. ``init_noise=(3.1, 1.3)`` starts anywhere in the safe part of the swing, the
    exploration that learned swing-ups need. ``reset(options={"state": [q1, q2, w1, w2, I1,
    I2]})`` sets an exact state (the paper's experiment starts at all zeros).

    A mixture of two start distributions: with ``wide_start_prob = p > 0`` each episode first
    draws :math:`u \\sim U[0, 1)` from the env's generator and starts from the widths
    ``wide_init_noise`` where :math:`u < p`, from ``init_noise`` otherwise (unsafe draws are
    redrawn from the same component). Training on such a mixture keeps the hanging start the
    task begins from in every batch while the wide starts show the learner the target;
    ``p = 0`` (the default) draws nothing extra, so seeded starts are those of ``init_noise``
    alone.

    ## Episode End

    Never terminates on its own except when the state becomes non-finite (``info["nonfinite"]``).
    Truncation at 1000 steps (10 s) comes from ``max_episode_steps`` at registration.

    ## Arguments

    | Argument        | Default        | Meaning                                                |
    |-----------------|----------------|--------------------------------------------------------|
    | ``eps``         | ``0.005``      | inductance L (H); ``0`` = reduced model                |
    | ``dt``          | ``0.01``       | control period (s)                                     |
    | ``substeps``    | ``5``          | minimal ETDRK4 sub-steps per control period; doubled   |
    |                 |                | where the sub-step exceeds 1.25 motor time constants   |
    |                 |                | (eps < 9.6e-4 at the defaults; DESIGN 3)               |
    | ``q_target``    | ``(pi, 0)``    | target joint angles (rad)                              |
    | ``init_noise``  | ``0.01``       | width of the initial angle noise, or ``(n1, n2)`` (rad) |
    | ``wide_start_prob`` | ``0.0``    | probability of an episode starting from                |
    |                 |                | ``wide_init_noise`` instead (Starting State)           |
    | ``wide_init_noise`` | ``(3.1, 1.3)`` | widths of those wide starts, as ``init_noise``     |
    | ``reward_weights`` | ``(0.5, 1e-3)`` | weights of ``|w|^2`` and ``|a|^2`` in the reward  |
    | ``target_bonus`` | ``2.0``       | height :math:`c` of the Gaussian bonus at the target   |
    | ``bonus_width`` | ``10 deg``     | its width :math:`\\sigma` (rad)                         |
    | ``violation_tol`` | ``1e-6``     | a violation is ``hbar_j < -violation_tol``             |
    | ``rtol``, ``atol`` | ``1e-6``, ``1e-8`` | tolerances of the adaptive sub-steps under a     |
    |                 |                | stage feedback law (``CBFSafetyFilter``); see the      |
    |                 |                | README on the filtered loop's accuracy                 |
    | ``render_mode`` | ``None``       | ``"human"`` or ``"rgb_array"``                         |
    | ``params``      | ``ArmParams()``| all physical/barrier parameters at once                |
    | ``**physical``  |                | any field of ``ArmParams`` (``m``, ``R``, ``K_I``, ...)|

    ```python
    import gymnasium as gym, sp_gym
    env = gym.make("sp_gym/ArmMotor-v0", eps=1e-3, R=0.6)
    ```

    ## Version History

    * v0: initial version (quadratic tracking reward plus a Gaussian target bonus).
    """

    def __init__(
        self,
        eps: float = 0.005,
        dt: float = 0.01,
        substeps: int = 5,
        q_target: Any = (math.pi, 0.0),
        init_noise: Any = 0.01,
        wide_start_prob: float = 0.0,
        wide_init_noise: Any = (3.1, 1.3),
        reward_weights: Any = (0.5, 1e-3),
        target_bonus: float = 2.0,
        bonus_width: float = math.radians(10.0),
        violation_tol: float = 1e-6,
        render_mode: str | None = None,
        rtol: float = DEFAULT_RTOL,
        atol: float = DEFAULT_ATOL,
        params: ArmParams | None = None,
        **physical: Any,
    ) -> None:
        base = params if params is not None else ArmParams()
        if not isinstance(base, ArmParams):
            raise TypeError(f"params must be an ArmParams, got {type(base)!r}")
        system = ArmSystem(replace_params(base, physical, "ArmMotorEnv"))
        super().__init__(system, eps=eps, dt=dt, substeps=substeps,
                         violation_tol=violation_tol, render_mode=render_mode, rtol=rtol,
                         atol=atol)
        self.q_target = check_float_array("q_target", q_target, (2,), "two finite angles (rad)")
        self.init_noise = _start_widths("init_noise", init_noise)
        self.wide_init_noise = _start_widths("wide_init_noise", wide_init_noise)
        p = check_finite_positive("wide_start_prob", wide_start_prob, allow_zero=True)
        if p > 1.0:
            raise InvalidParameterError(
                f"wide_start_prob is a probability and must lie in [0, 1], got {wide_start_prob!r}")
        self.wide_start_prob = p
        try:
            w_w, w_a = (float(v) for v in reward_weights)
        except (TypeError, ValueError):
            raise InvalidParameterError(
                "reward_weights must be two numbers (velocity, effort), "
                f"got {reward_weights!r}") from None
        self.w_omega = check_finite_positive("reward_weights[0]", w_w, allow_zero=True)
        self.w_action = check_finite_positive("reward_weights[1]", w_a, allow_zero=True)
        self.target_bonus = check_finite_positive("target_bonus", target_bonus, allow_zero=True)
        self.bonus_width = check_finite_positive("bonus_width", bonus_width)
        self._inv_2sigma_sq = 1.0 / (2.0 * self.bonus_width ** 2)
        self.action_space = spaces.Box(-60.0, 60.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """A safe start at rest drawn with ``rng`` (see Starting State): from ``init_noise``,
        or with probability ``wide_start_prob`` from ``wide_init_noise``."""
        n1, n2 = self.init_noise
        if self.wide_start_prob > 0.0 and rng.random() < self.wide_start_prob:
            n1, n2 = self.wide_init_noise
        y = np.zeros(6)
        margins = np.empty(self.system.n_constraints)
        values = self.system.kernels.constraint_values
        assert values is not None, "completed kernels always have constraint_values"
        for _ in range(_MAX_START_DRAWS):
            y[0] = rng.uniform(0.0, n1) if n1 > 0 else 0.0
            y[1] = rng.uniform(-n2, n2) if n2 > 0 else 0.0
            values(y[:4], self.system.p_kernel, margins)
            if margins.min() >= 0.0:
                return y
        raise InvalidParameterError(
            f"no safe start in {_MAX_START_DRAWS} draws with widths {(n1, n2)} (init_noise="
            f"{self.init_noise}, wide_init_noise={self.wide_init_noise}, wide_start_prob="
            f"{self.wide_start_prob}); narrow them (the safe set is the joint box minus the "
            "obstacles)")

    def reward_kernel(self) -> tuple[Callable[..., None], np.ndarray]:
        prm = np.array([self.q_target[0], self.q_target[1], self.target_bonus,
                        self._inv_2sigma_sq, self.w_omega, self.w_action], dtype=np.float64)
        return _reward_batch_kernel, prm

    def success_batch(self, y: np.ndarray) -> np.ndarray:
        """Angle error :math:`\\|q - q_{target}\\| < 5^\\circ`."""
        return np.hypot(y[:, 0] - self.q_target[0], y[:, 1] - self.q_target[1]) < math.radians(5.0)

    def distance_to_target(self) -> float:
        """:math:`\\|q - q_{target}\\|` (rad)."""
        y = self._integrator.y
        return float(math.hypot(y[0] - self.q_target[0], y[1] - self.q_target[1]))

    def _draw(self, surface: Any) -> None:
        from sp_gym.envs.rendering import draw_arm

        prm = self.system.params
        draw_arm(surface, self._integrator.x[:2], prm.l, np.asarray(prm.obstacle_centres, float),
                 prm.obstacle_radius, self.q_target,
                 unsafe=bool(self._last_info.get("cost", 0.0) > 0.0))
