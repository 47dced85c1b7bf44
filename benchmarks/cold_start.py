"""Cold and warm start times of every sp_gym env, unfiltered and with ``CBFSafetyFilter``.

Run from a checkout: ``python benchmarks/cold_start.py`` (``--envs sp_gym/Toy-v0`` for some,
``--repeat 2`` for several cold/warm pairs, ``--kernels 8`` for the slowest kernels of each cold
start, with ``--mode foreground``; ``--against-env SP_GYM_NUMBA_INLINE_COPIES=1`` for each cold
start timed against one with that variable set, alternating, and the ratio). Every measurement is a
fresh Python process that imports sp_gym, makes the env (wrapped in
``CBFSafetyFilter(method="qp")`` for the filtered rows), resets it and steps it once (**first
step**: seconds from the process's start), then waits until every kernel is compiled and steps
again on the machine code (**compiled**):

* **cold**: with an empty temporary cache directory (``SP_GYM_CACHE_DIR``): every kernel is
  compiled. In the default mode (``SP_GYM_COMPILE=background``, :mod:`sp_gym._background`) by
  a background process while the first steps run uncompiled; with ``--mode foreground`` before
  the first step;
* **warm**: a second process on the cache the cold one left: every kernel is loaded.

Per-kernel compile times (foreground mode only: in the background mode another process
compiles) come from numba's ``numba:compile`` events in the cold process:
``total`` includes the kernels compiled while compiling this one (its callees), ``self``
excludes them; inlined helpers (``inline="always"``) compile as part of their callers. The
machine's load changes wall times by tens of percent (more on a shared 2-core host): repeat,
compare ranges, and prefer the CPU times (``cpu``: the process's CPU seconds), which load
changes far less.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
ENVS = ("sp_gym/Toy-v0", "sp_gym/ArmMotor-v0", "sp_gym/PlantOptimizer-v0")


def child(env_id: str, filtered: bool) -> None:
    """Import, make, reset and step one env; print the phases' times and the compilations."""
    t0 = time.perf_counter()
    from numba.core import event

    compiles: list[dict[str, Any]] = []
    # [wall start, cpu start, wall in callees, cpu in callees] per compilation in progress
    stack: list[list[float]] = []

    class _Timer(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            stack.append([time.perf_counter(), time.process_time(), 0.0, 0.0])

        def on_end(self, ev: event.Event) -> None:
            start, cpu_start, inner, cpu_inner = stack.pop()
            total = time.perf_counter() - start
            cpu = time.process_time() - cpu_start
            if stack:
                stack[-1][2] += total
                stack[-1][3] += cpu
            disp = ev.data["dispatcher"]
            name = f"{disp.py_func.__module__}:{disp.py_func.__qualname__}"
            compiles.append({"kernel": name, "total": total, "self": total - inner,
                             "self_cpu": cpu - cpu_inner})

    event.register("numba:compile", _Timer())
    import gymnasium as gym
    import numpy as np

    import sp_gym

    t1 = time.perf_counter()
    env = gym.make(env_id)
    if filtered:
        from sp_gym.wrappers import CBFSafetyFilter

        if not env.unwrapped.supports_cbf_filter:
            print("RESULT " + json.dumps({"skipped": "this env's action is not the input"}))
            return

        env = CBFSafetyFilter(env, method="qp")
    t2 = time.perf_counter()
    env.reset(seed=0)
    t3 = time.perf_counter()
    env.step(np.zeros(env.action_space.shape))
    t4 = time.perf_counter()
    cpu = time.process_time()
    # background mode: until every kernel is compiled (by the background process) and the next
    # step runs the machine code (loaded from the cache)
    sp_gym.wait_for_kernels()
    env.step(np.zeros(env.action_space.shape))
    t5 = time.perf_counter()
    print("RESULT " + json.dumps({"import": t1 - t0, "make": t2 - t1, "reset": t3 - t2,
                                  "step": t4 - t3, "total": t4 - t0, "cpu": cpu,
                                  "compiled": t5 - t0, "compiles": compiles}))


def measure(env_id: str, filtered: bool, cache: str, mode: str,
            extra_env: dict[str, str] | None = None) -> dict[str, Any]:
    """One fresh process with ``SP_GYM_CACHE_DIR=cache`` and ``SP_GYM_COMPILE=mode`` (and
    ``extra_env``); its RESULT and wall time."""
    env = {**os.environ, **(extra_env or {}), "SP_GYM_CACHE_DIR": cache, "SP_GYM_COMPILE": mode,
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    cmd = [sys.executable, __file__, "--child", env_id] + (["--filtered"] if filtered else [])
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    line = next(s for s in proc.stdout.splitlines() if s.startswith("RESULT "))
    return {**json.loads(line[len("RESULT "):]), "wall": wall}


def _range(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:7.2f}"
    return f"{min(values):6.2f}-{max(values):.2f} (median {statistics.median(values):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", nargs="*", default=list(ENVS))
    ap.add_argument("--repeat", type=int, default=1, help="cold/warm pairs per row")
    ap.add_argument("--kernels", type=int, default=6, help="slowest kernels listed per row")
    ap.add_argument("--unfiltered-only", action="store_true")
    ap.add_argument("--mode", choices=("background", "foreground"), default="background",
                    help="SP_GYM_COMPILE of the measured processes (foreground: compile before "
                         "the first call, and per-kernel compile times)")
    ap.add_argument("--against-env", metavar="NAME=VALUE",
                    help="also time each cold start with this variable set (the baseline), "
                         "alternating with the plain one, and print the ratio of the medians "
                         "of their 'compiled' times (e.g. SP_GYM_NUMBA_INLINE_COPIES=1)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--filtered", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.filtered)
        return
    baseline_env: dict[str, str] | None = None
    if args.against_env:
        name, sep, value = args.against_env.partition("=")
        if not sep or not name:
            ap.error(f"--against-env {args.against_env!r}: expected NAME=VALUE")
        baseline_env = {name: value}
    rows = []
    ratios = []
    for env_id in args.envs:
        for filtered in (False,) if args.unfiltered_only else (False, True):
            label = env_id + (" + CBFSafetyFilter(qp)" if filtered else "")
            cold, warm, base = [], [], []
            for _ in range(args.repeat):
                if baseline_env is not None:
                    with tempfile.TemporaryDirectory(prefix="sp_gym_cold_") as cache:
                        base.append(measure(env_id, filtered, cache, args.mode, baseline_env))
                        if "skipped" in base[-1]:
                            cold.append(base[-1])
                            break
                with tempfile.TemporaryDirectory(prefix="sp_gym_cold_") as cache:
                    cold.append(measure(env_id, filtered, cache, args.mode))
                    if "skipped" in cold[-1]:
                        break
                    warm.append(measure(env_id, filtered, cache, args.mode))
            if "skipped" in cold[-1]:
                print(f"{label}: skipped ({cold[-1]['skipped']})", flush=True)
                continue
            rows.append((label, cold, warm))
            print(f"{label}: cold first step {_range([r['total'] for r in cold])} s "
                  f"(cpu {_range([r['cpu'] for r in cold])} s), compiled "
                  f"{_range([r['compiled'] for r in cold])} s; "
                  f"warm {_range([r['total'] for r in warm])} s "
                  f"(process {_range([r['wall'] for r in warm])} s)", flush=True)
            if base:
                ratio = (statistics.median(r["compiled"] for r in cold)
                         / statistics.median(r["compiled"] for r in base))
                ratios.append((label, base, cold, ratio))
                print(f"    baseline ({args.against_env}): compiled "
                      f"{_range([r['compiled'] for r in base])} s (cpu "
                      f"{_range([r['cpu'] for r in base])} s); ratio {ratio:.2f}")
            slowest = sorted(cold[-1]["compiles"], key=lambda c: -c["self"])[:args.kernels]
            for c in slowest:
                print(f"    {c['self']:7.2f} s self ({c['self_cpu']:6.2f} s cpu) "
                      f"{c['total']:7.2f} s total  {c['kernel']}")
    print(f"\nSP_GYM_COMPILE={args.mode}; times from the process's start\n")
    print("| env | cold: first step (s) | cold: compiled (s) | warm: first step (s) |")
    print("|---|---|---|---|")
    for label, cold, warm in rows:
        print(f"| {label} | {_range([r['total'] for r in cold])} | "
              f"{_range([r['compiled'] for r in cold])} | "
              f"{_range([r['total'] for r in warm])} |")
    if ratios:
        print(f"\ncold 'compiled' time against {args.against_env} (alternating, same run)\n")
        print("| env | baseline (s) | this (s) | ratio of medians |")
        print("|---|---|---|---|")
        for label, base, cold, ratio in ratios:
            print(f"| {label} | {_range([r['compiled'] for r in base])} | "
                  f"{_range([r['compiled'] for r in cold])} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
