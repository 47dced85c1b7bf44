r"""The one layout of the integrator's context memory and scratch (pure constants, DESIGN 3).

Every offset that the compiled stepper (:mod:`sp_gym._stepper_template`), the lane-parallel
stepper (:mod:`sp_gym._arm_lanes`), the CBF stage feedback (:mod:`sp_gym.safety._filter_template`)
and their Python owners (:class:`sp_gym.integrate.Layout`, :mod:`sp_gym.safety.filters`, the envs)
share is named here, once. The compiled code imports these names as module globals, which numba
freezes as constants: a name costs nothing over a literal.

A context is one float64 vector (see :class:`sp_gym.integrate.Layout`), in this order:

``header`` (:data:`N_HEADER` slots ``HDR_*``)
    The step's scalars (``eps``, ``dt``), the adaptive sub-stepping's ``rtol``, ``atol`` and the
    sub-step carried between steps (:data:`ADAPT_H_LAST`), and the offsets (``HDR_<block>``) and
    sizes (``HDR_N_*``) of the blocks below, with the number of sub-steps and the row width.
    **Integers in float slots**: the offsets, sizes, ``n_sub`` and ``w`` are stored as float64
    (exact: all are far below :math:`2^{53}`) because the stepper takes *one* float array.
    Three arguments keep numba's Python -> compiled dispatch cheap (its cost grows with the
    argument count), and the vector env gets its ``(N, size)`` contexts as one 2-D array. They
    are written only by ``Layout.new`` and read back with ``int(...)`` only in the two steppers.
``diag`` (``n_z``), ``p`` (``n_p``), ``fp`` (``n_fp``)
    The fast diagonal :math:`D`, the system's packed parameters, the feedback law's parameters
    (for the CBF filter: the ``FP_*`` block below).
``out`` (:data:`OUT_U` ``+ n_u``)
    What a step reports: ``OUT_*`` slots, then the :data:`N_STATS` feedback statistics
    (``STAT_*``) at :data:`OUT_STATS` and the input ``u`` at :data:`OUT_U`.
``cval`` (``n_c``)
    Scratch for the constraint values.
the matrix block (``(N_WORK + N_COEF + n_x + n_z, w)``, ``w = max(n_x, n_z, n_u)``)
    Consecutive row blocks, each using its leading columns: the scratch rows ``work``
    (:data:`N_WORK`, the ``W_*`` rows below), the ETD table ``coef`` (:data:`N_COEF` rows
    ``C_*``), ``bmat`` (:math:`B = \partial f/\partial z`, ``n_x`` rows) and the Lyapunov matrix
    ``lyap`` (:math:`P`, ``n_z`` rows). One block, so the stepper makes its 2-D views with one
    reshape per call.

The scratch rows of ``work`` are live in *phases* (:data:`WORK_PHASES`); rows of different
phases may share storage where the phases never overlap in time, and ``tests/test_layout.py``
checks that no two rows live at the same time coincide.
"""

from __future__ import annotations

# --- feedback statistics (the N_STATS slots at OUT_STATS) ----------------------------------
#: Feedback statistics accumulated over one step: evaluations of the law, and how many of them
#: intervened, were infeasible or fell back, and the largest correction :math:`\|u - u_{des}\|`.
STAT_EVALS, STAT_INTERVENED, STAT_INFEASIBLE, STAT_FALLBACK, STAT_MAX_CORRECTION = range(5)
N_STATS = 5

# --- filter status codes (the values of sp_gym.safety.filters.FilterStatus) --------------------
#: Outcome codes of one filter evaluation (``FilterStatus`` takes its values from here).
STATUS_SOLVED, STATUS_INTERVENED, STATUS_INFEASIBLE, STATUS_FALLBACK = range(4)
#: The statistic each status counts (``-1``: none): the one place the two are related.
STAT_OF_STATUS = (-1, STAT_INTERVENED, STAT_INFEASIBLE, STAT_FALLBACK)

# --- output block ---------------------------------------------------------------------------
#: The minimum constraint margin over the step's stages, which constraint attained it, whether
#: the state stayed finite (1.0/0.0), the barrier :math:`h(x)` and composite barrier
#: :math:`V(x, z)` at the final state; then the statistics at ``OUT_STATS``, ``u`` at ``OUT_U``.
OUT_MARGIN, OUT_ARGMIN, OUT_FINITE, OUT_H, OUT_V, OUT_STATS = range(6)
OUT_U = OUT_STATS + N_STATS


def n_out(n_u: int) -> int:
    """Length of the output block of a system with ``n_u`` inputs."""
    return OUT_U + n_u


# --- header slots ---------------------------------------------------------------------------
(HDR_EPS, HDR_DT, HDR_N_SUB, HDR_COEF, HDR_DIAG, HDR_P, HDR_N_P, HDR_FP, HDR_N_FP, HDR_OUT,
 HDR_WORK, HDR_BMAT, HDR_CVAL, HDR_LYAP, HDR_N_C, HDR_W, HDR_RTOL, HDR_ATOL,
 ADAPT_H_LAST) = range(19)
#: Header length.
N_HEADER = 19
#: ``HDR_RTOL, HDR_ATOL, ADAPT_H_LAST`` are consecutive: the stepper's ``adapt`` view
#: ``ctx[HDR_RTOL:ADAPT_H_LAST + 1]``, indexed by these.
A_RTOL, A_ATOL, A_H_LAST = 0, 1, 2
#: The header slots that carry integers (see the module docstring).
HDR_INT_SLOTS = (HDR_N_SUB, HDR_COEF, HDR_DIAG, HDR_P, HDR_N_P, HDR_FP, HDR_N_FP, HDR_OUT,
                 HDR_WORK, HDR_BMAT, HDR_CVAL, HDR_LYAP, HDR_N_C, HDR_W)

# --- ETD coefficient table (rows of ``coef``, one column per fast component) -------------------
#: Rows of :func:`sp_gym.integrate.etd_coefficients` (:math:`v = D_i h/\epsilon`); each scalar
#: acting on the fast part has a ``*_B`` partner, the index-shifted scalar that couples the same
#: term into the slow part through ``B``:
#: ``C_EXP`` :math:`e^v` / ``C_EXP_B`` :math:`h\varphi_1(v)` (the sub-step's start);
#: ``C_HALF`` :math:`e^{v/2}` / ``C_HALF_B`` :math:`\tfrac h2\varphi_1(v/2)` (a half stage's base);
#: ``C_HALF_N`` :math:`\tfrac h2\varphi_1(v/2)` / ``C_HALF_N_B`` :math:`\tfrac{h^2}4\varphi_2(v/2)`
#: (a half stage's increment);
#: ``C_N1`` :math:`h(\varphi_1 - 3\varphi_2 + 4\varphi_3)` / ``C_N1_B``, ``C_N23``
#: :math:`2h(\varphi_2 - 2\varphi_3)` / ``C_N23_B``, ``C_N4`` :math:`h(4\varphi_3 - \varphi_2)` /
#: ``C_N4_B``: the weights of the stage remainders in the combine step.
(C_EXP, C_EXP_B, C_HALF, C_HALF_B, C_HALF_N, C_HALF_N_B, C_N1, C_N1_B, C_N23, C_N23_B, C_N4,
 C_N4_B) = range(12)
N_COEF = 12

# --- scratch rows of ``work`` -----------------------------------------------------------------
#: Stage derivatives of one ETDRK4 sub-step: slow ``W_KX1..4``, fast remainders ``W_KZ1..4``.
W_KX1, W_KX2, W_KX3, W_KX4, W_KZ1, W_KZ2, W_KZ3, W_KZ4 = range(8)
#: The stage state (``W_XS``, ``W_ZS``), the second stage's state kept for the fourth
#: (``W_XA``, ``W_ZA``) and the z-vector coupled through ``B`` (``W_WZ``).
W_XS, W_ZS, W_XA, W_ZA, W_WZ = 8, 9, 10, 11, 12
#: The adaptive error estimate's midpoint defect, after a sub-step (its stage rows are free by
#: then except ``W_KX1``, ``W_KZ1``, ``W_KX4``, ``W_KZ4``, which it reads): the Hermite midpoint
#: ``W_XM``, ``W_ZM``, the derivative and feedback there ``W_FM``, ``W_UM``, and the start's full
#: slow derivative ``W_FS``.
W_XM, W_ZM, W_FM, W_UM, W_FS = W_XS, W_ZS, W_XA, W_ZA, 13
#: Live across the sub-steps of a step: the sub-step's start ``W_X0``, ``W_Z0``; the kink
#: search's reference fast state ``W_ZKINK``; ``z_eq`` scratch of the first-stage cache
#: ``W_ZEQ``; the first-stage cache (feedback and full derivatives at the sub-step's start,
#: first same as last) ``W_F1``, ``W_G1``, ``W_U1``; the ETD table of a shortened sub-step
#: (``N_COEF`` rows from ``W_COEF``).
W_X0, W_Z0, W_ZKINK, W_ZEQ, W_F1, W_G1, W_U1, W_COEF = 14, 15, 16, 17, 18, 19, 20, 21
#: After the step (the end-of-step tail): the barrier's gradient and :math:`z - z^{eq}`.
W_GRAD, W_ZT = W_KX1, W_KX2
#: Scratch rows of ``work``.
N_WORK = W_COEF + N_COEF

#: Which rows are live together. ``step`` keeps ``"step"`` live throughout; ``substep`` and
#: ``defect`` run inside it one after the other; ``tail`` runs after it.
WORK_PHASES: dict[str, dict[str, tuple[int, ...]]] = {
    "step": {"x0": (W_X0,), "z0": (W_Z0,), "zkink": (W_ZKINK,), "zeq": (W_ZEQ,),
             "f1": (W_F1,), "g1": (W_G1,), "u1": (W_U1,),
             "coef_t": tuple(range(W_COEF, W_COEF + N_COEF))},
    "substep": {"kx": (W_KX1, W_KX2, W_KX3, W_KX4), "kz": (W_KZ1, W_KZ2, W_KZ3, W_KZ4),
                "xs": (W_XS,), "zs": (W_ZS,), "xa": (W_XA,), "za": (W_ZA,), "wz": (W_WZ,)},
    "defect": {"kx1": (W_KX1,), "kz1": (W_KZ1,), "kx4": (W_KX4,), "kz4": (W_KZ4,),
               "xm": (W_XM,), "zm": (W_ZM,), "fm": (W_FM,), "um": (W_UM,), "fs": (W_FS,)},
    "tail": {"grad": (W_GRAD,), "zt": (W_ZT,)},
}

# --- the CBF filter's parameter block (``fp``) ---------------------------------------------------
#: Header of a filter feedback's parameters: ``alpha``, ``eta``, ``sigma``, the method's code,
#: the nominal's parameter count, whether the input is bounded; from ``FP_HEAD``: the nominal's
#: parameters, the bounds ``lo``, ``hi`` (``n_u`` each) and the scratch vectors ``f0`` (``n_x``),
#: ``G`` (``n_x * n_u``), ``grad`` (``n_x``), ``u_des``, ``b``, ``t`` (``n_u`` each), in that order
#: (read by the filter template's ``_views``).
FP_ALPHA, FP_ETA, FP_SIGMA, FP_METHOD, FP_N_NOM, FP_BOUNDED, FP_HEAD = range(7)


def filter_scratch_size(n_x: int, n_u: int) -> int:
    """Length of the filter's scratch vectors after its bounds (see ``FP_HEAD``)."""
    return n_x + n_x * n_u + n_x + 3 * n_u
