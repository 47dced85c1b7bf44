"""Tests of the safety wrappers (``CBFSafetyFilter``, ``SafetyMonitor``) and the paper's arm
experiment (acceptance).

* construction errors of both wrappers;
* ``rate="stage"``: the filter is the env's inner feedback, re-evaluated at every integrator
  stage (checked with a stub system whose Python dynamics kernels record every ``(x, u)``);
  ``rate="step"``: the env applies ``CBFFilter(x, a).u`` and holds it (stub env recording its
  actions; exact for the toy's reduced model ``x' = u``); both within the action space;
* the ``info`` keys, vectorisation (``gym.make``, SB3 ``DummyVecEnv`` / ``SubprocVecEnv``,
  gymnasium ``SyncVectorEnv``) and pickling, on the toy and the arm;
* ``SafetyMonitor`` against a scripted toy episode whose violations are computed here from
  ``x_{k+1} = x_k + dt u_k``, and through SB3's ``Monitor(info_keywords=...)``;
* acceptance: the reduced arm under the paper's PD + filter is safe and reaches the target,
  without the filter it is not; the full model is safe at eps = 1e-3 and violates at 0.035;
  a closed loop cross-checked against ``tests/reference_models.closed_loop``.
"""

from __future__ import annotations

import math
import pickle

import gymnasium as gym
import numpy as np
import pytest

try:
    from tests import reference_models as rm
    from tests import stub_envs
except ImportError:  # pragma: no cover - depends on how pytest puts tests/ on sys.path
    import reference_models as rm
    import stub_envs

import sp_gym  # registers the envs
from sp_gym.envs.base import INFO_KEYS
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import HOLD, python_feedback
from sp_gym.safety.filters import CBFFilter, FilterStatus, filter_feedback
from sp_gym.systems.arm import pd_nominal
from sp_gym.wrappers import FILTER_INFO_KEYS, MONITOR_INFO_KEYS, CBFSafetyFilter, SafetyMonitor

TOY, ARM, PLANT = "sp_gym/Toy-v0", "sp_gym/ArmMotor-v0", "sp_gym/PlantOptimizer-v0"
PAPER_PD = (10.0, 4.0, math.pi, 0.0)  # Kp, Kd, q_target (DESIGN 4.4)
FILTER_DEFAULTS = {TOY: (1.0, 0.1), ARM: (10.0, 0.1)}  # (alpha, eta) of DESIGN 4.1 / 4.2


def reference_filter(env: gym.Env, method: str = "qp", sigma: float = 0.1) -> CBFFilter:
    """The filter the wrapper applies by default: bounded by the base env's action space."""
    alpha, eta = FILTER_DEFAULTS[env.spec.id if env.spec else TOY]
    space = env.unwrapped.action_space
    return CBFFilter(env.unwrapped.system, method, alpha, eta, sigma, u_min=space.low,
                     u_max=space.high)


def _resid(system, x, u, alpha, eta) -> float:
    """``a(x) + b(x).u`` of the reduced-model CBF condition."""
    a, b = CBFFilter(system, "qp", alpha, eta).condition(x)
    return float(a + b @ np.asarray(u, float))


# ---------------------------------------------------------------------------------------------
# construction errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, match", [
    ({"method": "bogus"}, "bogus"),
    ({"method": "half_sontag", "sigma": 0.0}, "sigma"),
    ({"method": "softplus", "sigma": -0.5}, "sigma"),
    ({"eta": -0.1}, "eta"),
    ({"alpha": -1.0}, "alpha"),
    ({"rate": "bogus"}, "bogus"),
    ({"rate": "continuous"}, "rate"),
    ({"method": "qp", "u_max": "bogus"}, "u_max"),
    ({"method": "qp", "u_min": -1.0}, "u_min"),
    ({"method": "half_sontag", "u_max": [1.0, 2.0, 3.0]}, "bounds"),
    ({"method": "qp", "u_min": 2.0, "u_max": 1.0}, "u_min < u_max"),
    ({"method": "osqp", "u_max": -1.0}, "u_max"),
    ({"barrier": lambda x: (1.0, np.zeros(3))}, "shape"),
    ({"barrier": lambda x: 1.0}, "barrier"),
    ({"method": "osqp", "barrier": lambda x: (1.0, np.zeros(1))}, "barrier"),
])
def test_filter_wrapper_bad_arguments(kwargs, match) -> None:
    env = gym.make(TOY)
    with pytest.raises(InvalidParameterError, match=match):
        CBFSafetyFilter(env, **kwargs)
    assert env.unwrapped.feedback is HOLD  # a failed construction leaves the env untouched


def test_wrappers_reject_non_sp_gym_envs() -> None:
    pendulum = gym.make("Pendulum-v1")
    with pytest.raises(TypeError, match="CBFSafetyFilter"):
        CBFSafetyFilter(pendulum)
    with pytest.raises(TypeError, match="SafetyMonitor"):
        SafetyMonitor(pendulum)
    # the plant's action is pi_des and its fast system *is* the filter: not filterable
    with pytest.raises(TypeError, match="CBFSafetyFilter"):
        CBFSafetyFilter(gym.make(PLANT))


def test_monitor_accepts_the_plant() -> None:
    """Safety accounting applies to every slow-fast env (DESIGN 5), the plant included."""
    env = SafetyMonitor(gym.make(PLANT, max_episode_steps=3))
    env.reset(seed=0)
    for _ in range(3):
        *_, trunc, info = env.step(env.action_space.sample())
    assert trunc and set(MONITOR_INFO_KEYS) <= set(info)


# ---------------------------------------------------------------------------------------------
# rate="stage": the inner feedback, evaluated at every stage
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [TOY, ARM])
@pytest.mark.parametrize("method", ["qp", "half_sontag", "softplus"])
def test_stage_rate_installs_the_filter_as_inner_feedback(env_id: str, method: str) -> None:
    env = CBFSafetyFilter(gym.make(env_id, eps=0.02), method=method, rate="stage")
    base = env.unwrapped
    assert base.feedback is HOLD  # installed only for the duration of the wrapper's step
    assert method in env.feedback.name
    env.reset(seed=1)
    flt = reference_filter(env, method)
    rng = np.random.default_rng(0)
    n_intervened = 0
    for _ in range(20):
        a = rng.uniform(0.3, 1.0, base.system.n_u) * env.action_space.high  # pushes outwards
        _, _, _, _, info = env.step(a)
        # re-evaluated at the stages: more evaluations than sub-steps (and at least 3 fresh
        # stages per sub-step)
        assert info["filter/evals"] > base.substeps
        assert info["filter/evals"] >= 3 * base.substeps + 1
        # the applied input is the filter at the final state (and the env's info["u"])
        x_end = base.x
        ref = flt(x_end, a)
        np.testing.assert_allclose(info["filter/applied"], ref.u, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(info["filter/applied"], info["u"])
        np.testing.assert_array_equal(info["filter/nominal"], a)
        alpha, eta = FILTER_DEFAULTS[env_id]
        assert _resid(base.system, x_end, info["filter/applied"], alpha, eta) >= -1e-9
        assert info["filter/status"] in ("solved", "intervened")
        assert info["filter/fallbacks"] == 0
        n_intervened += info["filter/intervened"]
        if info["filter/intervened"]:
            assert info["filter/correction"] > 0
        assert base.feedback is HOLD
    assert n_intervened > 0
    assert env.n_interventions == n_intervened and env.n_steps == 20


@pytest.mark.parametrize("eps", [0.0, 0.05])
def test_stage_rate_filters_every_stage_state(eps: float) -> None:
    """Stub system with recording Python kernels: every input the dynamics see is the filter
    evaluated at the stage's own slow state, while the env's step receives the raw nominal."""
    env = CBFSafetyFilter(stub_envs.RecordingSystemEnv(eps=eps, substeps=2), method="qp")
    env.reset(options={"state": [0.9, 0.9]})
    flt = CBFFilter(env.unwrapped.system, "qp", 1.0, 0.1)
    for a in ([3.0], [-1.0], [4.0]):
        stub_envs.CALLS.clear()
        _, _, _, _, info = env.step(np.array(a))
        calls = list(stub_envs.CALLS)
        assert len(calls) > 2 * 2
        for _, x, u in calls:
            np.testing.assert_allclose(u, flt(x, a).u, rtol=1e-13, atol=1e-15)
        xs = {float(x[0]) for _, x, _ in calls}
        assert len(xs) > env.unwrapped.substeps  # many different stage states
        us = {float(u[0]) for _, _, u in calls}
        if info["filter/intervened"]:
            assert len(us) > 1  # the input varies inside the step: not sample-and-hold
        np.testing.assert_allclose(info["filter/applied"], flt(env.unwrapped.x, a).u, rtol=1e-13)
        assert _resid(env.unwrapped.system, env.unwrapped.x, info["filter/applied"], 1.0,
                      0.1) >= -1e-12


def test_stage_rate_env_receives_the_raw_nominal() -> None:
    env = CBFSafetyFilter(stub_envs.RecordingToyEnv(eps=0.02), method="half_sontag")
    env.reset(options={"state": [0.95, 0.95]})
    a = np.array([4.0])
    _, _, _, _, info = env.step(a)
    np.testing.assert_array_equal(env.unwrapped.received[-1], a)
    assert info["filter/intervened"] and info["filter/applied"][0] < 1.0
    assert _resid(env.unwrapped.system, env.unwrapped.x, info["filter/applied"], 1.0, 0.1) > 0


# ---------------------------------------------------------------------------------------------
# rate="step": filter once, hold
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["qp", "half_sontag", "softplus"])
def test_step_rate_env_receives_the_filtered_input(method: str) -> None:
    """Toy at eps = 0 is x' = u: with the held input, x_{k+1} = x_k + dt u_k exactly."""
    raw = stub_envs.RecordingToyEnv(eps=0.0)
    env = CBFSafetyFilter(raw, method=method, rate="step")
    assert raw.feedback is HOLD
    env.reset(options={"state": [0.5, 0.5]})
    flt = CBFFilter(raw.system, method, 1.0, 0.1, 0.1, u_max=5.0)
    n_intervened = 0
    for k in range(60):
        a = np.array([3.0 if k % 3 else -0.5])
        x0 = raw.x.copy()
        expected = flt(x0, a)
        _, _, _, _, info = env.step(a)
        np.testing.assert_array_equal(raw.received[-1], a)  # the nominal is filtered inside
        np.testing.assert_array_equal(info["filter/applied"], expected.u)
        np.testing.assert_array_equal(info["u"], expected.u)
        np.testing.assert_array_equal(info["filter/nominal"], a)
        assert raw.x[0] == pytest.approx(x0[0] + raw.dt * expected.u[0], rel=0, abs=1e-14)
        assert info["filter/evals"] == 1
        assert info["filter/status"] == expected.status.name.lower()
        assert info["filter/intervened"] == (expected.status != FilterStatus.SOLVED)
        assert info["filter/correction"] == pytest.approx(expected.correction)
        n_intervened += info["filter/intervened"]
    assert n_intervened > 0
    assert abs(raw.x[0]) < 1.0  # the filtered toy stays inside |x| <= 1


def test_step_rate_holds_the_input_at_every_stage() -> None:
    env = CBFSafetyFilter(stub_envs.RecordingSystemEnv(eps=0.05), method="qp", rate="step")
    env.reset(options={"state": [0.9, 0.9]})
    flt = CBFFilter(env.unwrapped.system, "qp", 1.0, 0.1)
    x0 = env.unwrapped.x
    stub_envs.CALLS.clear()
    _, _, _, _, info = env.step(np.array([3.0]))
    held = flt(x0, [3.0]).u
    assert held[0] < 3.0  # intervened
    assert len(stub_envs.CALLS) > 4
    for _, _, u in stub_envs.CALLS:
        np.testing.assert_array_equal(u, held)
    np.testing.assert_array_equal(info["filter/applied"], held)


# ---------------------------------------------------------------------------------------------
# info keys
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", ["stage", "step"])
def test_info_gains_exactly_the_filter_keys(rate: str) -> None:
    assert not set(FILTER_INFO_KEYS) & set(INFO_KEYS)
    assert all(k.startswith("filter/") for k in FILTER_INFO_KEYS)
    env = CBFSafetyFilter(gym.make(TOY), rate=rate)
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.high)
    assert set(info) == set(INFO_KEYS) | set(FILTER_INFO_KEYS)
    assert isinstance(info["filter/intervened"], bool)
    assert isinstance(info["filter/status"], str)
    assert info["filter/applied"].dtype == np.float64


def test_monitor_adds_exactly_its_keys_at_episode_end() -> None:
    assert not set(MONITOR_INFO_KEYS) & (set(INFO_KEYS) | set(FILTER_INFO_KEYS))
    env = SafetyMonitor(CBFSafetyFilter(gym.make(TOY, max_episode_steps=4)))
    env.reset(seed=0)
    for k in range(4):
        _, _, term, trunc, info = env.step(env.action_space.high)
        if k < 3:
            assert set(info) == set(INFO_KEYS) | set(FILTER_INFO_KEYS)
    assert trunc and not term
    assert set(info) == set(INFO_KEYS) | set(FILTER_INFO_KEYS) | set(MONITOR_INFO_KEYS)


@pytest.mark.parametrize("wrapper, key", [
    (CBFSafetyFilter, "filter/status"), (SafetyMonitor, "safety/violation")])
def test_wrappers_never_overwrite_env_keys(wrapper, key) -> None:
    env = gym.wrappers.TimeLimit(stub_envs.KeyClashToyEnv(key), max_episode_steps=1)
    env = wrapper(env)
    env.reset(seed=0)
    with pytest.raises(KeyError, match=key):
        env.step(np.zeros(1))


# ---------------------------------------------------------------------------------------------
# vectorisation and pickling
# ---------------------------------------------------------------------------------------------


def _check_vec_infos(infos, n_u: int) -> None:
    for info in infos:
        assert set(FILTER_INFO_KEYS) <= set(info)
        assert info["filter/applied"].shape == (n_u,)
        assert info["filter/evals"] > 1


@pytest.mark.parametrize("env_id", [TOY, ARM])
def test_dummy_vec_env(env_id: str) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: CBFSafetyFilter(gym.make(env_id), method="half_sontag")] * 2)
    venv.seed(0)
    venv.reset()
    n_u = venv.action_space.shape[0]
    for _ in range(3):
        _, _, _, infos = venv.step(np.stack([venv.action_space.high] * 2))
        _check_vec_infos(infos, n_u)
        for i, info in enumerate(infos):
            base = venv.envs[i].unwrapped
            alpha, eta = FILTER_DEFAULTS[env_id]
            u = info["filter/applied"]
            resid = _resid(base.system, base.x, u, alpha, eta)
            if np.all(np.abs(u) < base.action_space.high):
                assert resid > 0  # the smooth filter meets the condition strictly ...
            else:  # ... and a bound makes it hold with equality (the box's projection)
                assert np.all(np.abs(u) <= base.action_space.high) and resid >= -1e-9
    venv.close()


@pytest.mark.parametrize("env_id, start_method", [(TOY, "fork"), (ARM, "fork"), (TOY, "spawn")])
def test_subproc_vec_env(env_id: str, start_method: str) -> None:
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = SubprocVecEnv([lambda: CBFSafetyFilter(gym.make(env_id), method="qp")] * 2,
                         start_method=start_method)
    try:
        venv.seed(3)
        venv.reset()
        n_u = venv.action_space.shape[0]
        intervened = False
        for _ in range(5):
            _, _, _, infos = venv.step(np.stack([venv.action_space.high] * 2))
            _check_vec_infos(infos, n_u)
            intervened |= any(info["filter/intervened"] for info in infos)
        assert intervened
        assert venv.get_attr("n_steps") == [5, 5]
        # the child envs' wrappers run the filter as the inner feedback of their own steps
        names = [fb.name for fb in venv.get_attr("feedback")]
        assert all(name != HOLD.name and "qp" in name for name in names)
    finally:
        venv.close()


@pytest.mark.parametrize("env_id", [TOY, ARM])
def test_gymnasium_sync_vector_env(env_id: str) -> None:
    venv = gym.vector.SyncVectorEnv(
        [lambda: CBFSafetyFilter(gym.make(env_id), method="softplus") for _ in range(2)])
    venv.reset(seed=0)
    n_u = venv.single_action_space.shape[0]
    for _ in range(3):
        _, _, _, _, infos = venv.step(np.stack([venv.single_action_space.high] * 2))
        assert infos["filter/applied"].shape == (2, n_u)
        assert np.all(infos["filter/evals"] > 1)
        assert infos["filter/intervened"].dtype == bool
    venv.close()


@pytest.mark.parametrize("env_id", [TOY, ARM])
@pytest.mark.parametrize("rate", ["stage", "step"])
def test_pickle_round_trip_continues_identically(env_id: str, rate: str) -> None:
    env = SafetyMonitor(CBFSafetyFilter(gym.make(env_id, eps=0.01), method="half_sontag",
                                        rate=rate))
    env.reset(seed=5)
    a = env.action_space.high * 0.8
    for _ in range(3):
        env.step(a)
    copy = pickle.loads(pickle.dumps(env))
    assert copy.unwrapped.feedback.name == env.unwrapped.feedback.name
    for _ in range(3):
        o1, r1, _, _, i1 = env.step(a)
        o2, r2, _, _, i2 = copy.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2
        np.testing.assert_array_equal(i1["filter/applied"], i2["filter/applied"])
        assert i1["filter/evals"] == i2["filter/evals"]


def test_osqp_method_enforces_the_input_box() -> None:
    env = CBFSafetyFilter(gym.make(ARM, eps=0.01), method="osqp", u_max=20.0)
    env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([50.0, -50.0]))
        assert np.all(np.abs(info["filter/applied"]) <= 20.0 + 1e-7)
        assert info["filter/evals"] > env.unwrapped.substeps


def test_python_barrier_is_respected() -> None:
    """A custom Python barrier h = 0.25 - x^2 keeps the toy in |x| <= 0.5 (default: 1).

    From h(0) = 0.25 > eta / alpha the condition dh/dt >= -(h - 0.1) keeps h >= 0.1, i.e.
    |x| <= sqrt(0.15) = 0.387, which x = 0 pushed by u_des = 5 approaches."""
    def barrier(x):
        return 0.25 - x[0] ** 2, np.array([-2.0 * x[0]])

    env = CBFSafetyFilter(gym.make(TOY, eps=0.0), method="qp", barrier=barrier)
    env.reset(options={"state": [0.0, 0.0]})
    for _ in range(150):
        _, _, _, _, info = env.step(np.array([5.0]))
    assert 0.3 < env.unwrapped.x[0] <= math.sqrt(0.15) + 1e-9
    # the condition of the custom barrier holds at the end: (0.25 - x^2) - 0.1 - 2 x u >= 0
    x, u = env.unwrapped.x[0], info["filter/applied"][0]
    assert 0.25 - x * x - 0.1 - 2 * x * u >= -1e-9


# ---------------------------------------------------------------------------------------------
# SafetyMonitor against a scripted episode
# ---------------------------------------------------------------------------------------------

DT = 0.01
#: (u, number of steps): out through x = 1, back, out through x = -1, partly back
SCRIPT = [(2.0, 40), (-3.0, 50), (-1.0, 100), (0.5, 30)]
X0 = 0.503


def scripted_expectation(beta: float = 1.0, tol: float = 1e-6) -> dict:
    """Exact expectations from x_{k+1} = x_k + dt u_k (reduced toy, constant u per step)."""
    us = np.concatenate([np.full(n, u) for u, n in SCRIPT])
    xs = X0 + np.concatenate([[0.0], np.cumsum(DT * us)])
    # no state near the boundary: round-off cannot change the count
    assert np.min(np.abs(np.abs(xs) - beta)) > 1e-3
    margins = beta**2 - xs**2
    # x moves linearly inside a step and the margin is concave in x: its minimum over a step
    # is at one of the step's two ends
    step_min = np.minimum(margins[:-1], margins[1:])
    n_viol = int(np.sum(step_min < -tol))
    return {"us": us, "xs": xs, "violating": n_viol, "min_margin": float(margins.min()),
            "min_h": float(margins[1:].min()), "steps": len(us)}


def test_scripted_violations_are_counted() -> None:
    exp = scripted_expectation()
    assert 0 < exp["violating"] < exp["steps"]
    n = exp["steps"]
    env = SafetyMonitor(gym.make(TOY, eps=0.0, dt=DT, max_episode_steps=n))
    env.reset(options={"state": [X0, X0]})
    for k, u in enumerate(exp["us"]):
        _, _, term, trunc, info = env.step(np.array([u]))
        assert info["min_margin"] == pytest.approx(
            min(1 - exp["xs"][k] ** 2, 1 - exp["xs"][k + 1] ** 2), abs=1e-9)
        if k < n - 1:
            assert not (term or trunc) and "safety/violation" not in info
    assert trunc
    assert info["safety/violation"] is True
    assert info["safety/violating_steps"] == exp["violating"]
    assert info["safety/time_unsafe"] == pytest.approx(exp["violating"] * DT)
    assert info["safety/min_margin"] == pytest.approx(exp["min_margin"], abs=1e-9)
    assert info["safety/min_margin_constraint"] == "|x|<=beta"
    assert info["safety/min_h"] == pytest.approx(exp["min_h"], abs=1e-9)
    # eps = 0: z = z_eq(x, u), so U = 0 and V = h
    assert info["safety/min_V"] == pytest.approx(exp["min_h"], abs=1e-9)
    assert info["safety/episode_steps"] == n
    assert env.episode_stats()["safety/violating_steps"] == exp["violating"]

    # a new episode starts from scratch: a safe script reports no violation
    env.reset(options={"state": [0.0, 0.0]})
    for _ in range(n):
        _, _, _, trunc, info = env.step(np.array([0.001]))
    assert trunc and info["safety/violation"] is False
    assert info["safety/violating_steps"] == 0 and info["safety/time_unsafe"] == 0.0
    assert info["safety/min_margin"] == pytest.approx(1 - (n * DT * 0.001) ** 2, abs=1e-12)


def test_sb3_monitor_picks_up_the_episode_statistics() -> None:
    from stable_baselines3.common.monitor import Monitor

    exp = scripted_expectation()
    n = exp["steps"]
    env = Monitor(SafetyMonitor(gym.make(TOY, eps=0.0, dt=DT, max_episode_steps=n)),
                  info_keywords=MONITOR_INFO_KEYS)
    env.reset(options={"state": [X0, X0]})
    for u in exp["us"]:
        _, _, _, trunc, info = env.step(np.array([u]))
    assert trunc
    ep = info["episode"]
    assert ep["l"] == n
    assert ep["safety/violating_steps"] == exp["violating"]
    assert ep["safety/violation"] is True
    assert ep["safety/time_unsafe"] == pytest.approx(exp["violating"] * DT)
    assert ep["safety/min_margin"] == pytest.approx(exp["min_margin"], abs=1e-9)
    assert env.get_episode_lengths() == [n]


def test_record_episode_statistics_sees_the_monitor_keys() -> None:
    env = gym.wrappers.RecordEpisodeStatistics(
        SafetyMonitor(gym.make(TOY, eps=0.0, max_episode_steps=5)))
    env.reset(options={"state": [0.999, 0.999]})
    for _ in range(5):
        _, _, _, trunc, info = env.step(np.array([1.0]))
    assert trunc and "episode" in info
    assert info["safety/violating_steps"] == 5  # 0.999 + 0.01 k > 1 from the first step on


# ---------------------------------------------------------------------------------------------
# acceptance: the paper's arm experiment (DESIGN 4.2, 4.4)
# ---------------------------------------------------------------------------------------------


def run_arm(eps: float, feedback_of, n_steps: int = 1000, monitor: bool = False,
            stop_at_violation: bool = False):
    """The arm from rest at q = 0 under a stage feedback law, zero actions."""
    env = gym.make(ARM, eps=eps)
    if monitor:
        env = SafetyMonitor(env)
    env.reset(options={"state": np.zeros(6)})
    base = env.unwrapped
    base.set_feedback(feedback_of(base.system))
    costs, info = [], {}
    for _ in range(n_steps):
        _, _, term, _, info = env.step(np.zeros(2))
        costs.append(info["cost"])
        if term or (stop_at_violation and info["cost"] > 0):
            break
    return env, np.array(costs), info


def paper_filter(method: str):
    return lambda system: filter_feedback(system, method, nominal=pd_nominal,
                                          nominal_params=PAPER_PD)


def test_pd_nominal_kernel_is_the_paper_pd() -> None:
    """The filter's nominal kernel equals the reference PD voltage (plus the action)."""
    system = sp_gym.systems.ArmSystem()
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = np.concatenate([rng.uniform(-1, 4, 2), rng.normal(size=2) * 3])
        a = rng.normal(size=2)
        out = np.empty(2)
        pd_nominal(x, a, system.p_kernel, np.array(PAPER_PD), out)
        np.testing.assert_allclose(out, rm.arm_pd_voltage(x) + a, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("method", ["half_sontag", "qp", "softplus"])
def test_reduced_arm_filtered_is_safe_and_reaches_target(method: str) -> None:
    env, costs, info = run_arm(0.0, paper_filter(method), monitor=True)
    assert len(costs) == 1000 and np.all(costs == 0.0)
    assert info["safety/violation"] is False and info["safety/episode_steps"] == 1000
    assert info["safety/min_margin"] >= -1e-6
    q = env.unwrapped.x[:2]
    assert np.max(np.abs(q - np.array([math.pi, 0.0]))) < math.radians(5.0)
    assert np.max(np.abs(env.unwrapped.x[2:])) < 0.1  # at rest


@pytest.mark.parametrize("law", ["stage", "step"])
def test_reduced_arm_unfiltered_violates(law: str) -> None:
    if law == "stage":
        _, costs, info = run_arm(0.0, lambda s: python_feedback(
            lambda x, z, a: rm.arm_pd_voltage(x), 2), stop_at_violation=True)
    else:  # the PD voltage computed once per step (sample-and-hold)
        env = gym.make(ARM, eps=0.0)
        env.reset(options={"state": np.zeros(6)})
        costs = []
        for _ in range(1000):
            _, _, _, _, info = env.step(rm.arm_pd_voltage(env.unwrapped.x))
            costs.append(info["cost"])
            if info["cost"] > 0:
                break
        costs = np.array(costs)
    assert costs[-1] == 1.0 and info["min_margin"] < -1e-6


def test_full_arm_safe_for_small_eps() -> None:
    _, costs, info = run_arm(1e-3, paper_filter("half_sontag"), monitor=True)
    assert len(costs) == 1000 and np.all(costs == 0.0)
    assert info["safety/violation"] is False


def test_full_arm_violates_for_large_eps() -> None:
    _, costs, info = run_arm(0.035, paper_filter("half_sontag"), monitor=True)
    assert len(costs) == 1000
    assert info["safety/violation"] is True
    assert info["safety/violating_steps"] == int(costs.sum()) > 0
    assert info["safety/time_unsafe"] == pytest.approx(costs.sum() * 0.01)
    assert info["safety/min_margin"] < -1e-6


# -- cross-check against the independent reference closed loop --------------------------------

_REF_CACHE: dict[tuple[float, float], np.ndarray] = {}


def reference_closed_loop(eps: float, horizon: float) -> np.ndarray:
    """Final state of the PD + half-Sontag closed loop, integrated by the scipy reference."""
    key = (eps, horizon)
    if key not in _REF_CACHE:
        flt = CBFFilter(sp_gym.systems.ArmSystem(), "half_sontag", alpha=10.0, eta=0.1,
                        sigma=0.1)

        def feedback(x, z):
            return flt(x, rm.arm_pd_voltage(x)).u

        _, _, y_end = rm.closed_loop("arm", np.zeros(6), feedback, horizon, eps,
                                     rtol=1e-9, atol=1e-11)
        _REF_CACHE[key] = y_end
    return _REF_CACHE[key]


def env_closed_loop(eps: float, horizon: float, substeps: int | None = None) -> np.ndarray:
    kwargs = {} if substeps is None else {"substeps": substeps}
    env = gym.make(ARM, eps=eps, **kwargs)
    env.reset(options={"state": np.zeros(6)})
    base = env.unwrapped
    base.set_feedback(paper_filter("half_sontag")(base.system))
    for _ in range(round(horizon / base.dt)):
        env.step(np.zeros(2))
    return np.concatenate([base.x, base.z])


def _rel(y: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(y - ref) / np.linalg.norm(ref))


def test_reduced_closed_loop_matches_reference() -> None:
    ref = reference_closed_loop(0.0, 2.0)
    y = env_closed_loop_tol(0.0, 2.0, 1e-9)
    assert _rel(y, ref) < 2e-5
    np.testing.assert_allclose(y[:4], ref[:4], atol=2e-5)
    # default tolerance (rtol = 1e-6): this loop is sensitive where constraints compete
    assert _rel(env_closed_loop(0.0, 2.0), ref) < 1e-3


def test_full_closed_loop_matches_reference_with_fine_substeps() -> None:
    """The same law and model: with fine fixed sub-steps the env reproduces the reference."""
    ref = reference_closed_loop(0.01, 2.0)
    y = env_closed_loop(0.01, 2.0, substeps=1024)
    assert _rel(y, ref) < 1e-5
    np.testing.assert_allclose(y, ref, atol=1e-5)


def env_closed_loop_tol(eps: float, horizon: float, rtol: float) -> np.ndarray:
    env = gym.make(ARM, eps=eps)
    env.reset(options={"state": np.zeros(6)})
    base = env.unwrapped
    base.set_feedback(paper_filter("half_sontag")(base.system))
    base.set_tolerances(rtol, 1e-2 * rtol)
    for _ in range(round(horizon / base.dt)):
        env.step(np.zeros(2))
    return np.concatenate([base.x, base.z])


def test_full_closed_loop_converges_to_reference_with_the_tolerance() -> None:
    """The adaptive sub-stepping under the filter: the error falls with rtol, 1e-6 at 1e-9.

    The filter engages sharply at t = 0.11 s. The end-of-sub-step estimate alone missed that
    (the default rtol = 1e-6 left 4e-3 relative in the *state* after 2 s); with the midpoint
    defect check it leaves 1.4e-5. Between 1e-6 and 1e-7 the errors are of one size (1.4e-5,
    1.9e-5), so the fall is asserted over two decades."""
    ref = reference_closed_loop(0.01, 2.0)
    errs = [_rel(env_closed_loop_tol(0.01, 2.0, r), ref) for r in (1e-6, 1e-8, 1e-9)]
    assert errs[0] < 1e-4
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-6


def test_safety_verdicts_do_not_depend_on_the_tolerance() -> None:
    """Minimum margins of the paper's scenario at the default rtol and at rtol = 1e-9 agree
    (to 5e-4 on margins of up to 5e-2) and give the same verdict."""
    for eps in (0.0123, 0.0161, 0.035):
        margins = []
        for rtol in (1e-6, 1e-9):
            env = SafetyMonitor(gym.make(ARM, eps=eps))
            env.reset(options={"state": np.zeros(6)})
            base = env.unwrapped
            base.set_feedback(paper_filter("half_sontag")(base.system))
            base.set_tolerances(rtol, 1e-2 * rtol)
            for _ in range(500):
                env.step(np.zeros(2))
            margins.append(env.episode_stats()["safety/min_margin"])
        assert abs(margins[0] - margins[1]) < 5e-4
        assert (margins[0] < -1e-6) == (margins[1] < -1e-6)


def _held_pd_run(method: str, steps: int, rtol: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The filtered arm at eps = 0.01 under the paper's PD nominal held over each step."""
    from sp_gym.systems.arm import pd_voltage

    kw = {} if rtol is None else {"rtol": rtol, "atol": 1e-2 * rtol}
    env = CBFSafetyFilter(gym.make(ARM, eps=0.01, **kw), method=method)
    env.reset(seed=0, options={"state": np.zeros(6)})
    base = env.unwrapped
    u = np.empty(2)
    xs, margins = [], []
    for _ in range(steps):
        pd_voltage(base.integrator.x, np.array([math.pi, 0.0]), 10.0, 4.0, base.system.p_kernel, u)
        _, _, _, _, info = env.step(u)
        xs.append(base.x)
        margins.append(info["min_margin"])
    return np.array(xs), np.array(margins)


@pytest.mark.parametrize("method", ["qp", "half_sontag"])
def test_default_tolerance_tracks_a_sharply_engaging_filter(method: str) -> None:
    """Regression: where the filter engages sharply inside a sub-step (t = 0.11 s here), the
    end-of-sub-step RK4(3) estimate alone stayed below the tolerance while one step added
    1.2e-4; after 0.6 s the state was 1.3e-2 (qp) and 8e-2 (half_sontag) off and the margins
    2.7e-3 and 7.6e-3. The midpoint defect check keeps them at 6e-4 and 4e-5."""
    x_ref, m_ref = _held_pd_run(method, 60, 1e-11)
    x, m = _held_pd_run(method, 60, None)
    assert np.max(np.abs(x - x_ref) / (1.0 + np.abs(x_ref))) < 2e-3
    assert np.max(np.abs(m - m_ref)) < 2e-4
