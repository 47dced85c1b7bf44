"""Kernels shared by systems whose fast dynamics have a single smooth mode."""

from __future__ import annotations

from sp_gym._jit import njit


@njit
def always_smooth(z, x, z_ref, p):  # noqa: ARG001
    """``switch_function`` of a system without modes: never changes sign."""
    return 1.0


@njit
def no_projection(z, p):  # noqa: ARG001
    """``project_fast`` of a system whose fast state is unconstrained."""
