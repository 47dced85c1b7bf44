"""sp_gym._numba_inline: numba's IR inliner without the copies of a fresh callee IR.

The fix must change compile time only: the same machine code, the same results, a callee inlined
at several sites (and compiled on its own too) unaffected by the sharing, and numba left alone
when its code is not the shape the fix was written for or when the opt-out variable is set.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import types

import numpy as np
import pytest

numba = pytest.importorskip("numba")

from numba.core import inline_closurecall  # noqa: E402

from sp_gym import _jit, _numba_inline  # noqa: E402, F401 - _jit installs the fix

_SOURCE = '''
import numba
import numpy as np


@numba.njit(inline="always")
def clipped(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@numba.njit(inline="always")
def fold(a, best, arg):
    for j in range(a.shape[0]):
        c = clipped(a[j], -2.0, 2.0)
        if c < best:
            best = c
            arg = j
    return best, arg


@numba.njit(inline="always")
def stage(a, k, out):
    for j in range(a.shape[0]):
        out[j] = a[j] * k + clipped(a[j] * a[j], 0.0, 3.0)
    return fold(out, np.inf, -1)


@numba.njit
def caller(a, out):
    total = 0.0
    arg_sum = 0
    for k in range(4):
        best, arg = stage(a, 0.5 * k - 1.0, out)  # inlined once, run four times
        total += best
        arg_sum += arg
    best, arg = fold(a, 1.0, -1)  # the same callee at a second site
    return total + best, arg_sum + arg
'''


def _build() -> types.ModuleType:
    """A fresh module of fresh dispatchers (nothing compiled or cached yet)."""
    module = types.ModuleType("sp_gym_test_inline_source")
    exec(compile(_SOURCE, "<sp_gym inline test>", "exec"), module.__dict__)
    return module


def _assembly(dispatcher: object) -> str:
    (asm,) = dispatcher.inspect_asm().values()  # type: ignore[attr-defined]
    asm = re.sub(r"_ZN[0-9A-Za-z_$]+", "SYM", asm)  # mangled names carry per-process ids
    # and so does the length of a constant named after one (numba's ".const.missing
    # Environment: <mangled name>" string): 179 or 180 bytes as the ids gain a digit
    return re.sub(r'(\.size\t"[^"]*SYM[^"]*"), \d+', r"\1, N", asm)


def test_the_fix_is_installed_on_import_of_sp_gym() -> None:
    assert _numba_inline.installed(), (
        "numba's InlineWorker.inline_function is numba's own: its code no longer has the shape "
        "sp_gym._numba_inline checks for (a new numba?); compiles are a third slower")


def test_same_machine_code_and_results_with_and_without_the_fix(
        monkeypatch: pytest.MonkeyPatch) -> None:
    a = np.array([0.3, -1.7, 2.5, 0.9, -0.2, 1.1])
    fixed = _build()
    expected = fixed.caller(a, np.empty_like(a))
    asm_fixed = _assembly(fixed.caller)

    original = inline_closurecall.InlineWorker.inline_function.__wrapped__
    monkeypatch.setattr(inline_closurecall.InlineWorker, "inline_function", original)
    assert not _numba_inline.installed()
    plain = _build()
    assert plain.caller(a, np.empty_like(a)) == expected
    assert _assembly(plain.caller) == asm_fixed


def test_a_callee_inlined_at_several_sites_and_compiled_alone_is_unaffected() -> None:
    module = _build()
    a = np.array([0.3, -1.7, 2.5, 0.9, -0.2, 1.1])
    total, arg_sum = module.caller(a, np.empty_like(a))
    # the same computation in numpy
    ref_total, ref_arg = 0.0, 0
    for k in range(4):
        c = np.clip(a * (0.5 * k - 1.0) + np.clip(a * a, 0.0, 3.0), -2.0, 2.0)
        ref_total += c.min()
        ref_arg += int(np.argmin(c))
    c = np.clip(a, -2.0, 2.0)
    assert c.min() < 1.0
    assert total == ref_total + c.min()
    assert arg_sum == ref_arg + int(np.argmin(c))
    # the helpers compiled on their own after being inlined
    assert module.fold(a, np.inf, -1) == (c.min(), int(np.argmin(c)))
    assert module.clipped(5.0, 0.0, 3.0) == 3.0


def test_numba_is_left_alone_when_its_code_has_another_shape() -> None:
    class InlineWorker:
        def inline_function(self, caller_ir, block, i, function, arg_typs=None):  # noqa: ANN001
            return None  # calls neither run_untyped_passes nor inline_ir

        def inline_ir(self, *args):  # noqa: ANN001, ANN002
            return None

    fake = types.ModuleType("fake_inline_closurecall")
    fake.InlineWorker = InlineWorker  # type: ignore[attr-defined]
    fake.copy = __import__("copy")  # type: ignore[attr-defined]
    assert not _numba_inline._shape_matches(fake)
    fake.InlineWorker.inline_function = lambda self: self.run_untyped_passes(self.inline_ir)
    assert not _numba_inline._shape_matches(fake), "no run_untyped_passes, no copy_ir"

    # numba's own code, but with a run_untyped_passes that caches its IR: the copies matter
    class CachingWorker(inline_closurecall.InlineWorker):
        _ir_cache: dict = {}

        def run_untyped_passes(self, func, enable_ssa=False):  # noqa: ANN001, ANN201
            if func not in self._ir_cache:
                self._ir_cache[func] = super().run_untyped_passes(func, enable_ssa)
            return self._ir_cache[func]

    CachingWorker.inline_function = inline_closurecall.InlineWorker.inline_function.__wrapped__
    caching = types.ModuleType("caching_inline_closurecall")
    caching.InlineWorker = CachingWorker  # type: ignore[attr-defined]
    caching.copy = fake.copy  # type: ignore[attr-defined]
    assert not _numba_inline._shape_matches(caching)
    plain = types.ModuleType("plain_inline_closurecall")
    original = inline_closurecall.InlineWorker.inline_function.__wrapped__
    plain.InlineWorker = type(  # type: ignore[attr-defined]
        "InlineWorker", (inline_closurecall.InlineWorker,), {"inline_function": original})
    plain.copy = fake.copy  # type: ignore[attr-defined]
    assert _numba_inline._shape_matches(plain), "numba's own code has the shape"
    assert _numba_inline.install() and _numba_inline.installed(), "idempotent"


def test_the_opt_out_variable_leaves_numba_alone() -> None:
    code = ("import sp_gym._jit, sp_gym._numba_inline as m; "
            "print(m.installed(), m.install())")
    env = {**os.environ, "SP_GYM_NUMBA_INLINE_COPIES": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.split() == ["False", "False"]
