"""Contract tests over every registered env id, plus the envs' own behaviour.

After gymnasium's ``tests/envs/test_envs.py``: ``check_env``, the passive checker, same-seed
determinism, pickle round-trip; then eps = 0, the ``info`` contract, exact resets, validation of
every argument, non-finite handling, truncation and rendering.
"""

from __future__ import annotations

import math
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.linalg import expm

import sp_gym
from sp_gym.envs import INFO_KEYS
from sp_gym.errors import InvalidActionError, InvalidParameterError, UnknownArgumentError

ENV_IDS = sorted(sp_gym.ENV_IDS)

#: Warnings check_env may give for these envs, by design: the action spaces are physical
#: (volts, ...) rather than normalised, and the states are unbounded.
EXPECTED_CHECK_ENV_WARNINGS = (
    "we recommend using a symmetric and normalized space",
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
)


def _unexpected(records, expected=()) -> list[str]:
    return [str(r.message) for r in records
            if not any(e in str(r.message) for e in expected)]


def _actions(env, n: int, seed: int = 0) -> list[np.ndarray]:
    space = env.action_space
    rng = np.random.default_rng(seed)
    return [rng.uniform(space.low, space.high).astype(np.float32) for _ in range(n)]


def _same_info(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k, va in a.items():
        vb = b[k]
        if isinstance(va, np.ndarray):
            if not np.array_equal(va, vb):
                return False
        elif not (va == vb or (isinstance(va, float) and math.isnan(va) and math.isnan(vb))):
            return False
    return True


def _n_constraints(env) -> int:
    return env.unwrapped.system.n_constraints


# --------------------------------------------------------------------------------------------
# contract tests, every registered id
# --------------------------------------------------------------------------------------------


def test_registry_lists_the_envs():
    assert set(ENV_IDS) == {"sp_gym/Toy-v0", "sp_gym/ArmMotor-v0", "sp_gym/PlantOptimizer-v0"}
    for env_id, (entry, vector_entry, steps) in sp_gym.ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == steps
        assert spec.entry_point == entry and spec.vector_entry_point == vector_entry


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert _unexpected(records, EXPECTED_CHECK_ENV_WARNINGS) == []
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_passive_checker_random_steps(env_id):
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        env = gym.make(env_id)  # default wrappers include PassiveEnvChecker
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(50):
            obs, reward, terminated, truncated, _info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert np.isfinite(reward) and not terminated and not truncated
        env.close()
    assert _unexpected(records) == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_determinism(env_id):
    env_a, env_b, env_c = gym.make(env_id), gym.make(env_id), gym.make(env_id)
    obs_a, info_a = env_a.reset(seed=123)
    obs_b, info_b = env_b.reset(seed=123)
    obs_c, _ = env_c.reset(seed=124)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert _same_info(info_a, info_b)
    assert not np.array_equal(obs_a, obs_c)
    for a in _actions(env_a, 100):
        ra = env_a.step(a)
        rb = env_b.step(a)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1] and ra[2] == rb[2] and ra[3] == rb[3]
        assert _same_info(ra[4], rb[4])
    # a re-seeded reset reproduces the first start exactly
    np.testing.assert_array_equal(env_a.reset(seed=123)[0], obs_b)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pickle_round_trip(env_id):
    env = gym.make(env_id)
    env.reset(seed=5)
    for a in _actions(env, 10, seed=1):
        env.step(a)
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(clone.unwrapped.x, env.unwrapped.x)
    np.testing.assert_array_equal(clone.unwrapped.z, env.unwrapped.z)
    for a in _actions(env, 20, seed=2):
        ra, rb = env.step(a), clone.step(a)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1:4] == rb[1:4]
        assert _same_info(ra[4], rb[4])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_eps_zero_is_the_reduced_model(env_id):
    env = gym.make(env_id, eps=0.0)
    obs, info = env.reset(seed=3)
    assert info["eps"] == 0.0
    system = env.unwrapped.system
    for a in _actions(env, 50, seed=3):
        obs, reward, terminated, _, info = env.step(a)
        assert np.all(np.isfinite(obs)) and np.isfinite(reward) and not terminated
        # z is algebraic: the equilibrium at the applied input
        np.testing.assert_allclose(env.unwrapped.z, system.z_eq(env.unwrapped.x, info["u"]),
                                   rtol=1e-14, atol=1e-14)
        # the composite barrier reduces to h (no boundary-layer error)
        assert info["V"] == pytest.approx(info["h"], abs=1e-12)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_info_keys_and_types_of_every_step(env_id):
    env = gym.make(env_id)
    env.reset(seed=9)
    unwrapped = env.unwrapped
    system = unwrapped.system
    n_u = system.n_u
    lyap = np.asarray(system.lyapunov_P)
    for a in _actions(env, 60, seed=9):
        x_start = unwrapped.x
        _, _, _, _, info = env.step(a)
        assert tuple(sorted(info)) == tuple(sorted(INFO_KEYS))
        for key in ("eps", "min_margin", "cost", "h", "V"):
            assert isinstance(info[key], float), (key, type(info[key]))
        assert isinstance(info["min_margin_constraint"], int)
        assert not isinstance(info["min_margin_constraint"], bool)
        assert isinstance(info["nonfinite"], bool) and info["nonfinite"] is False
        assert isinstance(info["u"], np.ndarray) and info["u"].dtype == np.float64
        assert info["u"].shape == (n_u,)
        # values: the held action is the input; the margins and barriers of the documented
        # definitions
        np.testing.assert_array_equal(info["u"], a.astype(np.float64))
        assert info["eps"] == unwrapped.eps
        j = info["min_margin_constraint"]
        assert 0 <= j < _n_constraints(env)
        start, _ = system.constraints(x_start)
        end, _ = system.constraints(unwrapped.x)
        assert info["min_margin"] <= min(start.min(), end.min())
        assert info["cost"] == (1.0 if info["min_margin"] < -unwrapped.violation_tol else 0.0)
        h, _ = system.barrier(unwrapped.x)
        assert info["h"] == pytest.approx(h, abs=1e-12)
        zt = unwrapped.z - system.z_eq(unwrapped.x, info["u"])
        assert info["V"] == pytest.approx(h - zt @ lyap @ zt, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_state_option_sets_exact_state(env_id):
    env = gym.make(env_id)
    n = env.observation_space.shape[0]
    rng = np.random.default_rng(17)
    y = rng.uniform(0.1, 0.9, n)  # inside every safe set, with a valid (>= 0) multiplier
    obs, info = env.reset(seed=0, options={"state": y})
    np.testing.assert_array_equal(np.concatenate([env.unwrapped.x, env.unwrapped.z]), y)
    np.testing.assert_array_equal(obs, y.astype(np.float32))
    assert obs.dtype == np.float32
    margins, _ = env.unwrapped.system.constraints(y[: env.unwrapped.system.n_x])
    assert info["min_margin"] == margins.min()
    assert info["min_margin_constraint"] == int(np.argmin(margins))
    # an ordinary reset afterwards draws from the distribution again
    obs2, _ = env.reset(seed=0)
    assert not np.array_equal(obs2, obs)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_rejects_bad_options(env_id):
    env = gym.make(env_id)
    n = env.observation_space.shape[0]
    with pytest.raises(UnknownArgumentError, match="initial_state"):
        env.reset(options={"initial_state": np.zeros(n)})
    with pytest.raises(TypeError, match="bogus"):  # UnknownArgumentError is a TypeError
        env.reset(options={"state": np.zeros(n), "bogus": 1})
    with pytest.raises(InvalidParameterError, match="state"):
        env.reset(options={"state": np.zeros(n + 1)})
    with pytest.raises(InvalidParameterError, match="state"):
        env.reset(options={"state": np.full(n, np.nan)})


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_env_never_truncates_itself_time_limit_does(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    limit = sp_gym.ENV_IDS[env_id][2]
    for k in range(1, limit + 1):
        _, _, terminated, truncated, _ = env.step(zero)
        assert not terminated
        if truncated:
            break
    assert k == limit and truncated
    # the env itself does not truncate
    raw = env.unwrapped
    assert raw.step(zero)[3] is False


# --------------------------------------------------------------------------------------------
# arguments
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"eps": -0.1}, InvalidParameterError, r"eps.*-0\.1"),
        ({"eps": math.nan}, InvalidParameterError, r"eps.*nan"),
        ({"eps": math.inf}, InvalidParameterError, r"eps.*inf"),
        ({"eps": "small"}, InvalidParameterError, r"eps.*small"),
        ({"dt": 0.0}, InvalidParameterError, r"dt.*0\.0"),
        ({"dt": -0.01}, InvalidParameterError, r"dt.*-0\.01"),
        ({"dt": math.inf}, InvalidParameterError, r"dt.*inf"),
        ({"substeps": 0}, InvalidParameterError, r"substeps.*0"),
        ({"substeps": 1.5}, InvalidParameterError, r"substeps.*1\.5"),
        ({"substeps": True}, InvalidParameterError, r"substeps.*True"),
        ({"violation_tol": -1e-3}, InvalidParameterError, r"violation_tol"),
        ({"render_mode": "bogus"}, InvalidParameterError, r"render_mode.*bogus"),
        ({"epsilon": 0.1}, TypeError, r"epsilon"),
        ({"eps": 0.1, "dtt": 0.1}, UnknownArgumentError, r"dtt"),
    ],
    ids=lambda v: repr(v) if not isinstance(v, type) else v.__name__,
)
@pytest.mark.filterwarnings("ignore:.*render_mode='bogus':UserWarning")
def test_invalid_arguments_raise_clearly(env_id, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        gym.make(env_id, **kwargs)


@pytest.mark.parametrize(
    ("env_id", "kwargs", "match"),
    [
        ("sp_gym/ArmMotor-v0", {"R": -1.0}, "R"),
        ("sp_gym/ArmMotor-v0", {"q_target": (1.0, 2.0, 3.0)}, "q_target"),
        ("sp_gym/ArmMotor-v0", {"init_noise": -0.1}, "init_noise"),
        ("sp_gym/Toy-v0", {"beta": 0.0}, "beta"),
        ("sp_gym/Toy-v0", {"x_target": math.nan}, "x_target"),
        ("sp_gym/PlantOptimizer-v0", {"gamma": -2.0}, "gamma"),
        ("sp_gym/PlantOptimizer-v0", {"optimizer": "bogus"}, "bogus"),
        ("sp_gym/PlantOptimizer-v0", {"optimizer": "exact", "eps": 0.1}, r"exact.*0\.1"),
    ],
)
def test_invalid_env_specific_arguments(env_id, kwargs, match):
    with pytest.raises(InvalidParameterError, match=match):
        gym.make(env_id, **kwargs)


def test_physical_parameters_are_make_keywords():
    env = gym.make("sp_gym/ArmMotor-v0", eps=1e-3, R=0.7, K_I=0.5)
    prm = env.unwrapped.system.params
    assert (prm.R, prm.K_I, prm.K_w) == (0.7, 0.5, 0.4)
    assert env.unwrapped.eps == 1e-3
    toy = gym.make("sp_gym/Toy-v0", beta=2.0)
    assert toy.unwrapped.system.params.beta == 2.0
    _, info = toy.reset(options={"state": [1.5, 1.5]})
    assert info["cost"] == 0.0  # |x| = 1.5 is safe with beta = 2


def test_plant_exact_optimizer_is_the_qp():
    env = gym.make("sp_gym/PlantOptimizer-v0", optimizer="exact")
    assert env.unwrapped.eps == 0.0
    env.reset(seed=0)
    system = env.unwrapped.system
    n_active = 0
    for a in _actions(env, 50, seed=4):
        env.step(a)
        u_star, lam = system.qp_solution(env.unwrapped.x[0], float(a[0]))
        np.testing.assert_allclose(env.unwrapped.z, [u_star, lam], rtol=0, atol=1e-14)
        n_active += lam > 0
    assert n_active > 0
    # and "exact" with eps explicitly 0 is accepted
    assert gym.make("sp_gym/PlantOptimizer-v0", optimizer="exact", eps=0).unwrapped.eps == 0.0


# --------------------------------------------------------------------------------------------
# actions
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize(("bad", "shown"),
                         [(math.nan, "nan"), (math.inf, "inf"), (-math.inf, "-inf")],
                         ids=["nan", "inf", "-inf"])
def test_nonfinite_actions_raise(env_id, bad, shown):
    env = gym.make(env_id)
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape)
    a[-1] = bad
    with pytest.raises(InvalidActionError, match=rf"finite.*{shown}"):
        env.step(a)


def test_wrong_action_shapes_raise():
    arm = gym.make("sp_gym/ArmMotor-v0")
    arm.reset(seed=0)
    with pytest.raises(InvalidActionError, match=r"shape.*\(2,\).*\(3,\)"):
        arm.step(np.zeros(3))
    with pytest.raises(InvalidActionError, match=r"\(1, 2\)"):
        arm.step(np.zeros((1, 2)))  # a batch needs the vector env
    with pytest.raises(InvalidActionError, match="numeric"):
        arm.step("forward")
    with pytest.raises(ValueError):  # InvalidActionError is a ValueError
        arm.step([1.0])
    toy = gym.make("sp_gym/Toy-v0")
    toy.reset(seed=0)
    with pytest.raises(InvalidActionError, match=r"\(2,\)"):
        toy.step(np.zeros(2))
    # a scalar for a one-dimensional action is accepted
    _, _, _, _, info = toy.step(0.25)
    np.testing.assert_array_equal(info["u"], [0.25])


# --------------------------------------------------------------------------------------------
# non-finite states
# --------------------------------------------------------------------------------------------


def test_overflowing_state_terminates_with_finite_observation():
    env = gym.make("sp_gym/Toy-v0", eps=0.1)
    obs0, _ = env.reset(seed=0)
    y0 = np.concatenate([env.unwrapped.x, env.unwrapped.z])
    obs, reward, terminated, truncated, info = env.step(np.array([1e308]))  # u / eps overflows
    assert terminated and not truncated
    assert info["nonfinite"] is True
    assert tuple(sorted(info)) == tuple(sorted(INFO_KEYS))
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)
    np.testing.assert_array_equal(obs, obs0)  # the last finite state
    np.testing.assert_array_equal(np.concatenate([env.unwrapped.x, env.unwrapped.z]), y0)


def test_state_beyond_observation_range_terminates_with_finite_observation():
    """A state that leaves float32's range ends the episode like a NaN (never a silent inf)."""
    env = gym.make("sp_gym/Toy-v0", eps=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the overflow's own RuntimeWarnings
        env.reset(options={"state": np.array([0.0, 0.0])})
        for _ in range(3):
            obs, reward, terminated, _, info = env.step(np.array([1e300]))
            if terminated:
                break
    assert terminated and info["nonfinite"] is True
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)


def test_reset_state_beyond_observation_range_raises():
    env = gym.make("sp_gym/Toy-v0", eps=0.1)
    with pytest.raises(ValueError, match="float32"):
        env.reset(options={"state": np.array([1e308, 1e308])})


# --------------------------------------------------------------------------------------------
# safety accounting inside the step
# --------------------------------------------------------------------------------------------


def test_min_margin_is_taken_over_the_stages_of_the_step():
    """A toy trajectory that leaves |x| <= 1 and comes back within one (long) step."""
    eps, dt, u = 0.1, 0.5, -3.0
    env = gym.make("sp_gym/Toy-v0", eps=eps, dt=dt, substeps=100)
    y0 = np.array([0.9, 6.0])  # x first overshoots to ~1.10, then falls back to ~0.25
    env.reset(options={"state": y0})
    _, _, _, _, info = env.step(np.array([u]))
    # exact trajectory of the linear system x' = z - x, eps z' = u + x - z
    aug = np.zeros((3, 3))
    aug[:2, :2] = [[-1.0, 1.0], [1.0 / eps, -1.0 / eps]]
    aug[1, 2] = u / eps
    ts = np.linspace(0.0, dt, 2001)
    xs = np.array([(expm(aug * t) @ np.append(y0, 1.0))[0] for t in ts])
    true_min = float(np.min(1.0 - xs**2))
    end_margin = 1.0 - env.unwrapped.x[0] ** 2
    assert true_min < -0.15 and end_margin > 0.5 and 1.0 - y0[0] ** 2 > 0.0  # the scenario
    assert info["cost"] == 1.0 and info["min_margin_constraint"] == 0
    assert info["min_margin"] == pytest.approx(true_min, abs=2e-3)


def test_starting_on_the_boundary_is_not_a_violation():
    """The arm's paper start q = 0 lies on q1 = q1_min; at rest with V = 0 it stays there."""
    env = gym.make("sp_gym/ArmMotor-v0")
    _, info0 = env.reset(options={"state": np.zeros(6)})
    assert info0["min_margin"] == 0.0 and info0["cost"] == 0.0
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["min_margin"] == 0.0 and info["cost"] == 0.0
    # a small push below the limit is counted
    env.reset(options={"state": np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0])})
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["cost"] == 1.0 and info["min_margin_constraint"] == 0 and info["min_margin"] < 0


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_rgb_array_render(env_id):
    pytest.importorskip("pygame")
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 0 and frame.shape[1] > 0
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 2  # something was drawn
    # the picture follows the state
    state = {"sp_gym/ArmMotor-v0": [2.0, 0.5, 0, 0, 0, 0], "sp_gym/Toy-v0": [0.8, 0.8],
             "sp_gym/PlantOptimizer-v0": [8.0, 0.0, 0.0]}[env_id]
    env.reset(options={"state": np.array(state, dtype=float)})
    frame2 = env.render()
    assert frame2.shape == frame.shape and not np.array_equal(frame, frame2)
    # pickling a rendering env drops the renderer and keeps working
    clone = pickle.loads(pickle.dumps(env))
    assert clone.render().shape == frame.shape
    clone.close()
    env.close()


def test_render_without_mode_warns():
    env = gym.make("sp_gym/Toy-v0")
    env.reset(seed=0)
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        assert env.unwrapped.render() is None
    assert any("render_mode" in str(r.message) for r in records)


def test_arm_wide_start_distribution_is_safe_and_covers_the_swing() -> None:
    env = gym.make("sp_gym/ArmMotor-v0", init_noise=(3.1, 1.3))
    system = env.unwrapped.system
    margins = np.empty(system.n_constraints)
    q = []
    for seed in range(300):
        obs, info = env.reset(seed=seed)
        y = env.unwrapped.integrator.y
        system.kernels.constraint_values(y[:4], system.p_kernel, margins)
        assert margins.min() >= 0.0 and info["min_margin"] >= 0.0
        assert np.all(y[2:] == 0.0)  # at rest, no current
        q.append(y[:2].copy())
    q = np.array(q)
    assert q[:, 0].min() >= 0.0 and q[:, 0].max() <= 3.1 and np.abs(q[:, 1]).max() <= 1.3
    # spread over the swing, not stuck near the hanging start
    assert np.percentile(q[:, 0], 90) > 2.5 and np.percentile(q[:, 0], 10) < 0.5


def test_arm_default_start_stream_is_unchanged() -> None:
    # a scalar init_noise draws q1 ~ U[0, n] then q2 ~ U[-n, n] from the env's generator
    env = gym.make("sp_gym/ArmMotor-v0", init_noise=0.01)
    env.reset(seed=7)
    rng = np.random.default_rng(7)
    expected = [rng.uniform(0.0, 0.01), rng.uniform(-0.01, 0.01)]
    np.testing.assert_array_equal(env.unwrapped.integrator.y[:2], expected)


def test_arm_start_mixture_draws_each_component_with_its_probability() -> None:
    # wide_start_prob=p: u ~ U[0, 1) first; u >= p -> the init_noise start from the same stream
    p, narrow = 0.3, 0.1
    env = gym.make("sp_gym/ArmMotor-v0", init_noise=narrow, wide_start_prob=p,
                   wide_init_noise=(3.1, 1.3))
    system = env.unwrapped.system
    margins = np.empty(system.n_constraints)
    n_wide = 0
    seeds = range(400)
    for seed in seeds:
        env.reset(seed=seed)
        y = env.unwrapped.integrator.y
        rng = np.random.default_rng(seed)
        if rng.random() >= p:  # narrow component: its first draw (always safe near hanging)
            expected = [rng.uniform(0.0, narrow), rng.uniform(-narrow, narrow)]
            np.testing.assert_array_equal(y[:2], expected)
        else:  # wide component: inside its widths, safe, at rest
            n_wide += 1
            assert 0.0 <= y[0] <= 3.1 and abs(y[1]) <= 1.3
            system.kernels.constraint_values(y[:4], system.p_kernel, margins)
            assert margins.min() >= 0.0
    # binomial(400, 0.3): mean 120, sd 9.2
    assert 90 <= n_wide <= 150
    # and the wide component really is wide: most of its starts are outside the narrow box
    qs = []
    for seed in seeds:
        env.reset(seed=seed)
        qs.append(env.unwrapped.integrator.y[:2].copy())
    outside = (np.array(qs)[:, 0] > narrow) | (np.abs(np.array(qs)[:, 1]) > narrow)
    assert 0.8 * n_wide <= outside.sum() <= n_wide


def test_arm_start_mixture_is_the_same_on_the_native_vector_env() -> None:
    kwargs = {"init_noise": 0.1, "wide_start_prob": 0.5}
    seeds = list(range(8))
    venv = gym.make_vec("sp_gym/ArmMotor-v0", num_envs=len(seeds),
                        vectorization_mode="vector_entry_point", **kwargs)
    venv.reset(seed=seeds)
    starts = venv.unwrapped.Y.copy()
    venv.close()
    for i, seed in enumerate(seeds):
        env = gym.make("sp_gym/ArmMotor-v0", **kwargs)
        env.reset(seed=seed)
        np.testing.assert_array_equal(starts[i], env.unwrapped.integrator.y)
    assert (starts[:, 0] > 0.1).any() and (starts[:, 0] <= 0.1).any()  # both components drawn


@pytest.mark.parametrize("kwargs, name", [
    ({"wide_start_prob": -0.1}, "wide_start_prob"), ({"wide_start_prob": 1.5}, "wide_start_prob"),
    ({"wide_start_prob": math.nan}, "wide_start_prob"),
    ({"wide_start_prob": "half"}, "wide_start_prob"),
    ({"wide_init_noise": (1.0, 2.0, 3.0)}, "wide_init_noise"),
    ({"wide_init_noise": (0.1, -0.1)}, "wide_init_noise"),
])
def test_arm_bad_start_mixture(kwargs, name) -> None:
    with pytest.raises(InvalidParameterError, match=name):
        gym.make("sp_gym/ArmMotor-v0", **kwargs)


@pytest.mark.parametrize("noise", [(1.0, 2.0, 3.0), (0.1, -0.1), (math.nan, 0.1)])
def test_arm_bad_init_noise(noise) -> None:
    with pytest.raises(InvalidParameterError, match="init_noise"):
        gym.make("sp_gym/ArmMotor-v0", init_noise=noise)


def test_arm_start_distribution_without_a_safe_state_is_reported() -> None:
    # every obstacle covers the whole reachable workspace: no start is safe
    env = gym.make("sp_gym/ArmMotor-v0", init_noise=(0.5, 0.5), obstacle_centres=((0.0, 0.0),),
                   obstacle_radius=5.0)
    with pytest.raises(InvalidParameterError, match="no safe start"):
        env.reset(seed=0)


# -- adaptive tolerances as constructor arguments ------------------------------------------------

def _filtered_run(env: gym.Env, steps: int = 15) -> np.ndarray:
    from sp_gym.wrappers import CBFSafetyFilter

    env = CBFSafetyFilter(env, method="qp")
    env.reset(seed=0, options={"state": np.zeros(6)})
    rng = np.random.default_rng(3)
    for _ in range(steps):
        env.step(rng.uniform(-60.0, 60.0, 2))
    return env.unwrapped.integrator.y.copy()


def test_rtol_atol_arguments_equal_set_tolerances() -> None:
    env = gym.make("sp_gym/ArmMotor-v0", eps=0.01, rtol=1e-9, atol=1e-11)
    it = env.unwrapped.integrator
    assert (it.rtol, it.atol) == (1e-9, 1e-11)
    y_arg = _filtered_run(env)
    other = gym.make("sp_gym/ArmMotor-v0", eps=0.01)
    other.unwrapped.set_tolerances(1e-9, 1e-11)
    np.testing.assert_array_equal(y_arg, _filtered_run(other))
    # and they matter: the default tolerance gives a different trajectory
    assert not np.array_equal(y_arg, _filtered_run(gym.make("sp_gym/ArmMotor-v0", eps=0.01)))


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize(("kwargs", "name"),
                         [({"rtol": -1e-6}, "rtol"), ({"rtol": math.nan}, "rtol"),
                          ({"atol": 0.0}, "atol"), ({"atol": "tight"}, "atol")])
def test_bad_tolerances_are_clear_errors(env_id: str, kwargs: dict, name: str) -> None:
    with pytest.raises(InvalidParameterError, match=name):
        gym.make(env_id, **kwargs)


def test_a_strided_action_reaches_the_stepper_contiguous() -> None:
    # a column of a batch is a strided view: passed on as it is, it would be a new argument
    # type of the compiled stepper, compiled afresh (the arm's: half a minute)
    batch = np.array([[10.0, -5.0], [7.0, 3.0], [0.5, -2.0]])
    column = batch[:2, 0]  # (10.0, 7.0), every other float of the batch
    assert not column.flags.c_contiguous
    envs = [gym.make("sp_gym/ArmMotor-v0") for _ in range(2)]
    for env in envs:
        env.reset(seed=3)
    stepper = envs[0].unwrapped.integrator.stepper
    envs[0].step(np.ascontiguousarray(column))  # the contiguous signature, compiled or cached
    known = list(stepper.signatures)
    obs, *_ = envs[0].step(column)
    assert list(stepper.signatures) == known
    envs[1].step(np.ascontiguousarray(column))
    obs_ref, *_ = envs[1].step(np.ascontiguousarray(column))
    np.testing.assert_array_equal(obs, obs_ref)
    assert np.array_equal(envs[0].unwrapped.last_action, column)


def test_a_transposed_batch_of_actions_reaches_the_batch_stepper_contiguous() -> None:
    venvs = [gym.make_vec("sp_gym/ArmMotor-v0", num_envs=3,
                          vectorization_mode="vector_entry_point") for _ in range(2)]
    for venv in venvs:
        venv.reset(seed=4)
    actions = np.array([[10.0, 7.0, 0.5], [-5.0, 3.0, -2.0]]).T  # (3, 2), Fortran order
    assert not actions.flags.c_contiguous
    lanes = venvs[0].unwrapped._lanes[0]  # the arm's lane stepper (its SIMD fast path)
    venvs[0].step(np.ascontiguousarray(actions))
    venvs[1].step(np.ascontiguousarray(actions))
    known = list(lanes.signatures)
    obs, *_ = venvs[0].step(actions)
    assert list(lanes.signatures) == known
    obs_ref, *_ = venvs[1].step(np.ascontiguousarray(actions))
    np.testing.assert_array_equal(obs, obs_ref)
    for venv in venvs:
        venv.close()
