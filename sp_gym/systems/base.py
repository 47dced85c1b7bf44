r"""The slow-fast system interface (paper eq. 2).

A system is

.. math:: \dot x = f(x, z, u), \qquad \epsilon \dot z = g(z, x, u),

with slow state :math:`x \in \mathbb{R}^n`, fast state :math:`z \in \mathbb{R}^p` and input
:math:`u \in \mathbb{R}^m`, plus what the theory needs: the equilibrium function
:math:`z^{eq}(x, u)` with :math:`g(z^{eq}(x,u), x, u) = 0` (Assumption 2), the reduced model
:math:`f_{rs}(x, u) = f(x, z^{eq}(x, u), u)` (eq. 5) in control-affine form
:math:`f_{rs} = f_0(x) + G(x) u`, the constraints :math:`\bar h_j(x) \ge 0` defining :math:`S_x`,
and a default barrier :math:`h(x)`.

The physics lives in compiled kernels (:class:`SystemKernels`) that write into caller-provided
float64 arrays; :class:`SlowFastSystem` wraps them with allocating, validating convenience methods.
The same kernels are used by the integrator, the environments (single and vectorised), the filters
and the tests, so the dynamics exist exactly once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from sp_gym.errors import InvalidParameterError, UnknownArgumentError


@dataclass(frozen=True)
class SystemKernels:
    """The compiled functions that define one slow-fast system.

    All take the packed parameter vector ``p`` (see ``Params.pack``) and write into ``out`` arrays.

    Attributes:
        slow: ``slow(x, z, u, p, out)``: :math:`f(x, z, u)` into ``out`` ``(n_x,)``.
        fast: ``fast(z, x, u, p, out)``: :math:`g(z, x, u)` into ``out`` ``(n_z,)``.
        z_eq: ``z_eq(x, u, p, out)``: :math:`z^{eq}(x, u)` into ``out`` ``(n_z,)``.
        reduced_affine: ``reduced_affine(x, p, f0, G)``: :math:`f_0(x)` ``(n_x,)`` and
            :math:`G(x)` ``(n_x, n_u)`` of the reduced model in its input.
        constraint_values: ``constraint_values(x, p, out)``: :math:`\\bar h_j(x)` ``(n_c,)``.
        constraints: ``constraints(x, p, out, grad)``: values and gradients ``(n_c, n_x)``.
        barrier: ``barrier(x, p, grad) -> h``: the default barrier and its gradient ``(n_x,)``.
        reduced_affine_barrier: optional ``reduced_affine_barrier(x, p, f0, G, grad) -> h``:
            ``reduced_affine`` and ``barrier`` in one call, bit-identical; the compiled CBF
            filter uses it with the default barrier (the arm shares its trigonometry).
        project_fast: ``project_fast(z, p)``: in-place projection of ``z`` onto its domain
            (identity except for multipliers, which stay ``>= 0``).
        slow_jac_z: ``slow_jac_z(x, p, B)``: :math:`B(x) = \\partial f/\\partial z` ``(n_x, n_z)``.
            Every system here has :math:`f` affine in :math:`z`, and the integrator uses ``B`` to
            integrate the slow response to fast transients exactly.
        switch_function: ``switch_function(z, x, z_ref, p) -> float``: positive while the
            dynamics stay in the smooth mode of ``z_ref``; a sign change inside a sub-step marks a
            kink (e.g. of a projected flow), which the integrator locates and restarts at.
        fast_in_mode: ``fast_in_mode(z, x, u, p, z_ref, out)``: :math:`g` continued smoothly in
            the mode of ``z_ref`` (no switching); used while locating a kink. Equal to ``fast``
            for systems without modes.
        slow_constraints: ``slow_constraints(x, z, u, p, out, cval)``: ``slow`` and
            ``constraint_values`` at one state in one call, with bit-identical results; the
            integrator evaluates both at every stage, and a system can share their common work
            (the arm's trigonometry) here.
        slow_constraints_jac: ``slow_constraints_jac(x, z, u, p, out, cval, B)``:
            ``slow_constraints`` and ``slow_jac_z`` at one state, bit-identical; the integrator
            calls it at the first stage of each sub-step, where ``B`` is frozen (the arm shares
            its mass matrix).
    """

    slow: Callable[..., Any]
    fast: Callable[..., Any]
    z_eq: Callable[..., Any]
    reduced_affine: Callable[..., Any]
    constraint_values: Callable[..., Any]
    constraints: Callable[..., Any]
    barrier: Callable[..., Any]
    project_fast: Callable[..., Any]
    slow_jac_z: Callable[..., Any]
    switch_function: Callable[..., Any]
    fast_in_mode: Callable[..., Any]
    slow_constraints: Callable[..., Any]
    slow_constraints_jac: Callable[..., Any]
    reduced_affine_barrier: Callable[..., Any] | None = None


def _reject_text(name: str, value: Any, what: str) -> None:
    """Strings convert to floats (``float("1")``) but are never meant as numbers here."""
    if isinstance(value, (str, bytes)):
        raise InvalidParameterError(
            f"{name} must be {what}, got the string {value!r}; pass a number, not text")


def check_float_array(name: str, value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``; :class:`InvalidParameterError` naming
    ``name`` and ``what`` it should be otherwise (wrong type, wrong shape or not finite)."""
    _reject_text(name, value, what)
    try:
        if np.asarray(value).dtype.kind in "USO":  # text (or objects) inside a sequence
            raise TypeError
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InvalidParameterError(f"{name} must be {what}, got {value!r}")
    return arr


def check_finite_positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float, raising :class:`InvalidParameterError` unless it is valid."""
    _reject_text(name, value, "a real number")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{name} must be a real number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise InvalidParameterError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def check_eps(eps: Any) -> float:
    """Validate the timescale parameter: finite, ``>= 0`` (``0`` selects the reduced model)."""
    _reject_text("eps", eps, "a real number >= 0 (0 selects the reduced model)")
    try:
        v = float(eps)
    except (TypeError, ValueError):
        raise InvalidParameterError(
            f"eps must be a real number >= 0 (0 selects the reduced model), got {eps!r}"
        ) from None
    if not np.isfinite(v) or v < 0:
        raise InvalidParameterError(
            f"eps must be finite and >= 0 (0 selects the reduced model), got {eps!r}"
        )
    return v


def replace_params(params: Any, overrides: dict[str, Any], owner: str) -> Any:
    """``dataclasses.replace`` that names the valid fields when given an unknown keyword."""
    names = {f.name for f in dataclasses.fields(params)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise UnknownArgumentError(
            f"{owner} got unexpected keyword argument(s) {unknown}; "
            f"valid physical parameters are {sorted(names)}"
        )
    return dataclasses.replace(params, **overrides) if overrides else params


class SlowFastSystem:
    """A slow-fast system: parameters plus the compiled kernels that implement its dynamics.

    Subclasses set the class attributes and implement ``_make_kernels``. Instances are cheap,
    immutable and picklable (kernels are module-level functions).

    Attributes:
        name: short name.
        n_x, n_z, n_u: dimensions of the slow state, fast state and input.
        constraint_names: one name per constraint :math:`\\bar h_j`.
        params: the frozen parameter dataclass.
        p: the packed float64 parameter vector the kernels read.
        fast_diag: ``(n_z,)`` the constant diagonal part :math:`D` of :math:`\\partial g/\\partial z`
            that the exponential integrator treats exactly (``g = D z + rest``).
        explicit_rate: a bound on the rate (times :math:`1/\\epsilon`) of the part of ``g`` that is
            integrated explicitly; it sets the minimal number of sub-steps for small ``eps``.
        stiff_substep_ratio, stiff_substep_factor: where a minimal sub-step is longer than
            ``stiff_substep_ratio`` fast time constants (``h max|D| / eps`` above it), the
            sub-steps are multiplied by ``stiff_substep_factor`` (ETDRK4's order reduction,
            :func:`sp_gym.integrate.n_substeps`); both measured per system.
    """

    name: ClassVar[str] = ""
    n_x: ClassVar[int] = 0
    n_z: ClassVar[int] = 0
    n_u: ClassVar[int] = 0
    constraint_names: ClassVar[tuple[str, ...]] = ()
    kernels: ClassVar[SystemKernels]
    #: Module of a lane-parallel (SIMD) batch stepper under held inputs, if the system has one:
    #: it defines ``step_batch_hold`` and ``lane_params_ok`` (see :mod:`sp_gym._arm_lanes`),
    #: which the vector env uses instead of the generic ``step_batch`` when no feedback law is
    #: installed. ``None``: the generic stepper only.
    hold_lane_module: ClassVar[str | None] = None

    def __init__(self, params: Any) -> None:
        self.params = params
        self.p: np.ndarray = np.ascontiguousarray(params.pack(), dtype=np.float64)
        self.p.setflags(write=False)

    # -- the constant stiff part -------------------------------------------------------------
    @property
    def fast_diag(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def explicit_rate(self) -> float:
        return 0.0

    @property
    def stiff_substep_ratio(self) -> float:
        return 1.25

    @property
    def stiff_substep_factor(self) -> float:
        return 1.0

    @property
    def n_constraints(self) -> int:
        return len(self.constraint_names)

    # -- allocating convenience wrappers (validate shapes; not for hot loops) --------------------
    def _vec(self, v: Any, n: int, what: str) -> np.ndarray:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
        if a.shape != (n,):
            raise InvalidParameterError(
                f"{type(self).__name__}: {what} must have shape ({n},), got shape {np.shape(v)}"
            )
        return a

    def slow(self, x: Any, z: Any, u: Any) -> np.ndarray:
        """:math:`f(x, z, u)`."""
        out = np.empty(self.n_x)
        self.kernels.slow(
            self._vec(x, self.n_x, "x"), self._vec(z, self.n_z, "z"),
            self._vec(u, self.n_u, "u"), self.p, out,
        )
        return out

    def fast(self, z: Any, x: Any, u: Any) -> np.ndarray:
        """:math:`g(z, x, u)` (so that :math:`\\epsilon \\dot z = g`)."""
        out = np.empty(self.n_z)
        self.kernels.fast(
            self._vec(z, self.n_z, "z"), self._vec(x, self.n_x, "x"),
            self._vec(u, self.n_u, "u"), self.p, out,
        )
        return out

    def z_eq(self, x: Any, u: Any) -> np.ndarray:
        """The equilibrium function :math:`z^{eq}(x, u)` (Assumption 2)."""
        out = np.empty(self.n_z)
        self.kernels.z_eq(self._vec(x, self.n_x, "x"), self._vec(u, self.n_u, "u"), self.p, out)
        return out

    def reduced(self, x: Any, u: Any) -> np.ndarray:
        """The reduced model :math:`f_{rs}(x, u) = f(x, z^{eq}(x, u), u)` (eq. 5)."""
        return self.slow(x, self.z_eq(x, u), u)

    def reduced_affine(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(f0, G)`` with :math:`f_{rs}(x, u) = f_0(x) + G(x) u`."""
        f0 = np.empty(self.n_x)
        g = np.empty((self.n_x, self.n_u))
        self.kernels.reduced_affine(self._vec(x, self.n_x, "x"), self.p, f0, g)
        return f0, g

    def constraints(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """Values :math:`\\bar h_j(x)` ``(n_c,)`` and gradients ``(n_c, n_x)``."""
        val = np.empty(self.n_constraints)
        grad = np.empty((self.n_constraints, self.n_x))
        self.kernels.constraints(self._vec(x, self.n_x, "x"), self.p, val, grad)
        return val, grad

    def barrier(self, x: Any) -> tuple[float, np.ndarray]:
        """The default barrier :math:`h(x)` and :math:`\\nabla h(x)`."""
        grad = np.empty(self.n_x)
        h = self.kernels.barrier(self._vec(x, self.n_x, "x"), self.p, grad)
        return float(h), grad

    def barrier_components(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """The individual barriers :math:`h_j(x)` ``(N,)`` and gradients ``(N, n_x)``.

        The default barrier aggregates these (or equals the only one). For relative-degree-one
        constraints they are the constraints themselves; the arm returns its HOCBFs.
        """
        return self.constraints(x)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.params == self.params  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((type(self), self.params))
