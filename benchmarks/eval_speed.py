"""Cost of ``sp-gym train``'s periodic evaluation, old path against new, in one process.

    PYTHONPATH=. python benchmarks/eval_speed.py [--episodes 2] [--repeats 3]

The evaluation ``train.py`` runs every ``eval_freq`` steps: SB3's ``evaluate_policy`` of the
deterministic policy on one env of the arm (eps 0.005, ``qp``, the yaml's evaluation
``env_kwargs`` and penalties) in ``VecNormalize``, episode after episode. Timed, round robin
``--repeats`` times (best of each, so the ratios share the machine's conditions), on a PPO
policy as ``train.py`` builds it from the arm's yaml (fresh weights; the cost per step does not
depend on them):

1. the model's ``predict`` on ``--vec native``'s former evaluation env (the native vector env
   of one env in :class:`sp_gym.sb3.SB3VecEnv`): the path before this change;
2. the model's ``predict`` on a ``DummyVecEnv`` of the single-env stack (what ``train.py``
   evaluates on now, under either ``--vec``);
3. :class:`sp_gym.training.callbacks.DeterministicPredictor` on that env (what
   ``ResumableEvalCallback`` predicts with now).

It also times ``predict`` alone (per call, one observation) and checks that the three paths
give the same episode returns, bit for bit.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

import numpy as np

ARM = "sp_gym/ArmMotor-v0"


def train_args(out: Path) -> Any:
    """``sp-gym train``'s arguments for the arm through ``qp`` at eps 0.005, seed 0."""
    from sp_gym.training import train as train_script

    return train_script.build_parser().parse_args(
        ["--env", ARM, "--filter", "qp", "--eps", "0.005", "--seed", "0", "--out", str(out)])


def eval_env(vec: str, hp: dict[str, Any], out: Path) -> Any:
    """train.py's evaluation env in VecNormalize (``vec="native"``: the former native one)."""
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.sb3 import lean_vec_normalize, make_sb3_vec_env
    from sp_gym.training import train as train_script
    from sp_gym.training.common import env_kwargs

    if vec == "native":
        venv = make_sb3_vec_env(ARM, 1, eps=0.005, filter="qp",
                                intervention_penalty=float(hp["intervention_penalty"]),
                                violation_penalty=float(hp["violation_penalty"]),
                                seed=[train_script.EVAL_SEED_OFFSET], **env_kwargs(hp))
    else:
        venv = train_script.make_vec_env(train_args(out), hp, out, training=False)
    return lean_vec_normalize(VecNormalize(venv, training=False, norm_reward=False))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=2, help="episodes per evaluation")
    p.add_argument("--repeats", type=int, default=3, help="round-robin runs of each (best)")
    args = p.parse_args()
    import torch
    from stable_baselines3.common.evaluation import evaluate_policy

    from sp_gym.training import train as train_script
    from sp_gym.training.callbacks import DeterministicPredictor
    from sp_gym.training.common import load_hyperparams

    torch.set_num_threads(1)
    hp = load_hyperparams("ppo", ARM)
    with TemporaryDirectory() as tmp:
        envs = {vec: eval_env(vec, hp, Path(tmp) / vec) for vec in ("native", "dummy")}
        model = train_script.build_model(train_args(Path(tmp)), hp, envs["dummy"], Path(tmp))
        predictor = DeterministicPredictor(model)
        predictor.eval_mode()
        runs = [("model.predict, native env of 1 (before)", model, "native"),
                ("model.predict, DummyVecEnv", model, "dummy"),
                ("DeterministicPredictor, DummyVecEnv (now)", predictor, "dummy")]
        best = [float("inf")] * len(runs)
        returns: list[Any] = [None] * len(runs)
        for _ in range(args.repeats):
            for k, (_, who, vec) in enumerate(runs):
                env = envs[vec]
                env.venv.seed(0)  # the same episodes every time, on both envs
                t0 = time.perf_counter()
                rewards, lengths = evaluate_policy(who, env, n_eval_episodes=args.episodes,
                                                   deterministic=True,
                                                   return_episode_rewards=True)
                best[k] = min(best[k], time.perf_counter() - t0)
                returns[k] = rewards
        steps = int(np.sum(lengths))
        obs = envs["dummy"].reset()
        per_call = {}
        for name, fn in (("model.predict", model.predict), ("DeterministicPredictor.predict",
                                                             predictor.predict)):
            t0 = time.perf_counter()
            for _ in range(2000):
                fn(obs, deterministic=True)
            per_call[name] = (time.perf_counter() - t0) / 2000 * 1e6
    print(f"one evaluation: {args.episodes} episodes, {steps} steps, best of {args.repeats}")
    print(f"{'path':44s} {'s':>7s} {'us/step':>8s} {'vs before':>10s}")
    for (name, _, _), sec in zip(runs, best, strict=True):
        print(f"{name:44s} {sec:7.2f} {sec / steps * 1e6:8.0f} {sec / best[0]:9.2f}x")
    for name, us in per_call.items():
        print(f"{name:44s} {us:7.0f} us a call (one observation)")
    same = all(r == returns[0] for r in returns)
    print(f"same episode returns on every path: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
