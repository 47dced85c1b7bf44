"""The arm's lane-parallel (SIMD) stepper against the generic compiled stepper it replaces.

The fast path claims the *same numbers* (same scheme, same operations in the same order), so
these tests compare for equality, not closeness: states, every output column (margin, argmin,
barrier, composite barrier, stats, input) and whole vector-env rollouts.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import sp_gym  # noqa: F401  (registers the ids)
from sp_gym import _arm_lanes
from sp_gym._arm_lanes import LANES, MAX_OBSTACLES, lane_params_ok, step_batch_hold
from sp_gym._fastmath import sincos, sincos_lanes
from sp_gym._jit import HAVE_NUMBA, njit
from sp_gym.envs.vector import SlowFastVectorEnv
from sp_gym.integrate import HDR_EPS, HDR_P, OUT_FINITE
from sp_gym.systems.arm import P_C0, P_NOBS, ArmParams

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the lane-parallel stepper is compiled")

ARM = "sp_gym/ArmMotor-v0"


def make_vec(num_envs: int, use_lanes: bool = True, **kwargs):
    old = SlowFastVectorEnv.use_lanes
    SlowFastVectorEnv.use_lanes = use_lanes
    try:
        return gym.make_vec(ARM, num_envs=num_envs, vectorization_mode="vector_entry_point",
                            **kwargs)
    finally:
        SlowFastVectorEnv.use_lanes = old


@njit
def _sincos_both(xs, s, c, sl, cl):
    for i in range(xs.shape[0]):
        s[i], c[i] = sincos(xs[i])
        sl[i], cl[i] = sincos_lanes(xs[i])


def test_sincos_lanes_is_bit_identical_to_sincos_in_range():
    rng = np.random.default_rng(0)
    k = np.arange(-60, 61) * (math.pi / 4)  # octant boundaries: every quadrant swap and sign
    xs = np.concatenate([rng.uniform(-10.0, 10.0, 100_000), rng.uniform(-7.9e5, 7.9e5, 10_000),
                         k, np.nextafter(k, np.inf), np.nextafter(k, -np.inf), [0.0, -0.0]])
    out = [np.empty_like(xs) for _ in range(4)]
    _sincos_both(xs, *out)
    np.testing.assert_array_equal(out[0], out[2])
    np.testing.assert_array_equal(out[1], out[3])


def _batch_inputs(n: int, eps: np.ndarray, seed: int, **kwargs):
    venv = make_vec(n, eps=eps, **kwargs)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    Y = venv.unwrapped.Y.copy()
    Y[:, :4] += rng.uniform(-1.5, 1.5, (n, 4))
    Y[:, 4:] = rng.uniform(-20.0, 20.0, (n, 2))
    A = rng.uniform(-60.0, 60.0, (n, 2))
    return venv.unwrapped, Y, A


def _both_paths(venv, Y, A, active, lane_ok=None):
    """(Y, OUT) after one step of the generic stepper and of lanes + generic on the fallback."""
    ctx1, ctx2 = venv.CTX.copy(), venv.CTX.copy()
    y1, y2 = Y.copy(), Y.copy()
    o1, o2 = np.zeros_like(venv.output), np.zeros_like(venv.output)
    venv.stepper(y1, A, ctx1, active, o1)
    ok = lane_params_ok(ctx2) if lane_ok is None else lane_ok
    fallback = np.zeros(len(Y), dtype=bool)
    step_batch_hold(y2, A, ctx2, active, o2, ok, fallback)
    lanes_only = (y2.copy(), o2.copy())
    venv.stepper(y2, A, ctx2, fallback, o2)
    return (y1, o1), (y2, o2), fallback, lanes_only


@pytest.mark.parametrize("n", [1, LANES, 3 * LANES + 17])
def test_one_step_equals_the_generic_stepper(n):
    rng = np.random.default_rng(n)
    # per-env eps across the range, including where the sub-steps double (1e-4: 10 of them)
    eps = rng.choice([1e-4, 3e-4, 1e-3, 1e-2, 0.05], size=n)
    venv, Y, A = _batch_inputs(n, eps, seed=n)
    active = rng.random(n) > 0.2
    (y1, o1), (y2, o2), fallback, _ = _both_paths(venv, Y, A, active)
    assert not fallback.any()
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(o1[active], o2[active])
    # inactive envs are not touched
    np.testing.assert_array_equal(y2[~active], Y[~active])
    np.testing.assert_array_equal(o2[~active], 0.0)


def test_rollout_equals_the_generic_stepper_over_many_steps():
    n = 2 * LANES + 5
    eps = np.geomspace(1e-4, 0.05, n)
    venv, Y, A = _batch_inputs(n, eps, seed=7)
    rng = np.random.default_rng(7)
    y_gen, y_lan = Y.copy(), Y.copy()
    active = np.ones(n, dtype=bool)
    for _ in range(60):
        A = np.clip(A + rng.normal(0.0, 10.0, A.shape), -60.0, 60.0)
        (y_gen, o1), _, _, _ = _both_paths(venv, y_gen, A, active)
        (_, _), (y_lan, o2), fallback, _ = _both_paths(venv, y_lan, A, active)
        assert not fallback.any()
        np.testing.assert_array_equal(y_gen, y_lan)
        np.testing.assert_array_equal(o1, o2)
    # the margins were really exercised: several constraints attained the minimum
    assert len(np.unique(o1[:, 1])) >= 3


def test_out_of_domain_lanes_fall_back_untouched():
    n = LANES + 3
    venv, Y, A = _batch_inputs(n, np.full(n, 1e-3), seed=1)
    Y[2, 0] = 1e6  # beyond sincos' argument reduction: math.sin in the generic stepper
    Y[5, 3] = 1e200  # overflows within the step: non-finite
    Y[LANES + 1, 4] = np.nan
    active = np.ones(n, dtype=bool)
    (y1, o1), (y2, o2), fallback, (y_lanes, o_lanes) = _both_paths(venv, Y, A, active)
    assert np.flatnonzero(fallback).tolist() == [2, 5, LANES + 1]
    # the fast path left them as they were, the generic one stepped them
    np.testing.assert_array_equal(y_lanes[fallback], Y[fallback])
    np.testing.assert_array_equal(o_lanes[fallback], 0.0)
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(o1, o2)
    assert o2[5, OUT_FINITE] == 0.0 and o2[2, OUT_FINITE] == 1.0


def test_lane_params_ok_excludes_reduced_model_and_other_parameters():
    n = 6
    venv, Y, A = _batch_inputs(n, np.array([1e-3, 0.0, 1e-2, 1e-3, 1e-3, 2e-3]), seed=2)
    ctx = venv.CTX.copy()
    o_p = int(ctx[0, HDR_P])
    ctx[3, o_p] *= 1.01  # another link mass
    ok = lane_params_ok(ctx)
    assert ok.tolist() == [True, False, True, False, True, True]
    assert ctx[1, HDR_EPS] == 0.0
    # the excluded envs are stepped by the generic stepper; all results as the generic one
    (y1, o1), (y2, o2), fallback, _ = _both_paths(venv, Y, A, np.ones(n, bool), lane_ok=ok)
    assert fallback.tolist() == [False, True, False, True, False, False]
    np.testing.assert_array_equal(y1[~fallback], y2[~fallback])
    np.testing.assert_array_equal(o1[~fallback], o2[~fallback])


def test_more_obstacles_than_the_fast_path_handles_use_the_generic_stepper():
    centres = tuple((2.0 + 0.1 * k, 1.0) for k in range(MAX_OBSTACLES + 1))
    venv = make_vec(3, eps=1e-3, params=ArmParams(obstacle_centres=centres))
    assert int(venv.unwrapped.system.p[P_NOBS]) == MAX_OBSTACLES + 1
    assert venv.unwrapped.lane_envs is not None
    assert not venv.unwrapped.lane_envs.any()
    # fewer obstacles: the fast path pads the centres with +inf, which never attain the minimum
    n = LANES + 1
    venv, Y, A = _batch_inputs(n, np.full(n, 1e-3), seed=3,
                               params=ArmParams(obstacle_centres=((1.2, -1.0), (0.0, 2.0))))
    assert venv.system.p[P_C0:].shape[0] == 4 and venv.lane_envs.all()
    (y1, o1), (y2, o2), fallback, _ = _both_paths(venv, Y, A, np.ones(n, bool))
    assert not fallback.any()
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(o1, o2)
    assert set(np.unique(o2[:, 1])) <= set(range(6))


@pytest.mark.parametrize("workers", [1, 2])
def test_vector_env_rollouts_are_identical_with_and_without_lanes(workers):
    n = 70
    eps = np.geomspace(1e-4, 0.05, n)
    kw = {"eps": eps, "max_episode_steps": 15}
    fast, slow = make_vec(n, True, workers=workers, **kw), make_vec(n, False, **kw)
    try:
        assert fast.unwrapped.lane_envs is not None and slow.unwrapped.lane_envs is None
        if workers == 2:
            assert fast.unwrapped.steps_in_workers
        rng = np.random.default_rng(11)
        o1, _ = fast.reset(seed=5)
        o2, _ = slow.reset(seed=5)
        np.testing.assert_array_equal(o1, o2)
        for _ in range(40):  # through autoresets
            a = rng.uniform(-60.0, 60.0, (n, 2)).astype(np.float32)
            r1, r2 = fast.step(a), slow.step(a)
            for x, y in zip(r1[:4], r2[:4]):
                np.testing.assert_array_equal(x, y)
            assert sorted(r1[4]) == sorted(r2[4])
            for k in r1[4]:
                np.testing.assert_array_equal(np.asarray(r1[4][k]), np.asarray(r2[4][k]),
                                              err_msg=k)
    finally:
        fast.close()
        slow.close()


def test_a_feedback_law_turns_the_fast_path_off():
    from sp_gym.wrappers import VectorCBFSafetyFilter

    venv = make_vec(4, eps=1e-3)
    assert venv.unwrapped.lane_envs is not None
    VectorCBFSafetyFilter(venv, method="qp")
    assert venv.unwrapped.lane_envs is None
    venv.unwrapped.set_feedback(None)
    assert venv.unwrapped.lane_envs is not None


def test_module_constants_match_the_arm():
    assert _arm_lanes.N_X == 4 and _arm_lanes.N_Z == 2 and _arm_lanes.N_U == 2
    assert int(ArmParams().pack()[P_NOBS]) <= MAX_OBSTACLES
