"""The worked example of ``docs/custom_system.md``: a system not in the package, built from the
guide alone (``examples/dc_motor_cart.py``), against independent references.

* the guide's ``python`` blocks are the example file (so following the guide builds this file);
* its trajectory equals ``scipy.integrate.solve_ivp`` (LSODA, rtol 1e-10) of the model written
  out independently here, after 1 s of a fixed piecewise-constant voltage (DESIGN 3: 1e-6
  relative), for several ``eps`` and for the reduced model (``eps = 0``);
* the tools work on it with no change outside its file: ``violation_rates`` (the filter keeps
  the cart off the wall where the unfiltered policy hits it), ``make_vector_env``, and the script
  itself;
* the declared API's errors for an incomplete system name what to write.

The contract tests shared with the built-in envs are in ``tests/test_contract.py``.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import sp_gym
from sp_gym import registry
from sp_gym.errors import InvalidParameterError
from sp_gym.evaluation import make_vector_env, violation_rates
from sp_gym.systems.base import SlowFastSystem, SystemKernels

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "custom_system.md"
EXAMPLE = ROOT / "examples" / "dc_motor_cart.py"


def _code_lines(text: str) -> list[str]:
    return [line.rstrip() for line in text.splitlines() if line.strip()]


def test_the_guides_code_blocks_are_the_example_file() -> None:
    blocks = re.findall(r"^```python\n(.*?)^```", DOC.read_text(), flags=re.S | re.M)
    assert len(blocks) >= 6
    assert _code_lines("\n".join(blocks)) == _code_lines(EXAMPLE.read_text())


# -- the model, written out independently for the reference ------------------------------------

M, B_FRICTION, K, R, P_MAX = 1.0, 0.1, 0.5, 1.0, 1.0


def _rhs(eps: float, v_in: float):
    def f(t, y):
        p, v, i = y
        return [v, (K * i - B_FRICTION * v) / M, (v_in - R * i - K * v) / eps]
    return f


def _rhs_reduced(v_in: float):
    def f(t, y):
        p, v = y
        return [v, (K * (v_in - K * v) / R - B_FRICTION * v) / M]
    return f


@pytest.mark.parametrize("eps", [0.1, 0.01, 1e-3, 0.0])
def test_trajectory_matches_solve_ivp(example, eps: float) -> None:
    """1 s of a voltage held for 50 ms pieces, from a moving start with a current off
    equilibrium: the env's state at every piece boundary within 1e-6 relative."""
    import gymnasium as gym

    env = gym.make(example.ENV_ID, eps=eps).unwrapped
    y0 = np.array([-0.3, 0.4, 1.5])
    env.reset(options={"state": y0})
    pieces = np.random.default_rng(0).uniform(-12.0, 12.0, 20)
    y_ref = y0.copy() if eps > 0 else y0[:2].copy()
    worst = 0.0
    for volt in pieces:
        for _ in range(5):
            obs, *_ = env.step(np.array([volt], dtype=np.float32))
        rhs = _rhs(eps, volt) if eps > 0 else _rhs_reduced(volt)
        sol = solve_ivp(rhs, (0.0, 0.05), y_ref, method="LSODA", rtol=1e-10, atol=1e-12)
        y_ref = sol.y[:, -1]
        got = env.integrator.y if eps > 0 else env.integrator.y[:2]
        worst = max(worst, float(np.linalg.norm(got - y_ref) / np.linalg.norm(y_ref)))
    assert worst < 1e-6, worst
    if eps == 0.0:  # the reduced model's current is algebraic: I = I_eq(x, V)
        i_eq = (pieces[-1] - K * env.integrator.y[1]) / R
        assert env.integrator.y[2] == pytest.approx(i_eq, rel=1e-6)


def test_violation_rates_filter_keeps_the_cart_off_the_wall(example) -> None:
    """Full voltage towards the wall: unfiltered it is hit at every eps; the CBF filter at stage
    rate keeps the small-eps cart safe (and the evaluation tools need nothing of the example
    beyond its registration)."""
    push = lambda obs: np.ones(1)  # noqa: E731 (rescaled action +1 = +12 V)
    raw = violation_rates(push, example.ENV_ID, eps=[0.01], episodes=2, seed=0, filter="none")
    safe = violation_rates(push, example.ENV_ID, eps=[0.001, 0.01], episodes=2, seed=0,
                           filter="qp")
    assert raw[0]["violation_rate"] == 1.0 and raw[0]["worst_min_margin"] < -0.1
    assert [row["violation_rate"] for row in safe] == [0.0, 0.0]
    assert all(row["worst_min_margin"] > -1e-6 for row in safe)
    assert all(row["intervention_rate"] > 0.0 for row in safe)


def test_make_vector_env_with_filter_and_monitor(example) -> None:
    venv = make_vector_env(example.ENV_ID, eps=[0.001, 0.01, 0.1], filter="half_sontag")
    venv.reset(seed=0)
    for _ in range(300):
        _, reward, _, _, info = venv.step(np.ones((3, 1), dtype=np.float32))
    assert np.all(np.isfinite(reward))
    assert np.all(info["min_margin"] > -1e-3)  # smooth filter: close to the wall, not through
    venv.close()


@pytest.mark.slow  # fresh processes compiling the example's kernels (cached, though __main__)
def test_the_example_runs_as_a_script_and_is_cached_like_a_module(example, tmp_path) -> None:
    """Run as a script (its module is ``__main__``), the generated stepper, fused and filter
    kernels are cached too: the second run compiles nothing and says nothing."""
    import os

    env = {**os.environ, "SP_GYM_CACHE_DIR": str(tmp_path / "cache")}
    runs = [subprocess.run([sys.executable, str(EXAMPLE)], capture_output=True, text=True,
                           timeout=600, check=True, env=env) for _ in range(2)]
    out = runs[0].stdout
    assert "filtered=False: violated the wall: True" in out
    assert "filtered=True: violated the wall: False" in out
    assert "sp_gym: compiling" in runs[0].stderr
    assert runs[1].stdout == out and "sp_gym:" not in runs[1].stderr, runs[1].stderr
    generated = list((tmp_path / "cache").glob("sp_gym_generated_*.py"))
    assert generated and any("_resolve('__main__:" in f.read_text() for f in generated)


SCRIPT_VECTOR = """
import warnings
import numpy as np
from sp_gym import _codegen
from sp_gym.envs.vector import SlowFastVectorEnv
from sp_gym.systems.toy import ToySystem
from sp_gym.integrate import get_stepper, HOLD

# a generated module that imports a script's __main__ is not portable to a fresh interpreter
stepper = get_stepper(CartSystem(), HOLD)[1]
assert _codegen.reference(stepper) is not None, "cached in this process"
assert _codegen.portable_reference(stepper) is None
assert _codegen.portable_reference(get_stepper(ToySystem(), HOLD)[1]) is not None
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    venv = SlowFastVectorEnv(DCMotorCartEnv, num_envs=4, workers=2)
    venv.reset(seed=0)
    for _ in range(3):
        obs, *_ = venv.step(np.full((4, 1), 12.0, dtype=np.float32))
venv.close()
assert np.all(np.isfinite(obs))
print("VECTOR OK", any("runs in this process" in str(w.message) for w in caught))
"""


def test_a_script_system_in_a_vector_env_with_workers_steps_in_this_process(
        example, tmp_path) -> None:
    """A stepper that imports ``__main__`` cannot be imported by the vector env's fresh worker
    interpreters: it runs in the parent, with the warning, instead of failing."""
    script = tmp_path / "script_system.py"
    text = EXAMPLE.read_text().split('if __name__ == "__main__":')[0]
    script.write_text(text + 'if __name__ == "__main__":\n' + "\n".join(
        "    " + line for line in SCRIPT_VECTOR.strip().splitlines()) + "\n")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=600, check=False)
    assert res.returncode == 0, res.stderr
    assert "VECTOR OK True" in res.stdout


def test_registration_is_one_table(example) -> None:
    entry = registry.ENVS[example.ENV_ID]
    assert entry.env_class() is example.DCMotorCartEnv
    assert entry.system_class() is example.CartSystem
    assert sp_gym.ENV_IDS[example.ENV_ID][2] == 500
    spec = gymnasium.spec(example.ENV_ID)
    assert spec.vector_entry_point == "sp_gym.registry:make_vector_my_lab_DCMotorCart_v0"
    assert '"vector_entry_point": "sp_gym.registry:make_vector_' in spec.to_json()
    # training: no block in the shipped files -> the documented default (the toy's block)
    from sp_gym.training import common

    for algo in registry.ALGOS:
        hp = common.load_hyperparams(algo, example.ENV_ID)
        assert hp == common.load_hyperparams(algo, registry.DEFAULT_HYPERPARAMS_FROM)
        hp["n_envs"] = -1  # a copy: the next call is unchanged
        assert common.load_hyperparams(algo, example.ENV_ID)["n_envs"] >= 1
    with pytest.raises(InvalidParameterError, match="already registered"):
        registry.register_env("sp_gym/Toy-v0", entry_point="dc_motor_cart:DCMotorCartEnv",
                              system="dc_motor_cart:CartSystem", max_episode_steps=500)
    # registering the same id again (a module imported twice) replaces it, as gymnasium does
    with pytest.warns(UserWarning, match="overriding"):
        again = registry.register_env(example.ENV_ID, entry_point=entry.entry_point,
                                      system=entry.system, max_episode_steps=400)
    assert registry.ENVS[example.ENV_ID] is again
    assert gymnasium.spec(example.ENV_ID).max_episode_steps == 400
    assert sp_gym.ENV_IDS[example.ENV_ID][2] == 400
    with pytest.warns(UserWarning, match="overriding"):  # as before
        registry.register_env(example.ENV_ID, entry_point=entry.entry_point,
                              system=entry.system, max_episode_steps=500)
    with pytest.raises(InvalidParameterError, match="built-in"):
        registry.unregister_env("sp_gym/Toy-v0")
    with pytest.raises(InvalidParameterError, match="namespace/Name-v0"):
        registry.register_env("Cart", entry_point="a:B", system="a:C", max_episode_steps=5)
    with pytest.raises(InvalidParameterError, match="positive integer"):
        registry.register_env("x/Cart-v0", entry_point="a:B", system="a:C", max_episode_steps=0)


# -- the declared API's errors --------------------------------------------------------------------

def test_incomplete_systems_fail_with_what_to_write(example) -> None:
    k = example.CartSystem.kernels
    with pytest.raises(TypeError, match="barrier"):  # a primitive left out
        SystemKernels(slow=k.slow, fast=k.fast, z_eq=k.z_eq, reduced_affine=k.reduced_affine,
                      constraints=k.constraints, slow_jac_z=k.slow_jac_z)

    class NoDiag(SlowFastSystem):
        n_x, n_z, n_u = 2, 1, 1
        constraint_names = ("wall",)
        kernels = example.CartSystem.kernels

    with pytest.raises(TypeError, match="fast_diag"):
        NoDiag(example.CartParams())
    with pytest.raises(TypeError, match="n_u must be a positive int"):
        class NoInput(SlowFastSystem):  # noqa: F841
            n_x, n_z = 2, 1
            kernels = example.CartSystem.kernels
