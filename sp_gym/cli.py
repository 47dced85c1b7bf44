"""The ``sp-gym`` command."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np


class UsageError(Exception):
    """Bad command-line input: printed as one line (no traceback), exit status 2."""


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def _rollout(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import sp_gym  # noqa: F401
    from sp_gym.envs.base import SlowFastEnv
    from sp_gym.registry import check_env_id, check_filter
    from sp_gym.wrappers import CBFSafetyFilter, SafetyMonitor

    env_id = check_env_id(args.env).id
    check_filter(env_id, args.filter)
    env = gym.make(env_id, eps=args.eps)
    if args.filter != "none":
        env = CBFSafetyFilter(env, method=args.filter)
    monitor = SafetyMonitor(env)
    monitor.reset(seed=args.seed)
    space = monitor.action_space
    assert isinstance(space, gym.spaces.Box), "sp_gym envs have Box action spaces"
    rng = np.random.default_rng(args.seed)
    for _ in range(args.steps):
        _, _, term, trunc, _ = monitor.step(rng.uniform(space.low, space.high))
        if term or trunc:
            break
    stats = monitor.episode_stats()
    base = monitor.unwrapped
    assert isinstance(base, SlowFastEnv), f"{env_id} is an sp_gym env"
    stats.update(env=args.env, eps=base.eps, filter=args.filter, seed=args.seed)
    print(json.dumps(stats, indent=2, default=float))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from sp_gym.reproduce import run

    run(args.experiment, args.out, figures=not args.no_figures, workers=args.workers)
    return 0


#: subcommands that are whole scripts of their own (the ``train`` extra): ``sp-gym NAME ARGS``
#: runs ``main(ARGS)`` of the module; name -> (module, help line).
_PASSTHROUGH = {
    "train": ("sp_gym.training.train", "train a nominal policy through the safety filter"),
    "evaluate": ("sp_gym.training.evaluate",
                 "evaluate a trained policy over eps, filtered and unfiltered"),
}


def _passthrough(name: str, argv: Sequence[str]) -> int:
    import importlib

    try:
        module = importlib.import_module(_PASSTHROUGH[name][0])
        return int(module.main(list(argv)))
    except ModuleNotFoundError as err:
        if err.name and err.name.split(".")[0] in ("stable_baselines3", "torch", "yaml"):
            print(f"sp-gym: error: sp-gym {name} needs the train extra ({err.name} is missing): "
                  "pip install -c constraints.txt -e '.[train]'", file=sys.stderr)
            return 2
        raise


def _study(args: argparse.Namespace) -> int:
    """``sp-gym study run`` / ``sp-gym study report`` (:mod:`sp_gym.study`)."""
    try:
        if args.study_command == "run":
            from sp_gym.study.runner import RayMissingError, main_run

            try:
                return main_run(args.study, args.out, args.address, args.max_concurrent,
                                args.max_failures)
            except RayMissingError as err:
                raise UsageError(str(err)) from None
        from sp_gym.study.report import write_report

        write_report(args.dir)
        return 0
    except ModuleNotFoundError as err:
        if err.name and err.name.split(".")[0] in ("stable_baselines3", "torch", "yaml"):
            raise UsageError(f"sp-gym study needs the train extra ({err.name} is missing): "
                             "pip install -c constraints.txt -e '.[train,distributed]'") from None
        raise


def _add_study_parser(sub: Any) -> None:
    """Add `study run` and `study report` to the subparsers `sub` (`add_subparsers()`)."""
    st = sub.add_parser("study", help="run a study (seeds x filters x eps) on Ray, or rebuild "
                                      "its report")
    ss = st.add_subparsers(dest="study_command", required=True)
    run = ss.add_parser("run", help="train and evaluate every trial of STUDY.yaml (resumes DIR)")
    run.add_argument("study", help="study yaml (e.g. studies/arm_filters.yaml)")
    run.add_argument("--out", required=True, help="study directory (resumed if it exists)")
    run.add_argument("--address", default=None,
                     help="join a Ray cluster: auto or ray://HOST:PORT (default: start a local "
                          "Ray inside the command)")
    run.add_argument("--max-concurrent", type=_positive_int, default=None,
                     help="most trials at once (default: the CPUs Ray has; a local Ray gets "
                          "this many CPUs)")
    run.add_argument("--max-failures", type=int, default=None,
                     help="retries of a trial whose worker dies (default: the study's "
                          "max_failures, 2)")
    run.set_defaults(func=_study)
    rep = ss.add_parser("report", help="rebuild study.csv, report.md and violation_rate.png "
                                       "from DIR's trial directories")
    rep.add_argument("dir", help="study directory")
    rep.set_defaults(func=_study)


def build_parser() -> argparse.ArgumentParser:
    from sp_gym import __version__

    parser = argparse.ArgumentParser(prog="sp-gym", description=__doc__)
    parser.add_argument("--version", action="version", version=f"sp-gym {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    ro = sub.add_parser("rollout",
                        help="run an env under random nominal actions and print a safety summary")
    ro.add_argument("--env", default="sp_gym/ArmMotor-v0")
    ro.add_argument("--eps", type=float, default=0.005)
    ro.add_argument("--filter", default="qp",
                    choices=["none", "qp", "half_sontag", "softplus", "osqp"])
    ro.add_argument("--steps", type=_positive_int, default=1000)
    ro.add_argument("--seed", type=int, default=0)
    ro.set_defaults(func=_rollout)
    rp = sub.add_parser("reproduce",
                        help="run the paper's experiments: figures, CSVs, summary.json")
    rp.add_argument("experiment", nargs="?", default="all",
                    choices=["all", "toy", "arm", "optimizer"])
    rp.add_argument("--out", default="reproduce_out",
                    help="output directory (default: reproduce_out)")
    rp.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rp.add_argument("--workers", type=_positive_int, default=None,
                    help="processes running the sweeps side by side (default: this machine's "
                    "CPUs; 1: one after another in this process); the results do not depend "
                    "on it")
    rp.set_defaults(func=_reproduce)
    _add_study_parser(sub)
    for name, (_, summary) in _PASSTHROUGH.items():
        sub.add_parser(name, add_help=False,
                       help=f"{summary} (sp-gym {name} --help: its arguments)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; bad input (an :class:`UsageError` or sp_gym's errors for an invalid
    parameter, action or argument) prints ``sp-gym: error: ...`` on one line and returns 2,
    like argparse. Anything else (a bug, a solver that cannot be set up) keeps its traceback."""
    from sp_gym._background import prefer_foreground
    from sp_gym.errors import InvalidActionError, InvalidParameterError, UnknownArgumentError

    prefer_foreground()  # batch commands need the machine code before their first step
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _PASSTHROUGH:
        return _passthrough(argv[0], argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (UsageError, InvalidParameterError, InvalidActionError, UnknownArgumentError) as err:
        print(f"sp-gym: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
