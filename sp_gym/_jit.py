"""Optional compilation of the pure dynamics kernels.

Every kernel in :mod:`sp_gym.systems`, :mod:`sp_gym.safety` and :mod:`sp_gym.integrate` is written
once, as plain Python on float64 arrays, and compiled with numba when it is available. Setting the
environment variable ``SP_GYM_DISABLE_JIT=1`` (or numba's own ``NUMBA_DISABLE_JIT=1``) runs the very
same functions uncompiled: identical results, about 100x slower, useful for debugging.
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

_DISABLED = os.environ.get("SP_GYM_DISABLE_JIT", "0") not in ("", "0", "false", "False")

try:  # pragma: no cover - exercised implicitly by every import
    if _DISABLED:
        raise ImportError
    import numba as _numba

    HAVE_NUMBA: bool = os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")
except ImportError:  # pragma: no cover
    _numba = None
    HAVE_NUMBA = False


#: Kernels are compiled without numba's reference-counting runtime (NRT). With it, every array
#: view and every array argument of a compiled call costs an atomic increment and decrement of
#: the owner's reference count (perf put a quarter of the arm stepper's time on those two atomic
#: instructions). Without it views and calls are free; the price is that such a kernel
#: cannot allocate an array (numba refuses to compile one that does), which the hot path never
#: needs. The few kernels that allocate use :func:`njit_alloc`.
#: (Fused multiply-adds, ``fastmath={"contract"}``, were tried and left out: 3% faster, but the
#: same formula then rounds differently where it is compiled into different callers.)
_KERNEL_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "_nrt": False}


_ROOT = Path(__file__).resolve().parent


def cache_dir() -> Path:
    """Where compiled kernels are cached: ``$SP_GYM_CACHE_DIR``, default ``~/.cache/sp_gym/kernels``."""
    env = os.environ.get("SP_GYM_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sp_gym" / "kernels"


@functools.cache
def source_digest() -> str:
    """Digest of every sp_gym source file and the numba version: the cache key of all kernels.

    Numba keys its on-disk cache on the caching function's own file and bytecode only. A kernel
    that inlines or calls kernels of other files (the arm's dynamics inline
    :func:`sp_gym._fastmath.sincos`; a generated stepper calls everything) would otherwise keep
    running stale machine code after any of those files changed, also across upgrades. So every
    sp_gym kernel is cached under this digest (see :class:`_PackageCacheLocator`), and the
    generated modules carry it in their names.
    """
    h = hashlib.sha256()
    for path in sorted(_ROOT.rglob("*.py")):
        h.update(str(path.relative_to(_ROOT)).encode())
        h.update(path.read_bytes())
    h.update((_numba.__version__ if _numba is not None else "none").encode())
    return h.hexdigest()[:16]


if _numba is not None:
    from numba.core import caching as _caching

    class _PackageCacheLocator(_caching._CacheLocator):
        """Numba cache locator for sp_gym's own kernels: ``cache_dir()/numba/<digest>/...``.

        Tried before numba's own locators; declines (``None``) every function outside sp_gym.
        """

        def __init__(self, py_func: Callable[..., Any], py_file: str) -> None:
            self._lineno = py_func.__code__.co_firstlineno
            rel = Path(py_file).resolve().relative_to(_ROOT).with_suffix("")
            self._path = str(cache_dir() / "numba" / source_digest() / rel)

        def get_cache_path(self) -> str:
            return self._path

        def get_source_stamp(self) -> str:
            return source_digest()

        def get_disambiguator(self) -> str:
            return str(self._lineno)

        @classmethod
        def from_function(cls, py_func: Callable[..., Any], py_file: str) -> _PackageCacheLocator | None:
            try:
                Path(py_file).resolve().relative_to(_ROOT)
            except (ValueError, OSError):
                return None
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError:
                return None  # unwritable: numba's own locators decide
            return self

    if _PackageCacheLocator not in _caching.CacheImpl._locator_classes:
        _caching.CacheImpl._locator_classes.insert(0, _PackageCacheLocator)


def njit(func: F) -> F:
    """Compile an allocation-free kernel in nopython mode, cached on disk, without the NRT.

    Identity without numba. See ``_KERNEL_OPTIONS`` for why the NRT is off.
    """
    if _numba is None:
        return func
    return _numba.njit(**_KERNEL_OPTIONS)(func)  # type: ignore[return-value]


def njit_alloc(func: F) -> F:
    """Like :func:`njit` for a kernel that allocates arrays (with the NRT; not for hot paths)."""
    if _numba is None:
        return func
    return _numba.njit(cache=True, nogil=True)(func)  # type: ignore[return-value]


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
    return _numba.njit(**_KERNEL_OPTIONS, inline="always")(func)  # type: ignore[return-value]


def njit_inline_nocache(func: F) -> F:
    """:func:`njit_inline` for a closure built at run time (not cached)."""
    if _numba is None:
        return func
    return _numba.njit(**{**_KERNEL_OPTIONS, "cache": False}, inline="always")(func)  # type: ignore[return-value]


def njit_nocache(func: F) -> F:
    """Compile a closure built at run time (closures cannot be cached on disk)."""
    if _numba is None:
        return func
    return _numba.njit(**{**_KERNEL_OPTIONS, "cache": False})(func)  # type: ignore[return-value]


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
    return _numba.njit(**{**_KERNEL_OPTIONS, "_nrt": True}, error_model="numpy")(func)  # type: ignore[return-value]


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
else:  # pragma: no cover - without numba the lane kernels are never called
    stack_buffer = None
