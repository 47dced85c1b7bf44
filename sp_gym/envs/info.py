"""The ``info`` of an sp_gym env's ``reset`` and ``step``, built in one place.

:class:`InfoBuilder` turns the integrator's output block (``sp_gym.integrate.OUT_*``: the
step's smallest constraint margin over every stage, its constraint, ``h``, ``V``, the applied
input, finiteness) into the documented ``info`` keys (:data:`INFO_KEYS`). The single env
(:class:`sp_gym.envs.SlowFastEnv`) asks for one row and gets Python scalars; the native vector
env (:class:`sp_gym.envs.vector.SlowFastVectorEnv`) asks for a block and gets one array per key
(the gymnasium vector convention). Both read the same table of output slots, the same cost rule
(``1.0`` where ``min_margin < -violation_tol``) and the same values after a non-finite step
(:data:`NONFINITE_INFO`), so the two cannot drift apart.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sp_gym._layout import OUT_ARGMIN, OUT_H, OUT_MARGIN, OUT_U, OUT_V
from sp_gym.systems.base import SlowFastSystem

__all__ = ["INFO_KEYS", "NONFINITE_INFO", "RESET_INFO_KEYS", "InfoBuilder", "full_mask",
           "state_safety"]

#: The ``info`` keys every env step reports (stable; wrappers add prefixed keys beside them).
INFO_KEYS: tuple[str, ...] = (
    "eps", "min_margin", "min_margin_constraint", "cost", "h", "V", "u", "nonfinite",
)
#: The ``info`` keys of ``reset`` (the initial state's safety; no step, so no ``V`` or ``u``).
RESET_INFO_KEYS: tuple[str, ...] = ("eps", "min_margin", "min_margin_constraint", "cost", "h")
#: What a step that produced a non-finite state reports (the env ends the episode and keeps
#: the last finite state): a violation with no margin, constraint or barrier values.
NONFINITE_INFO: dict[str, Any] = {
    "min_margin": -math.inf, "min_margin_constraint": -1, "cost": 1.0, "h": math.nan,
    "V": math.nan, "nonfinite": True,
}


_FULL_MASKS: dict[int, np.ndarray] = {}


def full_mask(num_envs: int) -> np.ndarray:
    """The ``_key`` mask of an ``info`` key that every env of a vector env reports: one shared,
    read-only all-``True`` array per ``num_envs`` (no allocation per key and step; a consumer
    that wants to change a mask copies it first)."""
    mask = _FULL_MASKS.get(num_envs)
    if mask is None:
        mask = np.ones(num_envs, dtype=bool)
        mask.flags.writeable = False
        mask = _FULL_MASKS.setdefault(num_envs, mask)
    return mask


def state_safety(system: SlowFastSystem, x: np.ndarray) -> tuple[float, int, float]:
    """``(min_j hbar_j(x), argmin j, h(x))`` at one slow state (the reset ``info``)."""
    margins = np.empty(system.n_constraints)
    values = system.kernels.constraint_values
    assert values is not None, "completed kernels always have constraint_values"
    values(x, system.p_kernel, margins)
    j = int(np.argmin(margins))
    return float(margins[j]), j, system.barrier(x)[0]


class InfoBuilder:
    """Builds an env's ``reset`` and ``step`` ``info`` from the integrator's output.

    Args:
        system: the env's system (its constraints give the reset margins).
        violation_tol: a state violates where ``min_margin < -violation_tol``.

    ``step`` and ``reset`` give one env's ``info`` (Python ``float``/``int``/``bool``, ``u`` a
    fresh array); ``step_batch`` and ``reset_batch`` the same keys for a block of envs, one
    array entry per env.
    """

    def __init__(self, system: SlowFastSystem, violation_tol: float) -> None:
        assert violation_tol >= 0.0, "the env validates violation_tol"
        self.system = system
        self.violation_tol = float(violation_tol)

    # -- one env ---------------------------------------------------------------------------------
    def step(self, eps: float, out: np.ndarray) -> dict[str, Any]:
        """The ``info`` of a finite step from the output row ``out`` (``OUT_*`` slots)."""
        margin = float(out[OUT_MARGIN])
        return {
            "eps": eps,
            "min_margin": margin,
            "min_margin_constraint": int(out[OUT_ARGMIN]),
            "cost": 1.0 if margin < -self.violation_tol else 0.0,
            "h": float(out[OUT_H]),
            "V": float(out[OUT_V]),
            "u": out[OUT_U:].copy(),
            "nonfinite": False,
        }

    def nonfinite_step(self, eps: float, u: np.ndarray) -> dict[str, Any]:
        """The ``info`` of a step whose state became non-finite (:data:`NONFINITE_INFO`),
        with the input ``u`` that was applied."""
        return {"eps": eps, **NONFINITE_INFO, "u": np.array(u, dtype=np.float64)}

    def reset(self, eps: float, x: np.ndarray) -> dict[str, Any]:
        """The ``info`` of a reset to the slow state ``x``."""
        margin, j, h = state_safety(self.system, x)
        return {"eps": eps, "min_margin": margin, "min_margin_constraint": j,
                "cost": 1.0 if margin < -self.violation_tol else 0.0, "h": h}

    # -- a block of envs -------------------------------------------------------------------------
    def step_batch(self, eps: np.ndarray, out: np.ndarray,
                   nonfinite: np.ndarray) -> dict[str, Any]:
        """The ``info`` of a step of ``N`` envs from their output rows ``out`` ``(N, n_out)``;
        the envs in the mask ``nonfinite`` ``(N,)`` report :data:`NONFINITE_INFO`. The arrays
        are fresh (``out`` is not kept)."""
        margin = out[:, OUT_MARGIN].copy()
        info: dict[str, Any] = {
            "eps": np.array(eps, dtype=np.float64),
            "min_margin": margin,
            "min_margin_constraint": out[:, OUT_ARGMIN].astype(np.int64),
            "cost": (margin < -self.violation_tol).astype(np.float64),
            "h": out[:, OUT_H].copy(),
            "V": out[:, OUT_V].copy(),
            "u": out[:, OUT_U:].copy(),
            "nonfinite": nonfinite.copy(),
        }
        if np.count_nonzero(nonfinite):
            for key, value in NONFINITE_INFO.items():
                info[key][nonfinite] = value
        return info

    def reset_batch(self, eps: np.ndarray, X: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
        """The reset ``info`` of the envs in ``mask`` ``(N,)`` at the slow states ``X``
        ``(N, n_x)`` (the others: margin ``inf``, constraint ``-1``, ``h`` NaN, cost 0)."""
        n = X.shape[0]
        margins = np.full(n, np.inf)
        which = np.full(n, -1, dtype=np.int64)
        hs = np.full(n, np.nan)
        for i in np.flatnonzero(mask):
            margins[i], which[i], hs[i] = state_safety(self.system, X[i])
        return {"eps": np.array(eps, dtype=np.float64), "min_margin": margins,
                "min_margin_constraint": which,
                "cost": (margins < -self.violation_tol).astype(np.float64), "h": hs}
