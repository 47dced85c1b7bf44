"""Regression tests of the hardening round: the filter wrapper leaves its env as it found it,
input bounds for every filter method, determinism across ``reset``, clear errors for bad input,
and ``sp-gym reproduce`` never mixing an interrupted run into a previous one."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import RescaleAction

import sp_gym  # noqa: F401
from sp_gym import cli
from sp_gym.errors import InvalidParameterError
from sp_gym.integrate import HOLD
from sp_gym.safety.filters import CBFFilter, OSQPFilter, filter_feedback, project_halfspace_box
from sp_gym.systems import ArmSystem
from sp_gym.wrappers import CBFSafetyFilter

TOY, ARM, PLANT = "sp_gym/Toy-v0", "sp_gym/ArmMotor-v0", "sp_gym/PlantOptimizer-v0"
METHODS = ("qp", "half_sontag", "softplus", "osqp")


# -- the wrapper leaves the inner env unchanged ----------------------------------------------------
@pytest.mark.parametrize("rate", ["stage", "step"])
def test_inner_env_stays_unfiltered(rate: str) -> None:
    inner = gym.make(TOY, eps=0.01)
    env = CBFSafetyFilter(inner, method="qp", rate=rate)
    env.reset(seed=0)
    high = env.action_space.high
    _, _, _, _, info = env.step(high)
    assert info["filter/intervened"]  # the filter acts through the wrapper ...
    assert inner.unwrapped.feedback is HOLD and inner.unwrapped.action_filter is None
    _, _, _, _, raw = inner.step(high)  # ... and stepping the inner env directly applies none
    assert not any(k.startswith("filter/") for k in raw)
    np.testing.assert_array_equal(raw["u"], high.astype(np.float64))


@pytest.mark.parametrize("rate", ["stage", "step"])
def test_direct_steps_of_the_inner_env_do_not_leak_into_the_next_filtered_episode(
        rate: str) -> None:
    """Same seed, same filtered episode, whether or not the inner env was stepped directly (with
    its own closed loop and adaptive sub-step) in between."""
    inner = gym.make(TOY, eps=0.05)
    env = CBFSafetyFilter(inner, method="half_sontag", rate=rate)

    def episode() -> list[np.ndarray]:
        env.reset(seed=3)
        return [env.step(np.array([4.0]))[4]["filter/applied"] for _ in range(8)]

    first = episode()
    inner.reset(seed=5)
    for _ in range(4):
        inner.step(np.array([-2.0]))
    np.testing.assert_array_equal(episode(), first)


@pytest.mark.parametrize("rate", ["stage", "step"])
def test_applied_is_the_input_the_base_env_applied_behind_rescale_action(rate: str) -> None:
    base = gym.make(ARM, eps=0.005)
    env = CBFSafetyFilter(RescaleAction(base, -1.0, 1.0), method="qp", rate=rate)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    system = base.unwrapped.system
    ref = CBFFilter(system, "qp", u_min=-60.0, u_max=60.0)
    for _ in range(20):
        a = rng.uniform(-1.0, 1.0, size=2)
        x0 = base.unwrapped.x
        _, _, term, _, info = env.step(a)
        volts = info["filter/nominal"]  # what RescaleAction sent on (float32 arithmetic)
        np.testing.assert_allclose(volts, 60.0 * a, rtol=1e-6)
        np.testing.assert_array_equal(info["filter/applied"], info["u"])
        assert np.all(np.abs(info["filter/applied"]) <= 60.0)
        if rate == "step":  # the held input is the filter of the volts at the step's start
            np.testing.assert_allclose(info["filter/applied"], ref(x0, volts).u, rtol=1e-12)
        if term:
            break


@pytest.mark.parametrize("rate", ["stage", "step"])
def test_inner_autoreset_step_passes_through_unfiltered(rate: str) -> None:
    from gymnasium.wrappers import Autoreset

    env = CBFSafetyFilter(Autoreset(gym.make(TOY, eps=0.05, max_episode_steps=3)), rate=rate)
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, info = env.step(np.array([4.0]))
        assert "filter/applied" in info
    assert trunc
    obs, reward, term, trunc, info = env.step(np.array([4.0]))  # Autoreset resets instead
    assert not any(k.startswith("filter/") for k in info) and not (term or trunc)
    assert env.n_steps == 3
    _, _, _, _, info = env.step(np.array([4.0]))  # and the next episode is filtered again
    assert "filter/applied" in info and env.n_steps == 4


def test_hold_is_a_singleton_through_pickle() -> None:
    import pickle

    assert pickle.loads(pickle.dumps(HOLD)) is HOLD
    env = pickle.loads(pickle.dumps(gym.make(TOY).unwrapped))
    assert env.feedback is HOLD


def _deterministic_check(env_id: str, method: str, rate: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float32 bounds and the like: not what is tested here
        env = CBFSafetyFilter(gym.make(env_id).unwrapped, method=method, rate=rate)
        check_env(env, skip_render_check=True)


@pytest.mark.parametrize("env_id, method, rate",
                         [(e, m, r) for e, m, r in itertools.product(
                             (TOY, ARM), METHODS, ("stage", "step"))
                          if not (m == "osqp" and e == ARM and r == "stage")])
def test_check_env_is_clean_for_every_method(env_id: str, method: str, rate: str) -> None:
    _deterministic_check(env_id, method, rate)


@pytest.mark.slow
def test_check_env_is_clean_for_osqp_on_the_arm_at_stage_rate() -> None:
    _deterministic_check(ARM, "osqp", "stage")  # uncompiled Python feedback: slow


def test_osqp_same_seed_same_results_across_resets() -> None:
    env = CBFSafetyFilter(gym.make(TOY, eps=0.05), method="osqp", rate="step")

    def episode() -> list[np.ndarray]:
        env.reset(seed=1)
        return [env.step(np.array([5.0]))[4]["filter/applied"] for _ in range(5)]

    first = episode()
    env.step(np.array([-3.0]))  # warm start elsewhere
    np.testing.assert_array_equal(episode(), first)


def test_osqp_filter_after_reset_equals_a_fresh_one() -> None:
    arm = ArmSystem()
    rng = np.random.default_rng(0)
    xs = [np.concatenate([rng.uniform([0.0, -1.3], [3.2, 1.3]), rng.normal(size=2) * 2.0])
          for _ in range(100)]
    uds = [rng.uniform(-60, 60, 2) for _ in range(100)]
    used = OSQPFilter(arm, u_max=60.0)
    first = np.array([used(x, u).u for x, u in zip(xs, uds)])
    used.reset()
    again = np.array([used(x, u).u for x, u in zip(xs, uds)])
    fresh = OSQPFilter(arm, u_max=60.0)
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(np.array([fresh(x, u).u for x, u in zip(xs, uds)]), first)


# -- input bounds ----------------------------------------------------------------------------------
def _projection_by_enumeration(a: float, b: np.ndarray, t: np.ndarray, lo: np.ndarray,
                               hi: np.ndarray) -> np.ndarray | None:
    """Independent reference: the projection of ``t`` onto ``{a + b.u >= 0} & box`` by trying
    every face (each coordinate free, at ``lo`` or at ``hi``; the half-space active or not)."""
    best, best_d = None, np.inf
    n = t.shape[0]
    for fix in itertools.product((None, "lo", "hi"), repeat=n):
        u = t.copy()
        free = np.array([f is None for f in fix])
        for i, f in enumerate(fix):
            if f is not None:
                u[i] = lo[i] if f == "lo" else hi[i]
        candidates = [u.copy()]
        bf = b[free]
        if bf @ bf > 0:  # the half-space active: u_F = t_F + lam b_F
            lam = -(a + b[~free] @ u[~free] + bf @ t[free]) / (bf @ bf)
            v = u.copy()
            v[free] = t[free] + lam * bf
            candidates.append(v)
        for v in candidates:
            if np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12) and a + b @ v >= -1e-9:
                d = float(np.sum((v - t) ** 2))
                if d < best_d:
                    best, best_d = v, d
    return best


def test_projection_onto_halfspace_and_box_matches_enumeration() -> None:
    rng = np.random.default_rng(0)
    checked = infeasible = 0
    for _ in range(3000):
        n = int(rng.integers(1, 4))
        lo = -rng.uniform(0.5, 3.0, n)
        hi = rng.uniform(0.5, 3.0, n)
        b = rng.normal(size=n) * (rng.uniform(size=n) > 0.15)  # some zero entries
        a = float(rng.normal() * 3.0)
        t = rng.normal(size=n) * 3.0
        u = np.empty(n)
        ok = project_halfspace_box(a, b, t, lo, hi, u)
        ref = _projection_by_enumeration(a, b, t, lo, hi)
        if ref is None:
            assert not ok
            infeasible += 1
            # least-violating: the box's maximiser of a + b.u
            best = a + np.sum(np.where(b > 0, b * hi, b * lo))
            assert a + b @ u == pytest.approx(best, abs=1e-12)
            assert np.all((u >= lo) & (u <= hi))
        else:
            assert ok
            np.testing.assert_allclose(u, ref, atol=1e-9)
            assert a + b @ u >= -1e-9
            checked += 1
    assert checked > 1000 and infeasible > 50


def _largest_applied_input(method: str, **bounds) -> float:
    """Largest ``|V_i|`` applied over 400 steps of random nominals (seeded) on the arm."""
    env = CBFSafetyFilter(gym.make(ARM, eps=0.005), method=method, **bounds)
    env.reset(seed=0)
    env.action_space.seed(0)
    worst = 0.0
    for _ in range(400):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        worst = max(worst, float(np.max(np.abs(info["filter/applied"]))))
        if term or trunc:
            env.reset()
    return worst


@pytest.mark.parametrize("method", ["qp", "half_sontag", "softplus"])
def test_closed_form_filters_stay_in_the_action_space(method: str) -> None:
    worst = _largest_applied_input(method)
    assert worst <= 60.0
    assert worst > 55.0  # the bound is reached: without it these nominals exceed 60 V


def test_unbounded_filter_exceeds_the_action_space_with_u_max_none() -> None:
    assert _largest_applied_input("qp", u_max=None) > 60.0


def test_bounded_qp_is_the_box_constrained_qp() -> None:
    """The compiled bounded filter against the same QP solved by OSQP (one aggregated condition
    and the box), at random arm states and nominals."""
    arm = ArmSystem()
    rng = np.random.default_rng(1)
    ours = CBFFilter(arm, "qp", u_max=60.0)
    osqp_f = OSQPFilter(arm, u_max=60.0, components=False)
    compared = 0
    for _ in range(300):
        x = np.concatenate([rng.uniform([0.0, -1.3], [3.2, 1.3]), rng.normal(size=2) * 2.0])
        ud = rng.uniform(-60.0, 60.0, 2)
        r, q = ours(x, ud), osqp_f(x, ud)
        if q.status == 2:  # infeasible in the box: both give a least-violating input
            assert r.status == 2
            assert r.residual >= q.residual - 1e-6 * (1 + abs(q.residual))
            continue
        np.testing.assert_allclose(r.u, q.u, atol=1e-5)
        compared += 1
    assert compared > 200


def test_smooth_filter_at_the_bound_far_from_the_constraint_is_solved() -> None:
    """The smooth filter nudges every nominal a little (here u = -5 - 1e-4); where the bound
    takes that nudge back, the applied input is the nominal and the status says so."""
    from sp_gym.systems import ToySystem

    x, ud = [0.1], [-5.0]
    unbounded = CBFFilter(ToySystem(), "half_sontag")(x, ud)
    bounded = CBFFilter(ToySystem(), "half_sontag", u_max=5.0)(x, ud)
    assert unbounded.intervened and unbounded.u[0] < -5.0
    np.testing.assert_array_equal(bounded.u, ud)
    assert bounded.status.name == "SOLVED" and bounded.correction == 0.0


def test_infeasible_in_the_box_gives_the_least_violating_input_and_is_counted() -> None:
    env = CBFSafetyFilter(gym.make(TOY, eps=0.0), method="qp", rate="step", u_max=0.01)
    # at x = 0.99 the reduced toy x' = u needs -2 x u + (1 - x^2) - 0.1 >= 0, i.e. u <= -0.0405,
    # beyond the box [-0.01, 0.01]: the least-violating input is its lower edge
    env.reset(options={"state": [0.99, 0.0]})
    _, _, _, _, info = env.step(np.array([5.0]))
    assert info["filter/status"] == "infeasible"
    np.testing.assert_array_equal(info["filter/applied"], [-0.01])
    assert info["filter/fallbacks"] == 1 and env.n_fallbacks == 1


def test_stage_feedback_with_bounds_is_bit_identical_unbounded_when_inactive() -> None:
    arm = ArmSystem()
    plain = filter_feedback(arm, "qp")
    wide = filter_feedback(arm, "qp", u_max=1e9)
    rng = np.random.default_rng(2)
    for _ in range(100):
        x = np.concatenate([rng.uniform([0.0, -1.3], [3.2, 1.3]), rng.normal(size=2)])
        a = rng.uniform(-60, 60, 2)
        outs = []
        for fb in (plain, wide):
            u = np.empty(2)
            fb.kernel(x, np.zeros(2), a, arm.p_kernel, fb.params.copy(), u, np.zeros(8))
            outs.append(u)
        np.testing.assert_array_equal(outs[0], outs[1])


# -- clear errors ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    ({"R": "1"}, "R must be a real number"),
    ({"q_target": "ab"}, "q_target"),
    ({"q_min": "ab"}, "q_min"),
    ({"eps": "0.1"}, "eps"),
    ({"substeps": 10 ** 9}, "substeps"),
    ({"obstacle_centres": "x"}, "obstacle_centres"),
    ({"q_target": ["1", "2"]}, "q_target"),
])
def test_constructor_arguments_of_the_wrong_type(kwargs, match) -> None:
    with pytest.raises(InvalidParameterError, match=match):
        gym.make(ARM, **kwargs)


@pytest.mark.parametrize("bounds", [{"u_max": "60"}, {"u_max": [60.0, "60"]},
                                    {"u_max": 60.0, "u_min": 60.0}, {"u_max": np.inf},
                                    {"u_min": -1.0}])
def test_bad_bounds_of_the_filters(bounds) -> None:
    for make in (lambda: CBFFilter(ArmSystem(), "qp", **bounds),
                 lambda: OSQPFilter(ArmSystem(), **bounds),
                 lambda: filter_feedback(ArmSystem(), "qp", **bounds)):
        with pytest.raises(InvalidParameterError, match="u_m"):
            make()


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sp_gym.cli", *argv], capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("argv, match", [
    (["rollout", "--env", "ArmMotor-v0"], "did you mean --env sp_gym/ArmMotor-v0?"),
    (["rollout", "--env", "sp_gym/Toy-v0", "--eps", "-1"], "eps must be finite and >= 0"),
    (["rollout", "--steps", "-5"], "--steps"),
    (["rollout", "--env", "sp_gym/PlantOptimizer-v0"], "--filter none"),
])
def test_cli_bad_input_is_one_line_without_traceback(argv, match) -> None:
    res = _cli(*argv)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert match in res.stderr.strip().splitlines()[-1]  # the error is the last line
    if not argv[1].startswith("--steps") and "--steps" not in argv:
        assert len(res.stderr.strip().splitlines()) == 1  # ours: one line (argparse adds usage)


def test_cli_version() -> None:
    res = _cli("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"sp-gym {sp_gym.__version__}"


# -- reproduce never mixes runs --------------------------------------------------------------------
def test_interrupted_reproduce_leaves_the_previous_run_untouched(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sp_gym import experiments as ex
    from sp_gym import reproduce

    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"previous": true}\n')

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "optimizer_experiment", interrupted)
    monkeypatch.setattr(ex, "OPTIMIZER_EPS", ex.OPTIMIZER_EPS[:1])
    with pytest.raises(KeyboardInterrupt):
        reproduce.run("optimizer", out, figures=False, log=lambda s: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no partial directory left
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert json.loads((out / "summary.json").read_text()) == {"previous": True}


def test_cli_main_reports_library_errors_as_one_line(capsys) -> None:
    assert cli.main(["rollout", "--env", "sp_gym/Toy-v0", "--eps", "nan"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sp-gym: error: eps") and err.count("\n") == 1


@pytest.mark.parametrize("env_id, option, hint", [
    ("ArmMotor-v0", "--env", "did you mean --env sp_gym/ArmMotor-v0?"),
    ("sp_gym/armmotor-v0", None, "did you mean 'sp_gym/ArmMotor-v0'?"),
    ("sp_gym/ArmMotr-v0", "env", "did you mean env sp_gym/ArmMotor-v0?"),
    ("Pendulum-v1", "--env", "use one of them with --env"),
])
def test_one_env_id_check_for_every_tool(env_id, option, hint) -> None:
    """The CLI, training, evaluation and studies all report an unknown id with
    :func:`sp_gym.registry.check_env_id`: the id, the likely intended one, the registered ids."""
    from sp_gym.registry import ENV_IDS, check_env_id

    with pytest.raises(InvalidParameterError) as err:
        check_env_id(env_id, option)
    assert str(err.value).startswith(f"unknown env {env_id!r}; {hint}")
    assert all(i in str(err.value) for i in ENV_IDS)
    assert check_env_id("sp_gym/Toy-v0").id == "sp_gym/Toy-v0"


def test_one_filter_check_for_every_tool() -> None:
    from sp_gym.evaluation import make_env
    from sp_gym.registry import check_filter, supports_cbf_filter

    assert supports_cbf_filter("sp_gym/ArmMotor-v0")
    assert not supports_cbf_filter("sp_gym/PlantOptimizer-v0")
    check_filter("sp_gym/PlantOptimizer-v0", "none")
    with pytest.raises(InvalidParameterError, match="--filter qp: sp_gym/PlantOptimizer-v0 .* "
                                                    "use --filter none"):
        check_filter("sp_gym/PlantOptimizer-v0", "qp")
    with pytest.raises(InvalidParameterError, match="filter 'qp': .* use filter 'none'"):
        make_env("sp_gym/PlantOptimizer-v0", filter="qp")
