"""The compiled-kernel infrastructure: the inlinable sincos and the generated-module cache key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sp_gym import _codegen
from sp_gym._fastmath import sincos
from sp_gym._jit import HAVE_NUMBA, njit
from sp_gym.systems import arm as arm_mod
from sp_gym.systems import common as common_mod


@njit
def _sincos_many(xs, s, c):
    for i in range(xs.shape[0]):
        s[i], c[i] = sincos(xs[i])


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), np.finfo(float).tiny))


@pytest.mark.parametrize("span", [4.0, 1e3, 7.9e5, 1e12])
def test_sincos_is_within_two_ulps_of_libm(span):
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.uniform(-span, span, 200_000),
                         # multiples of pi/2 (the reduction's hard cases) and their neighbours
                         np.arange(-40, 41) * (math.pi / 2),
                         np.nextafter(np.arange(-40, 41) * (math.pi / 2), np.inf)])
    s, c = np.empty_like(xs), np.empty_like(xs)
    _sincos_many(xs, s, c)
    # relative accuracy where the value is not tiny; absolute 2e-16 everywhere
    big_s, big_c = np.abs(np.sin(xs)) > 1e-3, np.abs(np.cos(xs)) > 1e-3
    assert _ulps(s, np.sin(xs))[big_s].max() <= 2.0
    assert _ulps(c, np.cos(xs))[big_c].max() <= 2.0
    assert np.abs(s - np.sin(xs)).max() <= 2.3e-16
    assert np.abs(c - np.cos(xs)).max() <= 2.3e-16


def test_sincos_special_values():
    xs = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1e-300, -1e-300])
    s, c = np.empty_like(xs), np.empty_like(xs)
    _sincos_many(xs, s, c)
    assert s[0] == 0.0 and c[0] == 1.0 and c[1] == 1.0
    assert np.all(np.isnan(s[2:5])) and np.all(np.isnan(c[2:5]))
    assert s[5] == 1e-300 and s[6] == -1e-300 and c[5] == 1.0


def test_arm_angles_match_extended_precision():
    # the sum angle comes from the addition theorem, which is *more* accurate than
    # sin(q1 + q2) in float64 (rounding q1 + q2 costs up to ulp(q)/2 of argument): compare
    # against the sum taken in extended precision
    rng = np.random.default_rng(1)
    for q1, q2 in rng.uniform(-20, 20, (2000, 2)):
        got = arm_mod.angles(q1, q2)
        q12 = np.longdouble(q1) + np.longdouble(q2)
        want = (math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2),
                float(np.sin(q12)), float(np.cos(q12)))
        np.testing.assert_allclose(got, want, rtol=0, atol=4e-16)


@pytest.mark.skipif(not HAVE_NUMBA, reason="generated modules need numba")
def test_generated_module_name_follows_its_dependencies(monkeypatch, tmp_path):
    monkeypatch.setenv("SP_GYM_CACHE_DIR", str(tmp_path))
    bindings = {"slow": arm_mod.slow}
    a = _codegen.instantiate("sp_gym._stepper_template", bindings, {"n_x": 4}, {})
    deps = {"sp_gym._codegen", "sp_gym._jit", "sp_gym.systems.arm",
            *_codegen.template_imports("sp_gym._stepper_template")}
    digest = _codegen.dependency_digest(tuple(sorted(deps)))
    assert f"# dependency digest {digest}" in (tmp_path / f"{a.__name__}.py").read_text()
    # changed code in what the instance calls gives a new module (a fresh numba cache)
    monkeypatch.setattr(_codegen, "dependency_digest", lambda mods: "0123456789abcdef")
    b = _codegen.instantiate("sp_gym._stepper_template", bindings, {"n_x": 4}, {})
    assert b.__name__ != a.__name__
    assert "0123456789abcdef" in (tmp_path / f"{b.__name__}.py").read_text()


def _phi_exact(v: float) -> list[float]:
    from fractions import Fraction

    x = Fraction(v)
    out = []
    for k in range(1, 5):
        total, term = Fraction(0), Fraction(1)
        for n in range(400):  # enough for |v| <= 60
            total += term / math.factorial(n + k)
            term *= x
        out.append(float(total))
    return out


def test_phi_functions_match_the_exact_series():
    from sp_gym.integrate import phi1234

    vs = [0.0, 1e-12, -1e-12, -0.5, 0.5, -1.0, 1.0, -1.999, 1.999, -2.0, 2.0, -2.5, 3.0,
          -10.0, -60.0]
    for v in vs:
        got, want = phi1234(v), _phi_exact(v)
        np.testing.assert_allclose(got, want, rtol=3e-15 if abs(v) >= 2 else 5e-16, atol=0,
                                   err_msg=f"v={v}")


@pytest.mark.parametrize("system_name", ["toy", "arm", "optimizer"])
def test_fused_stage_kernels_equal_the_separate_ones_bit_for_bit(system_name):
    """``slow_constraints`` and ``slow_constraints_jac`` (the integrator's per-stage calls) give
    exactly ``slow``, ``constraint_values`` and ``slow_jac_z`` evaluated one by one."""
    from sp_gym.systems import ArmSystem, PlantOptimizerSystem, ToySystem

    system = {"toy": ToySystem, "arm": ArmSystem, "optimizer": PlantOptimizerSystem}[system_name]()
    k, p = system.kernels, system.params.pack()
    rng = np.random.default_rng(7)
    n_x, n_z, n_u, n_c = system.n_x, system.n_z, system.n_u, system.n_constraints
    for _ in range(300):
        x = rng.normal(0.0, 2.0, n_x)
        z, u = rng.normal(0.0, 3.0, n_z), rng.normal(0.0, 10.0, n_u)
        f, cv, B = np.empty(n_x), np.empty(n_c), np.empty((n_x, n_z))
        k.slow(x, z, u, p, f)
        k.constraint_values(x, p, cv)
        k.slow_jac_z(x, p, B)
        f1, cv1 = np.full(n_x, np.nan), np.full(n_c, np.nan)
        k.slow_constraints(x, z, u, p, f1, cv1)
        f2, cv2, B2 = np.full(n_x, np.nan), np.full(n_c, np.nan), np.full((n_x, n_z), np.nan)
        k.slow_constraints_jac(x, z, u, p, f2, cv2, B2)
        for got in (f1, f2):
            np.testing.assert_array_equal(got, f)
        for got in (cv1, cv2):
            np.testing.assert_array_equal(got, cv)
        np.testing.assert_array_equal(B2, B)


@pytest.mark.skipif(not HAVE_NUMBA, reason="generated modules need numba")
@pytest.mark.parametrize("env_id, moded", [("sp_gym/Toy-v0", False),
                                            ("sp_gym/ArmMotor-v0", False),
                                            ("sp_gym/PlantOptimizer-v0", True)])
def test_kink_location_only_in_steppers_of_systems_with_modes(env_id, moded):
    """The stepper's kink location (and the called ``substep`` only it uses) is compiled only
    for a system with its own ``switch_function``; without modes the branch is pruned."""
    import gymnasium as gym

    import sp_gym  # noqa: F401

    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    env.step(env.action_space.sample())
    stepper = env.integrator.stepper
    namespace = stepper.py_func.__globals__
    assert namespace["has_modes"] is moded
    assert (namespace["switch"] is not common_mod.always_smooth) is moded
    if not moded:
        assert not namespace["substep"].signatures  # never typed, so never compiled


SPECIALISATIONS = r'''
import json
import gymnasium as gym
import numpy as np
import sp_gym
from sp_gym import experiments as ex
from sp_gym.evaluation import simulate
from sp_gym.systems import arm
from sp_gym.wrappers import CBFSafetyFilter

env = CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0"), method="qp")
env.reset(seed=0)
env.step(np.zeros(2))
system, fb = ex.ArmSystem(), ex.arm_feedback()
simulate(system, 1e-3, fb, np.zeros(6), 0.02, substeps=6, rtol=ex.RTOL, atol=ex.ATOL)
system.barrier(np.zeros(4))
system.z_eq(np.zeros(4), np.zeros(2))
kernels = {"barrier": arm.barrier, "constraint_values": arm.constraint_values,
           "z_eq": arm.z_eq, "arm_feedback": fb.kernel}
print("RESULT " + json.dumps({k: len(d.signatures) for k, d in kernels.items()}))
'''


@pytest.mark.skipif(not HAVE_NUMBA, reason="specialisations are numba's")
def test_python_calls_share_the_steppers_specialisation_of_each_kernel() -> None:
    """The env's barrier and constraint values, simulate's initial feedback and the system's
    wrappers call kernels from Python with ``p_kernel`` (writable, as the steppers' ``p``): one
    compiled specialisation per kernel, not a second one for a read-only ``p``."""
    import json
    import subprocess
    import sys

    from sp_gym.systems import ArmSystem

    system = ArmSystem()
    assert not system.p.flags.writeable and system.p_kernel.flags.writeable
    assert np.array_equal(system.p, system.p_kernel)
    res = subprocess.run([sys.executable, "-c", SPECIALISATIONS], capture_output=True, text=True,
                         timeout=900, check=False)
    assert res.returncode == 0, res.stderr
    line = next(s for s in res.stdout.splitlines() if s.startswith("RESULT "))
    assert json.loads(line[len("RESULT "):]) == {
        "barrier": 1, "constraint_values": 1, "z_eq": 1, "arm_feedback": 1}
