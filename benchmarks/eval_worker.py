"""Wall clock of ``sp-gym train`` with its periodic evaluations in a worker process, against in
this process, on the arm's recipe, alternating, each run in a fresh process:

    PYTHONPATH=. python benchmarks/eval_worker.py [--timesteps 100000] [--rounds 2] [--seed 0]

Each round runs ``sp-gym train`` (the shipped PPO yaml, ``qp``, eps 0.005, evaluation every
25k steps on 5 episodes, no checkpoints) once with ``--eval-worker off`` and once with
``--eval-worker on``, in alternating order, and prints both ``train_seconds`` (``model.learn``'s
wall clock, from ``config.json``) and their ratio; the last column checks that the two runs'
``evaluations.npz`` and ``best.json`` are the same, bit for bit. Run it alone: the worker needs
the machine's second CPU, and a busy host shrinks the gain.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def train(out: Path, worker: str, timesteps: int, seed: int) -> float:
    argv = [sys.executable, "-m", "sp_gym.cli", "train", "--env", "sp_gym/ArmMotor-v0",
            "--algo", "ppo", "--filter", "qp", "--eps", "0.005", "--seed", str(seed),
            "--timesteps", str(timesteps), "--checkpoint-freq", "0", "--eval-freq", "25000",
            "--eval-episodes", "5", "--threads", "1", "--no-progress-bar",
            "--eval-worker", worker, "--out", str(out)]
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    config = json.loads((out / "config.json").read_text())
    assert config["eval_worker"] is (worker == "on"), config["eval_worker_reason"]
    return float(config["train_seconds"])


def same_evaluations(a: Path, b: Path) -> bool:
    ea, eb = np.load(a / "evaluations.npz"), np.load(b / "evaluations.npz")
    return (ea.files == eb.files and all(np.array_equal(ea[k], eb[k]) for k in ea.files)
            and (a / "best.json").read_text() == (b / "best.json").read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timesteps", type=int, default=100_000)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"sp-gym train, arm recipe, {args.timesteps} steps, evaluation every 25k steps")
    print(f"{'round':>5} {'in process [s]':>15} {'worker [s]':>11} {'ratio':>6}  same results")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = ("off", "on") if r % 2 == 0 else ("on", "off")
            seconds = {}
            for worker in order:
                seconds[worker] = train(Path(tmp) / f"{r}_{worker}", worker, args.timesteps,
                                        args.seed)
            same = same_evaluations(Path(tmp) / f"{r}_off", Path(tmp) / f"{r}_on")
            print(f"{r + 1:>5} {seconds['off']:>15.1f} {seconds['on']:>11.1f} "
                  f"{seconds['on'] / seconds['off']:>5.2f}x  {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
