"""Train a nominal policy through the reduced-order safety filter (stable-baselines3).

    sp-gym train --env sp_gym/ArmMotor-v0 --algo ppo --eps 0.005 --filter qp \
        --timesteps 400000 --seed 0 --out runs/arm_ppo_qp

Writes into ``--out``: ``model.zip``, ``config.json`` (the exact arguments and hyperparameters),
``vecnormalize.pkl`` (observation/reward normalisation, when used), ``checkpoints/`` (every
``--checkpoint-freq`` steps, model + normalisation + replay buffer for off-policy algorithms;
0: no checkpoints), ``progress.csv`` and TensorBoard logs. A non-empty ``--out`` is refused
unless ``--overwrite`` (delete that run's files first) or ``--resume`` (continue from the newest
checkpoint; refused where ``--env``, ``--algo``, ``--filter``, ``--eps``, ``--eps-dist``,
``--seed`` or the hyperparameters differ from the run's ``config.json``). On ``--resume`` the
earlier ``progress.csv`` is moved aside whole as ``progress.csv.1`` (``.2``, ... on later
resumes; its rows after the checkpoint's step are those of the interrupted, redone stretch) and
``progress.csv`` starts again at the checkpoint. Every argument is checked before anything in
``--out`` is written or deleted; bad input prints one line ``train.py: error: ...`` (exit 2).
Every ``--eval-freq`` steps the deterministic policy is evaluated on ``--eval-episodes``
episodes of a separate env (SB3's ``EvalCallback``; the shaped training reward, penalties
included); the best one is kept as ``best_model.zip`` + ``best_vecnormalize.pkl`` (``best.json``
says when; every evaluation is kept in ``evaluations.npz``, which ``--resume`` extends), which
``evaluate.py`` loads by default. PPO's deterministic policy can get worse late
in training (on the arm it drifts back to leaning on the filter), so the best is what to evaluate.
With ``--eval-worker auto`` (the default) the evaluations run in a worker process forked at the
start of training, on the machine's second CPU, while training goes on: the same files, bit for
bit, as ``--eval-worker off`` (in this process), recorded under each evaluation's own step when
its result arrives (:class:`~sp_gym.training.callbacks.ResumableEvalCallback`). ``auto``
evaluates in this process off Linux, where there is one CPU, torch runs more than one thread or
the process is a Ray worker (a study's trial); ``config.json`` records which (``eval_worker``)
and why.

The training envs run on one native vector env (``--vec native``, the default: one compiled
call steps every env, :mod:`sp_gym.sb3`; one ``monitor/native.monitor.csv`` for all envs) or
as single envs in SB3's ``DummyVecEnv`` (``--vec dummy``: one ``monitor/<rank>.monitor.csv``
per env). Both build the same wrappers and, with the same seeds, give the same transitions;
``--eps-dist`` (a per-episode ``eps``) needs ``--vec dummy`` and is what it defaults to there.
The evaluation env is one single env in a ``DummyVecEnv`` under either ``--vec`` (for one env
the faster stack, with the same transitions). PPO trains as
:class:`~sp_gym.training.lean_ppo.LeanPPO`: SB3's PPO with a leaner policy call in its
rollouts, the same run bit for bit (``model.zip`` is a PPO zip).

rl-zoo3 users get the same wrapper stack (filter, monitor, rescaling, penalty; SB3's Monitor
outermost) and algorithm keywords from the files in :mod:`sp_gym.training.zoo`
(``python -m rl_zoo3.train ... --conf-file "$(python -m sp_gym.training.zoo ppo)"``), on single
envs in a ``DummyVecEnv``.

Per-env yaml keys beyond SB3's own: ``n_envs``, ``normalize`` (VecNormalize), ``env_kwargs``
(keywords for ``gym.make``), ``train_env_kwargs`` (the same, for the training envs only: not
the periodic evaluation nor ``evaluate.py``, e.g. a wider start distribution),
``train_eps_factors: [lo, hi]`` (the training envs' ``eps`` log-spaced from ``lo`` to ``hi``
times ``--eps``, one per env; the evaluation stays at ``--eps``; see :func:`train_eps`),
``intervention_penalty`` and ``violation_penalty``
(:class:`sp_gym.wrappers.SafetyPenalty`, training reward only: SB3's Monitor, hence
``rollout/ep_rew_mean``, sees the shaped reward; ``evaluate.py`` reports the task reward),
``action_noise_std`` (TD3), and
``lin_<value>`` schedules for ``learning_rate`` / ``clip_range``, and ``eval_freq`` (the default
of ``--eval-freq`` for that env: a recipe whose policy improves and collapses within
``100_000`` steps needs the periodic evaluation more often to keep its best policy).

The shipped PPO recipe for ``sp_gym/ArmMotor-v0`` trains on a mixture of start distributions
(``train_env_kwargs: wide_start_prob``, see :class:`sp_gym.envs.ArmMotorEnv`): half of the
training episodes start near hanging, as the task does, the other half anywhere in the safe
part of the swing, which shows the learner the target; the training envs also pay a 5x target
bonus (``train_env_kwargs: target_bonus``), so that policies do not park short of the target,
and each training env runs at its own ``eps`` from 0.4x to 4x ``--eps`` (``train_eps_factors``),
so that leaning on the filter, which the motors' lag turns into violations, costs in training.
The periodic evaluation (and ``evaluate.py``) use the task's env, ``env_kwargs`` alone (the
hanging start with ``init_noise`` 0.1 rad, the task's bonus); ``eval_freq: 25000`` keeps the
best of its policies. Per-seed results: ``docs/training/seeds.csv``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sp_gym.errors import InvalidParameterError
from sp_gym.evaluation import FILTERS, make_env
from sp_gym.registry import check_filter
from sp_gym.training.common import (
    ALGOS,
    NON_ALGO_KEYS,
    check_eps,
    env_kwargs,
    load_hyperparams,
    read_config,
    run_cli,
    seed_everything,
    set_torch_threads,
    write_json,
)
from sp_gym.wrappers import MONITOR_INFO_KEYS, SafetyPenalty, parse_eps_dist


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="sp_gym/ArmMotor-v0")
    p.add_argument("--algo", default="ppo", choices=ALGOS)
    p.add_argument("--eps", type=float, default=0.005,
                   help="timescale parameter of the evaluation and of the training envs (these "
                        "log-spaced around it where the yaml has train_eps_factors)")
    p.add_argument("--eps-dist", default=None,
                   help="draw eps per episode, e.g. loguniform:1e-3:3e-2 (overrides --eps)")
    p.add_argument("--filter", default="qp", choices=FILTERS)
    p.add_argument("--timesteps", type=int, default=400_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--hyperparams", default=None,
                   help="yaml file (default: the hyperparams/ALGO.yaml shipped in sp_gym.training)")
    p.add_argument("--checkpoint-freq", type=int, default=50_000,
                   help="env steps between checkpoints (0: none)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: faster on 2 cores)")
    p.add_argument("--eval-freq", type=int, default=None,
                   help="env steps between evaluations of the deterministic policy (0: none); "
                        "the best one is kept as best_model.zip (default: the yaml's "
                        f"eval_freq, else {DEFAULT_EVAL_FREQ})")
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    p.add_argument("--eval-worker", default="auto", choices=EVAL_WORKER_MODES,
                   help="run the periodic evaluations in a forked worker process while training "
                        "goes on (the same results; on: always, off: in this process, auto "
                        "(default): on Linux, where the machine has a second CPU, torch one "
                        "thread and the process is not a Ray worker)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the newest checkpoint in --out (same --env, --algo, "
                        "--filter, --eps, --eps-dist, --seed and hyperparameters as config.json)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (its models, checkpoints and logs are "
                        "deleted); without it (or --resume) a non-empty --out is refused")
    p.add_argument("--vec", default=None, choices=VEC_MODES,
                   help="native: one compiled vector env for all training envs (default; "
                        "--eps-dist needs dummy, the default then); dummy: single envs in "
                        "SB3's DummyVecEnv")
    p.add_argument("--no-progress-bar", action="store_true")
    return p


#: ``--eval-worker`` choices (:class:`sp_gym.training.callbacks.ResumableEvalCallback`).
EVAL_WORKER_MODES = ("auto", "on", "off")


def resolve_eval_worker(args: argparse.Namespace) -> tuple[bool, str]:
    """Whether the periodic evaluations run in a worker process, and why (``--eval-worker``;
    after :func:`set_torch_threads`, which ``auto`` reads)."""
    from sp_gym.training.callbacks import eval_worker_available

    if args.eval_freq == 0:
        return False, "no periodic evaluation"
    if args.eval_worker == "off":
        return False, "--eval-worker off"
    ok, why = eval_worker_available()
    if args.eval_worker == "on" and why == "this platform cannot fork":
        raise InvalidParameterError(
            "--eval-worker on needs os.fork, which this platform lacks; use --eval-worker off")
    if args.eval_worker == "on":
        return True, "--eval-worker on"
    return ok, why


#: ``--eval-freq`` where neither the command line nor the yaml's ``eval_freq`` gives one.
DEFAULT_EVAL_FREQ = 100_000


def resolve_eval_freq(eval_freq: int | None, hp: dict[str, Any]) -> int:
    """Steps between periodic evaluations: ``--eval-freq`` where given, else the yaml's
    ``eval_freq``, else :data:`DEFAULT_EVAL_FREQ`; an integer >= 0 (0: no evaluations)."""
    source, value = ("--eval-freq", eval_freq) if eval_freq is not None else (
        ("eval_freq (yaml)", hp["eval_freq"]) if "eval_freq" in hp
        else ("--eval-freq", DEFAULT_EVAL_FREQ))
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InvalidParameterError(
            f"{source} must be an integer >= 0 (env steps between evaluations; 0: none), "
            f"got {value!r}")
    return int(value)


#: ``--vec`` choices: sp_gym's native vector env (:mod:`sp_gym.sb3`) or SB3's DummyVecEnv.
VEC_MODES = ("native", "dummy")


def resolve_vec(args: argparse.Namespace) -> str:
    """``--vec``, defaulting to ``native`` (``dummy`` with ``--eps-dist``, which draws ``eps``
    per episode: the native vector env keeps one ``eps`` per env)."""
    if args.vec is None:
        return "dummy" if args.eps_dist else "native"
    if args.vec == "native" and args.eps_dist:
        raise InvalidParameterError(
            f"--vec native does not support --eps-dist {args.eps_dist} (the native vector env "
            "keeps one eps per env); use --vec dummy, or a fixed --eps")
    return str(args.vec)


#: Seed offset of the evaluation env (its episodes never coincide with training's or evaluate.py's).
EVAL_SEED_OFFSET = 500_000


def train_eps(args: argparse.Namespace, hp: dict[str, Any]) -> list[float] | None:
    """The training envs' ``eps`` under the yaml's ``train_eps_factors: [lo, hi]``: log-spaced
    from ``lo * --eps`` to ``hi * --eps`` over the ``n_envs`` envs (env ``i`` keeps its
    value; one env: ``lo * --eps``). ``None`` without the key, and with ``--eps-dist`` (which
    draws the training ``eps`` itself). The periodic evaluation and ``evaluate.py`` stay at
    ``--eps``."""
    factors = hp.get("train_eps_factors")
    if factors is None or args.eps_dist:
        return None
    try:
        lo, hi = (float(f) for f in factors)
    except (TypeError, ValueError):
        raise InvalidParameterError(
            f"train_eps_factors must be two numbers [lo, hi] (e.g. [0.4, 4.0]), got "
            f"{factors!r}") from None
    if not (0.0 < lo <= hi < math.inf):
        raise InvalidParameterError(
            f"train_eps_factors needs 0 < lo <= hi (finite), got [{lo}, {hi}]")
    n = int(hp.get("n_envs", 1))
    if args.eps == 0.0:  # the reduced model: a spread of zero is zero
        return [0.0] * n
    return [float(e) for e in np.geomspace(lo * args.eps, hi * args.eps, n)]


def make_vec_env(args: argparse.Namespace, hp: dict[str, Any], out: Path,
                 training: bool = True) -> Any:
    """The training envs (``n_envs`` of them, Monitor logs in ``out/monitor``): a native vector
    env (:func:`sp_gym.sb3.make_sb3_vec_env`) or a ``DummyVecEnv`` of single envs by
    ``args.vec`` (the same wrappers, seeds and transitions either way). With ``training=False``
    the one evaluation env (no log file, seeds offset by ``EVAL_SEED_OFFSET``), always a
    ``DummyVecEnv``: for one env the single-env stack steps in about half the native vector
    env's time (``benchmarks/eval_speed.py``), with the same numbers."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    filtered = args.filter != "none"
    penalty = {"intervention": float(hp.get("intervention_penalty", 0.0)) if filtered else 0.0,
               "violation": float(hp.get("violation_penalty", 0.0))}
    n_envs = int(hp.get("n_envs", 1)) if training else 1
    spread = train_eps(args, hp) if training else None
    if training and resolve_vec(args) == "native":
        from sp_gym.sb3 import make_sb3_vec_env

        kwargs = {**env_kwargs(hp), **env_kwargs(hp, "train_env_kwargs")}
        (out / "monitor").mkdir(parents=True, exist_ok=True)
        return make_sb3_vec_env(
            args.env, n_envs, eps=None if args.eps_dist else (spread or args.eps),
            filter=args.filter,
            rescale=True, intervention_penalty=penalty["intervention"],
            violation_penalty=penalty["violation"],
            seed=[args.seed + 1000 * r for r in range(n_envs)],
            monitor_file=str(out / "monitor" / "native"),
            # (nothing in training reads per-step info keys: SB3, VecNormalize and
            # SafetyStatsCallback read those of episode ends)
            override_existing=not args.resume, per_step_info=False, **kwargs)

    def factory(rank: int) -> Any:
        def _make() -> Any:
            kwargs = {**env_kwargs(hp), **(env_kwargs(hp, "train_env_kwargs") if training else {})}
            eps = None if args.eps_dist else (args.eps if spread is None else spread[rank])
            env = make_env(args.env, eps, args.filter, rescale=True, eps_dist=args.eps_dist,
                           **kwargs)
            if any(penalty.values()):
                env = SafetyPenalty(env, **penalty)
            # on --resume, append to the episode logs instead of truncating them
            env = Monitor(env, str(out / "monitor" / f"{rank}") if training else None,
                          info_keywords=MONITOR_INFO_KEYS, override_existing=not args.resume)
            env.reset(seed=args.seed + 1000 * rank + (0 if training else EVAL_SEED_OFFSET))
            return env
        return _make

    (out / "monitor").mkdir(parents=True, exist_ok=True)
    return DummyVecEnv([factory(r) for r in range(n_envs)])


def algo_class(algo: str) -> Any:
    """The SB3 class that trains ``algo``: :class:`~sp_gym.training.lean_ppo.LeanPPO` for PPO
    (SB3's PPO, the same run bit for bit with a leaner rollout; its zips are PPO zips), SB3's
    SAC and TD3."""
    import stable_baselines3 as sb3

    from sp_gym.training.lean_ppo import LeanPPO

    return {"ppo": LeanPPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]


def build_model(args: argparse.Namespace, hp: dict[str, Any], venv: Any, out: Path) -> Any:
    from stable_baselines3.common.noise import NormalActionNoise

    kwargs = {k: v for k, v in hp.items() if k not in NON_ALGO_KEYS}
    for key in ("learning_rate", "clip_range"):
        if isinstance(kwargs.get(key), str):
            kwargs[key] = parse_schedule(key, kwargs[key])
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"dict": dict})  # noqa: S307
    if "action_noise_std" in hp:
        n = venv.action_space.shape[0]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n),
                                                   float(hp["action_noise_std"]) * np.ones(n))
    cls = algo_class(args.algo)
    return cls(hp.get("policy", "MlpPolicy"), venv, seed=args.seed, verbose=0,
               tensorboard_log=str(out / "tb"), **kwargs)


def parse_schedule(key: str, spec: str) -> Any:
    """rl-baselines3-zoo's ``lin_<v>``: a value decaying linearly from ``v`` to 0 over training."""
    if not spec.startswith("lin_"):
        raise InvalidParameterError(f"{key}: expected a number or 'lin_<value>', got {spec!r}")
    try:
        v0 = float(spec[4:])
    except ValueError:
        raise InvalidParameterError(
            f"{key}: expected a number or 'lin_<value>', got {spec!r}") from None

    def schedule(progress_remaining: float) -> float:
        return progress_remaining * v0

    return schedule


def eval_callback(args: argparse.Namespace, hp: dict[str, Any], out: Path, venv: Any,
                  worker: bool = False) -> Any:
    """SB3's ``EvalCallback`` keeping the best deterministic policy (by the shaped training
    reward, penalties included) as ``best_model.zip`` + ``best_vecnormalize.pkl``; ``best.json``
    records when, and lets ``--resume`` continue the comparison. ``worker``: evaluate in a
    forked worker process while training goes on (the same results)."""
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.sb3 import lean_vec_normalize
    from sp_gym.training.callbacks import ResumableEvalCallback, SaveBestStats

    eval_env = make_vec_env(args, hp, out, training=False)
    if isinstance(venv, VecNormalize):
        # statistics are copied from the training env before every evaluation
        eval_env = lean_vec_normalize(
            VecNormalize(eval_env, training=False, norm_reward=False, gamma=venv.gamma))
    n_envs = int(hp.get("n_envs", 1))
    cb = ResumableEvalCallback(eval_env, callback_on_new_best=SaveBestStats(out),
                               n_eval_episodes=args.eval_episodes,
                               eval_freq=max(args.eval_freq // n_envs, 1),
                               best_model_save_path=str(out),
                               log_path=str(out), deterministic=True, verbose=0,
                               resume=args.resume, worker=worker)
    best = out / "best.json"
    if args.resume and best.exists():
        cb.best_mean_reward = float(json.loads(best.read_text())["mean_reward"])
    return cb


def newest_checkpoint(out: Path) -> Path | None:
    """The newest ``checkpoints/model_<steps>_steps.zip`` of a run directory, or ``None``."""
    ckpts = sorted((out / "checkpoints").glob("model_*_steps.zip"),
                   key=lambda p: int(p.stem.split("_")[1]))
    return ckpts[-1] if ckpts else None


def checkpoint_files(ckpt: Path, normalize: bool, off_policy: bool) -> list[Path]:
    """The files of the checkpoint ``ckpt`` (``model_<steps>_steps.zip``): the model, and the
    normalisation statistics and replay buffer where the run has them."""
    steps = ckpt.stem.split("_")[1]
    files = [ckpt]
    if normalize:
        files.append(ckpt.with_name(f"model_vecnormalize_{steps}_steps.pkl"))
    if off_policy:
        files.append(ckpt.with_name(f"model_replay_buffer_{steps}_steps.pkl"))
    return files


def torn_checkpoint(ckpt: Path, normalize: bool, off_policy: bool) -> str | None:
    """Why the checkpoint ``ckpt`` cannot be loaded (SB3 writes checkpoints in place, so a
    killed process can leave the newest half-written: a model zip that fails its CRC check,
    statistics or a replay buffer missing or not unpickling), or ``None`` if it is whole."""
    import pickle
    import zipfile

    model, *rest = checkpoint_files(ckpt, normalize, off_policy)
    try:
        with zipfile.ZipFile(model) as z:
            # (a truncated file can still parse: the tail of the stored torch archive inside
            # is itself a zip, so also ask for SB3's own members)
            missing = {"data", "policy.pth"} - set(z.namelist())
            bad = z.testzip()
        if missing:
            return f"{model.name}: no {' or '.join(sorted(missing))} in the archive (truncated)"
        if bad is not None:
            return f"{model.name}: member {bad} fails its CRC check"
        for part in rest:
            with open(part, "rb") as fh:
                pickle.load(fh)
    except (OSError, zipfile.BadZipFile, EOFError, pickle.UnpicklingError, ValueError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


#: What train.py (and evaluate.py, by default) writes into a run directory: ``--overwrite``
#: deletes these, and nothing else.
RUN_FILES = ("model.zip", "vecnormalize.pkl", "config.json", "best_model.zip",
             "best_vecnormalize.pkl", "best.json", "evaluations.npz", "evaluations.partial.npz",
             "progress.csv", "eval.csv", "violation_rate.png")
RUN_DIRS = ("checkpoints", "monitor", "tb")
#: ``args`` keys that must match the run's ``config.json`` on ``--resume`` (its provenance).
RESUME_KEYS = ("env", "algo", "filter", "eps", "eps_dist", "seed")


def validate(args: argparse.Namespace) -> dict[str, Any]:
    """Check every argument (and the hyperparameters, by building one env and the schedules)
    before anything is written; return the hyperparameters."""
    check_eps(args.eps)
    if args.eps_dist:
        parse_eps_dist(args.eps_dist)
    if args.timesteps < 1:
        raise InvalidParameterError(f"--timesteps must be >= 1, got {args.timesteps}")
    if (args.eval_freq is not None and args.eval_freq < 0) or args.eval_episodes < 1:
        raise InvalidParameterError(f"need --eval-freq >= 0 and --eval-episodes >= 1, got "
                                    f"{args.eval_freq}, {args.eval_episodes}")
    if args.checkpoint_freq < 0:
        raise InvalidParameterError(
            f"--checkpoint-freq must be >= 0 (0: no checkpoints), got {args.checkpoint_freq}")
    if args.threads < 1:
        raise InvalidParameterError(f"--threads must be >= 1, got {args.threads}")
    if args.seed < 0:
        raise InvalidParameterError(f"--seed must be >= 0, got {args.seed}")
    if args.resume and args.overwrite:
        raise InvalidParameterError("--resume and --overwrite exclude each other: continue the "
                                    "run in --out or replace it")
    hp = load_hyperparams(args.algo, args.env, args.hyperparams)
    # the effective cadence goes into config.json's args (None would not say which was used)
    args.eval_freq = resolve_eval_freq(args.eval_freq, hp)
    check_filter(args.env, args.filter)
    for key in ("learning_rate", "clip_range"):
        if isinstance(hp.get(key), str):
            parse_schedule(key, hp[key])
    if isinstance(hp.get("policy_kwargs"), str):
        try:
            eval(hp["policy_kwargs"], {"dict": dict})  # noqa: S307
        except Exception as exc:  # noqa: BLE001 (any error of the expression is the yaml's)
            raise InvalidParameterError(
                f"policy_kwargs: cannot evaluate {hp['policy_kwargs']!r}: {exc}") from None
    train_eps(args, hp)  # a bad train_eps_factors fails here
    vec = resolve_vec(args)
    # the envs the run will build (bad env_kwargs, eps, filter fail here, not mid-setup);
    # without gymnasium's RescaleAction warning about its float64 [-1, 1] bounds, which would
    # otherwise come before a one-line error
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*precision lowered by casting to float32",
                                category=UserWarning)
        for kwargs in ({**env_kwargs(hp), **env_kwargs(hp, "train_env_kwargs")}, env_kwargs(hp)):
            if vec == "native":
                from sp_gym.sb3 import make_sb3_vec_env

                make_sb3_vec_env(args.env, 1, eps=args.eps, filter=args.filter,
                                 episode_stats=False, **kwargs).close()
            else:
                make_env(args.env, None if args.eps_dist else args.eps, args.filter,
                         rescale=True, eps_dist=args.eps_dist, **kwargs).close()
    return hp


def check_resume_provenance(args: argparse.Namespace, hp: dict[str, Any], out: Path) -> None:
    """On ``--resume``: the arguments that define the run must be those in its ``config.json``."""
    cfg = out / "config.json"
    if not cfg.is_file():
        return
    config = read_config(cfg)
    old_args = config.get("args", {})
    diffs = [f"--{key.replace('_', '-')} {getattr(args, key)} (run: {old_args[key]})"
             for key in RESUME_KEYS if key in old_args and old_args[key] != getattr(args, key)]
    old_hp = config.get("hyperparams")
    new_hp = json.loads(json.dumps(hp, default=float))
    if old_hp is not None and old_hp != new_hp:
        keys = sorted(k for k in {*old_hp, *new_hp} if old_hp.get(k) != new_hp.get(k))
        diffs.append(f"other hyperparameters ({', '.join(keys)})")
    if diffs:
        raise InvalidParameterError(
            f"--resume: the run in {out} was started with other arguments ({cfg.name}): "
            f"{'; '.join(diffs)}; resume with the run's own arguments, or start a new run "
            "(another --out, or --overwrite)")


def next_free(path: Path) -> Path:
    """``path.1``, ``path.2``, ...: the first that does not exist."""
    n = 1
    while path.with_name(f"{path.name}.{n}").exists():
        n += 1
    return path.with_name(f"{path.name}.{n}")


def prepare_run_dir(args: argparse.Namespace, hp: dict[str, Any], out: Path) -> Path | None:
    """Refuse a non-empty ``out`` (unless ``--overwrite`` or ``--resume``), check ``--resume``'s
    provenance, and only then clear (``--overwrite``) or set aside (``--resume``: the old
    ``progress.csv`` becomes ``progress.csv.N``) what is there. Returns the checkpoint to resume
    from, if any."""
    if out.exists() and not out.is_dir():
        raise InvalidParameterError(f"--out {out} exists and is not a directory")
    occupied = out.is_dir() and any(out.iterdir())
    ckpt = None
    if args.resume:
        check_resume_provenance(args, hp, out)
        ckpt = newest_checkpoint(out)
        normalize, off_policy = bool(hp.get("normalize")), args.algo != "ppo"
        while ckpt is not None and (why := torn_checkpoint(ckpt, normalize, off_policy)):
            # set aside (never deleted): the run resumes from the newest whole checkpoint
            for part in checkpoint_files(ckpt, normalize, off_policy):
                if part.exists():
                    os.replace(part, part.with_name(part.name + ".torn"))
            print(f"--resume: the newest checkpoint {ckpt} is torn ({why}); set aside as "
                  "*.torn, resuming from the one before", file=sys.stderr)
            ckpt = newest_checkpoint(out)
        if ckpt is None and occupied:
            raise InvalidParameterError(
                f"--resume: no checkpoint in {out / 'checkpoints'} to continue from; use "
                "--overwrite to start the run in it again")
    elif occupied and not args.overwrite:
        raise InvalidParameterError(
            f"--out {out} is not empty (it holds an earlier run); pass --overwrite to replace it "
            "or --resume to continue it")
    # everything is checked: from here on files change
    if args.overwrite and occupied:
        import shutil

        for name in RUN_FILES:
            (out / name).unlink(missing_ok=True)
        for old in out.glob("progress.csv.*"):
            old.unlink()
        # SB3's TensorBoard logger writes into the run's root; left there, TensorBoard would
        # show the replaced run's curves with the new run's
        for old in out.glob("events.out.tfevents.*"):
            old.unlink()
        for name in RUN_DIRS:
            shutil.rmtree(out / name, ignore_errors=True)
    if ckpt is not None and (out / "progress.csv").exists():
        # SB3's csv logger truncates progress.csv: keep the earlier rows (up to the interruption)
        kept = next_free(out / "progress.csv")
        os.replace(out / "progress.csv", kept)
        print(f"--resume: earlier progress rows kept in {kept}")
    if args.resume and ckpt is None:
        print(f"--resume: no checkpoint in {out / 'checkpoints'}; starting fresh", file=sys.stderr)
    return ckpt


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: bad input prints one line ``train.py: error: ...`` and returns 2."""
    return run_cli("train.py", run, argv)


def run(argv: Sequence[str] | None = None) -> int:
    """Train (see the module docstring); raises :class:`sp_gym.errors.SPGymError` on bad input,
    before anything in ``--out`` is written or deleted."""
    args = build_parser().parse_args(argv)
    hp = validate(args)
    set_torch_threads(args.threads)
    # (checked before prepare_run_dir touches --out; auto reads torch's thread count)
    eval_worker, eval_worker_why = resolve_eval_worker(args)
    seed_everything(args.seed)
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.sb3 import lean_vec_normalize
    from sp_gym.training.callbacks import SafetyStatsCallback

    out = Path(args.out)
    ckpt = prepare_run_dir(args, hp, out)
    out.mkdir(parents=True, exist_ok=True)
    # "vec": the vector env the run used (args.vec is None when --vec was not given)
    config: dict[str, Any] = {"args": vars(args), "vec": resolve_vec(args), "hyperparams": hp,
              "argv": list(argv) if argv is not None else sys.argv[1:],
              "eval_worker": eval_worker, "eval_worker_reason": eval_worker_why,
              "train_eps": train_eps(args, hp)}
    venv = make_vec_env(args, hp, out)
    if hp.get("normalize"):
        stats = None if ckpt is None else ckpt.with_name(
            ckpt.stem.replace("model_", "model_vecnormalize_", 1) + ".pkl")
        if stats is not None and stats.exists():
            venv = VecNormalize.load(str(stats), venv)
        else:
            venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=hp.get("gamma", 0.99))
        venv = lean_vec_normalize(venv)  # the same numbers, less Python per step
    if ckpt is not None:
        model = algo_class(args.algo).load(str(ckpt), env=venv, tensorboard_log=str(out / "tb"))
        buf = ckpt.with_name(ckpt.stem.replace("model_", "model_replay_buffer_", 1) + ".pkl")
        if buf.exists() and hasattr(model, "load_replay_buffer"):
            model.load_replay_buffer(str(buf))
        config["resumed_from"] = str(ckpt)
        print(f"resuming from {ckpt} at {model.num_timesteps} steps")
    else:
        model = build_model(args, hp, venv, out)
    model.set_logger(configure(str(out), ["stdout", "csv", "tensorboard"]))
    write_json(out / "config.json", config)
    n_envs = int(hp.get("n_envs", 1))
    callbacks: list[Any] = []
    if args.checkpoint_freq > 0:  # 0: no checkpoints
        callbacks.append(
            CheckpointCallback(max(args.checkpoint_freq // n_envs, 1), str(out / "checkpoints"),
                               name_prefix="model", save_replay_buffer=args.algo != "ppo",
                               save_vecnormalize=bool(hp.get("normalize"))))
    callbacks.append(SafetyStatsCallback(print_freq=max(20_000 // n_envs, 1)))
    evaluator = eval_callback(args, hp, out, venv, eval_worker) if args.eval_freq > 0 else None
    if evaluator is not None:
        callbacks.append(evaluator)
    callback_list = CallbackList(callbacks)
    remaining = args.timesteps - model.num_timesteps
    t0 = time.time()
    try:
        if remaining > 0:
            model.learn(remaining, callback=callback_list, reset_num_timesteps=ckpt is None,
                        progress_bar=not args.no_progress_bar)
    finally:
        if evaluator is not None:
            evaluator.close()  # stops the evaluation worker if learn stopped on an exception
    model.save(str(out / "model.zip"))
    if hp.get("normalize"):
        venv.save(str(out / "vecnormalize.pkl"))
    config["train_seconds"] = round(time.time() - t0, 3)
    config["num_timesteps"] = int(model.num_timesteps)
    write_json(out / "config.json", config)
    print(f"saved {out / 'model.zip'} after {model.num_timesteps} steps "
          f"({config['train_seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
