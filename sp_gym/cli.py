"""The ``sp-gym`` command."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import numpy as np


def _rollout(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import sp_gym  # noqa: F401
    from sp_gym.wrappers import CBFSafetyFilter, SafetyMonitor

    env = gym.make(args.env, eps=args.eps)
    if args.filter != "none":
        env = CBFSafetyFilter(env, method=args.filter)
    env = SafetyMonitor(env)
    base = env.unwrapped
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    info: dict = {}
    for _ in range(args.steps):
        action = rng.uniform(env.action_space.low, env.action_space.high)
        _, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    stats = env.episode_stats()  # type: ignore[attr-defined]
    stats.update(env=args.env, eps=base.eps, filter=args.filter, seed=args.seed)
    print(json.dumps(stats, indent=2, default=float))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from sp_gym.reproduce import run

    run(args.experiment, args.out, figures=not args.no_figures)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sp-gym", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    ro = sub.add_parser("rollout", help="run an env under random nominal actions and print a safety summary")
    ro.add_argument("--env", default="sp_gym/ArmMotor-v0")
    ro.add_argument("--eps", type=float, default=0.005)
    ro.add_argument("--filter", default="qp", choices=["none", "qp", "half_sontag", "softplus", "osqp"])
    ro.add_argument("--steps", type=int, default=1000)
    ro.add_argument("--seed", type=int, default=0)
    ro.set_defaults(func=_rollout)
    rp = sub.add_parser("reproduce", help="run the paper's experiments: figures, CSVs, summary.json")
    rp.add_argument("experiment", nargs="?", default="all", choices=["all", "toy", "arm", "optimizer"])
    rp.add_argument("--out", default="reproduce_out", help="output directory (default: reproduce_out)")
    rp.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rp.set_defaults(func=_reproduce)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
