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

**Writing a new system** (walk-through: ``docs/custom_system.md``): a frozen parameter dataclass
with ``pack()``, seven primitive kernels (:data:`PRIMITIVE_KERNELS`), and a
:class:`SlowFastSystem` subclass declaring the dimensions, ``constraint_names``, ``kernels`` and
``fast_diag``. Everything else has a declared default: the remaining kernels
(:data:`DERIVED_KERNELS`) are generated from the primitives on first use (a system may still
write one, e.g. to share work between two of them), and the attributes ``lyapunov_P``,
``default_alpha``, ``default_eta``, ``explicit_rate``, ``stiff_substep_ratio`` and
``stiff_substep_factor`` have documented defaults.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from sp_gym.errors import InvalidParameterError, UnknownArgumentError

#: The kernels every system writes (see :class:`SystemKernels` for each contract).
PRIMITIVE_KERNELS: tuple[str, ...] = (
    "slow", "fast", "z_eq", "reduced_affine", "constraints", "barrier", "slow_jac_z")
#: The kernels a system may leave out: generated from the primitives (or the defaults below).
DERIVED_KERNELS: tuple[str, ...] = (
    "constraint_values", "project_fast", "switch_function", "fast_in_mode", "slow_constraints",
    "slow_constraints_jac", "reduced_affine_barrier")


@dataclass(frozen=True, kw_only=True)
class SystemKernels:
    """The compiled functions that define one slow-fast system.

    All take the packed parameter vector ``p`` (see ``Params.pack``) and write into ``out``
    arrays; none allocates (they are compiled without numba's NRT: use ``@sp_gym._jit.njit``).
    Shapes: ``x`` ``(n_x,)``, ``z`` ``(n_z,)``, ``u`` ``(n_u,)``; ``n_c`` constraints.

    Primitives (required):
        slow: ``slow(x, z, u, p, out)``: :math:`f(x, z, u)` into ``out`` ``(n_x,)`` (eq. 2).
            Affine in ``z`` (every system here is; the integrator relies on it, see
            ``slow_jac_z``).
        fast: ``fast(z, x, u, p, out)``: :math:`g(z, x, u)` into ``out`` ``(n_z,)``, so that
            :math:`\\epsilon\\dot z = g` (eq. 2).
        z_eq: ``z_eq(x, u, p, out)``: :math:`z^{eq}(x, u)` into ``out`` ``(n_z,)``, with
            :math:`g(z^{eq}(x,u), x, u) = 0` (Assumption 2).
        reduced_affine: ``reduced_affine(x, p, f0, G)``: :math:`f_0(x)` ``(n_x,)`` and
            :math:`G(x)` ``(n_x, n_u)`` of the reduced model :math:`f_{rs} = f_0 + G u` (eq. 5).
        constraints: ``constraints(x, p, out, grad)``: :math:`\\bar h_j(x)` into ``out``
            ``(n_c,)`` and :math:`\\nabla\\bar h_j` into ``grad`` ``(n_c, n_x)``; the safe set is
            :math:`S_x = \\{\\bar h_j \\ge 0\\ \\forall j\\}`.
        barrier: ``barrier(x, p, grad) -> h``: the default barrier :math:`h(x)` of the filter
            (a constraint itself where it has relative degree one, else e.g. its HOCBF) and
            :math:`\\nabla h` into ``grad`` ``(n_x,)``.
        slow_jac_z: ``slow_jac_z(x, p, B)``: :math:`B(x) = \\partial f/\\partial z` ``(n_x, n_z)``;
            the integrator uses ``B`` to integrate the slow response to fast transients exactly.

    Derived (optional; ``None`` = generated or defaulted, bit-identical to the composition):
        constraint_values: ``constraint_values(x, p, out)``: the values of ``constraints`` only
            (evaluated at every integrator stage). Default: ``constraints`` with its gradients
            written to stack scratch (needs ``constraint_names`` as a class tuple).
        project_fast: ``project_fast(z, p)``: in-place projection of ``z`` onto its domain
            (multipliers stay ``>= 0``). Default: the identity.
        switch_function: ``switch_function(z, x, z_ref, p) -> float``: positive while the
            dynamics stay in the smooth mode of ``z_ref``; a sign change inside a sub-step marks a
            kink (e.g. of a projected flow), which the integrator locates and restarts at.
            Default: ``1.0`` (a single smooth mode).
        fast_in_mode: ``fast_in_mode(z, x, u, p, z_ref, out)``: :math:`g` continued smoothly in
            the mode of ``z_ref``. Default: ``fast``.
        slow_constraints: ``slow_constraints(x, z, u, p, out, cval)``: ``slow`` and
            ``constraint_values`` in one call (the arm shares its trigonometry here).
            Default: the two calls.
        slow_constraints_jac: ``slow_constraints_jac(x, z, u, p, out, cval, B)``:
            ``slow_constraints`` and ``slow_jac_z`` in one call (the arm shares its mass
            matrix). Default: the three calls.
        reduced_affine_barrier: ``reduced_affine_barrier(x, p, f0, G, grad) -> h``:
            ``reduced_affine`` and ``barrier`` in one call. Default ``None``: the compiled CBF
            filter then calls the two (:mod:`sp_gym.safety.filters`).
    """

    slow: Callable[..., Any]
    fast: Callable[..., Any]
    z_eq: Callable[..., Any]
    reduced_affine: Callable[..., Any]
    constraints: Callable[..., Any]
    barrier: Callable[..., Any]
    slow_jac_z: Callable[..., Any]
    constraint_values: Callable[..., Any] | None = None
    project_fast: Callable[..., Any] | None = None
    switch_function: Callable[..., Any] | None = None
    fast_in_mode: Callable[..., Any] | None = None
    slow_constraints: Callable[..., Any] | None = None
    slow_constraints_jac: Callable[..., Any] | None = None
    reduced_affine_barrier: Callable[..., Any] | None = None

    def __post_init__(self) -> None:
        for name in PRIMITIVE_KERNELS + DERIVED_KERNELS:
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise TypeError(f"SystemKernels.{name} must be a kernel (a function), "
                                f"got {value!r}")


class _CompletedKernels:
    """Class attribute ``kernels`` of a system: its declared :class:`SystemKernels`, completed
    (:func:`sp_gym.systems._fused.complete_kernels`) on first access, once per class."""

    def __init__(self, declared: SystemKernels) -> None:
        self.declared = declared
        self._done: dict[type, SystemKernels] = {}

    def __get__(self, obj: Any, owner: type) -> SystemKernels:
        done = self._done.get(owner)
        if done is None:
            from sp_gym.systems._fused import complete_kernels

            names = owner.__dict__.get("constraint_names", getattr(owner, "constraint_names", ()))
            n_c = len(names) if isinstance(names, tuple) else None
            n_x: int = owner.n_x  # type: ignore[attr-defined]
            done = self._done[owner] = complete_kernels(self.declared, owner.__name__, n_x, n_c)
        return done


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


class SlowFastSystem(ABC):
    """A slow-fast system: parameters plus the compiled kernels that implement its dynamics.

    The declared interface: a subclass sets the class attributes below (dimensions,
    ``constraint_names``, ``kernels``), implements ``fast_diag`` and may override any attribute
    with a default. Instances are cheap, immutable and picklable (kernels are module-level
    functions).

    Required:
        name: short name (``ClassVar[str]``).
        n_x, n_z, n_u: dimensions of the slow state :math:`x`, fast state :math:`z` and input
            :math:`u` (``ClassVar[int]``, each ``>= 1``).
        constraint_names: one name per constraint :math:`\\bar h_j` (a class tuple, or a
            property where the number depends on the parameters, as the arm's obstacles).
        kernels: the :class:`SystemKernels` (the seven primitives; the rest is generated).
        fast_diag: ``(n_z,)`` the constant diagonal part :math:`D` of
            :math:`\\partial g/\\partial z` that the exponential integrator treats exactly
            (``g = D z + rest``; units 1/s times :math:`\\epsilon`).

    With defaults:
        lyapunov_P: ``(n_z, n_z)`` :math:`P` of the boundary-layer Lyapunov function
            :math:`U(\\tilde z) = \\tilde z^\\top P \\tilde z`, :math:`\\tilde z = z - z^{eq}`
            (Assumption 4; the composite barrier :math:`V = h - U` in every step's ``info``).
            Default :math:`P = I/2`, i.e. :math:`U = |\\tilde z|^2/2`, a Lyapunov function of the
            boundary layer wherever :math:`\\partial g/\\partial z` has a negative definite
            symmetric part (e.g. ``g = D z + r(x, u)`` with ``D < 0``); override otherwise.
        default_alpha: gain of the filter's class-K function :math:`\\alpha(h) = \\alpha h`
            (1/s; default 1).
        default_eta: the filter's robustness margin :math:`\\eta` (default 0.1).
        explicit_rate: a bound on the rate (times :math:`1/\\epsilon`) of the part of ``g`` that
            is integrated explicitly; it sets the minimal number of sub-steps for small ``eps``
            (default 0: ``g``'s ``z``-dependence is all in ``D``).
        stiff_substep_ratio, stiff_substep_factor: where a minimal sub-step is longer than
            ``stiff_substep_ratio`` fast time constants (``h max|D| / eps`` above it), the
            sub-steps are multiplied by ``stiff_substep_factor`` (ETDRK4's order reduction,
            :func:`sp_gym.integrate.n_substeps`); measured per system (defaults 1.25 and 1).
        hold_lane_module: module of a lane-parallel stepper (default ``None``).

    Set at construction:
        params: the frozen parameter dataclass.
        p: the packed float64 parameter vector the kernels read (read-only).
    """

    name: ClassVar[str] = ""
    n_x: ClassVar[int] = 0
    n_z: ClassVar[int] = 0
    n_u: ClassVar[int] = 0
    constraint_names: ClassVar[tuple[str, ...]] = ()
    kernels: ClassVar[SystemKernels]
    #: Default filter gain (alpha(h) = alpha * h, 1/s) and margin eta.
    default_alpha: ClassVar[float] = 1.0
    default_eta: ClassVar[float] = 0.1
    #: Module of a lane-parallel (SIMD) batch stepper under held inputs, if the system has one:
    #: it defines ``step_batch_hold`` and ``lane_params_ok`` (see :mod:`sp_gym._arm_lanes`),
    #: which the vector env uses instead of the generic ``step_batch`` when no feedback law is
    #: installed. ``None``: the generic stepper only.
    hold_lane_module: ClassVar[str | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Check the declaration and make ``kernels`` complete itself on first use."""
        super().__init_subclass__(**kwargs)
        declared = cls.__dict__.get("kernels")
        if declared is not None and not isinstance(declared, _CompletedKernels):
            if not isinstance(declared, SystemKernels):
                raise TypeError(f"{cls.__name__}.kernels must be a SystemKernels, got "
                                f"{type(declared).__name__}")
            cls.kernels = _CompletedKernels(declared)  # type: ignore[assignment]
        if "kernels" in cls.__dict__:  # a concrete system: its dimensions must be declared
            for dim in ("n_x", "n_z", "n_u"):
                value = getattr(cls, dim)
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise TypeError(f"{cls.__name__}.{dim} must be a positive int class "
                                    f"attribute, got {value!r}")

    def __init__(self, params: Any) -> None:
        if not hasattr(type(self), "kernels"):
            raise TypeError(f"{type(self).__name__} declares no kernels: set the class "
                            "attribute kernels = SystemKernels(...) (see SystemKernels)")
        if not callable(getattr(params, "pack", None)):
            raise TypeError(f"{type(self).__name__}: params must have a pack() method returning "
                            f"the float64 parameter vector, got {type(params).__name__}")
        self.params = params
        #: The packed parameter vector (read-only: the parameters are frozen).
        self.p: np.ndarray = np.ascontiguousarray(params.pack(), dtype=np.float64)
        self.p.setflags(write=False)
        #: The same numbers, writable, for kernel calls from Python: numba types a read-only
        #: array apart from a writable one, so ``kernel(x, self.p, ...)`` would compile a second
        #: specialisation of every kernel it reaches beside the one the steppers call (whose
        #: ``p`` is a view of their writable context). Kernels never write it; nor should you.
        self.p_kernel: np.ndarray = self.p.copy()

    # -- the constant stiff part -------------------------------------------------------------
    @property
    @abstractmethod
    def fast_diag(self) -> np.ndarray:
        """``(n_z,)`` the constant diagonal :math:`D` of :math:`\\partial g/\\partial z`."""

    @property
    def lyapunov_P(self) -> np.ndarray:
        """:math:`P` of :math:`U(\\tilde z) = \\tilde z^\\top P \\tilde z`; default
        :math:`I/2` (see the class docstring)."""
        return 0.5 * np.eye(self.n_z)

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
        # contiguous: a strided view (a column, x[::2]) would be a new argument type for every
        # kernel it reaches, each compiled afresh
        a = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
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
            self._vec(u, self.n_u, "u"), self.p_kernel, out,
        )
        return out

    def fast(self, z: Any, x: Any, u: Any) -> np.ndarray:
        """:math:`g(z, x, u)` (so that :math:`\\epsilon \\dot z = g`)."""
        out = np.empty(self.n_z)
        self.kernels.fast(
            self._vec(z, self.n_z, "z"), self._vec(x, self.n_x, "x"),
            self._vec(u, self.n_u, "u"), self.p_kernel, out,
        )
        return out

    def z_eq(self, x: Any, u: Any) -> np.ndarray:
        """The equilibrium function :math:`z^{eq}(x, u)` (Assumption 2)."""
        out = np.empty(self.n_z)
        self.kernels.z_eq(self._vec(x, self.n_x, "x"), self._vec(u, self.n_u, "u"),
                          self.p_kernel, out)
        return out

    def reduced(self, x: Any, u: Any) -> np.ndarray:
        """The reduced model :math:`f_{rs}(x, u) = f(x, z^{eq}(x, u), u)` (eq. 5)."""
        return self.slow(x, self.z_eq(x, u), u)

    def reduced_affine(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(f0, G)`` with :math:`f_{rs}(x, u) = f_0(x) + G(x) u`."""
        f0 = np.empty(self.n_x)
        g = np.empty((self.n_x, self.n_u))
        self.kernels.reduced_affine(self._vec(x, self.n_x, "x"), self.p_kernel, f0, g)
        return f0, g

    def constraints(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """Values :math:`\\bar h_j(x)` ``(n_c,)`` and gradients ``(n_c, n_x)``."""
        val = np.empty(self.n_constraints)
        grad = np.empty((self.n_constraints, self.n_x))
        self.kernels.constraints(self._vec(x, self.n_x, "x"), self.p_kernel, val, grad)
        return val, grad

    def barrier(self, x: Any) -> tuple[float, np.ndarray]:
        """The default barrier :math:`h(x)` and :math:`\\nabla h(x)`."""
        grad = np.empty(self.n_x)
        h = self.kernels.barrier(self._vec(x, self.n_x, "x"), self.p_kernel, grad)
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
        return type(other) is type(self) and other.params == self.params

    def __hash__(self) -> int:
        return hash((type(self), self.params))
