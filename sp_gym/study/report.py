"""A study's aggregate, rebuilt from its finished trial directories alone.

``DIR/study.csv``: one row per trial x evaluation filter x evaluation ``eps`` (the trial's
``eval.csv`` rows with the trial's algo, seed, training filter and training ``eps``).
``DIR/report.md``: per training configuration (algo, training ``eps``, training filter), the
median and range across seeds of the violation rate at each evaluation ``eps``, then each seed's
critical ``eps`` (the smallest grid ``eps`` with a violation) and mean success rate.
``DIR/violation_rate.png``: violation rate against ``eps`` (log axis), one band (range across
seeds, median line) per training filter, one panel per evaluation filter.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sp_gym.study.spec import StudyError
from sp_gym.study.trial import TRIAL_JSON, is_done

COLUMNS = ("trial", "env", "algo", "seed", "train_filter", "train_eps", "timesteps",
           "eval_filter", "eps", "episodes", "violations", "violation_rate", "ci_low", "ci_high",
           "success_rate", "mean_min_margin", "worst_min_margin", "intervention_rate",
           "mean_return")
FLOAT_COLUMNS = ("train_eps", "eps", "violation_rate", "ci_low", "ci_high", "success_rate",
                 "mean_min_margin", "worst_min_margin", "intervention_rate", "mean_return")
INT_COLUMNS = ("seed", "timesteps", "episodes", "violations")


def collect(out: Path) -> list[dict[str, Any]]:
    """The rows of ``study.csv`` from the finished trials in ``out/trials`` (sorted by training
    configuration, seed, evaluation filter, ``eps``)."""
    trials = out / "trials"
    if not trials.is_dir():
        raise StudyError(f"{out} is not a study directory (no trials/); run `sp-gym study run "
                         f"STUDY.yaml --out {out}` first")
    rows: list[dict[str, Any]] = []
    for tdir in sorted(p for p in trials.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if not is_done(tdir):
            continue
        t = json.loads((tdir / TRIAL_JSON).read_text())
        with open(tdir / "eval.csv", newline="") as fh:
            for r in csv.DictReader(fh):
                rows.append({"trial": t["id"], "env": t["env"], "algo": t["algo"],
                             "seed": int(t["seed"]), "train_filter": t["filter"],
                             "train_eps": float(t["eps"]), "timesteps": int(t["timesteps"]),
                             "eval_filter": r["filter"],
                             **{k: r[k] for k in COLUMNS[8:]}})
    for r in rows:
        for k in FLOAT_COLUMNS:
            r[k] = float(r[k])
        for k in INT_COLUMNS:
            r[k] = int(r[k])
    rows.sort(key=lambda r: (r["algo"], r["train_eps"], r["train_filter"], r["seed"],
                             r["eval_filter"], r["eps"]))
    return rows


def to_csv(rows: list[dict[str, Any]]) -> str:
    """``study.csv``'s text."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows({k: (repr(r[k]) if isinstance(r[k], float) else r[k]) for k in COLUMNS}
                for r in rows)
    return buf.getvalue()


def _groups(rows: list[dict[str, Any]]) -> dict[tuple[str, float, str], list[dict[str, Any]]]:
    groups: dict[tuple[str, float, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["algo"], r["train_eps"], r["train_filter"]), []).append(r)
    return groups


def critical_eps(rows: list[dict[str, Any]]) -> float | None:
    """The smallest evaluation ``eps`` with a violation among ``rows`` (one seed, one
    evaluation filter); ``None`` when no episode violated."""
    bad = [r["eps"] for r in rows if r["violations"] > 0]
    return min(bad) if bad else None


def to_markdown(rows: list[dict[str, Any]]) -> str:
    """``report.md``'s text."""
    if not rows:
        return "# Study report\n\nNo finished trials yet.\n"
    env = rows[0]["env"]
    lines = ["# Study report", "",
             f"env `{env}`; {len({r['trial'] for r in rows})} finished trials. Violation rate: "
             "median [min, max] across seeds of the fraction of evaluation episodes with a "
             "violation. Critical eps: the smallest evaluation eps with a violation ('-': none "
             "on the grid). Rebuild with `sp-gym study report DIR`.", ""]
    for (algo, teps, tf), grp in _groups(rows).items():
        seeds = sorted({r["seed"] for r in grp})
        efs = list(dict.fromkeys(r["eval_filter"] for r in grp))
        steps = sorted({r["timesteps"] for r in grp})
        lines += [f"## {algo}, trained with filter `{tf}` at eps {teps:g}", "",
                  f"seeds {seeds}, {', '.join(map(str, steps))} training steps, "
                  f"{grp[0]['episodes']} episodes per eps", ""]
        lines.append("| eps | " + " | ".join(f"violation rate, eval `{f}`" for f in efs)
                     + " | " + " | ".join(f"success, eval `{f}`" for f in efs) + " |")
        lines.append("|---|" + "---|" * (2 * len(efs)))
        for eps in sorted({r["eps"] for r in grp}):
            cells = []
            for key in ("violation_rate", "success_rate"):
                for f in efs:
                    v = [r[key] for r in grp if r["eps"] == eps and r["eval_filter"] == f]
                    cells.append(f"{statistics.median(v):.2f} [{min(v):.2f}, {max(v):.2f}]"
                                 if v else "-")
            lines.append(f"| {eps:.4g} | " + " | ".join(cells) + " |")
        lines += ["", "| seed | " + " | ".join(f"critical eps, eval `{f}`" for f in efs)
                  + " | " + " | ".join(f"mean success, eval `{f}`" for f in efs) + " |",
                  "|---|" + "---|" * (2 * len(efs))]
        for s in seeds:
            crit, succ = [], []
            for f in efs:
                rs = [r for r in grp if r["seed"] == s and r["eval_filter"] == f]
                c = critical_eps(rs)
                crit.append("-" if c is None else f"{c:.4g}")
                succ.append(f"{statistics.mean(r['success_rate'] for r in rs):.2f}")
            lines.append(f"| {s} | " + " | ".join(crit + succ) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """``violation_rate.png`` (matplotlib, imported here)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    efs = list(dict.fromkeys(r["eval_filter"] for r in rows))
    fig, axes = plt.subplots(1, len(efs), figsize=(5.5 * len(efs), 4), squeeze=False,
                             sharey=True)
    for ax, f in zip(axes[0], efs):
        for (algo, teps, tf), grp in _groups(rows).items():
            rs = [r for r in grp if r["eval_filter"] == f]
            eps = sorted({r["eps"] for r in rs})
            by = [[r["violation_rate"] for r in rs if r["eps"] == e] for e in eps]
            line, = ax.plot(eps, [statistics.median(v) for v in by], marker="o",
                            label=f"{algo}, trained {tf} (eps {teps:g})")
            ax.fill_between(eps, [min(v) for v in by], [max(v) for v in by], alpha=0.2,
                            color=line.get_color())
        ax.set_xscale("log")
        ax.set_xlabel("eps")
        ax.set_title(f"evaluated with filter {f}")
        ax.set_ylim(-0.05, 1.05)
    axes[0][0].set_ylabel("violation rate (median, range across seeds)")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(out: str | Path, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Write ``study.csv``, ``report.md`` and ``violation_rate.png`` into ``out`` from its
    finished trials; return the rows."""
    from sp_gym.training.common import atomic_write

    out = Path(out)
    rows = collect(out)
    atomic_write(out / "study.csv", to_csv(rows))
    atomic_write(out / "report.md", to_markdown(rows))
    if rows:
        try:
            plot(rows, out / "violation_rate.png")
        except ImportError:
            log("study: violation_rate.png skipped (matplotlib is missing: pip install -c "
                "constraints.txt -e '.[plot]')")
    n = len({r["trial"] for r in rows})
    log(f"study: {n} finished trials, {len(rows)} rows -> {out / 'study.csv'}, "
        f"{out / 'report.md'}")
    return rows
