"""Ray's per-trial overhead in ``sp-gym study``: one trial's training alone vs in a Ray task.

    PYTHONPATH=. python benchmarks/study_overhead.py [--steps 20000] [--repeats 2]

Trains the same run (``sp_gym/ArmMotor-v0``, PPO with the shipped hyperparameters, filter qp,
``eps = 0.005``, no periodic evaluation) alternately (a) as ``sp-gym train`` in a fresh
subprocess, the way a user runs it, and (b) as a Ray task on a local Ray with one CPU, the way
``sp-gym study run`` runs a trial's training (``sp_gym.training.train.run`` in the worker). Prints
per repeat the training throughput (steps / the seconds ``model.learn`` took, from
``config.json``) and the wall time of the whole run (process start or task round trip included),
then the medians' ratios Ray / alone, and the one-off ``ray.init`` time. On a shared machine run
it when nothing else is running, or compare only ratios from one invocation.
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


def train_argv(out: Path, steps: int) -> list[str]:
    """``sp-gym train``'s arguments of the benchmark run."""
    return ["--env", "sp_gym/ArmMotor-v0", "--algo", "ppo", "--eps", "0.005", "--filter", "qp",
            "--timesteps", str(steps), "--seed", "0", "--out", str(out),
            "--checkpoint-freq", "10000", "--eval-freq", "0", "--threads", "1",
            "--no-progress-bar", "--overwrite"]


def ray_train(argv: list[str]) -> None:
    """The Ray task: the trial's training call (output discarded, as a trial logs to a file)."""
    import contextlib
    import io

    from sp_gym.training import train

    with contextlib.redirect_stdout(io.StringIO()):
        train.run(argv)


def throughput(out: Path) -> float:
    """Steps per second of ``model.learn`` in a finished run directory."""
    cfg = json.loads((out / "config.json").read_text())
    return float(cfg["num_timesteps"]) / float(cfg["train_seconds"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args(argv)
    import ray

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    t0 = time.perf_counter()
    ray.init(num_cpus=1, include_dashboard=False, configure_logging=False,
             log_to_driver=False)
    init_s = time.perf_counter() - t0
    task = ray.remote(ray_train).options(num_cpus=1, max_retries=0)
    res: dict[str, dict[str, list[float]]] = {k: {"sps": [], "wall": []}
                                              for k in ("alone", "ray")}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for kind in ("alone", "ray"):
                out = Path(tmp) / f"{kind}{i}"
                t0 = time.perf_counter()
                if kind == "alone":
                    subprocess.run([sys.executable, "-m", "sp_gym.cli", "train",
                                    *train_argv(out, args.steps)], check=True, env=env,
                                   stdout=subprocess.DEVNULL)
                else:
                    ray.get(task.remote(train_argv(out, args.steps)))
                wall = time.perf_counter() - t0
                res[kind]["sps"].append(throughput(out))
                res[kind]["wall"].append(wall)
                print(f"repeat {i} {kind:5s}: {res[kind]['sps'][-1]:8.0f} steps/s in "
                      f"model.learn, {wall:6.1f} s wall", flush=True)
    ray.shutdown()
    med: dict[str, Any] = {k: {m: statistics.median(v) for m, v in d.items()}
                           for k, d in res.items()}
    print(f"ray.init (once per study): {init_s:.1f} s")
    print(f"training throughput ratio ray / alone: {med['ray']['sps'] / med['alone']['sps']:.3f}"
          f" (median {med['ray']['sps']:.0f} vs {med['alone']['sps']:.0f} steps/s)")
    print(f"wall time ratio ray / alone: {med['ray']['wall'] / med['alone']['wall']:.3f} "
          f"(median {med['ray']['wall']:.1f} vs {med['alone']['wall']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
