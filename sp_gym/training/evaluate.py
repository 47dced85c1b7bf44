"""Evaluate a trained nominal policy over eps, filtered and unfiltered.

    sp-gym evaluate --model runs/arm_ppo_qp --eps-grid 0.001:0.035:10 --episodes 50

Writes ``eval.csv`` (atomically) and ``violation_rate.png`` into the run directory (or ``--out``)
and prints the table. The env, wrappers and observation normalisation are rebuilt from the run's
``config.json``; episode ``k`` of every ``eps`` uses seed ``--seed + k``. A run trained with
``normalize: true`` must have the model's statistics (``best_vecnormalize.pkl`` /
``vecnormalize.pkl``): without them it is an error, not an evaluation on raw observations. Bad
input prints one line ``evaluate.py: error: ...`` (exit 2).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sp_gym.errors import InvalidParameterError
from sp_gym.evaluation import FILTERS, make_env, parse_eps_grid, violation_rates
from sp_gym.registry import check_filter
from sp_gym.training.common import (
    MissingRunFileError,
    atomic_write,
    env_kwargs,
    read_config,
    run_cli,
    set_torch_threads,
)

COLUMNS = ("filter", "eps", "episodes", "violations", "violation_rate", "ci_low", "ci_high",
           "mean_return", "success_rate", "mean_min_margin", "worst_min_margin",
           "intervention_rate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="run directory written by train.py")
    p.add_argument("--eps-grid", default="0.001:0.035:10", help="start:stop:count or a comma list")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--filters", default=None,
                   help="comma list to compare (default: the training filter and 'none')")
    p.add_argument("--out", default=None, help="output directory (default: the run directory)")
    p.add_argument("--which", choices=("best", "final"), default="best",
                   help="best_model.zip (kept by train.py's periodic evaluation; the default "
                        "where it exists) or the final model.zip")
    p.add_argument("--no-plot", action="store_true")
    return p


def run_files(run: Path, which: str = "final") -> tuple[Path, Path]:
    """``(model, normalisation statistics)`` paths of ``which`` model of a run directory."""
    if which not in ("best", "final"):
        raise InvalidParameterError(f"which must be 'best' or 'final', got {which!r}")
    prefix = "best_" if which == "best" and (run / "best_model.zip").exists() else ""
    return run / f"{prefix}model.zip", run / f"{prefix}vecnormalize.pkl"


def load_run(run: Path, which: str = "final"):
    """``(model, config, obs_transform)`` of a run directory.

    ``which="best"`` loads ``best_model.zip`` with ``best_vecnormalize.pkl`` (falling back to
    the final model where the run kept no best one), ``"final"`` ``model.zip`` with
    ``vecnormalize.pkl``.
    """
    model_path, stats = run_files(run, which)
    cfg_path = run / "config.json"
    if not cfg_path.exists() or not model_path.exists():
        raise MissingRunFileError(f"{run} is not a finished run: need config.json and model.zip")
    config = read_config(cfg_path)
    if not isinstance(config.get("args"), dict) or not isinstance(config.get("hyperparams"), dict):
        raise InvalidParameterError(f"{cfg_path} lacks the 'args' and 'hyperparams' train.py "
                                    "writes")
    if config["hyperparams"].get("normalize") and not stats.exists():
        other = "--which final" if which == "best" and model_path.name.startswith("best_") else None
        raise MissingRunFileError(
            f"{stats} is missing: run {run} was trained with normalize: true (config.json) and "
            f"{model_path.name} needs its observation statistics; restore the file"
            + (f" or evaluate the final model ({other})" if other else ""))
    model, transform = load_model(config, model_path, stats)
    return model, config, transform


def load_model(config: dict[str, Any], model_path: Path, stats: Path) -> tuple[Any, Any]:
    """``(model, obs_transform)`` of one saved model of a run (``config``: its config.json),
    e.g. a checkpoint ``checkpoints/model_N_steps.zip`` with
    ``checkpoints/model_vecnormalize_N_steps.pkl``; ``stats`` is read only where the run
    normalised observations."""
    import stable_baselines3 as sb3

    algo = config["args"]["algo"]
    cls: Any = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]
    model = cls.load(str(model_path), device="cpu")
    transform = None
    if config["hyperparams"].get("normalize"):
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        args = config["args"]
        dummy = DummyVecEnv([lambda: make_env(args["env"], args["eps"] or None, args["filter"],
                                              **env_kwargs(config["hyperparams"]))])
        from sp_gym.sb3 import lean_vec_normalize

        vn = lean_vec_normalize(VecNormalize.load(str(stats), dummy))
        vn.training = False
        transform = vn.normalize_obs
    return model, transform


def table(rows: list[dict]) -> str:
    head = ("| filter | eps | violation rate [95% CI] | success | mean return | worst margin "
            "| interventions |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['filter']} | {r['eps']:.4g} | {r['violation_rate']:.2f} "
                     f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] | {r['success_rate']:.2f} | "
                     f"{r['mean_return']:.1f} | {r['worst_min_margin']:.4f} | "
                     f"{r['intervention_rate']:.3f} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for f in dict.fromkeys(r["filter"] for r in rows):
        rs = [r for r in rows if r["filter"] == f]
        e = [r["eps"] for r in rs]
        v = [r["violation_rate"] for r in rs]
        err = [[r["violation_rate"] - r["ci_low"] for r in rs],
               [r["ci_high"] - r["violation_rate"] for r in rs]]
        ax.errorbar(e, v, yerr=err, marker="o", capsize=3, label=f"filter={f}")
    ax.set_xlabel("eps")
    ax.set_ylabel("violation rate (Wilson 95%)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: bad input prints one line ``evaluate.py: error: ...`` and returns 2."""
    return run_cli("evaluate.py", evaluate, argv)


def evaluate(argv: Sequence[str] | None = None) -> int:
    """Evaluate (see the module docstring); raises :class:`sp_gym.errors.SPGymError` on bad
    input."""
    args = build_parser().parse_args(argv)
    grid = parse_eps_grid(args.eps_grid)
    if args.episodes < 1:
        raise InvalidParameterError(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        raise InvalidParameterError(f"--seed must be >= 0, got {args.seed}")
    filters = args.filters.split(",") if args.filters else None
    for f in filters or ():
        if f not in FILTERS:
            raise InvalidParameterError(f"unknown filter {f!r}; choose from {FILTERS}")
    run = Path(args.model)
    set_torch_threads(1)
    model, config, transform = load_run(run, args.which)
    targs = config["args"]
    filters = filters or list(dict.fromkeys([targs["filter"], "none"]))
    for f in filters:
        check_filter(targs["env"], f, "--filters")
    print(f"evaluating {run_files(run, args.which)[0]}")
    rows = []
    for f in filters:
        for r in violation_rates(model, targs["env"], grid, args.episodes, args.seed, filter=f,
                                 obs_transform=transform, **env_kwargs(config["hyperparams"])):
            rows.append({"filter": f, **r})
    out = Path(args.out) if args.out else run
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows({k: r[k] for k in COLUMNS} for r in rows)
    atomic_write(out / "eval.csv", buf.getvalue())
    if not args.no_plot:
        plot(rows, out / "violation_rate.png")
    print(table(rows))
    print(f"wrote {out / 'eval.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
