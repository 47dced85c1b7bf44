"""``sp-gym reproduce``: run the paper's experiments and write figures, CSVs and summary.json."""

from __future__ import annotations

import csv
import dataclasses
import functools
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
    """A tqdm bar when tqdm is installed and stderr is a terminal, else one line per item
    (stamped with the seconds since the start at which it happened, also for a line relayed
    from another process: ``when`` is its ``time.time()``)."""

    def __init__(self, total: int) -> None:
        self._bar = None
        try:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="run", file=sys.stderr,
                             disable=None, dynamic_ncols=True)
        except ImportError:
            pass
        self._t0 = time.time()

    def __call__(self, what: str, when: float | None = None) -> None:
        if self._bar is not None and not self._bar.disable:
            self._bar.set_description(what[:40])
            self._bar.update(1)
        else:
            t = (time.time() if when is None else when) - self._t0
            print(f"[{t:6.1f}s] {what}", file=sys.stderr, flush=True)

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


def default_workers() -> int:
    """The CPUs this process may run on (``os.sched_getaffinity`` where available)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def run(which: str = "all", out: str | Path = "reproduce_out", figures: bool = True,
        log: Callable[[str], None] = print, workers: int | None = None) -> dict[str, Any]:
    """Run the experiments; write ``out/summary.json``, one CSV per sweep and the figures.

    The sweeps (the toy, the arm under each of its three filters, the plant) and the arm's
    Theorem 1 constants run as separate jobs on ``workers`` processes (default:
    :func:`default_workers`; ``1`` runs them one after another in this process), and so does
    each figure, queued once the results it draws are in. Every job is deterministic, so the
    files do not depend on ``workers``.

    Kernels compile in the foreground (:func:`sp_gym._background.prefer_foreground`).
    Everything is written into a hidden temporary directory inside ``out`` first and moved into
    ``out`` (one rename per file, ``summary.json`` last) only once every experiment and figure
    has finished: a run interrupted or failed before then leaves ``out`` as it was (a new
    ``out`` is removed again), never new CSVs beside an old ``summary.json``.
    """
    names = EXPERIMENTS if which == "all" else (which,)
    for n in names:
        if n not in EXPERIMENTS:
            raise ValueError(f"unknown experiment {n!r}; choose from {EXPERIMENTS + ('all',)}")
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    from sp_gym._background import prefer_foreground

    prefer_foreground()  # every job needs the machine code from its first step, on every core
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # inside ``out``: the same file system, so the final moves are renames
    work = Path(tempfile.mkdtemp(prefix=".partial-", dir=out))
    try:
        summary = _run_into(names, which, out, work, figures, workers)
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


#: A job of :func:`run`: ``(experiment, the arm's filter, "constants" or None)``.
Job = tuple[str, str | None]
#: The jobs of each experiment.
_JOBS: dict[str, list[Job]] = {
    "toy": [("toy", None)],
    "arm": [("arm", "half_sontag"), ("arm", "qp"), ("arm", "softplus"), ("arm", "constants")],
    "optimizer": [("optimizer", None)],
}


#: The arm's gains and the sampling of C: one setting for its sweeps and for the constants that
#: certify the half_sontag sweep (computed in a job of their own).
_ARM_SETTINGS: dict[str, Any] = {"sigma": 0.1, "kp": 10.0, "kd": 4.0, "n_samples": 20000,
                                 "seed": 0}


def _lines(job: Job) -> int:
    """About how many progress lines ``job`` prints (the bar's total)."""
    return {"toy": 2 * (len(ex.TOY_EPS) + 12), "optimizer": len(ex.OPTIMIZER_EPS) + 12,
            "arm": 1 if job[1] == "constants" else len(ex.ARM_EPS) + 13}[job[0]]


@dataclasses.dataclass(frozen=True)
class _Dependent:
    """A job that needs the results of others: queued, with ``payload(results)`` built in the
    parent, once every job in ``needs`` has finished, for whichever process is free then."""

    job: Job
    needs: tuple[Job, ...]
    payload: Callable[[dict[Job, Any]], Any]


#: The figures: ``("figure", name)`` jobs (:class:`_Dependent`): the file, and the function of
#: :mod:`sp_gym.plotting` that draws it from ``payload``, the results of the jobs it needs.
_FIGURES: dict[str, tuple[str, str]] = {
    "toy": ("toy_phase_plane.png", "toy_phase_plane"),
    "arm": ("arm.png", "arm_figures"),
    "optimizer": ("optimizer.png", "optimizer_figure"),
    "margins": ("margins_vs_eps.png", "violation_summary"),
}


def _run_job(job: Job, work: str, progress: Callable[[str], None], payload: Any = None) -> Any:
    """One sweep (its result), the arm's Theorem 1 constants, or a figure (``("figure",
    name)``, drawn from ``payload``; returns ``None``)."""
    name, method = job
    path = Path(work)
    if name == "figure":
        from sp_gym import plotting

        file, draw = _FIGURES[str(method)]
        getattr(plotting, draw)(payload, path / file)
        return None
    if name == "toy":
        res: Any = ex.toy_experiment(progress=progress)
    elif name == "arm" and method == "constants":  # the half_sontag run's Theorem 1 constants
        progress("arm: Theorem 1 constants (sampling C)")
        return ex.arm_constants("half_sontag", **_ARM_SETTINGS)
    elif name == "arm":
        res = ex.arm_experiment(method=method or "half_sontag", certify=False,
                                progress=progress, **_ARM_SETTINGS)
    elif name == "optimizer":
        res = ex.optimizer_experiment(progress=progress)
    else:
        raise ValueError(f"unknown reproduce job {job!r}")
    return res


def _take_jobs(jobs: Any, results: Any, work: str) -> None:
    """A worker process: run jobs from ``jobs`` until its ``None``, reporting to ``results``
    (``("line", time, text)``, ``("done", job, result)``, ``("error", job, text)``, then
    ``("exit",)``). Ctrl-C is the parent's to handle (it terminates the workers)."""
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        while (item := jobs.get()) is not None:
            job, payload = item
            try:
                res = _run_job(job, work, lambda text: results.put(("line", time.time(), text)),
                               payload)
            except Exception as err:
                results.put(("error", job, f"{type(err).__name__}: {err}\n"
                             + "".join(traceback.format_exception(err))))
                return
            results.put(("done", job, res))
    finally:
        results.put(("exit",))


def _run_jobs(jobs: list[Job], work: Path, workers: int,
              progress: Callable[[str, float | None], None],
              dependent: tuple[_Dependent, ...] = ()) -> dict[Job, Any]:
    """Run ``jobs``, each exactly once, on this process and ``workers - 1`` spawned ones, and
    each of ``dependent`` once the jobs it needs have finished.

    This process takes the first job; then every process takes the next job from one queue when
    it is free (in ``jobs``' order, a dependent job behind those queued before its inputs were
    in), so a process compiling kernels for minutes on a cold cache never holds up the others,
    and the last figure is drawn by whichever process is free, not after the last sweep. This
    process relays the workers' progress lines whenever it reports its own and while it waits
    for jobs; a worker's failure stops the run with its traceback.
    """
    known = set(jobs)
    for dep in dependent:
        missing = [n for n in dep.needs if n not in known]
        if missing:
            raise ValueError(f"reproduce: job {dep.job} needs {missing}, which no job before "
                             "it produces")
        known.add(dep.job)
    n_workers = min(workers, len(jobs)) - 1
    if n_workers <= 0:
        results: dict[Job, Any] = {}
        for job in jobs:
            results[job] = _run_job(job, str(work), lambda t: progress(t, None))
        for dep in dependent:
            results[dep.job] = _run_job(dep.job, str(work), lambda t: progress(t, None),
                                        dep.payload(results))
        return results
    import multiprocessing as mp
    import queue as queue_mod

    ctx = mp.get_context("spawn")
    todo, inbox = ctx.Queue(), ctx.Queue()
    for job in jobs:
        todo.put((job, None))
    waiting = list(dependent)
    stopped = False
    results = {}
    exited = 0

    def release() -> None:
        """Queue the dependent jobs whose inputs are in; after the last, one stop per process
        (this one included), so that every job is taken before any stop."""
        nonlocal stopped
        for dep in list(waiting):
            if all(n in results for n in dep.needs):
                todo.put((dep.job, dep.payload(results)))
                waiting.remove(dep)
        if not waiting and not stopped:
            for _ in range(n_workers + 1):
                todo.put(None)
            stopped = True

    def handle(msg: tuple[Any, ...]) -> None:
        nonlocal exited
        if msg[0] == "line":
            progress(msg[2], msg[1])
        elif msg[0] == "done":
            results[msg[1]] = msg[2]
        elif msg[0] == "error":
            raise RuntimeError(f"sp-gym reproduce: job {msg[1]} failed in a worker:\n{msg[2]}")
        else:
            exited += 1

    def relay() -> None:
        while True:
            try:
                handle(inbox.get_nowait())
            except queue_mod.Empty:
                release()
                return

    def check_workers() -> None:
        dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
        if dead and inbox.empty():
            raise RuntimeError(
                f"sp-gym reproduce: a worker process died (exit code {dead[0]}) "
                f"before finishing; rerun with --workers 1 to run in one process")

    def mine(text: str) -> None:
        progress(text, None)
        relay()

    def take() -> Any:
        """The next job for this process (``None``: stop). While dependent jobs wait for
        results, only briefly at a time, relaying meanwhile: a worker blocked in ``get`` holds
        the queue's read lock, so a timed ``get`` here returns empty while that worker waits."""
        while not stopped:
            try:
                return todo.get(timeout=0.05)
            except queue_mod.Empty:
                relay()
                check_workers()
        return todo.get()  # every job and stop is queued

    procs = [ctx.Process(target=_take_jobs, args=(todo, inbox, str(work)),
                         daemon=True) for _ in range(n_workers)]
    try:
        release()
        item = todo.get()  # the first job is this process's: taken before any worker starts
        for proc in procs:
            proc.start()
        while item is not None:
            job, payload = item
            results[job] = _run_job(job, str(work), mine, payload)
            relay()
            item = take()
        while exited < n_workers:
            try:
                handle(inbox.get(timeout=0.2))
            except queue_mod.Empty:
                check_workers()
        relay()
        missing = [job for job in [*jobs, *(d.job for d in dependent)] if job not in results]
        if missing:  # e.g. a result that could not be sent back (pickled) from its worker
            raise RuntimeError(f"sp-gym reproduce: jobs {missing} finished in a worker without "
                               "a result; rerun with --workers 1 to run in one process")
        return results
    finally:
        for proc in procs:
            if proc.pid is None:  # not started: the run failed (or was interrupted) before
                continue
            if proc.is_alive():
                proc.terminate()
            proc.join()


def _run_into(names: tuple[str, ...], which: str, out: Path, work: Path, figures: bool,
              workers: int) -> dict[str, Any]:
    """The experiments of :func:`run`, written into ``work``; returns the summary."""
    # the arm's certified run (the longest) first, then the toy and the plant: on a cold cache
    # the first jobs on different workers compile different kernels; then the arm's constants
    # and its other two filters, which share its kernels
    order = [j for n in ("arm", "toy", "optimizer") if n in names for j in _JOBS[n][:1]]
    order += [j for j in _JOBS["arm"][:0:-1] if "arm" in names]
    # the figures after every sweep (queued once their inputs are in), on whichever process is
    # free: the one of each experiment from its first job, the margins figure from all of them
    # (the arm's certified by its constants)
    plots = [_Dependent(("figure", n), (_JOBS[n][0],),
                        functools.partial(_job_result, _JOBS[n][0]))
             for n in EXPERIMENTS if n in names]
    plots.append(_Dependent(("figure", "margins"),
                            tuple(j for n in names for j in _JOBS[n][:1])
                            + ((("arm", "constants"),) if "arm" in names else ()),
                            lambda res: {n: _first_result(res, n) for n in EXPERIMENTS
                                         if n in names}))
    bar = _Progress(sum(_lines(j) for j in order))
    t0 = time.perf_counter()
    try:
        results = _run_jobs(order, work, workers, bar, tuple(plots) if figures else ())
    finally:
        bar.close()
    summary: dict[str, Any] = {}
    if "toy" in names:
        toy = results[("toy", None)]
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
    if "arm" in names:
        arm = _first_result(results, "arm")
        summary["arm"] = _sweep_summary(arm)
        summary["arm"]["comparison"] = {}
        _write_csv(arm, work / "arm_half_sontag.csv")
        for m in ("qp", "softplus"):
            r = results[("arm", m)]
            s = _sweep_summary(r)
            summary["arm"]["comparison"][m] = {k: s[k] for k in (
                "eps", "min_margin", "safe", "critical_eps", "min_margin_constraint",
                "final_distance_to_target")}
            _write_csv(r, work / f"arm_{m}.csv")
    if "optimizer" in names:
        summary["optimizer"] = _sweep_summary(results[("optimizer", None)])
        _write_csv(results[("optimizer", None)], work / "optimizer.csv")
    summary["_meta"] = {"command": f"sp-gym reproduce {which} --out {out}",
                        "seconds": round(time.perf_counter() - t0, 2), "deterministic": True}
    (work / "summary.json").write_text(json.dumps(summary, indent=2, default=_finite) + "\n")
    return summary


def _job_result(job: Job, results: dict[Job, Any]) -> Any:
    return results[job]


def _first_result(results: dict[Job, Any], name: str) -> Any:
    """The result of experiment ``name``'s first job; the arm's certified by its constants."""
    if name == "arm":
        return ex.certified(results[("arm", "half_sontag")], results[("arm", "constants")])
    return results[_JOBS[name][0]]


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
