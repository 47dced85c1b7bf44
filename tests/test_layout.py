"""Invariants of the one context layout (:mod:`sp_gym._layout`) and its users.

No two slots or rows that are live at the same time coincide, the blocks of every built-in
system's context tile it exactly, the filter's status codes map to their statistics explicitly,
and the compiled templates and the lane stepper index by name, not by literal row numbers.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from sp_gym import _codegen, _layout
from sp_gym._layout import (
    ADAPT_H_LAST,
    HDR_ATOL,
    HDR_INT_SLOTS,
    HDR_RTOL,
    N_COEF,
    N_HEADER,
    N_STATS,
    N_WORK,
    OUT_STATS,
    OUT_U,
    STAT_EVALS,
    STAT_MAX_CORRECTION,
    STAT_OF_STATUS,
    WORK_PHASES,
)
from sp_gym.integrate import Layout, etd_coefficients
from sp_gym.safety.filters import FilterStatus, filter_feedback
from sp_gym.systems.arm import ArmSystem
from sp_gym.systems.optimizer import PlantOptimizerSystem
from sp_gym.systems.toy import ToySystem

ROOT = Path(__file__).resolve().parents[1] / "sp_gym"


def _names(prefix: str) -> dict[str, int]:
    return {k: v for k, v in vars(_layout).items() if k.startswith(prefix) and isinstance(v, int)}


def test_header_slots_are_distinct_and_inside_the_header():
    slots = {**_names("HDR_"), "ADAPT_H_LAST": ADAPT_H_LAST}
    slots.pop("HDR_INT_SLOTS", None)
    assert sorted(slots.values()) == list(range(N_HEADER))
    # step() reads adapt = ctx[HDR_RTOL:ADAPT_H_LAST + 1] as [rtol, atol, h_last]
    assert (HDR_RTOL + _layout.A_RTOL, HDR_RTOL + _layout.A_ATOL,
            HDR_RTOL + _layout.A_H_LAST) == (HDR_RTOL, HDR_ATOL, ADAPT_H_LAST)
    assert set(HDR_INT_SLOTS) <= set(slots.values())


def test_output_block_slots_stats_and_input_do_not_overlap():
    singles = [v for k, v in _names("OUT_").items() if k not in ("OUT_STATS", "OUT_U")]
    assert len(set(singles)) == len(singles) and max(singles) < OUT_STATS
    assert OUT_U == OUT_STATS + N_STATS
    stats = _names("STAT_")
    assert sorted(stats.values()) == list(range(N_STATS))


def test_filter_status_to_statistic_mapping_is_explicit():
    assert [int(s) for s in FilterStatus] == [_layout.STATUS_SOLVED, _layout.STATUS_INTERVENED,
                                              _layout.STATUS_INFEASIBLE, _layout.STATUS_FALLBACK]
    assert len(STAT_OF_STATUS) == len(FilterStatus)
    assert STAT_OF_STATUS[FilterStatus.SOLVED] == -1  # counted in STAT_EVALS only
    counted = [STAT_OF_STATUS[s] for s in FilterStatus if s != FilterStatus.SOLVED]
    assert counted == [_layout.STAT_INTERVENED, _layout.STAT_INFEASIBLE, _layout.STAT_FALLBACK]
    assert len(set(counted)) == 3 and not {STAT_EVALS, STAT_MAX_CORRECTION} & set(counted)


def test_coefficient_rows_are_the_table_and_etd_coefficients_fills_each():
    rows = _names("C_")
    assert sorted(rows.values()) == list(range(N_COEF))
    table = np.full((N_COEF, 3), np.nan)
    etd_coefficients(np.array([-0.6, -2.0, 0.0]), 1e-2, 0.01 / 4, table)
    assert np.all(np.isfinite(table))


def test_scratch_rows_live_together_never_coincide():
    every = {v for k, v in _names("W_").items()}
    used: set[int] = set()
    for phase in ("substep", "defect", "tail"):
        rows = [r for name in ("step", phase) for group in WORK_PHASES[name].values()
                for r in group]
        assert len(rows) == len(set(rows)), f"rows live in {phase!r} coincide: {sorted(rows)}"
        used.update(rows)
    assert used == set(range(N_WORK)), "a scratch row is unused or out of range"
    assert every <= used


@pytest.mark.parametrize("system", [ArmSystem(), ToySystem(), PlantOptimizerSystem()],
                         ids=lambda s: type(s).__name__)
def test_context_blocks_tile_the_context(system):
    n_fp = 7
    layout = Layout(system, n_fp)
    spans = sorted((layout.offsets[k], layout.offsets[k] + layout.sizes[k], k)
                   for k in layout.offsets)
    assert spans[0][0] == N_HEADER and spans[-1][1] == layout.size
    for (_, end, _), (start, _, name) in zip(spans, spans[1:]):
        assert end == start, f"gap or overlap before block {name!r}"
    # the matrix blocks are consecutive rows of width w, in the stepper's order
    w = layout.w
    assert w == max(system.n_x, system.n_z, system.n_u)
    o = [layout.offsets[k] for k in Layout.MATRIX_BLOCKS]
    assert all((b - layout.offsets["work"]) % w == 0 for b in o) and o == sorted(o)
    assert layout.rows["work"] == N_WORK and layout.rows["coef"] == N_COEF
    assert layout.sizes["out"] == OUT_U + system.n_u
    ctx = layout.new(system, 1e-2, 0.01, 4, np.arange(n_fp, dtype=float), 1e-6, 1e-8)
    for slot, value in layout.header(1e-2, 0.01, 4, 1e-6, 1e-8).items():
        assert ctx[slot] == value
    for slot in HDR_INT_SLOTS:
        assert ctx[slot] == int(ctx[slot]) >= 0
    np.testing.assert_array_equal(layout.block(ctx, "fp"), np.arange(n_fp))
    np.testing.assert_array_equal(layout.block(ctx, "p"), system.p)
    np.testing.assert_array_equal(layout.block(ctx, "lyap")[:, :system.n_z], system.lyapunov_P)


@pytest.mark.parametrize("bounded", [False, True])
def test_filter_parameter_block_follows_the_fp_layout(bounded):
    arm = ArmSystem()
    kw = {"u_min": [-5.0, -5.0], "u_max": [5.0, 5.0]} if bounded else {}
    fb = filter_feedback(arm, "half_sontag", alpha=3.0, eta=0.2, sigma=0.4,
                         nominal_params=(1.0, 2.0), **kw)
    fp = fb.params
    assert (fp[_layout.FP_ALPHA], fp[_layout.FP_ETA], fp[_layout.FP_SIGMA]) == (3.0, 0.2, 0.4)
    assert fp[_layout.FP_N_NOM] == 2 and fp[_layout.FP_BOUNDED] == float(bounded)
    h = _layout.FP_HEAD
    assert list(fp[h:h + 2]) == [1.0, 2.0]
    if bounded:
        assert list(fp[h + 2:h + 6]) == [-5.0, -5.0, 5.0, 5.0]
    assert fp.shape[0] == h + 2 + 2 * arm.n_u + _layout.filter_scratch_size(arm.n_x, arm.n_u)


@pytest.mark.parametrize("path", ["_stepper_template.py", "_arm_lanes.py",
                                  "safety/_filter_template.py"])
def test_compiled_code_indexes_scratch_and_tables_by_name(path):
    text = (ROOT / path).read_text()
    literal = re.findall(r"\b(?:work|coef|c|lc|stats|fp|ctx|adapt)\[\s*\d+\s*[,\]]", text)
    assert not literal, f"literal row numbers in {path}: {literal}"


@pytest.mark.parametrize("template", ["sp_gym._stepper_template",
                                      "sp_gym.safety._filter_template"])
def test_templates_import_the_layout_themselves(template):
    assert "sp_gym._layout" in _codegen.template_imports(template)
