"""``sp-gym reproduce``: run the paper's experiments and write figures, CSVs and summary.json."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sp_gym import experiments as ex
from sp_gym.experiments import SweepResult

EXPERIMENTS = ("toy", "arm", "optimizer")


class _Progress:
    """A tqdm bar when tqdm is installed and stderr is a terminal, else one line per item."""

    def __init__(self, total: int) -> None:
        self._bar = None
        try:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="run", file=sys.stderr,
                             disable=None, dynamic_ncols=True)
        except ImportError:
            pass
        self._t0 = time.perf_counter()

    def __call__(self, what: str) -> None:
        if self._bar is not None and not self._bar.disable:
            self._bar.set_description(what[:40])
            self._bar.update(1)
        else:
            print(f"[{time.perf_counter() - self._t0:6.1f}s] {what}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def _sweep_summary(res: SweepResult) -> dict[str, Any]:
    rows = res.rows()
    out: dict[str, Any] = {
        "eps": res.eps,
        "min_margin": res.min_margin,
        "min_margin_constraint": [r["min_margin_constraint"] for r in rows],
        "min_margin_time": [r["min_margin_time"] for r in rows],
        "min_h": res.min_h,
        "min_V": res.min_V,
        "safe": res.safe,
        "certified": [r["certified"] for r in rows],
        "critical_eps": res.critical.value,
        "critical_eps_bracket": [res.critical.lower, res.critical.value],
        "grid_monotone": res.critical.monotone,
        "eps_bar": _finite(res.eps_bar),
        "V0": res.V0,
        "V0_nonnegative": bool(res.V0 >= 0.0),
        "baseline": {"min_margin": res.baseline.min_margin, "min_h": float(res.baseline.h.min()),
                     "safe": res.baseline.safe(res.tol)},
        "params": {k: _finite(v) for k, v in res.params.items()},
    }
    if res.constants is not None:
        c = dataclasses.asdict(res.constants)
        c.update(K1=res.constants.K1, K2=res.constants.K2)
        out["constants"] = c
    out.update({k: v for k, v in res.extra.items()})
    return out


def _write_csv(res: SweepResult, path: Path) -> None:
    rows = res.rows()
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def run(which: str = "all", out: str | Path = "reproduce_out", figures: bool = True,
        log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the experiments; write ``out/summary.json``, one CSV per sweep and the figures.

    Everything is written into a hidden temporary directory inside ``out`` first and moved into
    ``out`` (one rename per file, ``summary.json`` last) only once every experiment and figure
    has finished: a run interrupted or failed before then leaves ``out`` as it was (a new
    ``out`` is removed again), never new CSVs beside an old ``summary.json``.
    """
    names = EXPERIMENTS if which == "all" else (which,)
    for n in names:
        if n not in EXPERIMENTS:
            raise ValueError(f"unknown experiment {n!r}; choose from {EXPERIMENTS + ('all',)}")
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # inside ``out``: the same file system, so the final moves are renames
    work = Path(tempfile.mkdtemp(prefix=".partial-", dir=out))
    try:
        summary = _run_into(names, which, out, work, figures, log)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        if created and not any(out.iterdir()):
            out.rmdir()
        raise
    _move_into(work, out)
    work.rmdir()
    log(format_table(summary))
    log(f"wrote {out}/summary.json, CSVs and figures in {time.perf_counter() - t0:.1f} s")
    return summary


def _move_into(work: Path, out: Path) -> None:
    """Move every file of ``work`` into ``out`` (atomic per file), ``summary.json`` last."""
    files = sorted(work.iterdir(), key=lambda f: f.name == "summary.json")
    for f in files:
        os.replace(f, out / f.name)


def _run_into(names: tuple[str, ...], which: str, out: Path, work: Path, figures: bool,
              log: Callable[[str], None]) -> dict[str, Any]:
    """The experiments of :func:`run`, written into ``work``; returns the summary."""
    counts = {"toy": 2 * (len(ex.TOY_EPS) + 12), "arm": 3 * (len(ex.ARM_EPS) + 12) + 2,
              "optimizer": len(ex.OPTIMIZER_EPS) + 12}
    warm = None
    if len(names) > 1:
        # compile the later experiments' kernels in a second process (overlaps on 2 cores;
        # a no-op when they are already in the on-disk cache)
        import multiprocessing as mp

        warm = mp.get_context("spawn").Process(target=ex.warm_up, args=(names[1:],), daemon=True)
        warm.start()
    bar = _Progress(sum(counts[n] for n in names))
    summary: dict[str, Any] = {}
    results: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        if "toy" in names:
            toy = ex.toy_experiment(progress=bar)
            results["toy"] = toy
            starts = [_sweep_summary(r) for r in toy]
            summary["toy"] = {
                "eps": toy[0].eps,
                "starts": [dict(start=r.params["start"], **s) for r, s in zip(toy, starts)],
                "min_margin": [s["min_margin"] for s in starts],
                "safe": [s["safe"] for s in starts],
                "critical_eps": [s["critical_eps"] for s in starts],
                "eps_bar": starts[0]["eps_bar"],
                "V0_nonnegative": [s["V0_nonnegative"] for s in starts],
                "params": {k: v for k, v in toy[0].params.items() if k != "start"},
            }
            for i, r in enumerate(toy):
                _write_csv(r, work / f"toy_start{i}.csv")
        if warm is not None:
            warm.join()
        if "arm" in names:
            arm = ex.arm_experiment(progress=bar)
            results["arm"] = arm
            summary["arm"] = _sweep_summary(arm)
            summary["arm"]["comparison"] = {}
            _write_csv(arm, work / "arm_half_sontag.csv")
            for m in ("qp", "softplus"):
                r = ex.arm_experiment(method=m, certify=False, progress=bar)
                s = _sweep_summary(r)
                summary["arm"]["comparison"][m] = {k: s[k] for k in (
                    "eps", "min_margin", "safe", "critical_eps", "min_margin_constraint",
                    "final_distance_to_target")}
                _write_csv(r, work / f"arm_{m}.csv")
        if "optimizer" in names:
            opt = ex.optimizer_experiment(progress=bar)
            results["optimizer"] = opt
            summary["optimizer"] = _sweep_summary(opt)
            _write_csv(opt, work / "optimizer.csv")
    finally:
        bar.close()
    summary["_meta"] = {"command": f"sp-gym reproduce {which} --out {out}",
                        "seconds": round(time.perf_counter() - t0, 2), "deterministic": True}
    (work / "summary.json").write_text(json.dumps(summary, indent=2, default=_finite) + "\n")
    if figures:
        from sp_gym import plotting

        if "toy" in results:
            plotting.toy_phase_plane(results["toy"], work / "toy_phase_plane.png")
        if "arm" in results:
            plotting.arm_figures(results["arm"], work / "arm.png")
        if "optimizer" in results:
            plotting.optimizer_figure(results["optimizer"], work / "optimizer.png")
        plotting.violation_summary(results, work / "margins_vs_eps.png")
    return summary


def format_table(summary: dict[str, Any]) -> str:
    """Markdown table: critical eps (measured) against eps_bar (Theorem 1)."""
    lines = ["| experiment | eps grid | safe / runs | critical eps (bisection) "
             "| certified eps_bar | V(x0,z0) >= 0 |",
             "|---|---|---|---|---|---|"]

    def fmt(v: Any) -> str:
        if v is None:
            return "none in grid"
        if isinstance(v, str):
            return v
        return f"{v:.4g}"

    if "toy" in summary:
        t = summary["toy"]
        for s in t["starts"]:
            lines.append(f"| toy, start {tuple(s['start'])} | {t['eps'][0]:g}..{t['eps'][-1]:g} | "
                         f"{sum(s['safe'])}/{len(s['safe'])} | {fmt(s['critical_eps'])} | "
                         f"{fmt(s['eps_bar'])} | {s['V0_nonnegative']} |")
    for name in ("arm", "optimizer"):
        if name in summary:
            s = summary[name]
            label = f"arm ({s['params']['method']})" if name == "arm" else "plant + primal-dual"
            lines.append(f"| {label} | {s['eps'][0]:g}..{s['eps'][-1]:g} | "
                         f"{sum(s['safe'])}/{len(s['safe'])} | {fmt(s['critical_eps'])} | "
                         f"{fmt(s['eps_bar'])} | {s['V0_nonnegative']} |")
            if name == "arm":
                for m, c in s.get("comparison", {}).items():
                    lines.append(f"| arm ({m}) | {c['eps'][0]:g}..{c['eps'][-1]:g} | "
                                 f"{sum(c['safe'])}/{len(c['safe'])} | {fmt(c['critical_eps'])} | "
                                 f"n/a | {s['V0_nonnegative']} |")
    return "\n".join(lines)
