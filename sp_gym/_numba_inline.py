"""A compile-time fix for numba's IR inliner: no defensive copies of a freshly built callee IR.

Numba inlines an ``inline="always"`` callee (:func:`sp_gym._jit.njit_inline`) in
``InlineWorker.inline_function``: it builds the callee's IR afresh (``run_untyped_passes``) and
hands it to ``inline_ir``, which deep-copies it twice, block by block, before splicing it in: once
"because it gets mutated" and once to return an unmutated original. Each block's
``copy.deepcopy`` copies the function's whole ``Scope`` (every variable) again, so the cost is
blocks x variables per inlined call site. For the arm's stepper that was a third of its cold
compile (``cProfile``: 1,724 block copies, 6.2 million ``deepcopy`` calls; numba issues #8989 and
#9204 describe the same). Here the IR is fresh and private to the call, and numba's own caller
(``InlineInlinables``) discards the returned original, so neither copy protects anything.

:func:`install` replaces ``inline_function`` by one that runs ``inline_ir`` with the module's
``copy.deepcopy`` bound to the identity for the duration of the call (numba compiles under its
global compiler lock; ``copy_ir`` is the module's only user of ``copy``). Direct callers of
``inline_ir`` (numba's ``InlineOverloads``, which passes a cached IR) keep their copies. The
machine code is the same: the arm + ``qp`` kernels' assembly, compared function by function, is
identical with and without it. Cold compiles take 0.69-0.95 of the time (the arm + ``qp`` 44.0
-> 30.1 s, the arm 33.7 -> 24.1 s, the toy + ``qp`` 22.1 -> 18.5 s, the plant 22.1 -> 21.0 s:
``benchmarks/cold_start.py --mode foreground --repeat 2 --against-env
SP_GYM_NUMBA_INLINE_COPIES=1``, medians, alternating).

It is installed only when numba's code has the shape this module was written against (checked on
the code objects, not on a version number); otherwise numba is left as it is.
``SP_GYM_NUMBA_INLINE_COPIES=1`` leaves it as it is too.
"""

from __future__ import annotations

import copy
import os
import types
from typing import Any

__all__ = ["install", "installed"]

_FLAG = "_sp_gym_no_copies"


class _NoCopy:
    """Stands in for the ``copy`` module inside ``inline_ir``: ``deepcopy`` is the identity."""

    @staticmethod
    def deepcopy(obj: Any, memo: Any = None) -> Any:  # noqa: ARG004 - copy.deepcopy's signature
        return obj


def _nested_code(code: types.CodeType, name: str) -> types.CodeType | None:
    for const in code.co_consts:
        if isinstance(const, types.CodeType) and const.co_name == name:
            return const
    return None


def _shape_matches(module: types.ModuleType) -> bool:
    """Whether numba's inliner is the one this fix was written against.

    ``inline_function`` calls ``run_untyped_passes`` and then ``inline_ir``;
    ``run_untyped_passes`` builds the IR from the bytecode each time (it names no cache, which
    would make the copies necessary); ``inline_ir``'s nested ``copy_ir`` calls
    ``copy.deepcopy``; the module's ``copy`` is the standard module.
    """
    worker = getattr(module, "InlineWorker", None)
    codes: list[types.CodeType] = []
    for name in ("inline_function", "run_untyped_passes", "inline_ir"):
        function = getattr(worker, name, None)
        if not isinstance(function, types.FunctionType):
            return False
        codes.append(function.__code__)
    inline_function, run_untyped_passes, inline_ir = codes
    builds = run_untyped_passes.co_names
    copy_ir = _nested_code(inline_ir, "copy_ir")
    return (getattr(module, "copy", None) is copy
            and {"run_untyped_passes", "inline_ir"} <= set(inline_function.co_names)
            and "ExtractByteCode" in builds and not any("cache" in n.lower() for n in builds)
            and copy_ir is not None and {"copy", "deepcopy"} <= set(copy_ir.co_names))


def installed() -> bool:
    """Whether numba's ``InlineWorker.inline_function`` is this module's."""
    try:
        from numba.core import inline_closurecall
    except ImportError:  # pragma: no cover - numba is a core dependency
        return False
    return getattr(inline_closurecall.InlineWorker.inline_function, _FLAG, False)


def install() -> bool:
    """Install the fix (idempotent); ``True`` if it is in place afterwards."""
    if os.environ.get("SP_GYM_NUMBA_INLINE_COPIES", "0") not in ("", "0"):
        return False
    try:
        from numba.core import inline_closurecall as module
    except ImportError:  # pragma: no cover - numba is a core dependency
        return False
    if installed():
        return True
    if not _shape_matches(module):
        return False

    def inline_function(self: Any, caller_ir: Any, block: Any, i: int, function: Any,
                        arg_typs: Any = None) -> Any:
        """numba's ``InlineWorker.inline_function`` without the copies of the fresh callee IR
        (:mod:`sp_gym._numba_inline`)."""
        callee_ir = self.run_untyped_passes(function)
        freevars = function.__code__.co_freevars
        setattr(module, "copy", _NoCopy)  # noqa: B010 - a module global, swapped on purpose
        try:
            return self.inline_ir(caller_ir, block, i, callee_ir, freevars, arg_typs=arg_typs)
        finally:
            setattr(module, "copy", copy)  # noqa: B010

    setattr(inline_function, _FLAG, True)
    inline_function.__wrapped__ = module.InlineWorker.inline_function  # type: ignore[attr-defined]
    setattr(module.InlineWorker, "inline_function", inline_function)  # noqa: B010
    return True
