"""Completing a system's kernels: the ones it leaves out are generated from its primitives.

:class:`sp_gym.systems.base.SlowFastSystem` calls :func:`complete_kernels` on the first use of a
subclass's ``kernels``. The generated kernels (:mod:`sp_gym.systems._fused_template`) are
compositions of the primitive kernels, cached on disk like every generated kernel module.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from sp_gym._jit import HAVE_NUMBA, is_compiled

if TYPE_CHECKING:
    from sp_gym.systems.base import SystemKernels


def py_stack_matrix(rows: int, cols: int) -> np.ndarray:
    """Scratch ``(rows, cols)`` float64 for uncompiled kernels (a fresh array)."""
    return np.empty((rows, cols))


if HAVE_NUMBA:
    from numba import types as _types
    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic
    from numba.np.arrayobj import populate_array as _populate_array

    @_intrinsic
    def stack_matrix(typingctx: Any, rows: Any, cols: Any) -> Any:  # noqa: ARG001
        """A C-contiguous ``(rows, cols)`` float64 array on the calling kernel's stack (literal
        sizes), for kernels compiled without the NRT, which cannot allocate: its memory lives
        until the kernel returns (allocated once, in the kernel's entry block)."""
        literal = _types.IntegerLiteral
        if not (isinstance(rows, literal) and isinstance(cols, literal)):
            return None
        n_rows, n_cols = int(rows.literal_value), int(cols.literal_value)
        array_type = _types.Array(_types.float64, 2, "C")

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:  # noqa: ARG001
            data = _cgutils.alloca_once(builder, context.get_value_type(_types.float64),
                                        size=max(n_rows * n_cols, 1))
            array = context.make_array(array_type)(context, builder)
            intp = _types.intp
            _populate_array(
                array, data=data,
                shape=[context.get_constant(intp, n_rows), context.get_constant(intp, n_cols)],
                strides=[context.get_constant(intp, 8 * n_cols), context.get_constant(intp, 8)],
                itemsize=context.get_constant(intp, 8), meminfo=None)
            return array._getvalue()

        return array_type(rows, cols), codegen
else:  # pragma: no cover - without numba every kernel runs as Python
    stack_matrix = py_stack_matrix  # type: ignore[assignment]


#: The kernels a system may leave out, and what each defaults to.
DERIVED = ("constraint_values", "project_fast", "switch_function", "fast_in_mode",
           "slow_constraints", "slow_constraints_jac")


def complete_kernels(declared: SystemKernels, owner: str, n_x: int,
                     n_constraints: int | None) -> SystemKernels:
    """``declared`` with every kernel left out (``None``) generated from the primitives.

    Args:
        declared: the system's :class:`~sp_gym.systems.base.SystemKernels`.
        owner: the system class's name (for messages).
        n_x: slow-state dimension.
        n_constraints: number of constraints if fixed by the class (needed only to derive
            ``constraint_values`` from ``constraints``), else ``None``.
    """
    from sp_gym import _codegen
    from sp_gym.errors import InvalidParameterError
    from sp_gym.systems.common import always_smooth, no_projection

    k = declared
    fill: dict[str, Any] = {}
    if k.project_fast is None:
        fill["project_fast"] = no_projection
    if k.switch_function is None:
        fill["switch_function"] = always_smooth
    missing = [name for name in ("constraint_values", "fast_in_mode", "slow_constraints",
                                 "slow_constraints_jac") if getattr(k, name) is None]
    if missing:
        have_values = k.constraint_values is not None
        if not have_values and n_constraints is None:
            raise InvalidParameterError(
                f"{owner}: constraint_values can be generated from constraints only where the "
                "number of constraints is fixed by the class (a constraint_names tuple); "
                "write a constraint_values kernel, or declare constraint_names as a tuple")
        bindings = {"slow": k.slow, "fast": k.fast, "constraints": k.constraints,
                    "jac_z": k.slow_jac_z,
                    "given_values": k.constraint_values if have_values else k.constraints}
        compiled = HAVE_NUMBA and all(v is not None and is_compiled(v)
                                      for v in bindings.values())
        constants = {"n_x": int(n_x), "n_c": int(n_constraints or 0),
                     "HAVE_VALUES": int(have_values), "COMPILED": int(compiled)}
        shared = {"stack_matrix": "sp_gym.systems._fused:stack_matrix",
                  "py_stack_matrix": "sp_gym.systems._fused:py_stack_matrix"}
        mod = _codegen.instantiate("sp_gym.systems._fused_template", bindings, constants, shared)
        for name in missing:
            fill[name] = getattr(mod, f"default_{name}")
    return dataclasses.replace(k, **fill) if fill else k
