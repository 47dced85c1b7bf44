"""Sweeps over ``eps``: closed-loop simulation, critical ``eps`` by bisection, Wilson intervals."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import (
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    N_STATS,
    OUT_ARGMIN,
    OUT_H,
    OUT_MARGIN,
    OUT_V,
    Feedback,
    Integrator,
    fast_offset_energy,
)
from sp_gym.systems.base import SlowFastSystem


@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run sampled at the control period.

    Attributes:
        t: ``(K+1,)`` times (s). y: ``(K+1, n_x + n_z)`` states. u: ``(K+1, n_u)`` applied inputs
        (``u[0]`` at the start). margin: ``(K,)`` minimum constraint margin over all integrator
        stages of each step; argmin: ``(K,)`` which constraint. h, V: ``(K+1,)`` barrier and
        composite barrier at the samples (``V[0]`` at the initial state).
        finite: whether the state stayed finite.
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    margin: np.ndarray
    argmin: np.ndarray
    h: np.ndarray
    V: np.ndarray
    finite: bool

    @property
    def min_margin(self) -> float:
        return float(self.margin.min()) if self.margin.size else math.inf

    @property
    def min_margin_index(self) -> int:
        return int(self.argmin[int(np.argmin(self.margin))]) if self.margin.size else -1

    @property
    def min_margin_time(self) -> float:
        return float(self.t[1 + int(np.argmin(self.margin))]) if self.margin.size else 0.0

    def safe(self, tol: float = 1e-6) -> bool:
        """No constraint below ``-tol`` at any integrator stage (and the state stayed finite)."""
        return self.finite and self.min_margin >= -tol


def simulate(system: SlowFastSystem, eps: float, feedback: Feedback, y0: ArrayLike,
             horizon: float, dt: float = 0.01, substeps: int = 4,
             action: ArrayLike | None = None, rtol: float = DEFAULT_RTOL,
             atol: float = DEFAULT_ATOL, stop_below: float | None = None) -> Trajectory:
    """Run the closed loop ``u = feedback(x, z, action)`` of the *full* system for ``horizon``.

    ``eps = 0`` runs the reduced model. ``action`` (default zeros) is held constant; the
    feedback law is evaluated at every integrator stage, with adaptive sub-steps of tolerance
    ``rtol``/``atol``.

    ``stop_below`` ends the run after the first step whose smallest constraint margin is below
    it (the trajectory then ends there, shorter than ``horizon``): ``stop_below=-tol`` answers
    "does this run violate?" (``not safe(tol)``) exactly as the whole run would, sooner.
    """
    if stop_below is not None and not math.isfinite(stop_below):
        raise InvalidParameterError(
            f"simulate: stop_below must be finite or None, got {stop_below!r}")
    it = Integrator(system, eps, dt, substeps, feedback, rtol=rtol, atol=atol)
    it.y[:] = np.asarray(y0, dtype=np.float64)
    a = (np.zeros(system.n_u) if action is None
         else np.ascontiguousarray(action, dtype=np.float64))
    n = int(round(horizon / dt))
    t = dt * np.arange(n + 1)
    ys = np.empty((n + 1, it.y.shape[0]))
    us = np.empty((n + 1, system.n_u))
    margin = np.empty(n)
    argmin = np.empty(n, dtype=np.int64)
    hs = np.empty(n + 1)
    vs = np.empty(n + 1)
    # initial sample: the feedback at the initial state and V(x0, z0)
    h0, v0, u0 = initial_values(system, feedback, it.y, a)
    ys[0], us[0], hs[0], vs[0] = it.y, u0, h0, v0
    if eps == 0.0:  # reduced model: z is algebraic from the start
        it.y[system.n_x:] = system.z_eq(it.y[: system.n_x], u0)
        ys[0] = it.y
    done = 0  # completed steps
    finite = True
    for k in range(n):
        if not it.step(a):
            finite = False
            break
        out = it.out
        ys[k + 1] = it.y
        us[k + 1] = it.u
        margin[k] = out[OUT_MARGIN]
        argmin[k] = int(out[OUT_ARGMIN])
        hs[k + 1] = out[OUT_H]
        vs[k + 1] = out[OUT_V]
        done = k + 1
        if stop_below is not None and margin[k] < stop_below:
            break
    m = done
    return Trajectory(t[: m + 1], ys[: m + 1], us[: m + 1], margin[:m], argmin[:m], hs[: m + 1],
                      vs[: m + 1], finite)


def initial_values(system: SlowFastSystem, feedback: Feedback, y: np.ndarray, a: np.ndarray
                   ) -> tuple[float, float, np.ndarray]:
    """``(h(x0), V(x0, z0), u0)`` with ``u0 = feedback(x0, z0, a)``.

    ``V`` as the steppers compute it at the end of a step (:func:`fast_offset_energy`).
    """
    x, z = y[: system.n_x], y[system.n_x:]
    u = np.empty(system.n_u)
    stats = np.zeros(N_STATS)
    feedback.kernel(x, z, a, system.p_kernel, feedback.params.copy(), u, stats)
    h, _ = system.barrier(x)
    zt = np.array(system.z_eq(x, u), dtype=np.float64)
    lyap = np.ascontiguousarray(system.lyapunov_P, dtype=np.float64)
    uq = fast_offset_energy(np.ascontiguousarray(z, dtype=np.float64), zt, lyap, system.n_z)
    return float(h), float(h - uq), u


@dataclass(frozen=True)
class CriticalEps:
    """Result of :func:`critical_eps`.

    Attributes:
        value: the smallest violating ``eps`` found (``None``: no grid value violates).
        lower: the largest ``eps`` known safe below it.
        evaluations: number of extra simulations the bisection used.
        monotone: whether the grid's safe/violating pattern was monotone in ``eps``.
    """

    value: float | None
    lower: float | None
    evaluations: int
    monotone: bool


def critical_eps(violates: Callable[[float], bool], grid: Sequence[float],
                 grid_violates: Sequence[bool] | None = None, rtol: float = 1e-3,
                 lower: float = 0.0, max_iter: int = 60) -> CriticalEps:
    """The smallest ``eps`` at which a deterministic scenario violates, by bisection.

    Starts from the grid: the first violating grid value ``hi`` and the safe value before it
    (``lower`` if the first grid value already violates) bracket the critical ``eps``, which is
    then bisected until ``(hi - lo) / hi <= rtol``. Assumes safety is monotone in ``eps`` between
    the bracketing values (reported in ``monotone`` for the grid).

    Args:
        violates: ``eps -> bool`` for one simulation.
        grid: increasing ``eps`` values.
        grid_violates: the grid's results if already computed.
        rtol: relative bracket width to stop at.
        lower: an ``eps`` known safe below the grid (default 0, the reduced model).
    """
    g = [float(e) for e in grid]
    if any(b <= a for a, b in zip(g, g[1:])):
        raise InvalidParameterError(f"grid must be strictly increasing, got {g}")
    if not (0.0 < rtol < 1.0):
        raise InvalidParameterError(f"rtol must be in (0, 1), got {rtol}")
    flags = list(grid_violates) if grid_violates is not None else [violates(e) for e in g]
    monotone = all(not a or b for a, b in zip(flags, flags[1:]))
    if not any(flags):
        return CriticalEps(None, g[-1], 0, monotone)
    k = flags.index(True)
    lo, hi = (g[k - 1] if k > 0 else lower), g[k]
    n = 0
    while (hi - lo) > rtol * hi and n < max_iter:
        mid = 0.5 * (lo + hi)
        n += 1
        if violates(mid):
            hi = mid
        else:
            lo = mid
    return CriticalEps(hi, lo, n, monotone)


def wilson_interval(successes: int, trials: int,
                    z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # exact ends at p = 0 and p = 1 (the formula gives them only up to round-off)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return (lo, hi)


# ---------------------------------------------------------------------------------------------
# Policies over eps: violation rates
# ---------------------------------------------------------------------------------------------

FILTERS = ("none", "qp", "half_sontag", "softplus")


def parse_eps_grid(spec: str) -> list[float]:
    """``"0.001:0.035:10"`` (start:stop:count, inclusive) or ``"0.001,0.01,0.03"``."""
    try:
        if ":" in spec:
            start, stop, count = spec.split(":")
            n = int(count)
            if n < 1:
                raise ValueError
            grid = [float(v) for v in np.linspace(float(start), float(stop), n)]
        else:
            grid = [float(v) for v in spec.split(",") if v.strip()]
    except ValueError:
        raise InvalidParameterError(
            "eps grid must be 'start:stop:count' (e.g. 0.001:0.035:10) or a comma list, "
            f"got {spec!r}"
        ) from None
    if not grid or any(not math.isfinite(e) or e < 0 for e in grid):
        raise InvalidParameterError(f"eps grid values must be finite and >= 0, got {spec!r}")
    return grid


def _check_env_and_filter(env_id: str, filter: str) -> None:
    from sp_gym.registry import check_env_id, check_filter

    check_env_id(env_id, None)
    if filter not in FILTERS:
        raise InvalidParameterError(f"filter must be one of {FILTERS}, got {filter!r}")
    check_filter(env_id, filter, None)


def make_env(env_id: str, eps: float | None = None, filter: str = "qp", rescale: bool = True,
             eps_dist: str | None = None, **env_kwargs: Any) -> Any:
    """The standard wrapping for learning and evaluation.

    ``gym.make(env_id, eps=eps)`` -> [``RandomEps``] -> [``CBFSafetyFilter(method=filter)``] ->
    ``SafetyMonitor`` -> [``RescaleAction`` to ``[-1, 1]``]. The filter sits inside the
    rescaling, so the agent's (rescaled) action is the filter's nominal input.
    """
    import gymnasium as gym

    from sp_gym.wrappers import CBFSafetyFilter, RandomEps, SafetyMonitor, parse_eps_dist

    _check_env_and_filter(env_id, filter)
    kwargs = dict(env_kwargs)
    if eps is not None:
        kwargs["eps"] = eps
    env = gym.make(env_id, **kwargs)
    if eps_dist:
        dist, low, high = parse_eps_dist(eps_dist)
        env = RandomEps(env, low, high, dist)
    if filter != "none":
        env = CBFSafetyFilter(env, method=filter)
    env = SafetyMonitor(env)
    if rescale:
        env = gym.wrappers.RescaleAction(env, -1.0, 1.0)  # type: ignore[arg-type]
    return env


def _as_policy(policy: Any, deterministic: bool) -> Callable[[np.ndarray], np.ndarray]:
    if hasattr(policy, "predict"):
        return lambda obs: policy.predict(obs, deterministic=deterministic)[0]
    if callable(policy):
        return policy
    raise TypeError("policy must be an SB3 model (with .predict) or a callable obs -> action, "
                    f"got {policy!r}")


def violation_rates(policy: Any, env_id: str, eps: Sequence[float], episodes: int, seed: int,
                    filter: str = "qp", rescale: bool = True, deterministic: bool = True,
                    obs_transform: Callable[[np.ndarray], np.ndarray] | None = None,
                    env_factory: Callable[[float], Any] | None = None,
                    vectorized: bool | None = None,
                    **env_kwargs: Any) -> list[dict[str, Any]]:
    """Violation rate (with a Wilson 95% interval) and task statistics of a policy per ``eps``.

    Args:
        policy: an SB3 model (``predict``) or a callable ``obs -> action`` (in the action space
            the agent sees: ``[-1, 1]`` with ``rescale``).
        env_id: registered id. eps: the values to evaluate. episodes: per ``eps``.
        seed: episode ``k`` at every ``eps`` is reset with seed ``seed + k`` (common random
            numbers across ``eps``), so results are reproducible.
        filter: ``"none"`` or a filter method (see :func:`make_env`).
        obs_transform: e.g. ``VecNormalize.normalize_obs`` of a trained model.
        env_factory: ``eps -> env`` overriding :func:`make_env` (e.g. a scripted env).
        vectorized: run all ``len(eps) * episodes`` episodes at once in one native vector env
            (one compiled call per step; the policy gets a batch of observations). Default: on
            for SB3 models and filters ``"none"``/closed-form, off for plain callables (which
            then receive one observation at a time) and with ``env_factory``. Both paths give
            the same numbers (tested).
        **env_kwargs: passed to the env constructor; on the vector path also the vector env's
            own ``workers=k`` (step the batch in ``k`` processes; identical numbers).

    Returns:
        One dict per ``eps``: ``eps, episodes, violations, violation_rate, ci_low, ci_high,
        mean_return, success_rate, mean_min_margin, worst_min_margin, intervention_rate``
        (fraction of steps in which the filter changed the input).
    """
    if episodes < 1:
        raise InvalidParameterError(f"episodes must be >= 1, got {episodes}")
    act = _as_policy(policy, deterministic)
    if vectorized is None:
        vectorized = hasattr(policy, "predict") and env_factory is None
    if vectorized and env_factory is not None:
        raise InvalidParameterError(
            "env_factory builds single envs; pass vectorized=False with it (or drop env_factory)")
    if vectorized:
        return _violation_rates_vector(act, env_id, [float(e) for e in eps], episodes, seed,
                                       filter, rescale, obs_transform, env_kwargs)
    out = []
    for e in eps:
        env = env_factory(e) if env_factory is not None else make_env(
            env_id, e, filter, rescale, **env_kwargs)
        violations = 0
        successes = 0
        returns, margins = [], []
        steps = interventions = 0
        for k in range(episodes):
            obs, info = env.reset(seed=seed + k)
            ret = 0.0
            while True:
                o = obs_transform(obs) if obs_transform is not None else obs
                obs, r, term, trunc, info = env.step(act(o))
                ret += float(r)
                steps += 1
                interventions += int(info.get("filter/intervened", False))
                if term or trunc:
                    break
            violations += int(info["safety/violation"])
            margins.append(float(info["safety/min_margin"]))
            successes += int(bool(env.unwrapped.is_success()) and not info.get("nonfinite", False))
            returns.append(ret)
        env.close()
        lo, hi = wilson_interval(violations, episodes)
        out.append({
            "eps": float(e), "episodes": episodes, "violations": violations,
            "violation_rate": violations / episodes, "ci_low": lo, "ci_high": hi,
            "mean_return": float(np.mean(returns)), "success_rate": successes / episodes,
            "mean_min_margin": float(np.mean(margins)), "worst_min_margin": float(np.min(margins)),
            "intervention_rate": interventions / max(steps, 1),
        })
    return out


def make_vector_env(env_id: str, eps: Sequence[float] | None, filter: str = "qp",
                    rescale: bool = True, num_envs: int | None = None, **env_kwargs: Any) -> Any:
    """The vector counterpart of :func:`make_env`: one env per entry of ``eps`` (or, with
    ``eps=None``, ``num_envs`` envs at the env's default ``eps``). ``env_kwargs`` go to the
    native vector env (e.g. ``workers``, ``autoreset_mode``, ``max_episode_steps``)."""
    import gymnasium as gym

    from sp_gym.wrappers.vector import VectorCBFSafetyFilter, VectorSafetyMonitor

    _check_env_and_filter(env_id, filter)
    import warnings

    if eps is None:
        if num_envs is None:
            raise InvalidParameterError("make_vector_env: pass eps (one value per env) or "
                                        "num_envs (envs at the default eps)")
        n = int(num_envs)
    else:
        env_kwargs["eps"] = np.asarray(eps, dtype=np.float64)
        n = len(eps)
        if num_envs is not None and num_envs != n:
            raise InvalidParameterError(
                f"make_vector_env: num_envs={num_envs} but {n} eps values; pass one of them")
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                        **env_kwargs)
    if filter != "none":
        venv = VectorCBFSafetyFilter(venv, method=filter)
    venv = VectorSafetyMonitor(venv)
    if rescale:
        # the single env's RescaleAction transform, applied row-wise (identical numbers)
        from gymnasium.vector.utils import batch_space
        from gymnasium.wrappers.utils import rescale_box

        with warnings.catch_warnings():  # float64 bounds of the [-1, 1] box; same box batched
            warnings.simplefilter("ignore", UserWarning)
            space = venv.unwrapped.single_action_space
            assert isinstance(space, gym.spaces.Box)
            single, _, func = rescale_box(space,
                                          np.float32(-1.0), np.float32(1.0))
            venv = gym.wrappers.vector.TransformAction(venv, func, batch_space(single, n),
                                                       single_action_space=single)
    return venv


def rollout_episodes(venv: Any, act: Callable[[np.ndarray], np.ndarray], seeds: list[int],
                     obs_transform: Callable[[np.ndarray], np.ndarray] | None = None
                     ) -> dict[str, np.ndarray]:
    """One episode in every env of ``venv`` (:func:`make_vector_env`: a native vector env under
    :class:`~sp_gym.wrappers.VectorSafetyMonitor`), env ``i`` reset with ``seeds[i]``, under the
    batched policy ``act(obs) -> actions``; returns per-episode arrays (one entry per env):
    ``returns`` and ``steps``, ``interventions`` (steps the filter corrected), ``violation``
    (any violating step), ``min_margin`` (the episode's smallest margin) and ``success`` (the
    task's success at the end, not after a non-finite state). The envs that ended keep their
    final state while the others finish."""
    obs, _ = venv.reset(seed=list(seeds))
    n = len(seeds)
    done = np.zeros(n, dtype=bool)
    returns = np.zeros(n)
    steps = np.zeros(n)
    interventions = np.zeros(n)
    violation = np.zeros(n, dtype=bool)
    margin = np.zeros(n)
    success = np.zeros(n, dtype=bool)
    base = venv.unwrapped
    while not done.all():
        o = obs_transform(obs) if obs_transform is not None else obs
        obs, r, term, trunc, info = venv.step(np.asarray(act(o)))
        live = ~done
        returns[live] += r[live]
        steps[live] += 1
        if "filter/intervened" in info:
            interventions[live] += info["filter/intervened"][live]
        ended = live & (term | trunc)
        if ended.any():
            violation[ended] = info["safety/violation"][ended]
            margin[ended] = info["safety/min_margin"][ended]
            success[ended] = base.success()[ended] & ~info["nonfinite"][ended]
            done |= ended
    return {"returns": returns, "steps": steps, "interventions": interventions,
            "violation": violation, "min_margin": margin, "success": success}


def _violation_rates_vector(act: Callable[[np.ndarray], np.ndarray], env_id: str,
                            eps: list[float], episodes: int, seed: int, filter: str,
                            rescale: bool, obs_transform: Callable[[np.ndarray], np.ndarray] | None,
                            env_kwargs: dict[str, Any]) -> list[dict[str, Any]]:
    # env j: eps index j // episodes, episode j % episodes
    grid = np.repeat(np.asarray(eps), episodes)
    venv = make_vector_env(env_id, list(grid), filter, rescale, **env_kwargs)
    n = grid.size
    ep = rollout_episodes(venv, act, [seed + (j % episodes) for j in range(n)], obs_transform)
    venv.close()
    returns, steps, interventions = ep["returns"], ep["steps"], ep["interventions"]
    violation, margin, success = ep["violation"], ep["min_margin"], ep["success"]
    out = []
    for i, e in enumerate(eps):
        sl = slice(i * episodes, (i + 1) * episodes)
        v = int(violation[sl].sum())
        lo, hi = wilson_interval(v, episodes)
        out.append({
            "eps": float(e), "episodes": episodes, "violations": v,
            "violation_rate": v / episodes, "ci_low": lo, "ci_high": hi,
            "mean_return": float(returns[sl].mean()), "success_rate": float(success[sl].mean()),
            "mean_min_margin": float(margin[sl].mean()),
            "worst_min_margin": float(margin[sl].min()),
            "intervention_rate": float(interventions[sl].sum() / max(steps[sl].sum(), 1)),
        })
    return out
