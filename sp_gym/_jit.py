"""Optional compilation of the pure dynamics kernels.

Every kernel in :mod:`sp_gym.systems`, :mod:`sp_gym.safety` and :mod:`sp_gym.integrate` is written
once, as plain Python on float64 arrays, and compiled with numba when it is available. Setting the
environment variable ``SP_GYM_DISABLE_JIT=1`` (or numba's own ``NUMBA_DISABLE_JIT=1``) runs the very
same functions uncompiled: identical results, 80-500x slower (the arm's step behind ``qp``:
8.7-22 ms against 0.26 ms compiled, ``benchmarks/results.md``), useful for debugging.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

from sp_gym import _cache
from sp_gym._cache import cache_dir, compile_subject

__all__ = ["HAVE_NUMBA", "cache_dir", "compile_subject", "is_compiled", "njit", "njit_alloc",
           "njit_inline", "njit_inline_nocache", "njit_lanes", "njit_nocache", "stack_buffer",
           "unliteral"]

F = TypeVar("F", bound=Callable[..., Any])

_DISABLED = os.environ.get("SP_GYM_DISABLE_JIT", "0") not in ("", "0", "false", "False")

try:  # pragma: no cover - exercised implicitly by every import
    if _DISABLED:
        raise ImportError
    import numba as _numba

    HAVE_NUMBA: bool = os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")
    from sp_gym import _numba_inline

    _numba_inline.install()  # a third off the arm's cold compile, same machine code
except ImportError:  # pragma: no cover
    _numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False


#: Kernels are compiled without numba's reference-counting runtime (NRT). With it, every array
#: view and every array argument of a compiled call costs an atomic increment and decrement of
#: the owner's reference count (perf put a quarter of the arm stepper's time on those two atomic
#: instructions). Without it views and calls are free; the price is that such a kernel
#: cannot allocate an array (numba refuses to compile one that does), which the hot path never
#: needs. The few kernels that allocate use :func:`njit_alloc`.
#: (Fused multiply-adds, ``fastmath={"contract"}``, were tried and left out: 3% faster, but the
#: same formula then rounds differently where it is compiled into different callers.)
#: (``cache`` is off here: :func:`_cached` installs sp_gym's own disk cache, see
#: :mod:`sp_gym._cache`.)
_KERNEL_OPTIONS: dict[str, Any] = {"cache": False, "nogil": True, "_nrt": False}


def _cached(disp: Any) -> Any:
    """Put a fresh dispatcher under sp_gym's kernel cache (:func:`sp_gym._cache.install`).

    (With ``NUMBA_DISABLE_JIT`` numba hands back the plain function: nothing to cache.)
    """
    return _cache.install(disp) if is_compiled(disp) else disp


def njit(func: F) -> F:
    """Compile an allocation-free kernel in nopython mode, cached on disk, without the NRT.

    Identity without numba. See ``_KERNEL_OPTIONS`` for why the NRT is off.
    """
    if _numba is None:
        return func
    return _cached(_numba.njit(**_KERNEL_OPTIONS)(func))  # type: ignore[no-any-return]


def njit_alloc(func: F) -> F:
    """Like :func:`njit` for a kernel that allocates arrays (with the NRT; not for hot paths)."""
    if _numba is None:
        return func
    return _cached(_numba.njit(nogil=True)(func))  # type: ignore[no-any-return]


def njit_inline(func: F) -> F:
    """Like :func:`njit`, and inlined into its callers at the numba-IR level.

    For tiny scalar helpers called in inner loops: a non-inlined call costs more than the helper
    itself (e.g. the arm barrier takes 220 ns with a called ``soft_min_update``, 90 ns with it
    inlined). Whole kernels only where it pays for their compile time: the stepper's sub-step
    and the arm's per-stage ``slow_constraints`` are inlined (arm step 1.46 -> 1.23 us, first
    compile of a stepper about 16 -> 32 s, cached on disk afterwards).
    """
    if _numba is None:
        return func
    return _cached(_numba.njit(**_KERNEL_OPTIONS, inline="always")(func))  # type: ignore[no-any-return]


def njit_inline_nocache(func: F) -> F:
    """:func:`njit_inline` for a closure built at run time (not cached)."""
    if _numba is None:
        return func
    return _numba.njit(**_KERNEL_OPTIONS, inline="always")(func)  # type: ignore[return-value]


def njit_nocache(func: F) -> F:
    """Compile a closure built at run time (closures cannot be cached on disk)."""
    if _numba is None:
        return func
    return _numba.njit(**_KERNEL_OPTIONS)(func)  # type: ignore[return-value]


def is_compiled(func: Callable[..., Any]) -> bool:
    """Whether ``func`` is a numba dispatcher (as opposed to a plain Python function)."""
    return _numba is not None and isinstance(func, _numba.core.registry.CPUDispatcher)


#: Kernels whose inner loop runs across lanes (envs) and is meant to be vectorised (SIMD) by the
#: compiler: as :func:`njit`, with numpy's error model, so that a float division compiles to a
#: plain instruction (Python's model tests every divisor for zero and raises, a branch that
#: stops the vectoriser; numpy's gives inf/NaN as IEEE does).
#: The NRT stays on here: ``numba.carray`` (the view of a :func:`stack_buffer`) needs it; the
#: lane loops index their buffers and make no views, so it costs nothing there.
def njit_lanes(func: F) -> F:
    """Like :func:`njit` with ``error_model="numpy"`` and the NRT (see above)."""
    if _numba is None:
        return func
    return _cached(_numba.njit(**{**_KERNEL_OPTIONS, "_nrt": True},  # type: ignore[no-any-return]
                               error_model="numpy")(func))


if _numba is not None:
    from numba import types as _types
    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def stack_buffer(typingctx: Any, size: Any) -> Any:  # noqa: ARG001
        """A pointer to ``size`` float64 on the calling kernel's stack (``size`` a literal int).

        Wrapped with ``numba.carray`` this gives a scratch array that the compiler knows cannot
        alias any argument, so it vectorises loops that read and write it. (Through argument
        arrays it needed one run-time overlap test per pair of pointers and gave up: "too many
        memory checks needed".) Allocated once in the function's entry block.
        """
        if not isinstance(size, _types.IntegerLiteral):
            return None
        n = int(size.literal_value)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:  # noqa: ARG001
            return _cgutils.alloca_once(builder, context.get_value_type(_types.float64), size=n)

        return _types.CPointer(_types.float64)(size), codegen

    @_intrinsic
    def unliteral(typingctx: Any, value: Any) -> Any:  # noqa: ARG001
        """``value`` typed as its plain type (``bool``, ``int64``), not as a literal.

        Numba types a constant argument (``False``, ``-1``) as a literal and compiles a called
        kernel once per combination of literal arguments: the stepper's called ``substep`` was
        compiled three times (``(False, True)``, ``(False, False)``, ``arg`` -1 or int64), about
        22 CPU seconds each. Passing ``unliteral(False)`` gives one specialisation (the arm's
        cold start 120 -> 79 CPU seconds, ``benchmarks/cold_start.py``); the values, and so the
        results, are the same.
        """
        plain = _types.unliteral(value)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:  # noqa: ARG001
            if isinstance(value, _types.Literal):
                return context.get_constant(plain, value.literal_value)
            return args[0]

        return plain(value), codegen
else:  # pragma: no cover - without numba the lane kernels are never called
    stack_buffer = None

    def unliteral(value: Any) -> Any:
        """Identity (see the numba version)."""
        return value
