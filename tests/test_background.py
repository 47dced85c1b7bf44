"""Background compilation (:mod:`sp_gym._background`): a cold kernel's first calls run its pure
twin while another process compiles it into the cache, then the machine code takes over.

The process tests run fresh interpreters on a temporary cache directory (``SP_GYM_CACHE_DIR``)
with ``SP_GYM_COMPILE`` set explicitly (the suite's own default is the foreground mode, see
``conftest.py``); a small kernel in a user file (``labk.py``) keeps them short, and one test
runs a whole env.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sp_gym import _background
from sp_gym._jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="background compilation needs numba")

ROOT = Path(__file__).resolve().parents[1]

KERNELS = '''"""Probe kernels in a user file."""
import math

import numba
import numpy as np

from sp_gym._jit import njit, njit_inline


@njit_inline
def helper(v):
    return v * 3.0 + 1.0


@njit
def kernel(x, out):
    total = 0.0
    for i in range(x.shape[0]):
        out[i] = helper(x[i]) ** 0.5 / (1.0 + x[i] * x[i])
        total += out[i]
    return total


@njit
def domain(x, out):
    out[0] += 1.0              # once per call: twice if the arrays were not restored
    out[1] = math.sqrt(x[0])   # plain Python raises for x[0] < 0; machine code gives NaN
    return out[1]


@njit
def numba_only(x):
    return numba.float64(x) + 1.0   # names numba itself: no pure twin
'''

#: Calls ``kernel`` (twice around ``wait_for_kernels``) and ``numba_only``; prints the values and
#: what the process compiled itself (numba's cache misses) or loaded (hits), as one JSON line.
SCRIPT = '''
import json, sys
import numpy as np
import sp_gym
from sp_gym import _background
import labk
if len(sys.argv) > 1 and sys.argv[1] == "broken-worker":  # a background process that dies
    import subprocess, threading
    def broken():
        proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.readline(); "
                                 "sys.exit(3)"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        threading.Thread(target=_background._read_replies, args=(proc,), daemon=True).start()
        return proc
    _background._start_worker = broken
x = np.linspace(0.1, 2.0, 7)
out = np.zeros(7)
first = [labk.kernel(x, out), out.tolist()]
during = {"signatures": len(labk.kernel.signatures), "pending": _background.pending()}
done = sp_gym.wait_for_kernels(timeout=300)
out2 = np.zeros(7)
second = [labk.kernel(x, out2), out2.tolist()]
nb = labk.numba_only(2.0)
stats = {k: [sum(d._cache_misses.values()), sum(d._cache_hits.values()), len(d.signatures)]
         for k, d in {"kernel": labk.kernel, "numba_only": labk.numba_only}.items()}
print("RESULT " + json.dumps({"first": first, "second": second, "during": during,
                              "done": done, "numba_only": nb, "stats": stats}))
'''


def _env(tmp_path: Path, mode: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "SP_GYM_"))}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(tmp_path)])
    env["SP_GYM_CACHE_DIR"] = str(tmp_path / "cache")
    if mode is not None:
        env["SP_GYM_COMPILE"] = mode
    return env


def _run(tmp_path: Path, mode: str | None, *args: str,
         script: str = SCRIPT) -> tuple[dict[str, Any], str]:
    """Run ``script`` beside ``labk.py`` in a fresh interpreter; its RESULT line and stderr."""
    (tmp_path / "labk.py").write_text(KERNELS)
    (tmp_path / "probe.py").write_text(script)
    proc = subprocess.run([sys.executable, str(tmp_path / "probe.py"), *args], cwd=tmp_path,
                          env=_env(tmp_path, mode), capture_output=True, text=True, timeout=600,
                          check=False)
    assert proc.returncode == 0, f"probe failed (rc {proc.returncode}):\n{proc.stderr}"
    line = next(s for s in proc.stdout.splitlines() if s.startswith("RESULT "))
    return json.loads(line[len("RESULT "):]), proc.stderr


def _reference() -> tuple[float, list[float]]:
    x = np.linspace(0.1, 2.0, 7)
    out = (x * 3.0 + 1.0) ** 0.5 / (1.0 + x * x)
    total = 0.0
    for v in out:
        total += v
    return total, out.tolist()


@pytest.mark.slow  # fresh processes and a background compiler (3-7 s)
def test_default_mode_runs_the_twin_then_loads_what_the_background_compiled(tmp_path):
    cold, err = _run(tmp_path, None)  # unset: the default, background
    total, out = _reference()
    # the first call ran uncompiled (no machine code in this process yet), right to the bit
    assert cold["during"] == {"signatures": 0, "pending": 1}
    assert cold["first"] == [total, out]
    assert "compiling sp_gym kernels in the background (once; cached in" in err
    # then the background process compiled it into the cache, and this process loaded it
    assert cold["done"] is True
    assert cold["second"] == cold["first"]
    assert cold["stats"]["kernel"] == [0, 1, 1]  # loaded (a hit), never compiled here
    # the kernel without a pure twin was compiled here, before its call
    assert cold["numba_only"] == 3.0
    assert cold["stats"]["numba_only"] == [1, 0, 1]
    # a second process starts warm: machine code from the first call, nothing printed
    warm, err = _run(tmp_path, "background")
    assert warm["during"] == {"signatures": 1, "pending": 0}
    assert warm["first"] == cold["first"]
    assert warm["stats"] == {"kernel": [0, 1, 1], "numba_only": [0, 1, 1]}
    assert err == ""


def test_foreground_mode_compiles_before_the_first_call(tmp_path):
    result, err = _run(tmp_path, "foreground")
    assert result["during"] == {"signatures": 1, "pending": 0}
    assert result["first"] == list(_reference())
    assert result["stats"]["kernel"] == [1, 0, 1]
    assert "in the background" not in err
    assert "compiling sp_gym kernels (once; cached in" in err


@pytest.mark.slow  # fresh processes and a background compiler (3-7 s)
def test_a_dead_background_process_warns_and_compiles_here(tmp_path):
    result, err = _run(tmp_path, "background", "broken-worker")
    assert result["first"] == list(_reference())  # the twin ran meanwhile
    assert result["done"] is True  # nothing left pending once the process is gone
    assert "the background compiler stopped (exit status 3); compiling 1 kernel(s) in this " \
           "process" in err
    assert result["second"] == result["first"]
    assert result["stats"]["kernel"] == [1, 0, 1]  # compiled here, at the next call


FORK_SCRIPT = '''
import json, os, sys
import numpy as np
import sp_gym
import labk
x, out = np.linspace(0.1, 2.0, 7), np.zeros(7)
parent_first = labk.kernel(x, out)  # queued in the parent's background process
pid = os.fork()
if pid == 0:  # the child: the parent's background process is not its own
    value = labk.kernel(x, out)
    done = sp_gym.wait_for_kernels(timeout=300)
    again = labk.kernel(x, out)
    with open("child.json", "w") as fh:
        json.dump({"value": value, "done": done, "again": again,
                   "signatures": len(labk.kernel.signatures)}, fh)
    os._exit(0)
os.waitpid(pid, 0)
print("RESULT " + json.dumps({"first": parent_first, "done": sp_gym.wait_for_kernels(300)}))
'''


@pytest.mark.slow  # fresh processes and a background compiler (3-7 s)
@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_child_gets_its_kernels_compiled_too(tmp_path):
    parent, _ = _run(tmp_path, "background", script=FORK_SCRIPT)
    total, _ = _reference()
    child = json.loads((tmp_path / "child.json").read_text())
    assert child == {"value": total, "done": True, "again": total, "signatures": 1}
    assert parent == {"first": total, "done": True}


DOMAIN_SCRIPT = '''
import json, math
import numpy as np
import sp_gym
import labk
out = np.full(2, 7.0)
value = labk.domain(np.array([-1.0]), out)
print("RESULT " + json.dumps({"nan": math.isnan(value), "out0": out[0],
                              "out1_nan": math.isnan(out[1]),
                              "signatures": len(labk.domain.signatures),
                              "done": sp_gym.wait_for_kernels(timeout=300)}))
'''


@pytest.mark.slow  # fresh processes and a background compiler (3-7 s)
def test_a_python_only_error_of_the_twin_is_redone_by_the_machine_code(tmp_path):
    result, err = _run(tmp_path, "background", script=DOMAIN_SCRIPT)
    # the machine code's answer (NaN), on the restored arrays (7 + 1: incremented once),
    # compiled here at once instead of a crash
    assert result == {"nan": True, "out0": 8.0, "out1_nan": True, "signatures": 1, "done": True}
    assert "domain uncompiled raised ValueError: math domain error where its machine code " \
           "gives inf or NaN; compiling it in this process" in err


def test_a_bad_mode_is_an_error_naming_the_value_and_the_choices(tmp_path):
    proc = subprocess.run([sys.executable, "-c", "import sp_gym"], env=_env(tmp_path, "sideways"),
                          capture_output=True, text=True, check=False)
    assert proc.returncode != 0
    assert "SP_GYM_COMPILE='sideways' is not a compilation mode; use one of background, " \
           "foreground" in proc.stderr


def test_the_twin_of_a_real_kernel_is_bit_identical_and_calls_twins():
    from sp_gym.systems.arm import ArmSystem, barrier

    system = ArmSystem()
    pure = _background.twin(barrier)
    assert not _background._is_dispatcher(pure)
    # its callees are twins too: the barrier's module globals hold none of the dispatchers
    assert not any(_background._is_dispatcher(v) for v in pure.__globals__.values())
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform(-2.0, 2.0, system.n_x)
        g1, g2 = np.zeros(system.n_x), np.zeros(system.n_x)
        assert pure(x, system.p_kernel, g1) == barrier(x, system.p_kernel, g2)
        assert g1.tolist() == g2.tolist()


def _trajectory(env_id: str, filtered: bool, steps: int = 40) -> list[bytes]:
    import gymnasium as gym

    from sp_gym.wrappers import CBFSafetyFilter

    env = gym.make(env_id)
    if filtered:
        env = CBFSafetyFilter(env, method="qp")
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    record = []
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(rng.uniform(
            env.action_space.low, env.action_space.high).astype(env.action_space.dtype))
        record.append(obs.tobytes() + np.float64(reward).tobytes() + info["u"].tobytes()
                      + np.float64(info["min_margin"]).tobytes())
        if term or trunc:
            env.reset()
    return record


@pytest.mark.parametrize("env_id, filtered", [
    ("sp_gym/Toy-v0", False), ("sp_gym/Toy-v0", True), ("sp_gym/ArmMotor-v0", False),
    ("sp_gym/ArmMotor-v0", True), ("sp_gym/PlantOptimizer-v0", False)])
def test_the_stepper_twins_of_the_builtin_envs_are_bit_identical(env_id, filtered, monkeypatch):
    """Every built-in env, filtered and not: the same trajectory when each step runs the
    stepper's pure twin (all it calls included: dynamics, constraints, the filter's QP)."""
    from sp_gym import integrate

    compiled = _trajectory(env_id, filtered)
    real = integrate.get_stepper

    def twin_stepper(system: Any, feedback: Any) -> Any:
        step, batch = real(system, feedback)
        return _background.twin(step), batch

    monkeypatch.setattr(integrate, "get_stepper", twin_stepper)
    assert _trajectory(env_id, filtered) == compiled


def test_only_kernels_that_run_as_python_have_twins():
    import gymnasium as gym

    from sp_gym import _arm_lanes
    from sp_gym.integrate import get_stepper
    from sp_gym.systems.arm import barrier
    from sp_gym.wrappers import CBFSafetyFilter

    assert _background.has_twin(barrier)
    env = CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0"), method="qp")
    for feedback in (env.unwrapped.feedback, env.feedback):  # unfiltered, and through the qp
        step, _ = get_stepper(env.unwrapped.system, feedback)
        assert _background.has_twin(step)
    # the lane stepper uses numba.carray on stack buffers: compiled in the foreground
    lane_kernels = [v for v in vars(_arm_lanes).values() if _background._is_dispatcher(v)
                    and "carray" in v.py_func.__code__.co_names]
    assert lane_kernels
    assert not any(_background.has_twin(k) for k in lane_kernels)


ENV_SCRIPT = '''
import hashlib, json, sys
import gymnasium as gym
import numpy as np
import sp_gym
from sp_gym.wrappers import CBFSafetyFilter
env = CBFSafetyFilter(gym.make("sp_gym/Toy-v0"), method="qp")
env.reset(seed=0)
from sp_gym.integrate import get_stepper
stepper, _ = get_stepper(env.unwrapped.system, env.feedback)  # the filtered closed loop's
rng = np.random.default_rng(0)
digest = hashlib.sha256()
compiled = []
for i in range(120):
    if i == 60:
        sp_gym.wait_for_kernels(timeout=600)
    obs, reward, term, trunc, info = env.step(rng.uniform(-2.0, 2.0, 1))
    digest.update(obs.tobytes() + np.float64(reward).tobytes() + info["u"].tobytes())
    compiled.append(len(stepper.signatures))
    if term or trunc:
        env.reset()
print("RESULT " + json.dumps({"digest": digest.hexdigest(), "compiled": compiled}))
'''


@pytest.mark.slow
def test_an_env_steps_uncompiled_then_compiled_with_the_same_numbers(tmp_path):
    """The toy behind the qp filter on a cold cache: the first 60 steps run the twins, the
    rest the machine code; the trajectory equals the foreground run's bit for bit."""
    (tmp_path / "env_probe.py").write_text(ENV_SCRIPT)

    def run(mode: str) -> tuple[dict[str, Any], str]:
        proc = subprocess.run([sys.executable, str(tmp_path / "env_probe.py")], cwd=tmp_path,
                              env=_env(tmp_path, mode), capture_output=True, text=True,
                              timeout=900, check=False)
        assert proc.returncode == 0, proc.stderr
        line = next(s for s in proc.stdout.splitlines() if s.startswith("RESULT "))
        return json.loads(line[len("RESULT "):]), proc.stderr

    cold, err = run("background")
    assert "compiling Toy + CBF filter (qp) kernels in the background" in err
    assert set(cold["compiled"][:60]) == {0}  # uncompiled (the machine code was not there)
    assert set(cold["compiled"][60:]) == {1}  # loaded once the background process saved it
    warm, err = run("foreground")
    assert err == ""  # everything was compiled and cached by the background process
    assert warm["compiled"] == [1] * 120
    assert warm["digest"] == cold["digest"]
