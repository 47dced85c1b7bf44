"""stable-baselines3 on the native vector envs: one compiled call per step for all envs.

:func:`make_sb3_vec_env` builds the training stack of ``sp-gym train`` on a native vector env
(``SlowFastVectorEnv`` with ``autoreset_mode="same_step"`` -> [``VectorCBFSafetyFilter``] ->
``VectorSafetyMonitor`` -> action rescaling to ``[-1, 1]`` -> [``VectorSafetyPenalty``]) and
hands it to SB3 through :class:`SB3VecEnv`, an SB3 ``VecEnv`` with SB3's conventions:

* autoreset in the same step: an env that ended returns the new episode's first observation,
  its ``infos[i]`` holding ``terminal_observation`` and ``TimeLimit.truncated`` (truncated and
  not terminated), as ``DummyVecEnv`` does;
* ``infos`` a list of one dict per env with the single env's keys (Python scalars, arrays for
  vectors), the ``safety/*`` keys of :data:`sp_gym.wrappers.MONITOR_INFO_KEYS` at episode ends,
  and (``episode_stats=True``) SB3 ``Monitor``'s ``infos[i]["episode"] = {"r", "l", "t", ...}``
  with those keys, optionally logged to a ``monitor.csv`` file;
* ``seed``, ``reset``, ``get_attr`` / ``set_attr`` / ``env_method``, ``env_is_wrapped`` and
  ``close`` (which stops the ``workers``).

With the same seeds it produces the same transitions, bit for bit, as a ``DummyVecEnv`` of the
single-env stack (``tests/test_sb3.py``). stable-baselines3 is imported only when the adapter
is first used (it stays in the ``train`` extra): ``import sp_gym.sb3`` works without it.

Example:
    >>> from sp_gym.sb3 import make_sb3_vec_env
    >>> venv = make_sb3_vec_env("sp_gym/Toy-v0", n_envs=2, filter="qp", seed=0)
    >>> obs = venv.reset()
    >>> obs.shape, venv.action_space.high.tolist()
    ((2, 2), [1.0])
    >>> venv.close()
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from sp_gym.envs.vector import SlowFastVectorEnv
from sp_gym.errors import InvalidParameterError
from sp_gym.wrappers.safety_monitor import MONITOR_INFO_KEYS

__all__ = ["LeanVecNormalize", "SB3VecEnv", "lean_vec_normalize",  # noqa: F822 (__getattr__)
           "make_sb3_vec_env", "split_infos"]

#: Keys of the native env's ``info`` that the adapter consumes itself (not copied per env).
_INTERNAL_KEYS = frozenset({"final_obs", "reset_min_margin", "reset_min_margin_constraint"})


def split_infos(info: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """A gymnasium vector ``info`` (arrays with ``_key`` masks) as one dict per env.

    1-d arrays become Python scalars (``tolist``), rows of 2-d arrays stay arrays; a key with a
    ``_key`` mask appears only in the envs the mask selects. Internal keys of the native env's
    same-step autoreset (``final_obs``, ``reset_min_margin*``) are left out.
    """
    keys: list[str] = []
    columns: list[Any] = []  # the keys every env gets, as one sequence of num_envs values each
    partial: list[tuple[str, Any, np.ndarray]] = []  # (key, values, mask) of the others
    full: dict[int, bool] = {}  # whether a mask selects every env, by mask (often one shared)
    for key, value in info.items():
        if key[0] == "_" or key in _INTERNAL_KEYS:
            continue
        mask = info.get("_" + key)
        if mask is not None:
            every = full.get(id(mask))
            if every is None:
                every = full[id(mask)] = bool(
                    mask.all() if isinstance(mask, np.ndarray) else all(mask))
            if every:
                mask = None
        if isinstance(value, np.ndarray):
            values: Any = value.tolist() if value.ndim == 1 else list(value)
        elif isinstance(value, (list, tuple)):
            values = value
        else:  # a scalar shared by every env
            values = [value] * num_envs
        if mask is None:
            keys.append(key)
            columns.append(values)
        else:
            partial.append((key, values, mask))
    # one dict per env from the columns in one pass (dict(zip) instead of a set per key and env)
    infos: list[dict[str, Any]] = [dict(zip(keys, row)) for row in zip(*columns)] \
        if columns else [{} for _ in range(num_envs)]
    for key, values, mask in partial:
        for i in np.flatnonzero(mask):
            infos[i][key] = values[i]
    return infos


def _native(venv: VectorEnv) -> SlowFastVectorEnv:
    base = venv.unwrapped
    if not isinstance(base, SlowFastVectorEnv):
        raise TypeError("SB3VecEnv needs an sp_gym native vector env (gym.make_vec(..., "
                        "vectorization_mode='vector_entry_point', autoreset_mode='same_step')), "
                        f"got {type(base).__name__}")
    mode = base.metadata.get("autoreset_mode")
    if mode is not AutoresetMode.SAME_STEP:
        raise InvalidParameterError(
            f"SB3VecEnv needs the native vector env's autoreset_mode='same_step' (SB3 resets an "
            f"env within the step that ended it), got {mode!r}; build it with "
            "gym.make_vec(..., autoreset_mode='same_step') or use make_sb3_vec_env")
    return base


def _chain(venv: VectorEnv) -> list[Any]:
    """The wrappers of ``venv`` from the outermost in, then the base env."""
    out: list[Any] = [venv]
    while isinstance(out[-1], VectorWrapper):
        out.append(out[-1].env)
    return out


@functools.cache
def _sb3_class() -> type:
    """Build :class:`SB3VecEnv` (a subclass of SB3's ``VecEnv``) on first use."""
    try:
        from stable_baselines3.common.monitor import Monitor, ResultsWriter
        from stable_baselines3.common.vec_env import VecEnv
    except ImportError as exc:  # pragma: no cover - SB3 is installed in the test env
        raise ImportError("sp_gym.sb3 needs stable-baselines3: pip install 'sp_gym[train]'"
                          ) from exc

    class SB3VecEnv(VecEnv):
        """An SB3 ``VecEnv`` over a (wrapped) native vector env in ``same_step`` autoreset mode.

        Args:
            venv: ``SlowFastVectorEnv(autoreset_mode="same_step")``, possibly wrapped by
                gymnasium vector wrappers (those of :mod:`sp_gym.wrappers.vector`, action
                rescaling).
            episode_stats: add SB3 ``Monitor``'s ``infos[i]["episode"]`` at episode ends
                (``r`` the sum of the rewards, rounded to 6 digits as ``Monitor``; ``l``;
                ``t`` seconds since construction; and the ``info_keywords``), so that SB3 logs
                ``rollout/ep_rew_mean`` without a ``VecMonitor``; ``env_is_wrapped(Monitor)``
                then answers ``True`` (SB3's ``evaluate_policy`` reads these statistics).
            monitor_file: also write every episode to this ``Monitor`` csv file (``.monitor.csv``
                is appended as SB3's ``Monitor`` does); needs ``episode_stats``.
            info_keywords: keys of ``info`` at episode end copied into ``episode`` and the csv.
            override_existing: start ``monitor_file`` afresh (``False``: append to it).
            per_step_info: give every step's ``infos[i]`` all of the step's info keys (the
                default, as ``DummyVecEnv``). ``False``: only an env whose episode ended in the
                step gets them (with ``terminal_observation``, ``episode`` and the ``safety/*``
                keys, the same dict as with ``True``); the others get ``TimeLimit.truncated``
                alone. SB3's algorithms and ``VecNormalize`` read only those keys, and splitting
                the batch's info into per-env dicts was the adapter's largest cost (``sp-gym
                train`` uses ``False``; a callback that reads per-step keys needs ``True``).
        """

        def __init__(self, venv: VectorEnv, episode_stats: bool = True,
                     monitor_file: str | None = None,
                     info_keywords: tuple[str, ...] = MONITOR_INFO_KEYS,
                     override_existing: bool = True, per_step_info: bool = True) -> None:
            self.venv = venv
            self.per_step_info = bool(per_step_info)
            self._base = _native(venv)
            if monitor_file is not None and not episode_stats:
                raise InvalidParameterError("SB3VecEnv: monitor_file needs episode_stats=True")
            n = self._base.num_envs
            super().__init__(n, venv.single_observation_space, venv.single_action_space)
            self.episode_stats = bool(episode_stats)
            self.info_keywords = tuple(info_keywords)
            self._t_start = time.time()
            self._writer = None
            if monitor_file is not None:
                self._writer = ResultsWriter(
                    monitor_file, header={"t_start": self._t_start, "env_id": str(self._env_id())},
                    extra_keys=self.info_keywords, override_existing=override_existing)
            self._ep_ret = np.zeros(n)
            self._ep_len = np.zeros(n, dtype=np.int64)
            self._actions: np.ndarray | None = None
            self._monitor_cls = Monitor

        def _env_id(self) -> Any:
            spec = getattr(self.venv, "spec", None)
            return None if spec is None else spec.id

        # -- the VecEnv API ----------------------------------------------------------------
        def reset(self) -> np.ndarray:
            """Reset every env (with the seeds of :meth:`seed`, once); returns observations."""
            if any(self._options):
                raise InvalidParameterError(
                    "SB3VecEnv: per-env reset options are not supported (the native vector env "
                    "resets all envs together); reset the gymnasium vector env with "
                    "options={'state': Y} instead")
            if any(s is not None for s in self._seeds):
                obs, info = self.venv.reset(seed=list(self._seeds))  # type: ignore[arg-type]
            else:
                obs, info = self.venv.reset()
            self._reset_seeds()
            self._reset_options()
            self.reset_infos = split_infos(info, self.num_envs)
            self._ep_ret[:] = 0.0
            self._ep_len[:] = 0
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
            if self._actions is None:
                raise RuntimeError("SB3VecEnv.step_wait without step_async")
            obs, rew, term, trunc, info = self.venv.step(self._actions)
            self._actions = None
            rew64 = np.asarray(rew, dtype=np.float64)
            term = np.asarray(term, dtype=bool)
            trunc = np.asarray(trunc, dtype=bool)
            dones = term | trunc
            any_done = np.count_nonzero(dones) > 0
            time_limit = (trunc & ~term).tolist()
            if self.per_step_info or any_done:  # (else: only the envs that ended get them)
                every = split_infos(info, self.num_envs)
                infos = every if self.per_step_info else [
                    every[i] if d else {} for i, d in enumerate(dones.tolist())]
                for i, tl in enumerate(time_limit):
                    infos[i]["TimeLimit.truncated"] = tl
            else:
                infos = [{"TimeLimit.truncated": tl} for tl in time_limit]
            self._ep_ret += rew64
            self._ep_len += 1
            if any_done:
                final = info["final_obs"]
                for i in np.flatnonzero(dones).tolist():
                    infos[i]["terminal_observation"] = final[i].copy()
                    if self.episode_stats:
                        self._end_episode(i, infos[i])
                self._ep_ret[dones] = 0.0
                self._ep_len[dones] = 0
            return obs, rew64.astype(np.float32), dones, infos

        def _end_episode(self, i: int, info: dict[str, Any]) -> None:
            """SB3 ``Monitor``'s episode record (into ``info["episode"]`` and the csv)."""
            if "episode" in info:
                raise KeyError("SB3VecEnv: info already has key 'episode'")
            ep: dict[str, Any] = {"r": round(float(self._ep_ret[i]), 6),
                                  "l": int(self._ep_len[i]),
                                  "t": round(time.time() - self._t_start, 6)}
            for key in self.info_keywords:
                ep[key] = info[key]
            info["episode"] = ep
            if self._writer is not None:
                self._writer.write_row(ep)

        def close(self) -> None:
            """Close the vector env (stops its worker processes) and the monitor file."""
            self.venv.close()
            if self._writer is not None:
                self._writer.close()
                self._writer = None

        def get_images(self) -> Sequence[np.ndarray | None]:
            return [None] * self.num_envs  # the native vector envs do not render

        def _indices(self, indices: Any) -> list[int]:
            return list(self._get_indices(indices))

        def _holder(self, name: str) -> Any:
            """The outermost object of the wrapper chain that has attribute ``name``."""
            for e in _chain(self.venv):
                if name in vars(e) or hasattr(type(e), name):
                    return e
            raise AttributeError(
                f"SB3VecEnv: no wrapper of {self.venv} nor the native vector env has an "
                f"attribute {name!r}")

        def _per_env(self, value: Any) -> bool:
            return isinstance(value, np.ndarray) and value.ndim >= 1 and \
                value.shape[0] == self.num_envs

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            """Attribute ``attr_name`` of the vector env stack, once per env of ``indices``.

            A per-env array (first dimension ``num_envs``, e.g. ``eps``) gives each env its
            entry; any other value is the same object for every env.
            """
            value = getattr(self._holder(attr_name), attr_name)
            idx = self._indices(indices)
            if self._per_env(value):
                return [value[i] for i in idx]
            return [value for _ in idx]

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            """Set ``attr_name``: the entries of ``indices`` of a per-env array, else the one
            attribute shared by all envs (then ``indices`` must select every env). An
            attribute nobody has is set on the outermost wrapper (as ``DummyVecEnv``)."""
            idx = self._indices(indices)
            try:
                holder = self._holder(attr_name)
            except AttributeError:
                holder = self.venv
            current: Any = getattr(holder, attr_name, None)
            if self._per_env(current):
                current[idx] = value
                return
            if sorted(idx) != list(range(self.num_envs)):
                raise InvalidParameterError(
                    f"SB3VecEnv.set_attr({attr_name!r}): the attribute is shared by all envs of "
                    f"the native vector env, so it cannot be set for envs {idx} only; pass "
                    "indices=None")
            setattr(holder, attr_name, value)

        def env_method(self, method_name: str, *method_args: Any, indices: Any = None,
                       **method_kwargs: Any) -> list[Any]:
            """Call ``method_name`` once on the vector env stack (its methods act on the whole
            batch, so ``indices`` must select every env); a per-env array result is split
            per env, anything else is repeated."""
            idx = self._indices(indices)
            if sorted(idx) != list(range(self.num_envs)):
                raise InvalidParameterError(
                    f"SB3VecEnv.env_method({method_name!r}, indices={idx}): the native vector "
                    "env's methods act on all envs together; pass indices=None")
            result = getattr(self._holder(method_name), method_name)(*method_args,
                                                                     **method_kwargs)
            if self._per_env(result):
                return [result[i] for i in idx]
            return [result for _ in idx]

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            """Whether a vector wrapper of ``wrapper_class`` is in the stack; SB3's ``Monitor``
            counts as present with ``episode_stats`` (the adapter records episodes as it)."""
            idx = self._indices(indices)
            hit = any(isinstance(e, wrapper_class) for e in _chain(self.venv))
            if self.episode_stats and issubclass(self._monitor_cls, wrapper_class):
                hit = True
            return [hit for _ in idx]

        @property
        def unwrapped_vector_env(self) -> SlowFastVectorEnv:
            """The native vector env at the bottom of the stack."""
            return self._base

    SB3VecEnv.__module__ = __name__
    SB3VecEnv.__qualname__ = "SB3VecEnv"
    return SB3VecEnv


def _moments(arr: np.ndarray) -> tuple[Any, Any]:
    """``(np.mean(arr, axis=0), np.var(arr, axis=0))``, bit for bit: the same ufunc calls as
    numpy's ``_mean`` and ``_var`` (``numpy/_core/_methods.py``) without their Python-level
    argument handling, which is most of their cost on a batch of a few envs."""
    n = np.intp(arr.shape[0])
    total = np.add.reduce(arr, axis=0, keepdims=True)
    np.true_divide(total, n, out=total, casting="unsafe")
    mean = total[0]  # (a numpy scalar for 1-d input, as np.mean's)
    x = arr - total
    np.multiply(x, x, out=x)
    sq = np.add.reduce(x, axis=0)
    if isinstance(sq, np.ndarray):
        var: Any = np.true_divide(sq, n, out=sq, casting="unsafe")
    else:  # numpy's scalar branch
        var = sq.dtype.type(sq / n)
    return mean, var


@functools.cache
def _lean_vec_normalize_class() -> type:
    """Build :class:`LeanVecNormalize` (a subclass of SB3's ``VecNormalize``) on first use."""
    import copyreg

    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym._jit import is_compiled
    from sp_gym._normalize import normalize_step as kernel

    # (uncompiled, the kernel's Python loops would be slower than numpy's calls)
    normalize_step = kernel if is_compiled(kernel) else None

    def update(rms: RunningMeanStd, arr: np.ndarray) -> None:
        if type(rms).update is not RunningMeanStd.update:  # a user's own statistics
            rms.update(arr)
            return
        mean, var = _moments(arr)
        rms.update_from_moments(mean, var, arr.shape[0])

    class LeanVecNormalize(VecNormalize):
        """SB3's ``VecNormalize`` with the same numbers, bit for bit, and less Python per step.

        A training step with float32 Box observations and both normalisations on is one
        compiled call (:func:`sp_gym._normalize.normalize_step`: the same floating-point
        operations in the same order as SB3 and numpy); ``benchmarks/vec_normalize.py`` times
        it at 14.5 against SB3's 93 us a step on 4 envs (0.16x). Other steps (evaluation,
        one normalisation off, numba disabled) skip ``np.mean``/``np.var``'s argument handling
        and a ``deepcopy`` of the observations (0.72-0.89x of SB3's).

        Box observations take the lean path; dict observations (and a custom ``obs_rms``)
        SB3's own. It pickles as a plain ``VecNormalize`` (``save`` writes a file that SB3,
        rl-zoo3 and ``VecNormalize.load`` read without sp_gym); :func:`lean_vec_normalize`
        turns a loaded one back into this class.
        """

        def _lean(self) -> bool:
            # (no obs_rms without norm_obs; a dict of them for dict observations)
            return isinstance(self.observation_space, spaces.Box) and \
                not isinstance(self.__dict__.get("obs_rms"), dict)

        def step_wait(self) -> Any:
            if not self._lean():
                return super().step_wait()
            obs: Any
            obs, rewards, dones, infos = self.venv.step_wait()
            self.old_obs = obs
            self.old_reward = rewards
            compiled = self._compiled_step(obs, rewards, dones)
            if compiled is not None:  # (it also zeroes the returns of the envs that ended)
                obs, rewards = compiled
            else:
                if self.training and self.norm_obs:
                    update(self.obs_rms, obs)  # type: ignore[arg-type]
                obs = self._normalize_array(obs)
                if self.training:
                    self.returns = self.returns * self.gamma + rewards
                    update(self.ret_rms, self.returns)
                rewards = self.normalize_reward(rewards)
                self.returns[dones] = 0
            if np.count_nonzero(dones):
                for idx in np.flatnonzero(dones).tolist():
                    if "terminal_observation" in infos[idx]:
                        infos[idx]["terminal_observation"] = self._normalize_array(
                            infos[idx]["terminal_observation"])
            return obs, rewards, dones, infos

        def _compiled_step(self, obs: Any, rewards: Any,
                           dones: Any) -> tuple[np.ndarray, np.ndarray] | None:
            """The training step's arithmetic in one compiled call
            (:func:`sp_gym._normalize.normalize_step`, the same bits) where it applies: float32
            observations ``(n, d)`` and rewards, training, both normalisations on, SB3's own
            statistics. Returns the normalised observations and rewards (and has updated the
            statistics and returns), or ``None`` where it does not apply (nothing changed)."""
            if not (normalize_step is not None and self.training and self.norm_obs
                    and self.norm_reward):
                return None
            obs_rms, ret_rms = self.obs_rms, self.ret_rms
            if not (isinstance(obs, np.ndarray)
                    and obs.dtype == np.float32 and obs.ndim == 2
                    and isinstance(rewards, np.ndarray) and rewards.dtype == np.float32
                    and rewards.shape == (obs.shape[0],) and dones.shape == rewards.shape
                    and type(obs_rms) is RunningMeanStd and type(ret_rms) is RunningMeanStd
                    and np.shape(obs_rms.mean) == obs.shape[1:] and np.ndim(ret_rms.mean) == 0
                    and isinstance(self.returns, np.ndarray)
                    and self.returns.shape == rewards.shape):
                return None
            n, d = obs.shape
            counts = np.array([obs_rms.count, ret_rms.count], dtype=np.float64)
            returns = self.returns.astype(np.float64)  # (SB3 rebinds it every step)
            new = np.empty(2 * d + 2)
            obs_out = np.empty((n, d), dtype=np.float32)
            rew_out = np.empty(n, dtype=np.float32)
            normalize_step(np.ascontiguousarray(obs), np.ascontiguousarray(rewards),
                           np.ascontiguousarray(dones, dtype=np.bool_),
                           np.asarray(obs_rms.mean, dtype=np.float64),
                           np.asarray(obs_rms.var, dtype=np.float64),
                           np.asarray(ret_rms.mean, dtype=np.float64).reshape(1),
                           np.asarray(ret_rms.var, dtype=np.float64).reshape(1),
                           counts, returns, float(self.gamma), float(self.epsilon),
                           float(self.clip_obs), float(self.clip_reward), np.empty(2 * d + n),
                           obs_out, rew_out, new[:d], new[d:2 * d], new[2 * d:2 * d + 1],
                           new[2 * d + 1:])
            obs_rms.mean, obs_rms.var = new[:d], new[d:2 * d]
            ret_rms.mean, ret_rms.var = new[2 * d], new[2 * d + 1]
            obs_rms.count, ret_rms.count = float(counts[0]), float(counts[1])
            self.returns = returns
            return obs_out, rew_out

        def normalize_obs(self, obs: Any) -> Any:
            if not isinstance(obs, np.ndarray) or not self._lean():
                return super().normalize_obs(obs)
            return self._normalize_array(obs)

        def _normalize_array(self, obs: np.ndarray) -> np.ndarray:
            """``normalize_obs`` of a Box observation (the caller has checked ``_lean``)."""
            if not self.norm_obs:
                return obs.copy()  # SB3 deep-copies; for an array that is a copy
            rms: Any = self.obs_rms
            return np.clip((obs - rms.mean) / np.sqrt(rms.var + self.epsilon), -self.clip_obs,
                           self.clip_obs).astype(np.float32)

        def __reduce_ex__(self, protocol: Any) -> Any:
            # pickled (``save``) as SB3's own class, so the file needs no sp_gym to load
            # (copyreg's reconstructor: __newobj__ must name the object's own class)
            return (copyreg._reconstructor,  # type: ignore[attr-defined]
                    (VecNormalize, object, None), self.__getstate__())

    LeanVecNormalize.__module__ = __name__
    LeanVecNormalize.__qualname__ = "LeanVecNormalize"
    return LeanVecNormalize


def lean_vec_normalize(vec_normalize: Any) -> Any:
    """The same ``VecNormalize`` object (statistics, settings and wrapped env), as a
    :class:`LeanVecNormalize`; e.g. ``lean_vec_normalize(VecNormalize.load(path, venv))``.
    A subclass of ``VecNormalize`` other than SB3's own is returned unchanged."""
    from stable_baselines3.common.vec_env import VecNormalize

    cls = _lean_vec_normalize_class()
    if not isinstance(vec_normalize, VecNormalize):
        raise TypeError(f"lean_vec_normalize needs an SB3 VecNormalize, got "
                        f"{type(vec_normalize).__name__}")
    if type(vec_normalize) is VecNormalize:
        vec_normalize.__class__ = cls  # adds no state: only step_wait/normalize_obs differ
    return vec_normalize


def __getattr__(name: str) -> Any:
    if name == "SB3VecEnv":
        return _sb3_class()
    if name == "LeanVecNormalize":
        return _lean_vec_normalize_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_sb3_vec_env(env_id: str, n_envs: int, eps: float | Sequence[float] | None = None,
                     filter: str = "qp", rescale: bool = True, intervention_penalty: float = 0.0,
                     violation_penalty: float = 0.0, workers: int = 1,
                     seed: int | Sequence[int | None] | None = None,
                     episode_stats: bool = True, monitor_file: str | None = None,
                     override_existing: bool = True, per_step_info: bool = True,
                     **env_kwargs: Any) -> Any:
    """``sp-gym train``'s training stack on one native vector env, as an SB3 ``VecEnv``.

    The same wrappers, in the same order, as ``train.py``'s single-env stack
    (:func:`sp_gym.evaluation.make_env` + ``SafetyPenalty`` + SB3 ``Monitor``): the native env
    (``same_step`` autoreset) -> [``VectorCBFSafetyFilter(method=filter)``] ->
    ``VectorSafetyMonitor`` -> [rescaling to ``[-1, 1]``] -> [``VectorSafetyPenalty``] ->
    :class:`SB3VecEnv`.

    Args:
        env_id: a registered sp_gym id. n_envs: number of envs.
        eps: one ``eps`` for every env, or one per env (``None``: the env's default).
            Drawing ``eps`` per episode (``RandomEps``) is not available on the native env.
        filter: ``"none"`` or a CBF filter method (``"qp"``, ``"half_sontag"``, ``"softplus"``).
        rescale: rescale actions to ``[-1, 1]``.
        intervention_penalty, violation_penalty: :class:`~sp_gym.wrappers.VectorSafetyPenalty`
            (left out when both are 0; the intervention penalty needs a filter).
        workers: processes stepping the batch (see ``SlowFastVectorEnv``).
        seed: seeds of a first reset (an integer: env ``i`` gets ``seed + i``; or one per env),
            as ``env.reset(seed=...)`` of each single env before it goes into a
            ``DummyVecEnv``. SB3's ``reset`` continues from there unless :meth:`seed` is called.
        episode_stats, monitor_file, override_existing, per_step_info: see
            :class:`SB3VecEnv`.
        **env_kwargs: keywords of the env (as ``gym.make``), e.g. ``max_episode_steps``.
    """
    from sp_gym.evaluation import make_vector_env
    from sp_gym.wrappers.vector import VectorSafetyPenalty

    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise InvalidParameterError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    if "autoreset_mode" in env_kwargs:
        raise InvalidParameterError("make_sb3_vec_env sets autoreset_mode='same_step' itself; "
                                    "do not pass it")
    per_env: list[float] | None = None
    if eps is not None:
        values = np.asarray(eps, dtype=np.float64)
        if values.ndim == 0:
            values = np.full(int(n_envs), float(values))
        if values.shape != (n_envs,):
            raise InvalidParameterError(
                f"make_sb3_vec_env: {values.size} eps values for n_envs={n_envs}; pass one "
                "eps or one per env")
        per_env = values.tolist()
    venv = make_vector_env(env_id, per_env, filter,
                           rescale, num_envs=int(n_envs), workers=workers,
                           autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
    if intervention_penalty or violation_penalty:
        venv = VectorSafetyPenalty(venv, intervention=intervention_penalty,
                                   violation=violation_penalty)
    if seed is not None:
        venv.reset(seed=seed if isinstance(seed, (int, np.integer)) else list(seed))
    return _sb3_class()(venv, episode_stats=episode_stats, monitor_file=monitor_file,
                        override_existing=override_existing, per_step_info=per_step_info)
