"""Where ``sp-gym reproduce``'s time went, and what its two speed-ups give, as ratios.

Run from a checkout with a warm kernel cache: ``python benchmarks/reproduce_speed.py``.

* **Theorem 1's constants of the arm**: :func:`sp_gym.safety.composite.estimate_constants` with
  the compiled closed loop (``arm_feedback``) against the per-sample algorithm it replaced
  (:func:`per_sample_reference`: the allocating wrappers and a Python ``CBFFilter`` policy,
  one spectral norm per sample), on the same samples in this process. Both give the same
  suprema (to the 15th digit: the compiled filter rounds differently).
* **the whole command**: ``sp-gym reproduce --workers 1`` (one process, one job after another)
  against the default (``--workers`` = this machine's CPUs, this process taking jobs too),
  alternating fresh runs; wall-clock ratios. The output files are the same either way.
* with ``--against OTHER_TREE`` (a checkout of an older commit, e.g. ``git worktree add
  /tmp/old <rev>``): the default command from this tree against the same from ``OTHER_TREE``
  (through ``PYTHONPATH``), alternating fresh runs: wall-clock seconds, CPU seconds (all the
  command's processes: the work, steadier than the wall clock on a noisy host) and whether their
  ``summary.json`` agree (but for the command and the seconds). Kernel files unchanged between
  the two trees share the warm cache. With ``--jobs``: each sweep's and the constants' CPU
  seconds instead, every job in turn in one fresh process per tree (the figures left out).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sp_gym import experiments as ex
from sp_gym.safety.composite import estimate_constants
from sp_gym.safety.filters import CBFFilter
from sp_gym.systems import ArmSystem


def per_sample_reference(system: ArmSystem, policy, samples: np.ndarray,
                         fd_step: float = 1e-6) -> tuple[float, float, float, float]:
    """``(L_f, L_h, L_rs, L_zeq)`` as ``estimate_constants`` computed them before (no refine)."""
    n_x, n_z = system.n_x, system.n_z
    bmat = np.empty((n_x, n_z))
    lf, lh, lrs, lzeq = [], [], [], []
    for x in samples:
        system.kernels.slow_jac_z(x, system.p_kernel, bmat)
        lf.append(float(np.linalg.norm(bmat, 2)))
        lh.append(float(np.linalg.norm(system.barrier(x)[1])))
        lrs.append(float(np.linalg.norm(system.reduced(x, policy(x)))))
        jac = np.empty((n_z, n_x))
        for i in range(n_x):
            e = np.zeros(n_x)
            e[i] = fd_step
            jac[:, i] = (system.z_eq(x + e, policy(x + e))
                         - system.z_eq(x - e, policy(x - e))) / (2 * fd_step)
        lzeq.append(float(np.linalg.norm(jac, 2)))
    return max(lf), max(lh), max(lrs), max(lzeq)


def constants(n: int, repeats: int) -> None:
    arm = ArmSystem()
    samples = ex.sample_arm_safe_set(n, seed=0)
    flt = CBFFilter(arm, "half_sontag", sigma=0.1)
    target = np.array([math.pi, 0.0])

    def policy(x: np.ndarray) -> np.ndarray:
        return flt(x, arm.pd_voltage(x, target, 10.0, 4.0)).u

    fb = ex.arm_feedback()
    estimate_constants(arm, fb, samples[:10], arm.default_alpha, arm.default_eta)  # load
    old, new = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        ref = per_sample_reference(arm, policy, samples)
        old.append(time.perf_counter() - t)
        t = time.perf_counter()
        c = estimate_constants(arm, fb, samples, arm.default_alpha, arm.default_eta)
        new.append(time.perf_counter() - t)
    got = (c.L_f, c.L_h, c.L_rs, c.L_zeq)
    worst = max(abs(a - b) / abs(b) for a, b in zip(got, ref))
    print(f"arm constants over {n} samples (best of {repeats}): per-sample reference "
          f"{min(old):.2f} s, estimate_constants {min(new):.2f} s: ratio "
          f"{min(old) / min(new):.1f}x (largest relative difference {worst:.1e})")


def reproduce(repeats: int) -> None:
    cli = [sys.executable, "-m", "sp_gym.cli", "reproduce"]
    walls: dict[str, list[float]] = {"--workers 1": [], "default": []}
    for _ in range(repeats):
        for label in walls:
            with tempfile.TemporaryDirectory() as out:
                extra = label.split() if label != "default" else []
                t = time.perf_counter()
                subprocess.run([*cli, "--out", str(Path(out) / "r"), *extra], check=True,
                               capture_output=True)
                walls[label].append(time.perf_counter() - t)
    one, par = walls["--workers 1"], walls["default"]
    print(f"sp-gym reproduce (warm), {repeats} alternating runs each: --workers 1 "
          f"{min(one):.1f}-{max(one):.1f} s, default {min(par):.1f}-{max(par):.1f} s: ratio of "
          f"medians {statistics.median(one) / statistics.median(par):.2f}x")


def against(other: Path, repeats: int) -> None:
    trees = {"this tree": Path(__file__).resolve().parents[1], "other tree": other.resolve()}
    walls: dict[str, list[float]] = {label: [] for label in trees}
    cpus: dict[str, list[float]] = {label: [] for label in trees}
    summaries: dict[str, dict] = {}
    for _ in range(repeats):
        for label, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": str(tree)}
            with tempfile.TemporaryDirectory() as out:
                t, c = time.perf_counter(), _children_cpu()
                subprocess.run([sys.executable, "-m", "sp_gym.cli", "reproduce", "--out",
                                str(Path(out) / "r")], check=True, capture_output=True, env=env)
                walls[label].append(time.perf_counter() - t)
                cpus[label].append(_children_cpu() - c)
                summary = json.loads((Path(out) / "r" / "summary.json").read_text())
                summary.pop("_meta")
                summaries[label] = summary
    new, old = walls["this tree"], walls["other tree"]
    same = summaries["this tree"] == summaries["other tree"]
    print(f"sp-gym reproduce (warm), {repeats} alternating runs each: this tree "
          f"{', '.join(f'{w:.1f}' for w in new)} s, {other} {', '.join(f'{w:.1f}' for w in old)}"
          f" s: ratio of medians {statistics.median(new) / statistics.median(old):.2f}; "
          f"summaries {'identical' if same else 'DIFFER'}")
    # CPU seconds (user + system, every process of the command): the work done, which the
    # host's scheduling noise (two cores, steal time) moves far less than the wall clock
    cn, co = cpus["this tree"], cpus["other tree"]
    print(f"  CPU seconds: this tree {', '.join(f'{c:.1f}' for c in cn)}, {other} "
          f"{', '.join(f'{c:.1f}' for c in co)}: ratio of medians "
          f"{statistics.median(cn) / statistics.median(co):.2f}")


#: One process running every sweep and constants job of ``sp-gym reproduce`` one after another
#: (no figures): the CPU seconds of each, as one line of JSON.
_JOBS_SCRIPT = """
import json, time
from sp_gym import reproduce as r
out = {}
for job in [j for n in ("toy", "arm", "optimizer") for j in r._JOBS[n]]:
    t = time.process_time()
    r._run_job(job, ".", lambda text: None)
    out["/".join(str(p) for p in job if p is not None)] = time.process_time() - t
print(json.dumps(out))
"""


def jobs_against(other: Path, repeats: int) -> None:
    """Each reproduce job's CPU seconds, this tree against ``other``: alternating fresh
    processes, one job after another in each; medians and their ratio per job."""
    trees = {"this tree": Path(__file__).resolve().parents[1], "other tree": other.resolve()}
    cpu: dict[str, list[dict[str, float]]] = {label: [] for label in trees}
    for _ in range(repeats):
        for label, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": str(tree)}
            with tempfile.TemporaryDirectory() as work:
                res = subprocess.run([sys.executable, "-c", _JOBS_SCRIPT], check=True,
                                     capture_output=True, text=True, env=env, cwd=work)
            cpu[label].append(json.loads(res.stdout.strip().splitlines()[-1]))
    print(f"reproduce's jobs, CPU seconds, medians of {repeats} alternating processes each "
          f"(this tree / {other}):")
    totals = {label: [sum(run.values()) for run in runs] for label, runs in cpu.items()}
    for job in cpu["this tree"][0]:
        a = statistics.median(run[job] for run in cpu["this tree"])
        b = statistics.median(run[job] for run in cpu["other tree"])
        print(f"  {job:16s} {a:6.2f} / {b:6.2f}: ratio {a / b:.2f}")
    a, b = statistics.median(totals["this tree"]), statistics.median(totals["other tree"])
    print(f"  {'all':16s} {a:6.2f} / {b:6.2f}: ratio {a / b:.2f}")


def _children_cpu() -> float:
    """User + system CPU seconds of this process's finished children (and theirs)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip-reproduce", action="store_true")
    ap.add_argument("--against", type=Path, default=None, metavar="OTHER_TREE",
                    help="only time the default command against the same from OTHER_TREE")
    ap.add_argument("--jobs", action="store_true",
                    help="with --against: each job's CPU seconds instead of the whole command")
    args = ap.parse_args()
    if args.against is not None:
        (jobs_against if args.jobs else against)(args.against, args.repeats)
        return
    constants(args.samples, args.repeats)
    if not args.skip_reproduce:
        reproduce(args.repeats)


if __name__ == "__main__":
    main()
