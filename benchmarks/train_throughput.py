"""Training throughput: SB3 PPO on Pendulum-v1 against train.py's PPO on the arm, in one run.

    PYTHONPATH=. python benchmarks/train_throughput.py [--timesteps 20480] [--repeats 2] \
        [--n-envs 16] [--n-steps 128] [--against /tmp/base18]

Prints env steps per second of ``model.learn`` (wall clock, torch on 1 thread) for:

1. SB3 PPO on ``Pendulum-v1`` (``make_vec_env``: single envs + ``Monitor`` in a
   ``DummyVecEnv``) with the issue's hyperparameters: ``n_envs`` 4, ``n_steps`` 256,
   ``batch_size`` 256, 10 epochs, ``[64, 64]``;
2. ``sp-gym train`` on ``sp_gym/ArmMotor-v0`` through the ``qp`` filter with ``--vec dummy`` and
   the same ``n_envs`` / ``n_steps`` (its other hyperparameters, ``VecNormalize``, the safety
   penalty, its callbacks and logging; no evaluation nor checkpoints): the earlier default
   path, "today's train.py" of the issue;
3. the same with ``--vec native`` (the default path), the same ``n_envs`` and ``n_steps``:
   the like-for-like comparison with 1;
4. SB3 PPO on ``Pendulum-v1`` with ``--n-envs`` envs and ``--n-steps`` steps per env and
   update (default 16 and 128: 2048 samples per update);
5. ``sp-gym train`` (``--vec native``) with the arm's yaml (``sp_gym/training/hyperparams/
   ppo.yaml``) but those ``n_envs`` and ``n_steps``;
6. SB3 PPO on ``Pendulum-v1`` as 1, in ``VecNormalize`` (the arm's yaml normalises
   observations and rewards, as rl-zoo3's Pendulum-v1 hyperparameters do): run 3 against it
   compares the same SB3 stack on both envs;

and the ratios: each arm run against the Pendulum run with the same ``n_envs`` and against
run 2. ``--against TREE`` adds a run of ``TREE/train/train.py`` (a checkout of the tree the
issue measured, e.g. ``git worktree add /tmp/base18 8a2d49e``: single envs and seven Python
wrappers in a ``DummyVecEnv``, its own yaml: 4 envs x 256 steps) in a fresh process with
``PYTHONPATH=TREE``, in the same round robin, and a column of ratios against it (that tree
trains on its own yaml's starts, the arm rows here on the shipped yaml's, and the arm rows share
this process: for a like-for-like comparison, ``bash benchmarks/train_fresh.sh TREE`` runs
each configuration in a fresh process). All run in
this process, round robin ``--repeats`` times, and each reports its best (least disturbed) run,
so the ratios share the machine's conditions (on a shared machine, other load only slows runs
down).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]

import sp_gym.training.train as train_script  # noqa: E402
from sp_gym.training.common import load_hyperparams  # noqa: E402

ARM = "sp_gym/ArmMotor-v0"
PPO_KW = {"n_steps": 256, "batch_size": 256, "n_epochs": 10,
          "policy_kwargs": {"net_arch": [64, 64]}}
#: The issue's baseline: n_envs and n_steps of the arm's yaml before it was tuned for speed.
BASELINE = {"n_envs": 4, "n_steps": 256}


def pendulum(timesteps: int, n_envs: int, seed: int, n_steps: int = 256,
             normalize: bool = False) -> float:
    """Steps/s of SB3 PPO on Pendulum-v1 (``normalize``: in ``VecNormalize``, as the arm's
    yaml and rl-zoo3's Pendulum-v1 hyperparameters have it)."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    venv = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=seed)
    if normalize:
        venv = VecNormalize(venv, gamma=0.99)
    model = sb3.PPO("MlpPolicy", venv, seed=seed, verbose=0, **{**PPO_KW, "n_steps": n_steps})
    t0 = time.perf_counter()
    model.learn(timesteps)
    return timesteps / (time.perf_counter() - t0)


def arm(timesteps: int, vec: str, override: dict | None, seed: int, tmp: Path,
        tag: str = "") -> float:
    """Steps/s of ``train.py`` on the arm through ``qp`` (``model.learn``'s time, from the run's
    config.json), with the yaml's hyperparameters updated by ``override``."""
    hp = {**load_hyperparams("ppo", ARM), **(override or {})}
    name = f"{tag}{vec}_{hp['n_envs']}"
    hp_file = tmp / f"{name}.yaml"
    hp_file.write_text(yaml.safe_dump({ARM: hp}))
    out = tmp / name
    argv = ["--env", ARM, "--algo", "ppo", "--filter", "qp", "--eps", "0.005",
            "--seed", str(seed), "--timesteps", str(timesteps), "--out", str(out),
            "--hyperparams", str(hp_file), "--eval-freq", "0", "--checkpoint-freq", "0",
            "--threads", "1", "--no-progress-bar", "--vec", vec]
    with contextlib.redirect_stdout(io.StringIO()):
        rc = train_script.main(argv)
    if rc != 0:
        raise SystemExit(f"train.py {' '.join(argv)} failed with exit status {rc}")
    config = json.loads((out / "config.json").read_text())
    return int(config["num_timesteps"]) / float(config["train_seconds"])


def old_tree(timesteps: int, tree: Path, seed: int, tmp: Path, tag: str) -> float:
    """Steps/s of ``tree/train/train.py`` (the issue's "today's train.py") on the arm through
    ``qp`` with its own yaml, in a fresh process importing ``tree``'s sp_gym."""
    out = tmp / f"{tag}old"
    argv = [sys.executable, str(tree / "train" / "train.py"), "--env", ARM, "--algo", "ppo",
            "--filter", "qp", "--eps", "0.005", "--seed", str(seed), "--timesteps",
            str(timesteps), "--out", str(out), "--eval-freq", "0", "--checkpoint-freq", "0",
            "--threads", "1", "--no-progress-bar"]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, cwd=tmp)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    config = json.loads((out / "config.json").read_text())
    return int(config["num_timesteps"]) / float(config["train_seconds"])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timesteps", type=int, default=20_480)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=16, help="n_envs of runs 4 and 5")
    p.add_argument("--n-steps", type=int, default=128, help="n_steps of runs 4 and 5")
    p.add_argument("--repeats", type=int, default=2, help="round-robin runs of each (best)")
    p.add_argument("--against", type=Path, default=None,
                   help="a checkout of the issue's tree (8a2d49e) whose train/train.py to time")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    own = {"n_envs": args.n_envs, "n_steps": args.n_steps}
    t = args.timesteps
    with tempfile.TemporaryDirectory() as tmp:
        # warm-up: load the compiled kernels (and import everything) outside the timings
        arm(1024, "native", None, args.seed, Path(tmp), tag="warmup_")
        runs = [("SB3 PPO Pendulum-v1", BASELINE,
                 lambda r: pendulum(t, BASELINE["n_envs"], args.seed, BASELINE["n_steps"])),
                ("train.py ArmMotor-v0 qp --vec dummy", BASELINE,
                 lambda r: arm(t, "dummy", BASELINE, args.seed, Path(tmp), f"{r}_")),
                ("train.py ArmMotor-v0 qp --vec native", BASELINE,
                 lambda r: arm(t, "native", BASELINE, args.seed, Path(tmp), f"{r}_")),
                ("SB3 PPO Pendulum-v1", own,
                 lambda r: pendulum(t, own["n_envs"], args.seed, own["n_steps"])),
                ("train.py ArmMotor-v0 qp --vec native", own,
                 lambda r: arm(t, "native", own, args.seed, Path(tmp), f"{r}_own_")),
                ("SB3 PPO Pendulum-v1 VecNormalize", BASELINE,
                 lambda r: pendulum(t, BASELINE["n_envs"], args.seed, BASELINE["n_steps"],
                                    normalize=True))]
        if args.against is not None:
            tree = args.against.resolve()
            runs.append((f"{tree.name}/train/train.py (the issue's)", BASELINE,
                         lambda r: old_tree(t, tree, args.seed, Path(tmp), f"{r}_")))
        best = [0.0] * len(runs)
        for r in range(args.repeats):
            for k, (_, _, run) in enumerate(runs):
                best[k] = max(best[k], run(r))
    pend = {runs[0][1]["n_envs"]: best[0], runs[3][1]["n_envs"]: best[3]}
    dummy = best[1]
    old = best[6] if args.against is not None else None
    print(f"PPO batch 256, 10 epochs, [64, 64], torch 1 thread, {t} steps each, best of "
          f"{args.repeats}")
    print(f"{'run':40s} {'n_envs':>6s} {'n_steps':>7s} {'steps/s':>9s} {'vs Pendulum':>12s} "
          f"{'vs dummy':>9s}" + ("" if old is None else f" {'vs issue':>9s}"))
    for (name, kw, _), sps in zip(runs, best, strict=True):
        ratios = "" if name.startswith("SB3") else (
            f"{sps / pend[kw['n_envs']]:11.2f}x {sps / dummy:8.2f}x"
            + ("" if old is None else f" {sps / old:8.2f}x"))
        print(f"{name:40s} {kw['n_envs']:6d} {kw['n_steps']:7d} {sps:9.0f} {ratios}")
    # the arm's yaml normalises (VecNormalize); so does the Pendulum run in the last row
    print(f"train.py --vec native / Pendulum-v1 in VecNormalize, n_envs {BASELINE['n_envs']}: "
          f"{best[2] / best[5]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
