"""Per-seed summary of trained runs: one row per run directory, for ``docs/training/seeds.csv``.

    python benchmarks/recipe_seeds.py runs/s0 runs/s1 runs/s2 runs/s3 runs/s4 \
        --out docs/training/seeds.csv

Each run's model (``best_model.zip`` by default, as ``sp-gym evaluate``) is evaluated at one
``--eps`` on ``--episodes`` episodes through the run's filter, with the run's evaluation
``env_kwargs`` from its ``config.json`` (e.g. ``init_noise: 0.1``) and the seeds of
``sp-gym evaluate`` (episode ``k`` reset with ``--seed + k``), so the success rate, violations
and mean return agree with that script's ``eval.csv`` row. Beyond it the table gives the spread
of the per-episode returns (standard deviation, minimum, maximum), the worst margin, the run's
wall-clock training time (``train_seconds`` in ``config.json``) and the steps to the best model
(``best.json``) and the wall-clock seconds to it (``time/time_elapsed`` of the first
``progress.csv`` row at or past those steps); ``safe_swing_up`` is
``success_rate >= --min-success`` with 0 violations.

``--checkpoints`` also judges the run's checkpoints (``checkpoints/model_N_steps.zip`` with
their statistics, every 50k steps by default) in order, the same way, and reports the first
that is a safe swing-up (``first_safe_checkpoint``, steps) and the wall clock to it
(``seconds_to_first_safe``): when training had first produced a policy that passes, whether or
not the periodic evaluation kept it as the best.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sp_gym.evaluation import make_vector_env, rollout_episodes, wilson_interval
from sp_gym.training.common import atomic_write, env_kwargs, read_config, set_torch_threads
from sp_gym.training.evaluate import load_model, load_run

COLUMNS = ("run", "seed", "episodes", "success_rate", "violations", "violation_rate", "ci_low",
           "ci_high", "mean_return", "std_return", "min_return", "max_return",
           "worst_min_margin", "intervention_rate", "train_seconds", "num_timesteps",
           "best_timesteps", "seconds_to_best", "safe_swing_up")
#: with ``--checkpoints``
CHECKPOINT_COLUMNS = ("first_safe_checkpoint", "seconds_to_first_safe")


def episode_stats(run: Path, eps: float, episodes: int, seed: int, which: str,
                  checkpoint: Path | None = None) -> dict[str, Any]:
    """Per-episode returns, violations, margins and successes of ``run``'s policy at ``eps``
    (``checkpoint``: that saved model of the run instead of ``which``)."""
    if checkpoint is None:
        model, config, transform = load_run(run, which)
    else:
        config = read_config(run / "config.json")
        stats = checkpoint.with_name(checkpoint.name.replace("model_", "model_vecnormalize_")
                                     ).with_suffix(".pkl")
        model, transform = load_model(config, checkpoint, stats)
    args = config["args"]
    venv = make_vector_env(args["env"], [eps] * episodes, args["filter"], True,
                           **env_kwargs(config["hyperparams"]))
    ep = rollout_episodes(venv, lambda o: model.predict(o, deterministic=True)[0],
                          [seed + k for k in range(episodes)], transform)
    venv.close()
    return {"returns": ep["returns"], "violation": ep["violation"], "margin": ep["min_margin"],
            "success": ep["success"],
            "intervention_rate": float(ep["interventions"].sum() / max(ep["steps"].sum(), 1)),
            "config": config}


def seconds_to(run: Path, timesteps: int | None) -> float | None:
    """Training wall clock (``time/time_elapsed`` in ``progress.csv``) when the run had taken
    ``timesteps`` steps; ``None`` where the run has no such row."""
    path = run / "progress.csv"
    if timesteps is None or not path.exists():
        return None
    with path.open() as fh:
        for row in csv.DictReader(fh):
            steps, elapsed = row.get("time/total_timesteps"), row.get("time/time_elapsed")
            if steps and elapsed and int(float(steps)) >= timesteps:
                return float(elapsed)
    return None


def safe_swing_up(st: dict[str, Any], min_success: float) -> bool:
    """The judgement: a success rate of at least ``min_success`` and no violation."""
    return bool(st["success"].mean() >= min_success and not st["violation"].any())


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """``(steps, path)`` of the run's checkpoints, in step order."""
    found = []
    for path in (run / "checkpoints").glob("model_*_steps.zip"):
        middle = path.name[len("model_"):-len("_steps.zip")]
        if middle.isdigit():
            found.append((int(middle), path))
    return sorted(found)


def first_safe(run: Path, eps: float, episodes: int, seed: int,
               min_success: float) -> dict[str, Any]:
    """The first checkpoint of ``run`` that is a safe swing-up, and the wall clock to it."""
    for steps, path in checkpoints(run):
        st = episode_stats(run, eps, episodes, seed, "final", checkpoint=path)
        if safe_swing_up(st, min_success):
            return {"first_safe_checkpoint": steps, "seconds_to_first_safe": seconds_to(run, steps)}
    return {"first_safe_checkpoint": None, "seconds_to_first_safe": None}


def summary(run: Path, eps: float, episodes: int, seed: int, which: str,
            min_success: float) -> dict[str, Any]:
    """One row of the table (see the module docstring)."""
    st = episode_stats(run, eps, episodes, seed, which)
    config = st["config"]
    best = run / "best.json"
    v = int(st["violation"].sum())
    lo, hi = wilson_interval(v, episodes)
    success_rate = float(st["success"].mean())
    best_steps = int(json.loads(best.read_text())["timesteps"]) if best.exists() else None
    return {
        "run": str(run), "seed": config["args"]["seed"], "episodes": episodes,
        "success_rate": success_rate, "violations": v, "violation_rate": v / episodes,
        "ci_low": round(lo, 4), "ci_high": round(hi, 4),
        "mean_return": round(float(st["returns"].mean()), 2),
        "std_return": round(float(st["returns"].std()), 2),
        "min_return": round(float(st["returns"].min()), 2),
        "max_return": round(float(st["returns"].max()), 2),
        "worst_min_margin": float(st["margin"].min()),
        "intervention_rate": round(st["intervention_rate"], 4),
        "train_seconds": config.get("train_seconds"),
        "num_timesteps": config.get("num_timesteps"),
        "best_timesteps": best_steps, "seconds_to_best": seconds_to(run, best_steps),
        "safe_swing_up": safe_swing_up(st, min_success),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories written by sp-gym train")
    p.add_argument("--eps", type=float, default=0.005)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=10_000, help="as sp-gym evaluate's --seed")
    p.add_argument("--which", choices=("best", "final"), default="best")
    p.add_argument("--min-success", type=float, default=0.9)
    p.add_argument("--checkpoints", action="store_true",
                   help="also judge the checkpoints: the first safe one and the time to it")
    p.add_argument("--out", default=None, help="csv file (default: print only)")
    args = p.parse_args(argv)
    set_torch_threads(1)
    rows = [summary(Path(r), args.eps, args.episodes, args.seed, args.which, args.min_success)
            for r in args.runs]
    if args.checkpoints:
        for row in rows:
            row.update(first_safe(Path(row["run"]), args.eps, args.episodes, args.seed,
                                  args.min_success))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS + (CHECKPOINT_COLUMNS if args.checkpoints else ()))
    w.writeheader()
    w.writerows(rows)
    if args.out:
        atomic_write(Path(args.out), buf.getvalue())
    print(buf.getvalue(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
