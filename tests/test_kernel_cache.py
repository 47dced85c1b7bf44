"""The on-disk kernel cache (:mod:`sp_gym._cache`): keys, corrupt entries, unusable directories,
concurrent cold starts and the compile message.

Every test runs fresh Python processes on a temporary copy of the package (``PYTHONPATH``) with
its own cache directory (``SP_GYM_CACHE_DIR``), so that files can be edited and cache entries
damaged without touching the real ones. The copy holds three small probe modules besides the
real package: ``_probe_helper`` (an inlined helper), ``_probe_user`` (a kernel that inlines it)
and ``_probe_other`` (an unrelated kernel); the toy system's kernels stand for real ones.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

import sp_gym
from sp_gym._jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the kernel cache needs numba")

PACKAGE = Path(sp_gym.__file__).resolve().parent

HELPER = '''"""Probe: an inlined helper."""
from sp_gym._jit import njit_inline


@njit_inline
def helper(x):
    """The helper's docstring."""
    return x + 1.0
'''

USER = '''"""Probe: a kernel that inlines the helper of another module."""
from sp_gym._jit import njit
from sp_gym._probe_helper import helper


@njit
def user(x):
    return helper(x) * 2.0
'''

OTHER = '''"""Probe: a kernel unrelated to the helper."""
import numpy as np

from sp_gym._jit import njit_alloc


@njit_alloc
def other(x):
    a = np.empty(2)  # allocates: numba's runtime (NRT) must be up when it is loaded warm
    a[0] = x
    a[1] = -1.0
    return a.sum()
'''

#: Calls the probe kernels and two toy kernels; prints their values and, per kernel, how often
#: this process compiled it (numba's cache misses) and loaded it (hits), as one JSON line.
SCRIPT = '''
import json, os, sys, time
import numpy as np
go = os.environ.get("PROBE_GO")
if go:  # concurrent start: wait until every process is ready
    while not os.path.exists(go):
        time.sleep(0.01)
from sp_gym import _probe_other, _probe_user
from sp_gym.systems import toy
p = toy.ToySystem().p
out = np.zeros(2)
toy.constraint_values(np.array([0.3]), p, out)
grad = np.zeros(1)
values = {"user": _probe_user.user(1.0), "other": _probe_other.other(1.0),
          "cvals": out.tolist(), "barrier": toy.barrier(np.array([0.3]), p, grad)}
kernels = {"user": _probe_user.user, "other": _probe_other.other,
           "cvals": toy.constraint_values, "barrier": toy.barrier}
stats = {k: [sum(d._cache_misses.values()), sum(d._cache_hits.values())]
         for k, d in kernels.items()}
# whether numba installed all its implementations (needed to compile, not to load a cached
# kernel; gdb_hook is among the modules only that installation imports)
refreshed = "numba.misc.gdb_hook" in sys.modules
print("RESULT " + json.dumps({"values": values, "stats": stats, "refreshed": refreshed}))
'''


def _make_copy(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A copy of the package with the probe modules, and the environment that runs it."""
    root = tmp_path / "src"
    shutil.copytree(PACKAGE, root / "sp_gym", ignore=shutil.ignore_patterns("__pycache__"))
    (root / "sp_gym" / "_probe_helper.py").write_text(HELPER)
    (root / "sp_gym" / "_probe_user.py").write_text(USER)
    (root / "sp_gym" / "_probe_other.py").write_text(OTHER)
    (tmp_path / "probe.py").write_text(SCRIPT)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("NUMBA_", "SP_GYM_")) and k != "PYTHONPATH"}
    # the foreground mode: these tests count the compilations of the process itself (the
    # background mode is tested in test_background.py)
    env.update(PYTHONPATH=str(root), SP_GYM_CACHE_DIR=str(tmp_path / "cache"),
               SP_GYM_COMPILE="foreground")
    return root / "sp_gym", env


def _start(tmp_path: Path, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(tmp_path / "probe.py")], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen[str]) -> tuple[dict[str, Any], str]:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, f"probe failed (rc {proc.returncode}):\n{err}"
    line = next(s for s in out.splitlines() if s.startswith("RESULT "))
    return json.loads(line[len("RESULT "):]), err


def _run(tmp_path: Path, env: dict[str, str]) -> tuple[dict[str, Any], str]:
    return _finish(_start(tmp_path, env))


def _compiled(result: dict[str, Any]) -> set[str]:
    return {k for k, (misses, _) in result["stats"].items() if misses}


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def _entries(env: dict[str, str], suffix: str, name: str) -> list[Path]:
    return sorted(p for p in (Path(env["SP_GYM_CACHE_DIR"]) / "numba").rglob(f"*{suffix}")
                  if f".{name}-" in p.name)


def test_warm_start_loads_everything_and_prints_nothing(tmp_path):
    _, env = _make_copy(tmp_path)
    cold, err = _run(tmp_path, env)
    assert _compiled(cold) == {"user", "other", "cvals", "barrier"}
    assert cold["values"]["user"] == 4.0 and cold["values"]["other"] == 0.0
    # one line says what is compiled, once, and where it is cached; not one per kernel
    lines = [s for s in err.splitlines() if s.startswith("sp_gym: compiling")]
    assert len(lines) == 1 and "once" in lines[0] and env["SP_GYM_CACHE_DIR"] in lines[0], err
    warm, err = _run(tmp_path, env)
    assert _compiled(warm) == set() and warm["values"] == cold["values"]
    assert "sp_gym:" not in err, err
    # loading machine code needs only numba's runtime, not all its implementations (a warm
    # start skips importing and installing them: 0.4-0.8 s)
    assert cold["refreshed"] and not warm["refreshed"]


@pytest.mark.parametrize("suffix", [".nbi", ".nbc"])
def test_corrupt_entry_is_discarded_with_a_warning_and_rebuilt(tmp_path, suffix):
    _, env = _make_copy(tmp_path)
    cold, _ = _run(tmp_path, env)
    (entry,) = _entries(env, suffix, "user")
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])  # truncated
    again, err = _run(tmp_path, env)
    assert again["values"] == cold["values"]
    warnings = [s for s in err.splitlines() if "warning" in s]
    assert len(warnings) == 1 and str(entry) in warnings[0] and "corrupt" in warnings[0], err
    assert _compiled(again) == {"user"}  # rebuilt, the other entries untouched
    healed, err = _run(tmp_path, env)
    assert _compiled(healed) == set() and "warning" not in err, err


def test_garbage_data_file_is_rebuilt(tmp_path):
    _, env = _make_copy(tmp_path)
    cold, _ = _run(tmp_path, env)
    (entry,) = _entries(env, ".nbc", "other")
    raw = bytearray(entry.read_bytes())
    raw[-20:] = bytes(20)  # same length, damaged payload
    entry.write_bytes(bytes(raw))
    again, err = _run(tmp_path, env)
    assert again["values"] == cold["values"] and _compiled(again) == {"other"}
    assert str(entry) in err


def test_docstring_or_unrelated_edit_recompiles_nothing(tmp_path):
    pkg, env = _make_copy(tmp_path)
    _run(tmp_path, env)
    # a longer docstring shifts every later line of toy.py; comments; an unrelated module
    _edit(pkg / "_probe_helper.py", '"""The helper\'s docstring."""',
          '"""The helper\'s docstring,\n    now on\n    three lines."""  # and a comment')
    _edit(pkg / "systems" / "toy.py", '"""', '"""Edited.\n\nMore text.\n')
    _edit(pkg / "systems" / "base.py", '"""', '"""Edited too. ')
    (pkg / "evaluation.py").write_text((pkg / "evaluation.py").read_text() + "\nX_UNUSED = 1\n")
    result, err = _run(tmp_path, env)
    assert _compiled(result) == set(), err
    assert "compiling" not in err


def test_helper_edit_recompiles_exactly_its_dependants(tmp_path):
    pkg, env = _make_copy(tmp_path)
    cold, _ = _run(tmp_path, env)
    _edit(pkg / "_probe_helper.py", "return x + 1.0", "return x + 2.0")
    result, _ = _run(tmp_path, env)
    assert result["values"]["user"] == 6.0  # the new helper, not stale machine code
    assert _compiled(result) == {"user"}
    # a helper of the toy's kernels: its importers recompile
    base = pkg / "systems" / "base.py"
    base.write_text(base.read_text() + "\n\n_NEW_CONSTANT = 1\n")
    result, _ = _run(tmp_path, env)
    assert _compiled(result) == {"cvals", "barrier"}
    assert result["values"]["cvals"] == cold["values"]["cvals"]


def _unusable_env(tmp_path: Path, env: dict[str, str]) -> dict[str, str]:
    """A cache directory that cannot be created, also by root: its parent is a regular file."""
    (tmp_path / "not_a_dir").write_text("")
    return {**env, "SP_GYM_CACHE_DIR": str(tmp_path / "not_a_dir" / "kernels")}


def test_unusable_cache_dir_warns_once_and_never_runs_stale_code(tmp_path):
    pkg, env = _make_copy(tmp_path)
    env = _unusable_env(tmp_path, env)
    first, err = _run(tmp_path, env)
    warnings = [s for s in err.splitlines() if "warning" in s]
    assert len(warnings) == 1 and "not_a_dir" in warnings[0], err
    assert first["values"]["user"] == 4.0
    assert _compiled(first) == {"user", "other", "cvals", "barrier"}
    # no fallback cache next to the sources (numba's __pycache__ keys on each file's timestamp)
    assert not [p for p in pkg.rglob("*") if p.suffix in (".nbi", ".nbc")]
    _edit(pkg / "_probe_helper.py", "return x + 1.0", "return x + 2.0")
    second, _ = _run(tmp_path, env)
    assert second["values"]["user"] == 6.0


def test_concurrent_cold_start_compiles_each_kernel_once(tmp_path):
    _, env = _make_copy(tmp_path)
    env = {**env, "PROBE_GO": str(tmp_path / "go")}
    procs = [_start(tmp_path, env) for _ in range(3)]
    time.sleep(2.0)  # let them import
    (tmp_path / "go").write_text("")
    results = [_finish(p)[0] for p in procs]
    assert all(r["values"] == results[0]["values"] for r in results)
    for kernel in ("user", "other", "cvals", "barrier"):
        misses = [r["stats"][kernel][0] for r in results]
        assert sum(misses) == 1, (kernel, misses)


TOY_ENV = '''
import json, os, time
go = os.environ.get("PROBE_GO")
if go:
    while not os.path.exists(go):
        time.sleep(0.01)
import gymnasium as gym
import numpy as np
import sp_gym
env = gym.make("sp_gym/Toy-v0")
obs, _ = env.reset(seed=3)
for _ in range(5):
    obs, reward, *_ = env.step(np.full(env.action_space.shape, 0.2))
print("RESULT " + json.dumps({"values": {"obs": obs.tolist(), "reward": float(reward)},
                              "stats": {}}))
'''


@pytest.mark.slow
def test_concurrent_cold_start_of_an_env(tmp_path):
    """Two processes make, reset and step the toy env at once: the stepper compiles once."""
    _, env = _make_copy(tmp_path)
    (tmp_path / "probe.py").write_text(TOY_ENV)
    env = {**env, "PROBE_GO": str(tmp_path / "go")}
    procs = [_start(tmp_path, env) for _ in range(2)]
    time.sleep(2.0)
    (tmp_path / "go").write_text("")
    (a, err_a), (b, err_b) = (_finish(p) for p in procs)
    assert a["values"] == b["values"]
    # the process that waited on the lock loaded what the other compiled: each entry was
    # saved once (one data file per kernel and signature)
    data = [p.name for p in (Path(env["SP_GYM_CACHE_DIR"]) / "numba").rglob("*.nbc")]
    assert len(data) == len(set(data))
    warm, err = _run(tmp_path, {k: v for k, v in env.items() if k != "PROBE_GO"})
    assert warm["values"] == a["values"] and "compiling" not in err


ARM_BARRIER = '''
import json
import numpy as np
from sp_gym.systems import arm
system = arm.ArmSystem()
x = np.array([0.4, -0.3, 0.1, 0.2])
grad = np.zeros(4)
print("RESULT " + json.dumps({"values": {"barrier": arm.barrier(x, system.p, grad)},
                              "stats": {"barrier": [sum(arm.barrier._cache_misses.values()),
                                                    0]}}))
'''


@pytest.mark.slow
def test_fastmath_edit_recompiles_the_arm_barrier(tmp_path):
    """The issue's case: after an edit of ``_fastmath.py`` the arm's barrier used old code."""
    pkg, env = _make_copy(tmp_path)
    (tmp_path / "probe.py").write_text(ARM_BARRIER)
    before, _ = _run(tmp_path, env)
    # a changed constant in the shared argument reduction: the barrier must change
    _edit(pkg / "_fastmath.py", "hz = 0.5 * z\n", "hz = 0.5 * z + 0.25\n")
    after, _ = _run(tmp_path, env)
    assert after["stats"]["barrier"][0] == 1
    assert after["values"]["barrier"] != before["values"]["barrier"]


#: A researcher's own module (outside the package): a kernel inlining an sp_gym helper.
LAB = '''"""Probe: a user kernel outside the package."""
from sp_gym._jit import njit
from sp_gym._probe_helper import helper


@njit
def lab_kernel(x):
    return helper(x) * 3.0
'''

LAB_SCRIPT = '''
import json
import cartlab
value = cartlab.lab_kernel(1.0)
d = cartlab.lab_kernel
print("RESULT " + json.dumps({"values": {"lab": value},
                              "stats": {"lab": [sum(d._cache_misses.values()),
                                                sum(d._cache_hits.values())]}}))
'''


def test_user_kernels_get_the_same_keys_and_checks(tmp_path):
    """A kernel in a user's own file is cached by sp_gym (not numba's timestamp-keyed
    ``__pycache__``): an edit of the sp_gym helper it inlines recompiles it (numba's own cache
    would run the old machine code), and a corrupt entry is discarded with a warning."""
    pkg, env = _make_copy(tmp_path)
    lab = tmp_path / "lab"
    lab.mkdir()
    (lab / "cartlab.py").write_text(LAB)
    (tmp_path / "probe.py").write_text(LAB_SCRIPT)
    env = {**env, "PYTHONPATH": f"{env['PYTHONPATH']}{os.pathsep}{lab}"}
    cold, _ = _run(tmp_path, env)
    assert cold["values"]["lab"] == 6.0 and _compiled(cold) == {"lab"}
    user_dir = Path(env["SP_GYM_CACHE_DIR"]) / "numba" / "user"
    assert [p.name for p in user_dir.iterdir()][0].startswith("cartlab-")
    assert not list(lab.rglob("*.nb[ic]"))  # nothing in numba's __pycache__ beside the file
    warm, err = _run(tmp_path, env)
    assert _compiled(warm) == set() and "compiling" not in err
    _edit(pkg / "_probe_helper.py", "return x + 1.0", "return x + 2.0")
    edited, _ = _run(tmp_path, env)
    assert edited["values"]["lab"] == 9.0 and _compiled(edited) == {"lab"}
    (entry,) = [p for p in user_dir.rglob("*.nbc") if p.stat().st_mtime
                == max(q.stat().st_mtime for q in user_dir.rglob("*.nbc"))]
    entry.write_bytes(entry.read_bytes()[:40])  # truncated
    again, err = _run(tmp_path, env)
    warnings = [s for s in err.splitlines() if "warning" in s]
    assert len(warnings) == 1 and str(entry) in warnings[0] and "corrupt" in warnings[0], err
    assert again["values"]["lab"] == 9.0 and _compiled(again) == {"lab"}


def test_an_uncachable_compile_result_warns_instead_of_crashing(tmp_path, monkeypatch):
    """Numba's check for results it cannot cache (dynamic globals, lifted loops: e.g. some
    kernels under ``NUMBA_OPT=0``) names the kernel's file; sp_gym's locator provides it (it
    was missing: an ``AttributeError`` in the middle of ``gym.make``)."""
    import types
    import warnings

    from numba.core.errors import NumbaWarning

    from sp_gym import _cache
    from sp_gym.systems import toy

    monkeypatch.setenv("SP_GYM_CACHE_DIR", str(tmp_path / "cache"))
    cache = _cache.KernelCache(toy.barrier.py_func)
    cres = types.SimpleNamespace(lifted=(), library=types.SimpleNamespace(
        has_dynamic_globals=True), fndesc=types.SimpleNamespace(qualname="toy.barrier"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert cache._impl.check_cachable(cres) is False
    (warning,) = [w for w in caught if issubclass(w.category, NumbaWarning)]
    assert warning.filename == str(Path(toy.__file__).resolve())
    assert "dynamic globals" in str(warning.message)
