r"""A cart on a rail driven by a DC motor, with a wall: a slow-fast system built from the guide.

This file is the code of ``docs/custom_system.md``, block by block (a test checks that the two
agree). The slow state is the cart's position and velocity :math:`x = (p, v)` (m, m/s), the fast
state the motor current :math:`z = I` (A), the input the motor voltage :math:`u = V` (V):

.. math::
    \dot p = v, \qquad m\dot v = K I - b v, \qquad
    \epsilon \dot I = V - R I - K v,

with the inductance :math:`L = \epsilon` (H). The safe set is :math:`p \le p_{max}` (a wall).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from sp_gym._jit import njit
from sp_gym.envs import SlowFastEnv
from sp_gym.registry import register_env
from sp_gym.systems.base import SlowFastSystem, SystemKernels, check_finite_positive

# -- 1. the parameters --------------------------------------------------------------------------

_M, _B, _K, _R, _PMAX, _GAMMA = range(6)  # positions in the packed vector p


@dataclass(frozen=True)
class CartParams:
    """Parameters of the motor-driven cart.

    Attributes:
        m: cart mass (kg).
        b: viscous friction (N s/m).
        K: motor constant (N/A, equal to the back-EMF constant in V s/m).
        R: winding resistance (ohm).
        p_max: position of the wall (m).
        gamma: HOCBF gain of the barrier (1/s).
    """

    m: float = 1.0
    b: float = 0.1
    K: float = 0.5
    R: float = 1.0
    p_max: float = 1.0
    gamma: float = 2.0

    def __post_init__(self) -> None:
        for name in ("m", "K", "R", "gamma"):
            check_finite_positive(name, getattr(self, name))
        check_finite_positive("b", self.b, allow_zero=True)
        if not math.isfinite(self.p_max):
            raise ValueError(f"p_max must be finite, got {self.p_max!r}")

    def pack(self) -> np.ndarray:
        return np.array([self.m, self.b, self.K, self.R, self.p_max, self.gamma])


# -- 2. the seven primitive kernels -------------------------------------------------------------

@njit
def slow(x, z, u, p, out):
    """f(x, z, u): dp/dt = v, dv/dt = (K I - b v) / m."""
    out[0] = x[1]
    out[1] = (p[_K] * z[0] - p[_B] * x[1]) / p[_M]


@njit
def fast(z, x, u, p, out):
    """g(z, x, u) = V - R I - K v (so that eps dI/dt = g)."""
    out[0] = u[0] - p[_R] * z[0] - p[_K] * x[1]


@njit
def z_eq(x, u, p, out):
    """The current at which g = 0: I_eq = (V - K v) / R."""
    out[0] = (u[0] - p[_K] * x[1]) / p[_R]


@njit
def reduced_affine(x, p, f0, G):
    """The reduced model f(x, z_eq(x, V), V) = f0(x) + G(x) V."""
    f0[0] = x[1]
    f0[1] = -(p[_B] + p[_K] * p[_K] / p[_R]) * x[1] / p[_M]
    G[0, 0] = 0.0
    G[1, 0] = p[_K] / (p[_R] * p[_M])


@njit
def constraints(x, p, out, grad):
    """The wall: hbar(x) = p_max - p >= 0, and its gradient."""
    out[0] = p[_PMAX] - x[0]
    grad[0, 0] = -1.0
    grad[0, 1] = 0.0


@njit
def barrier(x, p, grad):
    """The HOCBF h = d(hbar)/dt + gamma hbar = -v + gamma (p_max - p) (relative degree one)."""
    grad[0] = -p[_GAMMA]
    grad[1] = -1.0
    return -x[1] + p[_GAMMA] * (p[_PMAX] - x[0])


@njit
def slow_jac_z(x, p, B):
    """B = df/dz (f is affine in z)."""
    B[0, 0] = 0.0
    B[1, 0] = p[_K] / p[_M]


# -- 3. the system ------------------------------------------------------------------------------

class CartSystem(SlowFastSystem):
    """The DC-motor-driven cart; ``eps`` is the motor inductance L (H)."""

    name: ClassVar[str] = "dc_motor_cart"
    n_x: ClassVar[int] = 2
    n_z: ClassVar[int] = 1
    n_u: ClassVar[int] = 1
    constraint_names: ClassVar[tuple[str, ...]] = ("p<=p_max",)
    kernels: ClassVar[SystemKernels] = SystemKernels(
        slow=slow, fast=fast, z_eq=z_eq, reduced_affine=reduced_affine,
        constraints=constraints, barrier=barrier, slow_jac_z=slow_jac_z,
    )
    default_alpha: ClassVar[float] = 5.0  # alpha(h) = 5 h in the CBF condition

    def __init__(self, params: CartParams | None = None) -> None:
        super().__init__(params if params is not None else CartParams())

    @property
    def fast_diag(self) -> np.ndarray:
        """dg/dz = -R, treated exactly by the integrator."""
        return np.array([-self.params.R])


# -- 4. the environment -------------------------------------------------------------------------

@njit
def cart_reward(Y, A, prm, out):
    """r = -((p - p_target)^2 + w_v v^2 + w_a V^2) for each row; prm = (p_target, w_v, w_a)."""
    for i in range(Y.shape[0]):
        e = Y[i, 0] - prm[0]
        out[i] = -(e * e + prm[1] * Y[i, 1] * Y[i, 1] + prm[2] * A[i, 0] * A[i, 0])


class DCMotorCartEnv(SlowFastEnv):
    """Drive the cart to ``p_target`` (beyond the wall at ``p_max``) with voltage ``V``.

    Observation ``(p, v, I)``; action ``V`` in [-12, 12] V; start ``p ~ U[-0.5, 0]`` at rest.
    """

    def __init__(self, eps: float = 0.01, dt: float = 0.01, substeps: int = 4,
                 p_target: float = 1.2, violation_tol: float = 1e-6,
                 render_mode: str | None = None, **physical: Any) -> None:
        super().__init__(CartSystem(CartParams(**physical)), eps=eps, dt=dt, substeps=substeps,
                         violation_tol=violation_tol, render_mode=render_mode)
        self.p_target = float(p_target)
        self.action_space = spaces.Box(-12.0, 12.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.uniform(-0.5, 0.0), 0.0, 0.0])

    def reward_kernel(self) -> tuple[Any, np.ndarray]:
        return cart_reward, np.array([self.p_target, 0.01, 1e-3])

    def success_batch(self, y: np.ndarray) -> np.ndarray:
        return np.abs(y[:, 0] - min(self.p_target, self.system.params.p_max)) < 0.05


# -- 5. one registry call -----------------------------------------------------------------------

ENV_ID = "my_lab/DCMotorCart-v0"
register_env(ENV_ID, entry_point=f"{__name__}:DCMotorCartEnv",
             system=f"{__name__}:CartSystem", max_episode_steps=500)


# -- 6. use it ----------------------------------------------------------------------------------

if __name__ == "__main__":
    import gymnasium as gym

    from sp_gym.wrappers import CBFSafetyFilter, SafetyMonitor

    for filtered in (False, True):
        env = gym.make(ENV_ID, eps=0.01)
        if filtered:
            env = CBFSafetyFilter(env, method="qp")  # re-evaluated at every integrator stage
        env = SafetyMonitor(env)
        env.reset(seed=0)
        done = False
        while not done:  # full voltage towards the target, beyond the wall
            _, _, terminated, truncated, info = env.step(np.array([12.0], dtype=np.float32))
            done = terminated or truncated
        print(f"filtered={filtered}: violated the wall: {info['safety/violation']}, "
              f"min margin {info['safety/min_margin']:.4f} m")
