#!/usr/bin/env bash
# Training throughput with every configuration in its own fresh process, round robin:
#
#     bash benchmarks/train_fresh.sh /tmp/base18 [TIMESTEPS=24576] [ROUNDS=3]
#
# TREE (first argument) is a checkout of the tree the issue measured (git worktree add
# /tmp/base18 8a2d49e). Per round, steps/s (model.learn's wall clock, torch on 1 thread, no
# evaluation nor checkpoints) of:
#   A  TREE/train/train.py on the arm through qp with TREE's own yaml (4 envs x 256 steps);
#   B  sp-gym train (--vec native) with TREE's yaml: the same workload on this tree;
#   C  sp-gym train with the shipped yaml (16 envs x 128 steps);
#   D  SB3 PPO on Pendulum-v1, 4 envs x 256 steps (batch 256, 10 epochs, [64, 64]);
#   E  the same with 16 envs x 128 steps.
# Run from a checkout with its environment active (python and sp-gym on PATH).
set -euo pipefail
TREE=$(cd "${1:?usage: train_fresh.sh TREE [TIMESTEPS] [ROUNDS]}" && pwd)
T=${2:-24576}
ROUNDS=${3:-3}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
ARGS=(--env sp_gym/ArmMotor-v0 --algo ppo --filter qp --eps 0.005 --seed 0 --timesteps "$T"
      --eval-freq 0 --checkpoint-freq 0 --threads 1 --no-progress-bar)
sps() { python -c "import json, sys; c = json.load(open(sys.argv[1]))
print(round(c['num_timesteps'] / c['train_seconds']))" "$1/config.json"; }
pendulum() { python - "$1" "$2" "$T" <<'PY'
import sys, time
import torch
torch.set_num_threads(1)
import stable_baselines3 as sb3
from stable_baselines3.common.env_util import make_vec_env
n, n_steps, t = (int(a) for a in sys.argv[1:])
model = sb3.PPO("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n, seed=0), seed=0, verbose=0,
                n_steps=n_steps, batch_size=256, n_epochs=10, policy_kwargs={"net_arch": [64, 64]})
t0 = time.perf_counter()
model.learn(t)
print(round(t / (time.perf_counter() - t0)))
PY
}
echo "round A_issue_4x256 B_native_issue_yaml_4x256 C_native_shipped_16x128 D_pendulum_4 E_pendulum_16"
for r in $(seq "$ROUNDS"); do
  rm -rf "$WORK"/o*
  (cd "$WORK" && PYTHONPATH="$TREE" python "$TREE/train/train.py" "${ARGS[@]}" --out oA \
      > /dev/null 2>&1)
  sp-gym train "${ARGS[@]}" --out "$WORK/oB" --hyperparams "$TREE/train/hyperparams/ppo.yaml" \
      > /dev/null 2>&1
  sp-gym train "${ARGS[@]}" --out "$WORK/oC" > /dev/null 2>&1
  echo "$r $(sps "$WORK/oA") $(sps "$WORK/oB") $(sps "$WORK/oC") $(pendulum 4 256 2>/dev/null)" \
       "$(pendulum 16 128 2>/dev/null)"
done
