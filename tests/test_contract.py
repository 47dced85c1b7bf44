"""The same contract tests for every registered system and env: the built-ins and the worked
example of ``docs/custom_system.md`` (parametrised over the registry, ``conftest.CONTRACT_IDS``).

Per system: the declared API (dimensions, every kernel present after completion, the attributes
with their defaults), the reduced model against the full one (``f0 + G u = f(x, z_eq(x,u), u)``,
``g(z_eq) = 0``), ``f`` affine in ``z`` with ``B = df/dz``, the derived kernels equal to the
compositions of the primitives, and gradients against central differences. Per env: gymnasium's
``check_env``, same-seed determinism, pickling, the ``info`` contract, the single env against the
native vector env bit for bit (rewards and success included: written once, batch-first), the
CBF filter at stage rate and the safety monitor.
"""

from __future__ import annotations

import math
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sp_gym
from sp_gym import registry
from sp_gym.envs import INFO_KEYS
from sp_gym.systems.base import DERIVED_KERNELS, PRIMITIVE_KERNELS, SlowFastSystem
from sp_gym.wrappers import CBFSafetyFilter, SafetyMonitor
from sp_gym.wrappers.safety_monitor import MONITOR_INFO_KEYS

try:
    from tests.conftest import BUILTIN_IDS, CONTRACT_IDS, EXAMPLE_ID
except ImportError:  # pragma: no cover - depends on how pytest puts tests/ on sys.path
    from conftest import BUILTIN_IDS, CONTRACT_IDS, EXAMPLE_ID

EXPECTED_CHECK_ENV_WARNINGS = (
    "we recommend using a symmetric and normalized space",
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
)


def _actions(space: gym.spaces.Box, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(space.low, space.high).astype(np.float32) for _ in range(n)]


def _states(env: gym.Env, n: int, seed: int) -> list[np.ndarray]:
    """``n`` states near the env's starts: its initial-state draws, perturbed."""
    rng = np.random.default_rng(seed)
    base = env.unwrapped
    return [base.initial_state(rng) + rng.normal(0.0, 0.2, base.integrator.y.shape)
            for _ in range(n)]


def test_example_id_is_the_one_the_example_registers(example) -> None:
    assert example.ENV_ID == EXAMPLE_ID
    assert EXAMPLE_ID in sp_gym.ENV_IDS and EXAMPLE_ID in gym.registry
    assert set(BUILTIN_IDS) == {"sp_gym/Toy-v0", "sp_gym/ArmMotor-v0", "sp_gym/PlantOptimizer-v0"}


# -- the system API -----------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", CONTRACT_IDS)
def test_system_declares_the_api(env_id, env_id_registered) -> None:
    entry = registry.ENVS[env_id_registered(env_id)]
    cls = entry.system_class()
    assert issubclass(cls, SlowFastSystem)
    system = cls()
    assert gym.make(env_id).unwrapped.system == system  # the env steps the registered system
    for name in PRIMITIVE_KERNELS + DERIVED_KERNELS[:-1]:  # all but the optional fused filter
        assert callable(getattr(cls.kernels, name)), name
    p = np.asarray(system.lyapunov_P)
    assert p.shape == (cls.n_z, cls.n_z) and np.allclose(p, p.T)
    assert np.all(np.linalg.eigvalsh(p) > 0)
    assert np.asarray(system.fast_diag).shape == (cls.n_z,)
    assert system.default_alpha > 0 and system.default_eta >= 0
    assert len(system.constraint_names) == system.n_constraints >= 1


@pytest.mark.parametrize("env_id", CONTRACT_IDS)
def test_reduced_model_and_derived_kernels(env_id, env_id_registered) -> None:
    env = gym.make(env_id_registered(env_id)).unwrapped
    system, k, p = env.system, type(env.system).kernels, env.system.p_kernel
    n_x, n_z, n_c = system.n_x, system.n_z, system.n_constraints
    for i, (y, a) in enumerate(zip(_states(env, 12, 0), _actions(env.action_space, 12, 1))):
        x, z, u = y[:n_x], y[n_x:], a.astype(np.float64)
        zeq = system.z_eq(x, u)
        assert np.allclose(system.fast(zeq, x, u), 0.0, atol=1e-9), i  # Assumption 2
        if env.supports_cbf_filter:  # (the plant's reduced_affine is in its physical input)
            f0, g = system.reduced_affine(x)
            np.testing.assert_allclose(f0 + g @ u, system.reduced(x, u), rtol=1e-10, atol=1e-10)
        b = np.empty((n_x, n_z))
        k.slow_jac_z(x, p, b)
        np.testing.assert_allclose(system.slow(x, z, u) - system.slow(x, np.zeros(n_z), u),
                                   b @ z, rtol=1e-9, atol=1e-9)  # f affine in z
        # the derived (or overriding) kernels equal the primitives' composition, bit for bit
        val, grad = system.constraints(x)
        cv = np.empty(n_c)
        k.constraint_values(x, p, cv)
        np.testing.assert_array_equal(cv, val)
        out, cval, bb = np.empty(n_x), np.empty(n_c), np.empty((n_x, n_z))
        k.slow_constraints_jac(x, z, u, p, out, cval, bb)
        np.testing.assert_array_equal(out, system.slow(x, z, u))
        np.testing.assert_array_equal(cval, val)
        np.testing.assert_array_equal(bb, b)
        k.slow_constraints(x, z, u, p, out, cval)
        np.testing.assert_array_equal(out, system.slow(x, z, u))
        gm = np.empty(n_z)
        k.fast_in_mode(z, x, u, p, z, gm)
        np.testing.assert_array_equal(gm, system.fast(z, x, u))
        # gradients against central differences
        h, gh = system.barrier(x)
        d = 1e-6
        num_h = [(system.barrier(x + d * e)[0] - system.barrier(x - d * e)[0]) / (2 * d)
                 for e in np.eye(n_x)]
        np.testing.assert_allclose(gh, num_h, rtol=1e-5, atol=1e-5)
        num_c = np.array([(system.constraints(x + d * e)[0] - system.constraints(x - d * e)[0])
                          / (2 * d) for e in np.eye(n_x)]).T
        np.testing.assert_allclose(grad, num_c, rtol=1e-5, atol=1e-5)


# -- the env ------------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", CONTRACT_IDS)
def test_check_env_and_determinism(env_id, env_id_registered) -> None:
    env_id = env_id_registered(env_id)
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        check_env(gym.make(env_id).unwrapped, skip_render_check=True)
    unexpected = [str(r.message) for r in records
                  if not any(e in str(r.message) for e in EXPECTED_CHECK_ENV_WARNINGS)]
    assert not unexpected
    runs = []
    for _ in range(2):
        env = gym.make(env_id)
        obs, info = env.reset(seed=5)
        assert set(info) >= {"eps", "min_margin", "min_margin_constraint", "cost", "h"}
        trace = [obs]
        for a in _actions(env.action_space, 15, 2):
            obs, r, term, trunc, info = env.step(a)
            assert set(INFO_KEYS) <= set(info)
            assert isinstance(r, float) and not term and not trunc
            trace += [obs, np.array([r, info["min_margin"], info["h"], info["V"]])]
        runs.append(np.concatenate([np.ravel(t) for t in trace]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert gym.spec(env_id).max_episode_steps == registry.ENVS[env_id].max_episode_steps


@pytest.mark.parametrize("env_id", CONTRACT_IDS)
def test_pickle_round_trip(env_id, env_id_registered) -> None:
    env = gym.make(env_id_registered(env_id)).unwrapped
    env.reset(seed=1)
    acts = _actions(env.action_space, 6, 3)
    for a in acts[:3]:
        env.step(a)
    copy = pickle.loads(pickle.dumps(env))
    for a in acts[3:]:
        o1, r1, *_ = env.step(a)
        o2, r2, *_ = copy.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


@pytest.mark.parametrize("env_id", CONTRACT_IDS)
def test_vector_env_equals_single_envs_bit_for_bit(env_id, env_id_registered) -> None:
    """The registry's vector entry point steps the same kernels: observations, rewards (the one
    batch reward kernel), safety info and success agree with single envs exactly."""
    env_id = env_id_registered(env_id)
    eps = [0.02, 0.005, 0.05]
    venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", eps=eps)
    assert venv.spec.vector_entry_point == registry.ENVS[env_id].vector_entry_point
    singles = [gym.make(env_id, eps=e).unwrapped for e in eps]
    starts = np.array(_states(singles[0], 3, 4))
    vobs, _ = venv.reset(options={"state": starts})
    for s, y in zip(singles, starts):
        s.reset(options={"state": y})
    acts = [np.stack(a) for a in zip(*[_actions(s.action_space, 10, 7 + i)
                                        for i, s in enumerate(singles)])]
    for a in acts:
        vobs, vr, vterm, _, vinfo = venv.step(a)
        for i, s in enumerate(singles):
            obs, r, term, _, info = s.step(a[i])
            np.testing.assert_array_equal(vobs[i], obs)
            assert vr[i] == r and vterm[i] == term
            for key in ("min_margin", "h", "V", "cost"):
                assert vinfo[key][i] == info[key] or (math.isnan(info[key])
                                                      and math.isnan(vinfo[key][i])), key
            assert bool(venv.unwrapped.success()[i]) == s.is_success()
    venv.close()


@pytest.mark.parametrize("env_id", CONTRACT_IDS)
def test_filter_at_stage_rate_and_monitor(env_id, env_id_registered) -> None:
    env_id = env_id_registered(env_id)
    base = gym.make(env_id)
    if not base.unwrapped.supports_cbf_filter:
        with pytest.raises(Exception, match="filter"):
            CBFSafetyFilter(base, method="qp")
        return
    env = SafetyMonitor(CBFSafetyFilter(gym.make(env_id, max_episode_steps=25), method="qp"))
    env.reset(seed=0)
    done, steps = False, 0
    while not done:
        a = env.action_space.high  # push as hard as allowed
        _, _, term, trunc, info = env.step(a)
        done, steps = term or trunc, steps + 1
        assert "filter/intervened" in info
    assert steps == 25
    assert set(MONITOR_INFO_KEYS) <= set(info)
    assert info["safety/episode_steps"] == 25
