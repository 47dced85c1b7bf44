"""The native vector envs (``SlowFastVectorEnv``) and their safety wrappers.

Every result of a vector env is compared with ``num_envs`` single envs run one by one (same
seeds, same actions, gymnasium's ``NEXT_STEP`` autoreset emulated on the single side): the
vector env runs the same compiled stepper, so the numbers must agree exactly (to 1e-12).
"""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import sp_gym
from sp_gym.envs import INFO_KEYS
from sp_gym.envs.vector import SlowFastVectorEnv
from sp_gym.errors import (
    InvalidActionError,
    InvalidParameterError,
    SPGymError,
    UnknownArgumentError,
)
from sp_gym.evaluation import make_env, make_vector_env, violation_rates
from sp_gym.integrate import HDR_ATOL, HDR_RTOL, HOLD, get_stepper
from sp_gym.safety.filters import FilterStatus
from sp_gym.wrappers import (
    FILTER_INFO_KEYS,
    MONITOR_INFO_KEYS,
    CBFSafetyFilter,
    SafetyMonitor,
    VectorCBFSafetyFilter,
    VectorSafetyMonitor,
)

TOY, ARM, PLANT = "sp_gym/Toy-v0", "sp_gym/ArmMotor-v0", "sp_gym/PlantOptimizer-v0"
#: eps per env of a batch (one env at eps = 0, the reduced model, in each)
EPS = {TOY: [0.1, 0.0, 0.02], ARM: [0.005, 0.0, 0.001], PLANT: [0.05, 0.0, 0.01]}
ATOL = 1e-12
#: the step-info keys that the vector env also reports in its autoreset step (the reset info)
RESET_KEYS = ("eps", "min_margin", "min_margin_constraint", "h")


def make_vec(env_id: str, num_envs: int, **kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        **kwargs)


def random_actions(space: gym.spaces.Box, steps: int, num_envs: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(space.low, space.high, size=(steps, num_envs, *space.shape))


def assert_close(a, b, what: str) -> None:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, f"{what}: shape {a.shape} != {b.shape}"
    assert np.allclose(a, b, rtol=0.0, atol=ATOL, equal_nan=True), f"{what}: {a} != {b}"


def run_pair(venv, singles, actions, seed, on_step=None):
    """Step ``venv`` and the single envs side by side and compare everything the env reports.

    ``on_step(t, i, kind, vinfo, sinfo)`` gets each env's info (``kind``: ``"step"`` or
    ``"reset"``, the autoreset step). Returns the number of episode ends and autoresets per env.
    """
    n = len(singles)
    obs, _ = venv.reset(seed=seed)
    for i, s in enumerate(singles):
        so, _ = s.reset(seed=seed + i)
        assert np.array_equal(obs[i], so), f"env {i}: initial state differs"
    pending = [False] * n
    ends, resets = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    for t, A in enumerate(actions):
        obs, rew, term, trunc, info = venv.step(A)
        assert obs.dtype == np.float32 and obs.shape == venv.observation_space.shape
        assert rew.shape == term.shape == trunc.shape == (n,)
        for i, s in enumerate(singles):
            if pending[i]:  # NEXT_STEP: this call reset env i and ignored its action
                so, sinfo = s.reset()
                sr, st, su, kind = 0.0, False, False, "reset"
                resets[i] += 1
                for k in RESET_KEYS:
                    assert_close(info[k][i], sinfo[k], f"t={t} env {i} reset info[{k!r}]")
            else:
                so, sr, st, su, sinfo = s.step(A[i])
                kind = "step"
                for k in INFO_KEYS:
                    assert_close(info[k][i], sinfo[k], f"t={t} env {i} info[{k!r}]")
            assert np.array_equal(obs[i], so), f"t={t} env {i} ({kind}): {obs[i]} != {so}"
            assert abs(rew[i] - sr) <= ATOL, f"t={t} env {i} ({kind}): reward {rew[i]} != {sr}"
            assert (bool(term[i]), bool(trunc[i])) == (st, su), f"t={t} env {i} ({kind})"
            if on_step is not None:
                on_step(t, i, kind, info, sinfo)
            pending[i] = st or su
            ends[i] += pending[i]
    return ends, resets


# -- registration and construction -------------------------------------------------------------

@pytest.mark.parametrize("env_id", list(sp_gym.ENV_IDS))
def test_every_id_has_a_vector_entry_point(env_id):
    _, vec_entry, max_steps = sp_gym.ENV_IDS[env_id]
    spec = gym.spec(env_id)
    assert spec.vector_entry_point == vec_entry
    venv = make_vec(env_id, 3)
    single = gym.make(env_id)
    assert isinstance(venv, SlowFastVectorEnv)
    assert venv.num_envs == 3
    assert venv.max_episode_steps == max_steps  # the registration's horizon by default
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_action_space == single.action_space
    assert venv.single_observation_space == single.observation_space
    assert venv.action_space.shape == (3, *single.action_space.shape)
    assert venv.observation_space.shape == (3, *single.observation_space.shape)
    # no eps given: every env gets the single env's default
    np.testing.assert_array_equal(venv.eps, np.full(3, single.unwrapped.eps))
    assert make_vec(env_id, 2, max_episode_steps=7).max_episode_steps == 7


def test_one_batched_call_of_the_single_envs_stepper():
    venv = make_vec(ARM, 3, eps=np.array(EPS[ARM]))
    single = gym.make(ARM)
    step_ctx, step_batch = get_stepper(venv.unwrapped.system, HOLD)
    assert step_batch is not None
    assert venv.stepper is step_batch
    assert single.unwrapped.integrator.stepper is step_ctx
    # both entry points come from the same generated module (one copy of the physics)
    assert step_batch.py_func.__module__ == step_ctx.py_func.__module__
    calls = []

    def counting(Y, A, CTX, active, OUT):
        calls.append(active.copy())
        return step_batch(Y, A, CTX, active, OUT)

    venv._step_batch = counting
    # the arm's held-input steps take its lane-parallel stepper (same numbers, tests in
    # test_arm_lanes.py); the generic one runs only for the envs that it hands back
    kernel, lane_ok, fallback = venv._lanes
    lane_calls = []

    def counting_lanes(Y, A, CTX, active, OUT, ok, fb):
        lane_calls.append(active.copy())
        return kernel(Y, A, CTX, active, OUT, ok, fb)

    venv._lanes = (counting_lanes, lane_ok, fallback)
    venv.reset(seed=0)
    for A in random_actions(venv.single_action_space, 4, 3, seed=1):
        venv.step(A)
    assert len(lane_calls) == 4  # one call per vector step, all envs at once
    assert all(a.shape == (3,) and a.all() for a in lane_calls)
    # the reduced model (eps = 0) is not the lane stepper's: the generic one steps it
    assert (venv.eps == 0.0).any() and (venv.eps > 0.0).any()
    assert len(calls) == 4 and all(np.array_equal(a, venv.eps == 0.0) for a in calls)
    calls.clear()
    venv.use_lanes = False  # the generic stepper alone
    venv.set_feedback(None)
    assert venv.lane_envs is None and venv.stepper is step_batch
    venv._step_batch = counting
    for A in random_actions(venv.single_action_space, 4, 3, seed=2):
        venv.step(A)
    assert len(calls) == 4
    assert all(a.shape == (3,) and a.all() for a in calls)


@pytest.mark.parametrize("eps", [0.02, np.float64(0.02), [0.02], np.array([0.02])])
def test_scalar_eps_is_broadcast(eps):
    venv = make_vec(TOY, 3, eps=eps)
    _, info = venv.reset(seed=0)
    np.testing.assert_array_equal(info["eps"], [0.02, 0.02, 0.02])
    _, _, _, _, info = venv.step(np.zeros((3, 1)))
    np.testing.assert_array_equal(info["eps"], [0.02, 0.02, 0.02])


def test_eps_array_is_one_value_per_env():
    eps = np.array(EPS[TOY])
    venv = make_vec(TOY, 3, eps=eps)
    _, info = venv.reset(seed=0)
    np.testing.assert_array_equal(info["eps"], eps)
    _, _, _, _, info = venv.step(np.ones((3, 1)))
    np.testing.assert_array_equal(info["eps"], eps)
    # different eps, same start and action: the fast states must differ
    venv2 = make_vec(TOY, 3, eps=eps)
    obs, _ = venv2.reset(options={"state": np.tile([0.2, 0.1], (3, 1))})
    obs, *_ = venv2.step(np.ones((3, 1)))
    assert len({float(z) for z in obs[:, 1]}) == 3


# -- parity with single envs -----------------------------------------------------------------

@pytest.mark.parametrize("env_id", list(sp_gym.ENV_IDS))
def test_matches_single_envs_with_random_actions_and_autoreset(env_id):
    eps = EPS[env_id]
    n, horizon, steps = len(eps), 8, 20
    venv = make_vec(env_id, n, eps=np.array(eps), max_episode_steps=horizon)
    singles = [gym.make(env_id, eps=e, max_episode_steps=horizon) for e in eps]
    actions = random_actions(venv.single_action_space, steps, n, seed=3)
    ends, resets = run_pair(venv, singles, actions, seed=11)
    # episodes ended at steps 8 and 16, autoresets at 9 and 17 (then the rng streams continue)
    np.testing.assert_array_equal(ends, [2] * n)
    np.testing.assert_array_equal(resets, [2] * n)


def test_info_is_batched_with_the_single_env_keys_and_masks():
    venv = make_vec(ARM, 3, eps=np.array(EPS[ARM]))
    venv.reset(seed=0)
    _, _, _, _, info = venv.step(np.zeros((3, 2)))
    single = gym.make(ARM)
    single.reset(seed=0)
    *_, sinfo = single.step(np.zeros(2))
    assert set(sinfo) == set(INFO_KEYS)
    assert set(info) == set(INFO_KEYS) | {f"_{k}" for k in INFO_KEYS}
    for k in INFO_KEYS:
        assert isinstance(info[k], np.ndarray) and info[k].shape[0] == 3, k
        mask = info[f"_{k}"]
        assert mask.dtype == bool and mask.shape == (3,) and mask.all(), k
    assert info["u"].shape == (3, 2)
    assert info["min_margin_constraint"].dtype.kind == "i"
    assert info["nonfinite"].dtype == bool and not info["nonfinite"].any()


def test_reset_info_is_batched():
    venv = make_vec(ARM, 3, eps=np.array(EPS[ARM]))
    _, info = venv.reset(seed=4)
    for i in range(3):
        _, sinfo = gym.make(ARM, eps=EPS[ARM][i]).reset(seed=4 + i)
        for k in RESET_KEYS:
            assert_close(info[k][i], sinfo[k], f"env {i} reset info[{k!r}]")


def test_reset_info_has_the_single_env_reset_keys():
    venv = make_vec(TOY, 2)
    _, info = venv.reset(seed=0)
    _, sinfo = gym.make(TOY).reset(seed=0)
    assert set(sinfo) <= set(info)


def test_reset_info_has_masks():
    venv = make_vec(TOY, 2)
    _, info = venv.reset(seed=0)
    for k in [k for k in info if not k.startswith("_")]:
        assert f"_{k}" in info, k


def test_reset_state_option_matches_single_env():
    venv = make_vec(PLANT, 2, eps=np.array([0.05, 0.0]))
    Y = np.array([[3.0, -1.0, 0.0], [2.0, -2.0, 0.5]])
    obs, _ = venv.reset(options={"state": Y})
    for i, e in enumerate([0.05, 0.0]):
        so, _ = gym.make(PLANT, eps=e).reset(options={"state": Y[i]})
        np.testing.assert_array_equal(obs[i], so)  # eps = 0: z projected to the QP solution
    assert not np.array_equal(obs[1], Y[1].astype(np.float32))
    with pytest.raises(InvalidParameterError):
        venv.reset(options={"state": Y[:1]})
    with pytest.raises(SPGymError, match="bogus"):
        venv.reset(options={"bogus": 1})


def test_unknown_reset_option_raises_the_single_envs_error():
    with pytest.raises(UnknownArgumentError):
        gym.make(TOY).reset(options={"bogus": 1})  # the single env's contract
    with pytest.raises(UnknownArgumentError):
        make_vec(TOY, 2).reset(options={"bogus": 1})


# -- autoreset and seeding -----------------------------------------------------------------

def test_autoreset_next_step_semantics():
    venv = make_vec(TOY, 2, eps=0.1, max_episode_steps=3)
    ref = gym.make(TOY, eps=0.1)  # replays env 0's rng stream
    obs, _ = venv.reset(seed=5)
    np.testing.assert_array_equal(obs[0], ref.reset(seed=5)[0])
    a = np.full((2, 1), 2.0)
    for t in range(3):
        obs, rew, term, trunc, _ = venv.step(a)
        assert not term.any()
        assert trunc.tolist() == ([True, True] if t == 2 else [False, False])
        assert (rew < 0).all()
    # the step after the end: reset observation, reward 0, not done, action ignored
    obs, rew, term, trunc, info = venv.step(np.full((2, 1), -5.0))
    np.testing.assert_array_equal(obs[0], ref.reset()[0])
    np.testing.assert_array_equal(rew, [0.0, 0.0])
    assert not term.any() and not trunc.any()
    np.testing.assert_array_equal(info["cost"], [0.0, 0.0])
    # a new episode of 3 steps follows
    for t in range(3):
        _, _, term, trunc, _ = venv.step(a)
        assert trunc.tolist() == ([True, True] if t == 2 else [False, False])


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_autoreset_is_per_env():
    # env 0 terminates (non-finite state) at step 1; env 1 keeps going
    venv = make_vec(TOY, 2, eps=0.1, max_episode_steps=4)
    venv.reset(seed=0)
    _, rew, term, trunc, info = venv.step(np.array([[1e300], [1.0]]))
    assert term.tolist() == [True, False] and not trunc.any()
    assert info["nonfinite"].tolist() == [True, False]
    assert rew[0] == 0.0 and info["cost"][0] == 1.0 and info["min_margin"][0] == -math.inf
    obs, rew, term, trunc, _ = venv.step(np.ones((2, 1)))  # env 0 resets, env 1 steps
    ref = gym.make(TOY, eps=0.1)
    ref.reset(seed=0)
    np.testing.assert_array_equal(obs[0], ref.reset()[0])  # env 0's stream continues
    assert rew[0] == 0.0 and rew[1] < 0.0
    dones = []
    for _ in range(5):
        _, _, term, trunc, _ = venv.step(np.ones((2, 1)))
        dones.append((term | trunc).tolist())
    # env 1 ends after its 4th step (call 4), env 0 after 4 steps of its new episode (call 6)
    assert dones == [[False, False], [False, True], [False, False], [True, False],
                     [False, False]]


def test_seed_list_and_int_seed_offsets():
    venv = make_vec(ARM, 3)
    obs, _ = venv.reset(seed=[7, 3, 11])
    for i, s in enumerate([7, 3, 11]):
        np.testing.assert_array_equal(obs[i], gym.make(ARM).reset(seed=s)[0])
    obs, _ = venv.reset(seed=20)
    for i in range(3):
        np.testing.assert_array_equal(obs[i], gym.make(ARM).reset(seed=20 + i)[0])
    assert len({tuple(o) for o in obs}) == 3
    again, _ = venv.reset(seed=20)
    np.testing.assert_array_equal(obs, again)
    # no seed: each env's stream continues, as a single env's reset() does
    nxt, _ = venv.reset()
    for i in range(3):
        s = gym.make(ARM)
        s.reset(seed=20 + i)
        np.testing.assert_array_equal(nxt[i], s.reset()[0])
    with pytest.raises(InvalidParameterError, match="3 seeds"):
        venv.reset(seed=[1, 2])


# -- safety wrappers -------------------------------------------------------------------------

def _status_value(name: str) -> int:
    return int(FilterStatus[name.upper()])


@pytest.mark.parametrize("env_id", [TOY, ARM])
def test_vector_cbf_filter_and_monitor_match_single_wrappers(env_id):
    eps = EPS[env_id][:2] if env_id == ARM else EPS[env_id]
    n, horizon, steps = len(eps), 10, 25
    venv = VectorSafetyMonitor(VectorCBFSafetyFilter(
        make_vec(env_id, n, eps=np.array(eps), max_episode_steps=horizon), method="qp"))
    singles = [SafetyMonitor(CBFSafetyFilter(gym.make(env_id, eps=e, max_episode_steps=horizon),
                                             method="qp")) for e in eps]
    intervened, stats_seen = [], 0

    def check(t, i, kind, info, sinfo):
        nonlocal stats_seen
        for k in FILTER_INFO_KEYS:
            assert info[f"_{k}"][i], k
        if kind == "step":
            assert_close(info["filter/applied"][i], sinfo["filter/applied"], f"t={t} applied")
            assert info["filter/intervened"][i] == sinfo["filter/intervened"], f"t={t}"
            assert info["filter/status"][i] == _status_value(sinfo["filter/status"]), f"t={t}"
            assert_close(info["filter/correction"][i], sinfo["filter/correction"], "correction")
            assert info["filter/evals"][i] == sinfo["filter/evals"]
            assert info["filter/fallbacks"][i] == sinfo["filter/fallbacks"]
            assert_close(info["filter/nominal"][i], sinfo["filter/nominal"], "nominal")
            intervened.append(bool(sinfo["filter/intervened"]))
        ended = "safety/violation" in sinfo
        if ended:
            stats_seen += 1
            for k in MONITOR_INFO_KEYS:
                assert info[f"_{k}"][i], f"t={t} env {i}: mask of {k}"
                v, s = info[k][i], sinfo[k]
                if isinstance(s, str):
                    assert v == s, f"t={t} env {i} {k}"
                else:
                    assert_close(v, s, f"t={t} env {i} {k}")
        elif any(k in info for k in MONITOR_INFO_KEYS):
            assert not info[f"_{MONITOR_INFO_KEYS[0]}"][i], f"t={t} env {i}: stats too early"

    actions = random_actions(venv.single_action_space, steps, n, seed=7)
    ends, _ = run_pair(venv, singles, actions, seed=2, on_step=check)
    assert stats_seen == ends.sum() == 2 * n
    assert any(intervened) and not all(intervened)  # the filter had work to do


def test_vector_monitor_stats_only_when_an_episode_ends():
    horizon, ends_at = 30, (29, 60)  # episode ends; autoreset at 30, second episode 31..60
    venv = VectorSafetyMonitor(make_vec(TOY, 2, eps=0.0, max_episode_steps=horizon))
    singles = [SafetyMonitor(gym.make(TOY, eps=0.0, max_episode_steps=horizon))
               for _ in range(2)]
    steps_with_stats, violations = [], []

    def check(t, i, kind, info, sinfo):
        present = "safety/violation" in info
        assert present == any(k.startswith("safety/") for k in info)
        if i == 0:
            steps_with_stats.append(present)
        if present:
            for k in MONITOR_INFO_KEYS:
                np.testing.assert_array_equal(info[f"_{k}"], [t in ends_at] * 2)
        if "safety/violation" in sinfo:
            violations.append(sinfo["safety/violating_steps"])
            for k in MONITOR_INFO_KEYS:
                if isinstance(sinfo[k], str):
                    assert info[k][i] == sinfo[k], k
                else:
                    assert_close(info[k][i], sinfo[k], k)

    # full throttle toward the target: x moves 0.05 a step and leaves |x| <= 1 in 30 steps
    actions = np.full((61, 2, 1), 5.0)
    run_pair(venv, singles, actions, seed=0, on_step=check)
    assert steps_with_stats == [t in ends_at for t in range(61)]
    assert len(violations) == 4 and all(v > 0 for v in violations)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("env_id", [TOY, ARM, PLANT])
def test_nonfinite_step_info_matches_single_env(env_id):
    venv = make_vec(env_id, 2)
    single = gym.make(env_id)
    venv.reset(seed=0)
    single.reset(seed=0)
    n_u = venv.single_action_space.shape[0]
    _, _, _, _, info = venv.step(np.stack([np.full(n_u, 1e300), np.zeros(n_u)]))
    _, _, term, _, sinfo = single.step(np.full(n_u, 1e300))
    assert term and sinfo["nonfinite"] and info["nonfinite"][0]
    for k in INFO_KEYS:
        assert_close(info[k][0], sinfo[k], k)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_vector_monitor_matches_single_on_a_nonfinite_episode():
    venv = VectorSafetyMonitor(make_vec(TOY, 1, max_episode_steps=5))
    single = SafetyMonitor(gym.make(TOY, max_episode_steps=5))
    venv.reset(seed=0)
    single.reset(seed=0)
    for a in (1.0, 1.0, 1e300):
        _, _, term, _, info = venv.step(np.array([[a]]))
        _, _, sterm, _, sinfo = single.step(np.array([a]))
    assert term[0] and sterm
    for k in ("safety/min_h", "safety/min_V", "safety/min_margin", "safety/violating_steps"):
        assert_close(info[k][0], sinfo[k], k)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_nonfinite_at_the_time_limit_matches_single_env():
    venv = make_vec(TOY, 1, max_episode_steps=1)
    single = gym.make(TOY, max_episode_steps=1)
    venv.reset(seed=0)
    single.reset(seed=0)
    _, _, term, trunc, _ = venv.step(np.array([[1e300]]))
    _, _, sterm, strunc, _ = single.step(np.array([1e300]))
    assert (bool(term[0]), bool(trunc[0])) == (sterm, strunc)


def test_vector_wrappers_reject_non_native_vector_envs():
    sync = gym.make_vec(TOY, num_envs=2, vectorization_mode="sync")
    with pytest.raises(TypeError, match="VectorCBFSafetyFilter"):
        VectorCBFSafetyFilter(sync, method="qp")
    with pytest.raises(TypeError, match="VectorSafetyMonitor"):
        VectorSafetyMonitor(sync)
    sync.close()


def test_plant_optimizer_rejects_the_vector_cbf_filter():
    venv = make_vec(PLANT, 2)
    with pytest.raises(TypeError, match="VectorCBFSafetyFilter"):
        VectorCBFSafetyFilter(venv, method="qp")
    with pytest.raises(TypeError):
        CBFSafetyFilter(gym.make(PLANT), method="qp")  # as the single wrapper does
    # the env stays usable and unfiltered
    assert venv.feedback is HOLD
    venv.reset(seed=0)
    venv.step(np.zeros((2, 1)))


# -- bad input -----------------------------------------------------------------------------

@pytest.mark.parametrize("eps", [[0.1, 0.2], [0.1, 0.2, 0.3, 0.4], np.zeros((3, 2))])
def test_eps_of_the_wrong_length(eps):
    with pytest.raises(InvalidParameterError, match="eps must be a scalar or 3 values"):
        make_vec(TOY, 3, eps=eps)


@pytest.mark.parametrize("eps", [-0.1, [0.1, -1e-3, 0.1], [0.1, math.nan, 0.1], math.inf])
def test_negative_or_nonfinite_eps(eps):
    with pytest.raises(InvalidParameterError, match="eps"):
        make_vec(TOY, 3, eps=eps)


def test_exact_plant_rejects_nonzero_eps_in_the_batch():
    venv = make_vec(PLANT, 2, optimizer="exact")
    np.testing.assert_array_equal(venv.eps, [0.0, 0.0])
    with pytest.raises(InvalidParameterError, match="exact"):
        make_vec(PLANT, 2, optimizer="exact", eps=[0.0, 0.1])


@pytest.mark.parametrize("num_envs", [0, -1, 1.5, True])
def test_bad_num_envs(num_envs):
    with pytest.raises(InvalidParameterError, match="num_envs"):
        make_vec(TOY, num_envs)


def test_render_mode_is_rejected():
    with pytest.raises(InvalidParameterError, match="render"):
        make_vec(TOY, 2, render_mode="rgb_array")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_actions_raise_and_leave_the_state(bad):
    venv, fresh = make_vec(ARM, 3), make_vec(ARM, 3)
    venv.reset(seed=1)
    fresh.reset(seed=1)
    A = np.zeros((3, 2))
    A[1, 0] = bad
    with pytest.raises(InvalidActionError, match=r"finite; envs \[1\]"):
        venv.step(A)
    ok = np.ones((3, 2))
    np.testing.assert_array_equal(venv.step(ok)[0], fresh.step(ok)[0])


@pytest.mark.parametrize("shape", [(4, 2), (3, 3), (3,), (2, 2), (3, 2, 2)])
def test_wrong_action_shape(shape):
    venv = make_vec(ARM, 3)
    venv.reset(seed=0)
    with pytest.raises(InvalidActionError, match="shape"):
        venv.step(np.zeros(shape))


def test_transposed_action_batch_is_rejected():
    venv = make_vec(ARM, 3)
    venv.reset(seed=0)
    with pytest.raises(InvalidActionError):
        venv.step(np.arange(6.0).reshape(2, 3))


# -- violation_rates: vectorised == one by one ---------------------------------------------

class ProportionalPolicy:
    """A deterministic clipped P(D) controller in the rescaled [-1, 1] action space.

    ``predict`` takes one observation or a batch and answers in the same form (as SB3 does).
    """

    def __init__(self, index, target, kp, vel_index=None, kd=0.0):
        self.index, self.target = list(index), np.asarray(target, dtype=np.float64)
        self.kp, self.vel_index, self.kd = kp, vel_index, kd

    def predict(self, obs, deterministic=True):
        assert deterministic
        o = np.asarray(obs, dtype=np.float64)
        batch = np.atleast_2d(o)
        a = self.kp * (self.target - batch[:, self.index])
        if self.vel_index is not None:
            a = a - self.kd * batch[:, self.vel_index]
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        return (a if o.ndim == 2 else a[0]), None


ARM_POLICY = ProportionalPolicy([0, 1], [math.pi, 0.0], 2.0, [2, 3], 0.2)
TOY_POLICY = ProportionalPolicy([0], [1.5], 2.0)


@pytest.mark.parametrize("env_id, filter, policy, eps, episodes", [
    (TOY, "none", TOY_POLICY, [0.1, 0.0], 3),
    (ARM, "qp", ARM_POLICY, [0.005, 0.0], 1),
    # episodes following each other in the same env (the adaptive sub-step is reset)
    (ARM, "qp", ARM_POLICY, [0.005, 0.0], 3),
])
def test_violation_rates_vectorized_equals_sequential(env_id, filter, policy, eps, episodes):
    kw = dict(episodes=episodes, seed=5, filter=filter, max_episode_steps=40)
    seq = violation_rates(policy, env_id, eps, vectorized=False, **kw)
    vec = violation_rates(policy, env_id, eps, vectorized=True, **kw)
    assert len(seq) == len(vec) == 2
    for s, v in zip(seq, vec):
        assert s == v
    if filter == "none":
        assert sum(r["violations"] for r in seq) > 0  # the toy policy leaves |x| <= 1
    else:
        assert all(r["intervention_rate"] > 0 for r in seq)  # the filter acts on the arm


def _episode(env, seed, policy, steps=40):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(policy.predict(obs)[0])
        out.append(obs)
    return np.array(out)


def test_filtered_episode_does_not_depend_on_the_previous_one():
    used = make_env(ARM, 0.005, "qp", max_episode_steps=40)
    _episode(used, 6, ARM_POLICY)
    again = _episode(used, 7, ARM_POLICY)
    fresh = _episode(make_env(ARM, 0.005, "qp", max_episode_steps=40), 7, ARM_POLICY)
    np.testing.assert_array_equal(again, fresh)


def test_filtered_vector_episode_does_not_depend_on_the_previous_one():
    used = make_vector_env(ARM, [0.005], "qp", max_episode_steps=40)
    _episode(used, 6, ARM_POLICY)  # ends (truncated) at its 40th step
    again = _episode(used, 7, ARM_POLICY)
    fresh = _episode(make_vector_env(ARM, [0.005], "qp", max_episode_steps=40), 7, ARM_POLICY)
    np.testing.assert_array_equal(again, fresh)


# -- worker processes (workers=k) ---------------------------------------------------------------

def _rollout(venv, actions, seed):
    obs, _ = venv.reset(seed=seed)
    out = [obs]
    infos = []
    for A in actions:
        obs, rew, term, trunc, info = venv.step(A)
        out.append(obs)
        infos.append((rew, term, trunc, info))
    return np.array(out), infos


def test_workers_give_identical_results_with_filter_monitor_and_autoreset():
    eps = np.array([0.005, 0.0, 0.001, 0.02, 0.035])
    kw = {"eps": eps, "max_episode_steps": 12}
    actions = random_actions(make_vec(ARM, 5, **kw).single_action_space, 30, 5, seed=3)
    one = VectorSafetyMonitor(VectorCBFSafetyFilter(make_vec(ARM, 5, **kw), method="qp"))
    two = VectorSafetyMonitor(VectorCBFSafetyFilter(make_vec(ARM, 5, workers=2, **kw),
                                                    method="qp"))
    try:
        assert two.unwrapped.workers == 2 and two.unwrapped.steps_in_workers
        assert two.unwrapped.rewards_in_workers  # the rewards too are computed in the workers
        obs1, inf1 = _rollout(one, actions, seed=4)
        obs2, inf2 = _rollout(two, actions, seed=4)
        np.testing.assert_array_equal(obs1, obs2)
        for (r1, t1, u1, i1), (r2, t2, u2, i2) in zip(inf1, inf2):
            np.testing.assert_array_equal(r1, r2)
            np.testing.assert_array_equal(t1, t2)
            np.testing.assert_array_equal(u1, u2)
            assert sorted(i1) == sorted(i2)
            for k in i1:
                np.testing.assert_array_equal(np.asarray(i1[k]), np.asarray(i2[k]), err_msg=k)
        # the filter really ran in the workers (evaluations are counted there)
        assert np.asarray(inf2[-1][3]["filter/evals"]).sum() > 0
    finally:
        two.close()
    # closing stops the workers; the env keeps working in this process
    assert two.unwrapped.pool is None
    two.reset(seed=4)
    two.step(actions[0])


def test_workers_split_the_batch_and_close_frees_shared_memory():
    venv = make_vec(TOY, 7, workers=3)
    pool = venv.unwrapped.pool
    assert [hi - lo for lo, hi in pool._slices] == [2, 3, 2]
    names = list(pool.shared_memory_names)
    procs = list(pool.processes)
    assert venv.unwrapped.rewards_in_workers  # the toy's rewards are computed in the workers
    venv.reset(seed=0)
    one = make_vec(TOY, 7)
    one.reset(seed=0)
    A = np.linspace(-1.0, 1.0, 7)[:, None]
    np.testing.assert_array_equal(venv.step(A)[1], one.step(A)[1])
    venv.close()
    assert all(p.poll() is not None for p in procs)
    from multiprocessing.shared_memory import SharedMemory
    for name in names:
        with pytest.raises(FileNotFoundError):
            SharedMemory(name=name)


def test_an_unclosed_vector_env_with_workers_exits_quietly():
    # an env never closed (here kept alive to the final collection by a reference cycle) still
    # has arrays over its shared blocks at interpreter exit; SharedMemory.__del__ used to print
    # a BufferError traceback for each block then
    script = (
        "import numpy as np, gymnasium as gym, sp_gym\n"
        "v = gym.make_vec('sp_gym/Toy-v0', num_envs=4, workers=2,"
        " vectorization_mode='vector_entry_point')\n"
        "v.reset(seed=0)\n"
        "v.step(np.zeros((4, 1)))\n"
        "v.cycle = v\n"
        "print('stepped')\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "stepped"
    assert "BufferError" not in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_output_rows_are_the_steppers_output_blocks():
    venv = make_vec(ARM, 3, eps=np.array([1e-3, 0.0, 0.02])).unwrapped
    venv.reset(seed=0)
    venv.step(np.array([[5.0, -3.0], [0.0, 1.0], [-2.0, 2.0]]))
    o = int(venv.CTX[0, 9])  # the layout's output offset
    block = venv.CTX[:, o:o + venv.output.shape[1]]
    np.testing.assert_array_equal(venv.output, block)
    assert venv.output.flags.c_contiguous


@pytest.mark.parametrize("workers", [0, -2, 1.5, True])
def test_bad_workers(workers):
    with pytest.raises(InvalidParameterError, match="workers"):
        make_vec(TOY, 2, workers=workers)


def test_more_workers_than_envs():
    with pytest.raises(InvalidParameterError, match="workers=3 exceeds num_envs=2"):
        make_vec(TOY, 2, workers=3)


def test_a_dead_worker_raises_a_clear_error():
    venv = make_vec(TOY, 4, workers=2)
    venv.reset(seed=0)
    proc = venv.unwrapped.pool.processes[-1]
    proc.kill()
    proc.wait()
    with pytest.raises(RuntimeError, match="worker .* died"):
        venv.step(np.zeros((4, 1)))
    with pytest.raises(RuntimeError, match="workers are stopped.*build a new vector env"):
        venv.step(np.zeros((4, 1)))
    venv.close()


def test_violation_rates_with_workers_match_one_process():
    class ClippedPD:
        def predict(self, obs, deterministic=True):
            obs = np.atleast_2d(obs)
            return np.clip(0.3 * (np.array([math.pi, 0.0]) - obs[:, :2]) - 0.1 * obs[:, 2:4],
                           -1.0, 1.0), None

    kw = {"max_episode_steps": 60}
    one = violation_rates(ClippedPD(), ARM, [0.005, 0.03], 3, seed=5, **kw)
    two = violation_rates(ClippedPD(), ARM, [0.005, 0.03], 3, seed=5, workers=2, **kw)
    assert one == two
    assert all(r["intervention_rate"] > 0 for r in one)  # the filter had work to do


@pytest.mark.parametrize("value", ["-1", "soon", "nan", "inf"])
def test_bad_worker_spin_setting_is_a_clear_error(monkeypatch, value):
    monkeypatch.setenv("SP_GYM_WORKER_SPIN", value)
    with pytest.raises(InvalidParameterError, match=f"SP_GYM_WORKER_SPIN.*{value}"):
        make_vec(TOY, 2, workers=2)


def test_workers_without_polling_give_the_same_results(monkeypatch):
    actions = random_actions(make_vec(ARM, 4).single_action_space, 6, 4, seed=1)
    runs = []
    for spin in ("0", "0.002"):
        monkeypatch.setenv("SP_GYM_WORKER_SPIN", spin)
        venv = make_vec(ARM, 4, workers=2, eps=np.array([1e-3, 5e-3, 0.0, 0.02]))
        try:
            runs.append(_rollout(venv, actions, seed=2)[0])
        finally:
            venv.close()
    venv = make_vec(ARM, 4, eps=np.array([1e-3, 5e-3, 0.0, 0.02]))
    runs.append(_rollout(venv, actions, seed=2)[0])
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])


def test_worker_split_follows_the_measured_speed_and_results_do_not_depend_on_it():
    eps = np.array([1e-3, 5e-3, 0.0, 0.02, 0.01, 2e-3, 0.03, 1e-4])
    actions = random_actions(make_vec(ARM, 8).single_action_space, 8, 8, seed=6)
    ref = _rollout(make_vec(ARM, 8, eps=eps), actions, seed=1)[0]
    venv = make_vec(ARM, 8, workers=2, eps=eps)
    pool = venv.unwrapped.pool
    try:
        # the split is proportional to each process's speed, at least one env each
        assert pool._split([1.0, 1.0]) == [(0, 4), (4, 8)]
        assert pool._split([1.0, 3.0]) == [(0, 6), (6, 8)]
        assert pool._split([1.0, 1e6]) == [(0, 7), (7, 8)]
        assert pool._split([1e6, 1.0]) == [(0, 1), (1, 8)]
        # a worker measured 4x slower per env gets a quarter of this process's share
        venv.reset(seed=1)
        calls = []
        original = pool._run

        def slow_worker(what, messages, local=None):
            times = original(what, messages, local=local)
            calls.append([b - a for a, b in pool.slices])
            return [times[0], 4.0 * times[0] * (calls[-1][1] / calls[-1][0])]

        pool._run = slow_worker
        for _ in range(12):
            venv.step(actions[0])
        assert calls[0] == [4, 4] and calls[-1] == [6, 2]
        # whatever the split, each env gets the same steps as in one process
        pool._run = original
        pool._cost = [1.0, 5.0]
        pool._slices = pool._split(pool._cost)
        got = _rollout(venv, actions, seed=1)[0]
        np.testing.assert_array_equal(got, ref)
    finally:
        venv.close()


@pytest.mark.parametrize("env_id, kwargs, spread", [
    (ARM, {"reward_weights": (0.3, 2e-3), "target_bonus": 1.5}, 1.0),
    (TOY, {"x_target": 0.7}, 1.0),
    (PLANT, {"x_target": 1.3}, 0.1),  # its weights are 0.01 and 0.001
])
def test_batch_reward_kernel_equals_the_single_env_reward_bit_for_bit(env_id, kwargs, spread):
    """Every env has a compiled batch reward kernel (so the workers compute the rewards): on
    a batch it gives, row by row and bit for bit, the reward the single env's ``step`` returns
    from the same state under the same action."""
    env = gym.make(env_id, eps=1e-3, **kwargs).unwrapped
    kernel, params = env.reward_kernel()
    rng = np.random.default_rng(8)
    n_y = env.integrator.y.shape[0]
    n_u = env.action_space.shape[0]
    starts = rng.normal(0.0, 0.3, (64, n_y)) + env.reset(seed=0)[0]
    A = rng.uniform(-1, 1, (64, n_u)) * env.action_space.high
    single, after = [], []
    for y, a in zip(starts, A):
        env.reset(options={"state": y})
        _, reward, *_ = env.step(a)
        single.append(reward)
        after.append(env.integrator.y.copy())
    batch = np.empty(64)
    kernel(np.array(after), A, np.asarray(params, np.float64), batch)
    np.testing.assert_array_equal(batch, single)
    assert np.ptp(batch) > spread  # not constant


def test_vector_env_takes_the_single_envs_tolerances():
    """``rtol``/``atol`` reach every env's context, and filtered runs equal single envs."""
    kw = {"eps": np.array([0.01, 0.002]), "rtol": 1e-9, "atol": 1e-11}
    venv = VectorCBFSafetyFilter(make_vec(ARM, 2, **kw), method="qp")
    base = venv.unwrapped
    assert base.tolerances == (1e-9, 1e-11)
    np.testing.assert_array_equal(base.CTX[:, HDR_RTOL:HDR_ATOL + 1], [[1e-9, 1e-11]] * 2)
    actions = random_actions(venv.single_action_space, 8, 2, seed=2)
    venv.reset(seed=0)
    for A in actions:
        venv.step(A)
    for i, eps in enumerate(kw["eps"]):
        env = CBFSafetyFilter(gym.make(ARM, eps=float(eps), rtol=1e-9, atol=1e-11), method="qp")
        env.reset(seed=i)
        for A in actions:
            env.step(A[i])
        np.testing.assert_array_equal(env.unwrapped.integrator.y, base.Y[i])
    # set_tolerances re-installs the filter with the new values
    base.set_tolerances(1e-7, 1e-9)
    np.testing.assert_array_equal(base.CTX[:, HDR_RTOL:HDR_ATOL + 1], [[1e-7, 1e-9]] * 2)
    with pytest.raises(InvalidParameterError, match="rtol"):
        base.set_tolerances(-1.0)


def test_a_pickle_of_an_earlier_version_steps_as_the_original() -> None:
    # an env pickled before the SAME_STEP mask `_every` existed gets it on unpickling
    import pickle

    env = make_vec("sp_gym/ArmMotor-v0", 3, eps=0.01, autoreset_mode=AutoresetMode.SAME_STEP)
    env.reset(seed=4)
    old = pickle.loads(pickle.dumps(env.unwrapped))
    del old.__dict__["_every"]
    back = pickle.loads(pickle.dumps(old))
    actions = random_actions(env.single_action_space, 5, 3, seed=1)
    for a in actions:
        want = env.step(a)
        got = back.step(a)
        np.testing.assert_array_equal(want[0], got[0])
        np.testing.assert_array_equal(want[1], got[1])
