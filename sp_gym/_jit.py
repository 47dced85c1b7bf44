"""Optional compilation of the pure dynamics kernels.

Every kernel in :mod:`sp_gym.systems`, :mod:`sp_gym.safety` and :mod:`sp_gym.integrate` is written
once, as plain Python on float64 arrays, and compiled with numba when it is available. Setting the
environment variable ``SP_GYM_DISABLE_JIT=1`` (or numba's own ``NUMBA_DISABLE_JIT=1``) runs the very
same functions uncompiled: identical results, about 100x slower, useful for debugging.
"""

from __future__ import annotations

import os
from collections.abc import Callable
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


def njit(func: F) -> F:
    """Compile ``func`` in nopython mode with an on-disk cache (identity without numba)."""
    if _numba is None:
        return func
    return _numba.njit(cache=True, nogil=True)(func)  # type: ignore[return-value]


def njit_inline(func: F) -> F:
    """Like :func:`njit`, and inlined into its callers at the numba-IR level.

    For tiny scalar helpers called in inner loops: a non-inlined call costs more than the helper
    itself (e.g. the arm barrier takes 220 ns with a called ``soft_min_update``, 90 ns with it
    inlined). Kept to small helpers, since inlining whole kernels multiplies compile time.
    """
    if _numba is None:
        return func
    return _numba.njit(cache=True, nogil=True, inline="always")(func)  # type: ignore[return-value]


def njit_nocache(func: F) -> F:
    """Compile a closure built at run time (closures cannot be cached on disk)."""
    if _numba is None:
        return func
    return _numba.njit(cache=False, nogil=True)(func)  # type: ignore[return-value]


def is_compiled(func: Callable[..., Any]) -> bool:
    """Whether ``func`` is a numba dispatcher (as opposed to a plain Python function)."""
    return _numba is not None and isinstance(func, _numba.core.registry.CPUDispatcher)
