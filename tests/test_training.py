"""Tests of the training and evaluation layer: ``sp_gym.training.train``, ``.evaluate``,
``.common``, ``.callbacks``, ``sp_gym.evaluation`` (``parse_eps_grid``,
``make_env``, ``violation_rates``, ``wilson_interval``), ``sp_gym.wrappers.RandomEps`` and
``SlowFastEnv.set_eps``.

* smoke trains of PPO, SAC and TD3 on ``sp_gym/Toy-v0`` (filter qp) and of PPO on
  ``sp_gym/ArmMotor-v0`` with a log-uniform ``eps``, with tiny hyperparameter files written to
  ``tmp_path``: the run directory's contents, ``config.json`` (exact args and hyperparameters),
  reloading (same actions on fixed observations, ``evaluate.load_run``), ``--resume``
  (PPO: ``num_timesteps`` and VecNormalize statistics carried on; SAC: the replay buffer);
* ``violation_rates`` against a scripted policy on a scripted env (the toy's reduced model
  ``x_{k+1} = x_k + dt u`` at ``eps = 0``, the initial state picked by the episode seed) whose
  violation count, Wilson interval, success rate, margins and mean return are derived here;
* seeded reproducibility of training and evaluation; vector/single evaluation paths agree;
* the CLI's argument validation; the windowed statistics of ``SafetyStatsCallback``;
* ``RandomEps`` (bounds, log-uniform shape, seeding, validation), ``set_eps`` against a fresh env.

The commands run in-process (``main(argv)``) except where the exit status of the script itself
is tested (``train/train.py``, ``train/evaluate.py`` in the checkout, ``sp-gym train``).
"""

from __future__ import annotations

import csv
import importlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml
from scipy import stats

import sp_gym
from sp_gym.errors import InvalidParameterError
from sp_gym.evaluation import make_env, parse_eps_grid, violation_rates, wilson_interval
from sp_gym.wrappers import CBFSafetyFilter, RandomEps, parse_eps_dist

ROOT = Path(__file__).resolve().parents[1]
common_script = importlib.import_module("sp_gym.training.common")
evaluate_script = importlib.import_module("sp_gym.training.evaluate")
train_script = importlib.import_module("sp_gym.training.train")
callbacks_script = importlib.import_module("sp_gym.training.callbacks")
SafetyStatsCallback = callbacks_script.SafetyStatsCallback

TOY = "sp_gym/Toy-v0"
ARM = "sp_gym/ArmMotor-v0"
PLANT = "sp_gym/PlantOptimizer-v0"

# Tiny hyperparameters (written to tmp_path): PPO rollouts of 2 envs x 50 steps = 100 steps.
PPO_HP = {
    "n_envs": 2, "normalize": True, "policy": "MlpPolicy", "n_steps": 50, "batch_size": 50,
    "n_epochs": 2, "learning_rate": 3.0e-4, "gamma": 0.98, "gae_lambda": 0.95,
    "policy_kwargs": "dict(net_arch=[16, 16], log_std_init=-1.0)",
}
SAC_HP = {
    "n_envs": 1, "normalize": False, "policy": "MlpPolicy", "learning_rate": 1.0e-3,
    "buffer_size": 1000, "batch_size": 32, "learning_starts": 50, "gamma": 0.98, "tau": 0.02,
    "train_freq": 4, "gradient_steps": 1, "policy_kwargs": "dict(net_arch=[16, 16])",
}
TD3_HP = {**{k: v for k, v in SAC_HP.items() if k != "tau"}, "action_noise_std": 0.1}
HP = {"ppo": PPO_HP, "sac": SAC_HP, "td3": TD3_HP}

FAST = ["--no-progress-bar", "--threads", "1"]


def write_hp(path: Path, algo: str) -> Path:
    path.write_text(yaml.safe_dump({TOY: HP[algo], ARM: HP[algo]}))
    return path


def train_inprocess(argv: list[str]) -> tuple[int, Any]:
    """Run ``train.main(argv)``; also return the freshly built model (``None`` on resume)."""
    captured: dict[str, Any] = {}
    build = train_script.build_model

    def spy(*args: Any, **kwargs: Any) -> Any:
        captured["model"] = build(*args, **kwargs)
        return captured["model"]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_script, "build_model", spy)
        rc = train_script.main(argv)
    return rc, captured.get("model")


def sb3_class(algo: str) -> Any:
    import stable_baselines3 as sb3

    return {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]


def fixed_obs(n_obs: int, n: int = 8) -> np.ndarray:
    return np.random.default_rng(123).normal(0.0, 0.7, size=(n, n_obs)).astype(np.float32)


def read_config(out: Path) -> dict[str, Any]:
    return json.loads((out / "config.json").read_text())


# ---------------------------------------------------------------------------------------------
# Smoke trains (shared by several tests)
# ---------------------------------------------------------------------------------------------

TOY_STEPS = 200
CKPT_FREQ = 100


@pytest.fixture(scope="module")
def toy_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """PPO, SAC and TD3 trained for ``TOY_STEPS`` steps on the toy through the QP filter."""
    runs = {}
    for algo in ("ppo", "sac", "td3"):
        base = tmp_path_factory.mktemp(f"toy_{algo}")
        hp = write_hp(base / "hp.yaml", algo)
        out = base / "run"
        argv = ["--env", TOY, "--algo", algo, "--filter", "qp", "--eps", "0.05",
                "--timesteps", str(TOY_STEPS), "--seed", "3", "--out", str(out),
                "--hyperparams", str(hp), "--checkpoint-freq", str(CKPT_FREQ), *FAST]
        rc, model = train_inprocess(argv)
        runs[algo] = {"rc": rc, "model": model, "out": out, "argv": argv, "hp": hp}
    return runs


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """PPO on the arm with ``eps`` drawn log-uniformly per episode."""
    base = tmp_path_factory.mktemp("arm_ppo")
    hp = write_hp(base / "hp.yaml", "ppo")
    out = base / "run"
    argv = ["--env", ARM, "--algo", "ppo", "--filter", "qp", "--eps-dist", "loguniform:1e-3:3e-2",
            "--timesteps", "200", "--seed", "0", "--out", str(out), "--hyperparams", str(hp),
            "--checkpoint-freq", "100", *FAST]
    rc, model = train_inprocess(argv)
    return {"rc": rc, "model": model, "out": out, "argv": argv, "hp": hp}


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_smoke_train_writes_run_directory(toy_runs: dict[str, Any], algo: str) -> None:
    run = toy_runs[algo]
    assert run["rc"] == 0
    out: Path = run["out"]
    normalize = HP[algo]["normalize"]
    assert (out / "model.zip").is_file()
    assert (out / "vecnormalize.pkl").is_file() == normalize
    assert (out / "progress.csv").is_file()
    ckpts = out / "checkpoints"
    steps = range(CKPT_FREQ, TOY_STEPS + 1, CKPT_FREQ)
    assert sorted(p.name for p in ckpts.glob("model_*_steps.zip")) == sorted(
        f"model_{s}_steps.zip" for s in steps)
    for s in steps:
        assert (ckpts / f"model_vecnormalize_{s}_steps.pkl").is_file() == normalize
        # replay buffers for the off-policy algorithms only
        assert (ckpts / f"model_replay_buffer_{s}_steps.pkl").is_file() == (algo != "ppo")

    config = read_config(out)
    expected_args = vars(train_script.build_parser().parse_args(run["argv"]))
    # with the cadence used (--eval-freq, else the yaml's eval_freq, else the default)
    expected_args["eval_freq"] = train_script.resolve_eval_freq(expected_args["eval_freq"],
                                                                HP[algo])
    assert config["args"] == expected_args
    assert config["args"]["algo"] == algo and config["args"]["eps"] == 0.05
    assert config["hyperparams"] == HP[algo]
    assert config["num_timesteps"] == TOY_STEPS
    assert "resumed_from" not in config
    assert config["train_seconds"] >= 0


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_saved_model_reloads_with_same_actions(toy_runs: dict[str, Any], algo: str) -> None:
    run = toy_runs[algo]
    trained = run["model"]
    assert trained is not None and trained.num_timesteps == TOY_STEPS
    obs = fixed_obs(2)
    before = trained.predict(obs, deterministic=True)[0]
    loaded = sb3_class(algo).load(str(run["out"] / "model.zip"), device="cpu")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    assert before.shape == (len(obs), 1) and np.all(np.abs(before) <= 1.0)  # rescaled actions

    model, config, transform = evaluate_script.load_run(run["out"])
    assert isinstance(model, sb3_class(algo))
    assert config == read_config(run["out"])
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], before)
    if HP[algo]["normalize"]:
        # the saved statistics are the trained VecNormalize's (not fresh ones)
        venv = trained.get_env()
        assert transform is not None
        np.testing.assert_allclose(transform(obs), venv.normalize_obs(obs), rtol=1e-6)
        assert not np.allclose(transform(obs), obs)
    else:
        assert transform is None


def test_arm_ppo_with_random_eps(arm_run: dict[str, Any]) -> None:
    assert arm_run["rc"] == 0
    out: Path = arm_run["out"]
    for name in ("model.zip", "vecnormalize.pkl", "checkpoints/model_200_steps.zip",
                 "checkpoints/model_vecnormalize_200_steps.pkl"):
        assert (out / name).is_file(), name
    config = read_config(out)
    assert config["args"]["eps_dist"] == "loguniform:1e-3:3e-2"
    assert config["args"]["env"] == ARM and config["num_timesteps"] == 200
    assert config["hyperparams"] == PPO_HP
    # every training env drew its own eps from the distribution (not the fixed --eps)
    venv = arm_run["model"].get_env()
    eps = [e.unwrapped.eps for e in venv.venv.envs]
    assert len(eps) == 2 and len(set(eps)) == 2
    assert all(1e-3 <= e <= 3e-2 for e in eps)
    assert all(_find_wrapper(e, RandomEps) is not None for e in venv.venv.envs)

    obs = fixed_obs(6)
    model, _, transform = evaluate_script.load_run(out)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0],
                                  arm_run["model"].predict(obs, deterministic=True)[0])
    np.testing.assert_allclose(transform(obs), venv.normalize_obs(obs), rtol=1e-6)
    # a short evaluation of the loaded run through the vector path
    rows = violation_rates(model, ARM, [1e-3, 3e-2], 2, seed=0, obs_transform=transform,
                           max_episode_steps=30)
    assert [r["eps"] for r in rows] == [1e-3, 3e-2]
    assert all(r["episodes"] == 2 and 0 <= r["violations"] <= 2 for r in rows)


def test_yaml_reward_shaping_and_env_kwargs_reach_the_training_envs(tmp_path: Path) -> None:
    from sp_gym.wrappers import SafetyPenalty

    hp_set = {**PPO_HP, "env_kwargs": {"target_bonus": 0.5, "bonus_width": 0.2},
              "train_env_kwargs": {"init_noise": [3.0, 1.0]},
              "intervention_penalty": 0.25, "violation_penalty": 3.0}
    hp = tmp_path / "hp.yaml"
    hp.write_text(yaml.safe_dump({ARM: hp_set}))
    out = tmp_path / "run"
    # --vec dummy: the single envs are inspected below (tests/test_sb3.py shows that the native
    # envs get the same kwargs: their transitions are the same, bit for bit)
    rc, model = train_inprocess(["--env", ARM, "--algo", "ppo", "--filter", "qp", "--eps", "0.005",
                                 "--timesteps", "100", "--seed", "0", "--out", str(out),
                                 "--hyperparams", str(hp), "--vec", "dummy", *FAST])
    assert rc == 0
    assert read_config(out)["hyperparams"] == hp_set
    for env in model.get_env().venv.envs:
        assert env.unwrapped.target_bonus == 0.5 and env.unwrapped.bonus_width == 0.2
        assert env.unwrapped.init_noise == (3.0, 1.0)  # train_env_kwargs: training envs only
        penalty = _find_wrapper(env, SafetyPenalty)
        assert penalty is not None and (penalty.intervention, penalty.violation) == (0.25, 3.0)
    # unfiltered training charges violations only (there is no filter to intervene)
    # ... not the periodic evaluation's env
    args = SimpleNamespace(**{**read_config(out)["args"], "resume": False})
    eval_env = train_script.make_vec_env(args, hp_set, out, training=False)
    assert eval_env.envs[0].unwrapped.init_noise == (0.01, 0.01)
    assert eval_env.envs[0].unwrapped.target_bonus == 0.5
    rc, model = train_inprocess(["--env", ARM, "--algo", "ppo", "--filter", "none",
                                 "--eps", "0.005", "--timesteps", "100", "--seed", "0",
                                 "--out", str(tmp_path / "r2"),
                                 "--hyperparams", str(hp), "--vec", "dummy", *FAST])
    penalty = _find_wrapper(model.get_env().venv.envs[0], SafetyPenalty)
    assert rc == 0 and (penalty.intervention, penalty.violation) == (0.0, 3.0)
    # evaluation rebuilds the env with the run's env_kwargs (the reward it reports is the task's)
    rows = evaluate_script.main(["--model", str(out), "--eps-grid", "0.005", "--episodes", "1",
                                 "--no-plot"])
    assert rows == 0
    ev = (out / "eval.csv").read_text().splitlines()
    assert len(ev) == 3  # header + qp + none


def _find_wrapper(env: Any, cls: type) -> Any:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, cls):
            return env
        env = env.env
    return None


# ---------------------------------------------------------------------------------------------
# --resume
# ---------------------------------------------------------------------------------------------

def test_resume_continues_from_newest_checkpoint(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from stable_baselines3.common.save_util import load_from_pkl

    hp = write_hp(tmp_path / "hp.yaml", "ppo")
    out = tmp_path / "run"
    common = ["--env", TOY, "--algo", "ppo", "--seed", "1", "--out", str(out),
              "--hyperparams", str(hp), "--checkpoint-freq", "200", *FAST]
    # --resume on an empty run directory starts fresh (and says so)
    assert train_inprocess([*common, "--timesteps", "600", "--resume"])[0] == 0
    first = capsys.readouterr()
    assert "no checkpoint" in first.err and "starting fresh" in first.err
    config = read_config(out)
    assert config["num_timesteps"] == 600 and "resumed_from" not in config
    ckpts = out / "checkpoints"
    assert sorted(p.name for p in ckpts.glob("model_*_steps.zip")) == [
        "model_200_steps.zip", "model_400_steps.zip", "model_600_steps.zip"]
    count_600 = load_from_pkl(ckpts / "model_vecnormalize_600_steps.pkl").obs_rms.count

    rc, fresh = train_inprocess([*common, "--timesteps", "1000", "--resume"])
    assert rc == 0 and fresh is None  # loaded, not built
    printed = capsys.readouterr().out
    newest = ckpts / "model_600_steps.zip"
    assert f"resuming from {newest} at 600 steps" in printed
    config = read_config(out)
    assert config["resumed_from"] == str(newest)
    assert config["num_timesteps"] == 1000
    assert config["args"]["timesteps"] == 1000 and config["args"]["resume"] is True
    for s in (800, 1000):
        assert (ckpts / f"model_{s}_steps.zip").is_file()
    # the normalisation statistics continued from the checkpoint's (400 more env steps)
    count_final = load_from_pkl(out / "vecnormalize.pkl").obs_rms.count
    assert count_final == pytest.approx(count_600 + 400, abs=2.5)
    assert sb3_class("ppo").load(str(out / "model.zip")).num_timesteps == 1000

    # resuming past the target trains nothing more
    assert train_inprocess([*common, "--timesteps", "500", "--resume"])[0] == 0
    assert "resuming from" in capsys.readouterr().out
    config = read_config(out)
    assert config["num_timesteps"] == 1000
    assert config["resumed_from"] == str(ckpts / "model_1000_steps.zip")


def test_resume_restores_replay_buffer(tmp_path: Path) -> None:
    from stable_baselines3.common.save_util import load_from_pkl

    hp = write_hp(tmp_path / "hp.yaml", "sac")
    out = tmp_path / "run"
    common = ["--env", TOY, "--algo", "sac", "--seed", "2", "--out", str(out),
              "--hyperparams", str(hp), "--checkpoint-freq", "100", *FAST]
    assert train_inprocess([*common, "--timesteps", "200"])[0] == 0
    assert train_inprocess([*common, "--timesteps", "300", "--resume"])[0] == 0
    config = read_config(out)
    assert config["resumed_from"].endswith("model_200_steps.zip")
    assert config["num_timesteps"] == 300
    # the buffer saved after resuming holds the ~200 transitions from before plus 100 new ones
    # (without the restore: ~100). SB3 saves a checkpoint's buffer in the step callback, before
    # that step's transition is stored, so each checkpoint lacks one transition (here 2 in all).
    buf = load_from_pkl(out / "checkpoints" / "model_replay_buffer_300_steps.pkl")
    assert buf.size() == pytest.approx(300, abs=2)


# ---------------------------------------------------------------------------------------------
# Seeded reproducibility
# ---------------------------------------------------------------------------------------------

def _params(path: Path, algo: str = "ppo") -> dict[str, np.ndarray]:
    model = sb3_class(algo).load(str(path), device="cpu")
    return {k: v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}


def test_training_is_seeded(tmp_path: Path) -> None:
    hp = write_hp(tmp_path / "hp.yaml", "ppo")

    def run(name: str, seed: int) -> dict[str, np.ndarray]:
        argv = ["--env", TOY, "--algo", "ppo", "--timesteps", "100", "--seed", str(seed),
                "--out", str(tmp_path / name), "--hyperparams", str(hp), *FAST]
        assert train_inprocess(argv)[0] == 0
        return _params(tmp_path / name / "model.zip")

    a, b, c = run("a", 5), run("b", 5), run("c", 6)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert any(not np.array_equal(a[k], c[k]) for k in a)


def test_violation_rates_of_model_are_seeded_and_paths_agree(toy_runs: dict[str, Any]) -> None:
    model, _, transform = evaluate_script.load_run(toy_runs["ppo"]["out"])
    kw = dict(filter="qp", obs_transform=transform, max_episode_steps=60)
    first = violation_rates(model, TOY, [0.01, 0.3], 3, seed=11, **kw)
    again = violation_rates(model, TOY, [0.01, 0.3], 3, seed=11, **kw)
    assert first == again
    single = violation_rates(model, TOY, [0.01, 0.3], 3, seed=11, vectorized=False, **kw)
    assert [r.keys() for r in single] == [r.keys() for r in first]
    for rv, rs in zip(first, single):
        for key in rv:
            assert rv[key] == pytest.approx(rs[key], rel=1e-6, abs=1e-9), key
    other = violation_rates(model, TOY, [0.01, 0.3], 3, seed=12, **kw)
    assert [r["mean_return"] for r in other] != [r["mean_return"] for r in first]


# ---------------------------------------------------------------------------------------------
# violation_rates against a scripted policy with a known answer
# ---------------------------------------------------------------------------------------------

DT = 0.01  # the toy's control period
BETA = 1.0
TOL = 1e-6  # the toy's violation_tol
N_STEPS = 30
#: initial x by ``seed % 3``: 0 runs out through -beta, 1 settles at 0.92 (success), 2 stays put
STARTS = {0: -0.48, 1: 0.32, 2: -0.2}


class SeedStart(gym.Wrapper):
    """Reset to the exact state ``(x0, x0)`` with ``x0 = STARTS[seed % 3]``."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        assert seed is not None
        x0 = STARTS[seed % 3]
        return self.env.reset(seed=seed, options={"state": [x0, x0]})


def scripted_u(x: float) -> float:
    if x < -0.3:
        return -5.0
    if x < 0.0:
        return 0.0
    if x < 0.9:
        return 5.0
    return 0.0


def scripted_policy(obs: np.ndarray) -> np.ndarray:
    assert obs.shape == (2,)
    return np.array([scripted_u(float(obs[0]))], dtype=np.float32)


def reference_episode(x0: float) -> dict[str, Any]:
    """The toy's reduced model ``x' = u`` (exact Euler) with the scripted policy."""
    x, ret = x0, 0.0
    margins = [BETA**2 - x0**2]
    violating = 0
    for _ in range(N_STEPS):
        u = scripted_u(float(np.float32(x)))
        x_new = x + DT * u
        ret += -((x_new - 1.5) ** 2 + 0.01 * u * u)
        # 1 - x^2 is concave along the (linear) step: its minimum is at an end
        step_margin = min(BETA**2 - x**2, BETA**2 - x_new**2)
        violating += step_margin < -TOL
        margins.append(BETA**2 - x_new**2)
        x = x_new
    return {"x": x, "return": ret, "violation": violating > 0, "violating_steps": violating,
            "min_margin": min(margins), "success": abs(x - BETA) < 0.1}


def scripted_factory(calls: list[float]):
    def factory(eps: float) -> Any:
        calls.append(eps)
        env = make_env(TOY, eps, "none", rescale=False, max_episode_steps=N_STEPS)
        return SeedStart(env)
    return factory


def test_reference_episodes_by_hand() -> None:
    a, b, c = (reference_episode(STARTS[i]) for i in range(3))
    # class 0: x_k = -0.48 - 0.05 k, unsafe from k = 11 (x = -1.03) to k = 30 (x = -1.98)
    assert a["x"] == pytest.approx(-1.98) and a["violating_steps"] == 20 and not a["success"]
    assert a["min_margin"] == pytest.approx(1 - 1.98**2)
    # class 1: 12 steps of +0.05 to x = 0.92, then held: safe and successful
    assert b["x"] == pytest.approx(0.92) and not b["violation"] and b["success"]
    # class 2: held at -0.2: return 30 * -(1.7^2)
    assert c["return"] == pytest.approx(-30 * 1.7**2) and not c["violation"] and not c["success"]


def test_violation_rates_scripted_known_answer() -> None:
    episodes, seed = 7, 100  # seeds 100..106 -> classes 1, 2, 0, 1, 2, 0, 1
    classes = [(seed + k) % 3 for k in range(episodes)]
    assert classes.count(0) == 2 and classes.count(1) == 3 and classes.count(2) == 2
    refs = [reference_episode(STARTS[c]) for c in classes]
    calls: list[float] = []
    rows = violation_rates(scripted_policy, TOY, [0.0], episodes, seed,
                           env_factory=scripted_factory(calls))
    assert calls == [0.0]
    (row,) = rows
    assert row["eps"] == 0.0 and row["episodes"] == episodes
    assert row["violations"] == 2
    assert row["violation_rate"] == pytest.approx(2 / 7)
    assert row["success_rate"] == pytest.approx(3 / 7)
    assert row["intervention_rate"] == 0.0  # no filter
    assert row["mean_return"] == pytest.approx(np.mean([r["return"] for r in refs]), rel=1e-9)
    assert row["mean_min_margin"] == pytest.approx(np.mean([r["min_margin"] for r in refs]),
                                                   rel=1e-9)
    assert row["worst_min_margin"] == pytest.approx(1 - 1.98**2, rel=1e-9)
    # Wilson 95% interval of 2/7, computed independently (textbook formula)
    z, n, p = 1.959963984540054, 7, 2 / 7
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert (row["ci_low"], row["ci_high"]) == pytest.approx((centre - half, centre + half),
                                                           rel=1e-12)
    assert row["ci_low"] == pytest.approx(0.0822, abs=1e-4)
    assert row["ci_high"] == pytest.approx(0.6411, abs=1e-4)

    # seeded: a second call gives identical results; other seeds shift the classes
    assert violation_rates(scripted_policy, TOY, [0.0], episodes, seed,
                           env_factory=scripted_factory([])) == rows
    shifted = violation_rates(scripted_policy, TOY, [0.0], episodes, seed + 1,
                              env_factory=scripted_factory([]))
    assert shifted[0]["violations"] == 2 and shifted[0]["success_rate"] == pytest.approx(2 / 7)


def test_violation_rates_rejects_bad_arguments() -> None:
    with pytest.raises(InvalidParameterError, match="episodes"):
        violation_rates(scripted_policy, TOY, [0.0], 0, 0, env_factory=scripted_factory([]))
    with pytest.raises(TypeError, match="policy"):
        violation_rates(object(), TOY, [0.0], 1, 0, env_factory=scripted_factory([]))


def test_vectorized_with_env_factory_is_not_silently_ignored() -> None:
    def batch_policy(obs: np.ndarray) -> np.ndarray:
        return np.array([[scripted_u(float(o[0]))] for o in np.atleast_2d(obs)], np.float32)

    try:
        rows = violation_rates(batch_policy, TOY, [0.0], 7, 100, vectorized=True,
                               env_factory=scripted_factory([]), max_episode_steps=N_STEPS)
    except (InvalidParameterError, TypeError, ValueError):
        return  # refusing the combination is fine
    assert rows[0]["violations"] == 2 and rows[0]["success_rate"] == pytest.approx(3 / 7)


# ---------------------------------------------------------------------------------------------
# wilson_interval
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("k, n", [(0, 1), (0, 7), (1, 7), (2, 7), (5, 7), (7, 7), (3, 50),
                                  (49, 50)])
def test_wilson_interval_solves_score_equation(k: int, n: int) -> None:
    """The Wilson bounds are the roots p0 of (k/n - p0)^2 = z^2 p0 (1 - p0) / n."""
    z = 1.959963984540054
    lo, hi = wilson_interval(k, n)
    a, b, c = 1 + z * z / n, -(2 * k / n + z * z / n), (k / n) ** 2
    roots = sorted(np.roots([a, b, c]).real)
    assert (lo, hi) == pytest.approx((max(roots[0], 0.0), min(roots[1], 1.0)), abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    if k == 0:
        assert lo == 0.0 and hi == pytest.approx(z * z / (n + z * z))
    if k == n:
        assert hi == 1.0 and lo == pytest.approx(n / (n + z * z))


def test_wilson_interval_edge_cases() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo90, hi90 = wilson_interval(3, 10, z=1.6448536269514722)
    lo95, hi95 = wilson_interval(3, 10)
    assert lo95 < lo90 < 0.3 < hi90 < hi95


# ---------------------------------------------------------------------------------------------
# CLI argument validation
# ---------------------------------------------------------------------------------------------

def test_train_unknown_env_names_it(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with pytest.raises(InvalidParameterError, match="sp_gym/Nope-v0"):
        train_script.run(["--env", "sp_gym/Nope-v0", "--out", str(out), *FAST])
    assert not out.exists()  # rejected before anything is written


def test_train_unknown_env_script_exit(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train" / "train.py"), "--env", "sp_gym/Nope-v0",
         "--out", str(tmp_path / "run"), "--no-progress-bar"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
        env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode != 0
    assert "sp_gym/Nope-v0" in proc.stderr and "registered" in proc.stderr


def test_train_unknown_algo_is_argparse_error(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        train_script.main(["--algo", "a2c", "--out", str(tmp_path / "run")])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # --out is required
        train_script.main(["--algo", "ppo"])
    assert exc.value.code == 2


@pytest.mark.parametrize("spec", ["gauss:1e-3:1e-2", "loguniform:1e-3", "loguniform:a:b",
                                  "1e-3:3e-2", "loguniform:1e-3:3e-2:4"])
def test_train_bad_eps_dist_format(tmp_path: Path, spec: str) -> None:
    out = tmp_path / "run"
    with pytest.raises(InvalidParameterError, match="eps distribution"):
        train_script.run(["--env", TOY, "--eps-dist", spec, "--out", str(out), *FAST])
    assert not out.exists()


@pytest.mark.parametrize("spec", ["loguniform:0:3e-2", "loguniform:3e-2:1e-3", "uniform:-1:1",
                                  "uniform:0.1:0.1", "loguniform:1e-3:inf"])
def test_train_bad_eps_dist_bounds(tmp_path: Path, spec: str) -> None:
    with pytest.raises(InvalidParameterError, match="low"):
        train_script.run(["--env", TOY, "--eps-dist", spec, "--out", str(tmp_path / "r"),
                          "--hyperparams", str(write_hp(tmp_path / "hp.yaml", "ppo")), *FAST])


def test_train_bad_eps_dist_bounds_rejected_before_writing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with pytest.raises(InvalidParameterError):
        train_script.run(["--env", TOY, "--eps-dist", "loguniform:0:3e-2", "--out", str(out),
                          *FAST])
    assert not out.exists()


def test_train_bad_timesteps(tmp_path: Path) -> None:
    with pytest.raises(InvalidParameterError, match="--timesteps must be >= 1"):
        train_script.run(["--env", TOY, "--timesteps", "0", "--out", str(tmp_path / "r")])


def test_config_records_the_argv_it_ran(toy_runs: dict[str, Any]) -> None:
    run = toy_runs["ppo"]
    recorded = read_config(run["out"])["argv"]
    assert recorded[-len(run["argv"]):] == run["argv"]


@pytest.mark.parametrize("spec", ["1:2", "abc", "0.1:0.2:0", "0.1:0.2:x", "0.1:0.2:2.5",
                                  "0.01,-0.1", "nan", "0.01,inf", "", ",", "1:2:3:4"])
def test_parse_eps_grid_rejects(spec: str) -> None:
    with pytest.raises(InvalidParameterError, match="eps grid"):
        parse_eps_grid(spec)


def test_parse_eps_grid_accepts() -> None:
    assert parse_eps_grid("0.001:0.035:3") == pytest.approx([0.001, 0.018, 0.035])
    assert parse_eps_grid("0.01") == [0.01]
    assert parse_eps_grid("0.01:0.01:1") == [0.01]
    assert parse_eps_grid(" 0.001, 0.01 ,0.03,") == [0.001, 0.01, 0.03]
    assert parse_eps_grid("0") == [0.0]


@pytest.mark.parametrize("spec", ["1:2", "abc"])
def test_evaluate_bad_eps_grid(spec: str) -> None:
    # the grid is checked before the model is looked for
    with pytest.raises(InvalidParameterError, match="eps grid"):
        evaluate_script.evaluate(["--model", "/nonexistent", "--eps-grid", spec, "--no-plot"])


def test_evaluate_missing_model(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not a finished run"):
        evaluate_script.evaluate(["--model", "/nonexistent", "--eps-grid", "0.01", "--no-plot"])
    (tmp_path / "config.json").write_text("{}")  # config alone is not a finished run
    with pytest.raises(FileNotFoundError, match="model.zip"):
        evaluate_script.load_run(tmp_path)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train" / "evaluate.py"), "--model", "/nonexistent",
         "--eps-grid", "0.01", "--no-plot"],
        capture_output=True, text=True, cwd=ROOT, timeout=120)
    # one line on stderr, argparse's exit status, no traceback
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("evaluate.py: error: /nonexistent is not a finished run")


def test_evaluate_bad_episodes_and_filters(toy_runs: dict[str, Any]) -> None:
    run = str(toy_runs["sac"]["out"])
    with pytest.raises(InvalidParameterError, match="--episodes"):
        evaluate_script.evaluate(["--model", run, "--episodes", "0", "--no-plot"])
    with pytest.raises(InvalidParameterError, match="bogus"):
        evaluate_script.evaluate(["--model", run, "--filters", "qp,bogus", "--eps-grid",
                                  "0.01", "--episodes", "1", "--no-plot"])
    with pytest.raises(SystemExit) as exc:
        evaluate_script.main([])  # --model is required
    assert exc.value.code == 2


def test_evaluate_writes_table_matching_violation_rates(
        toy_runs: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = toy_runs["ppo"]["out"]
    assert evaluate_script.main(["--model", str(run), "--eps-grid", "0.01,0.2", "--episodes",
                                 "2", "--seed", "7", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "| filter | eps |" in printed and f"wrote {tmp_path / 'eval.csv'}" in printed
    assert (tmp_path / "violation_rate.png").stat().st_size > 0
    assert not (run / "eval.csv").exists()  # --out honoured
    import csv

    with open(tmp_path / "eval.csv") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == evaluate_script.COLUMNS
        rows = list(reader)
    # default filters: the training filter, then "none"
    assert [(r["filter"], float(r["eps"])) for r in rows] == [
        ("qp", 0.01), ("qp", 0.2), ("none", 0.01), ("none", 0.2)]
    model, _, transform = evaluate_script.load_run(run)
    for f in ("qp", "none"):
        direct = violation_rates(model, TOY, [0.01, 0.2], 2, 7, filter=f, obs_transform=transform)
        for d, r in zip(direct, [r for r in rows if r["filter"] == f]):
            for key in evaluate_script.COLUMNS[1:]:
                assert float(r[key]) == pytest.approx(float(d[key]), rel=1e-12), key


# ---------------------------------------------------------------------------------------------
# common.py: hyperparameter files
# ---------------------------------------------------------------------------------------------

def test_load_hyperparams_validation(tmp_path: Path) -> None:
    with pytest.raises(InvalidParameterError, match="a2c"):
        common_script.load_hyperparams("a2c", TOY)
    with pytest.raises(InvalidParameterError, match="sp_gym/Nope-v0"):
        common_script.load_hyperparams("ppo", "sp_gym/Nope-v0")
    f = tmp_path / "only_arm.yaml"
    f.write_text(yaml.safe_dump({ARM: PPO_HP}))
    with pytest.raises(InvalidParameterError, match="no hyperparameters for 'sp_gym/Toy-v0'"):
        common_script.load_hyperparams("ppo", TOY, str(f))
    assert common_script.load_hyperparams("ppo", ARM, str(f)) == PPO_HP


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_default_hyperparams_build_models(tmp_path: Path, algo: str) -> None:
    import torch

    data = yaml.safe_load((common_script.HYPERPARAMS / f"{algo}.yaml").read_text())
    for env_id in sp_gym.ENV_IDS:  # every registered env has a block
        hp = common_script.load_hyperparams(algo, env_id)
        assert hp == data[env_id]
        assert eval(hp["policy_kwargs"], {"dict": dict})["net_arch"] == [64, 64]  # noqa: S307
    hp = common_script.load_hyperparams(algo, TOY)
    args = train_script.build_parser().parse_args(["--env", TOY, "--algo", algo,
                                                   "--out", str(tmp_path)])
    venv = train_script.make_vec_env(args, hp, tmp_path)
    assert venv.num_envs == hp["n_envs"]
    model = train_script.build_model(args, hp, venv, tmp_path)
    assert isinstance(model, sb3_class(algo))
    assert model.gamma == hp["gamma"] and model.seed == 0
    if algo == "ppo":
        assert model.n_steps == hp["n_steps"] and model.batch_size == hp["batch_size"]
        assert torch.allclose(model.policy.log_std, torch.full_like(model.policy.log_std, -1.0))
    else:
        assert model.learning_starts == hp["learning_starts"]
        assert model.buffer_size == hp["buffer_size"]
    if algo == "td3":
        np.testing.assert_allclose(model.action_noise._sigma, [hp["action_noise_std"]])
    venv.close()


# ---------------------------------------------------------------------------------------------
# SafetyStatsCallback
# ---------------------------------------------------------------------------------------------

def _callback(window: int, print_freq: int) -> tuple[SafetyStatsCallback, Any]:
    from stable_baselines3.common.logger import Logger

    model = SimpleNamespace(get_env=lambda: SimpleNamespace(num_envs=2),
                            logger=Logger(folder=None, output_formats=[]), num_timesteps=0)
    cb = SafetyStatsCallback(window=window, print_freq=print_freq)
    cb.init_callback(model)
    cb.on_training_start({}, {})
    return cb, model


def _drive(cb: SafetyStatsCallback, model: Any) -> None:
    """env 0: intervenes at 3 of 4 steps, violates (margin -0.1); env 1: two clean steps."""
    flags = [(True, False), (False, False), (True, False), (True, False)]
    for k, (i0, i1) in enumerate(flags):
        d0, d1 = k == 3, k == 1
        infos = [{"filter/intervened": i0}, {"filter/intervened": i1}]
        if d0:
            infos[0].update({"safety/violation": True, "safety/min_margin": -0.1})
        if d1:
            infos[1].update({"safety/violation": False, "safety/min_margin": 0.5})
        model.num_timesteps += 2
        cb.update_locals({"infos": infos, "dones": np.array([d0, d1])})
        assert cb.on_step()


def test_safety_stats_callback_reads_the_monitors_episode_counts() -> None:
    """With the monitor's ``safety/interventions`` and ``safety/episode_steps`` at episode
    ends, the rate is theirs and the per-step flags are no longer read."""
    cb, model = _callback(window=100, print_freq=0)
    end = {"safety/violation": False, "safety/min_margin": 0.2, "safety/interventions": 3,
           "safety/episode_steps": 4}
    cb.update_locals({"infos": [dict(end), {}], "dones": np.array([True, False])})
    assert cb.on_step()
    # later steps: flags that contradict the counts are ignored
    cb.update_locals({"infos": [{"filter/intervened": True}, {"filter/intervened": True}],
                      "dones": np.array([False, False])})
    assert cb.on_step()
    cb.update_locals({"infos": [{}, {**end, "safety/interventions": 0}],
                      "dones": np.array([False, True])})
    assert cb.on_step()
    cb.on_rollout_end()
    assert model.logger.name_to_value["safety/intervention_rate"] == pytest.approx(
        (3 / 4 + 0 / 4) / 2)


def test_safety_stats_callback_window_stats(capsys: pytest.CaptureFixture[str]) -> None:
    cb, model = _callback(window=100, print_freq=4)
    _drive(cb, model)
    logged = model.logger.name_to_value
    assert "safety/violation_rate" not in logged  # recorded at the rollout's end, not per step
    cb.on_rollout_end()
    assert logged["safety/violation_rate"] == pytest.approx(0.5)
    assert logged["safety/min_margin"] == pytest.approx(-0.1)
    assert logged["safety/intervention_rate"] == pytest.approx((3 / 4 + 0 / 2) / 2)
    out = capsys.readouterr().out
    assert "[8 steps] episodes=2 violation_rate=0.500 intervention_rate=0.375" in out
    assert "min_margin=-0.1000" in out

    cb, model = _callback(window=1, print_freq=0)  # only the last episode (env 0's)
    _drive(cb, model)
    cb.on_rollout_end()
    logged = model.logger.name_to_value
    assert logged["safety/violation_rate"] == 1.0
    assert logged["safety/intervention_rate"] == pytest.approx(0.75)
    assert capsys.readouterr().out == ""


# ---------------------------------------------------------------------------------------------
# RandomEps
# ---------------------------------------------------------------------------------------------

def _draws(env: RandomEps, seed: int, n: int) -> np.ndarray:
    out = [env.reset(seed=seed)[1]["eps"]]
    out += [env.reset()[1]["eps"] for _ in range(n - 1)]
    return np.array(out)


def test_random_eps_loguniform_bounds_and_shape() -> None:
    low, high = 1e-3, 3e-2
    env = RandomEps(gym.make(TOY), low, high)
    e = _draws(env, 0, 3000)
    assert np.all((e >= low) & (e <= high))
    assert len(np.unique(e)) == len(e)
    # log-uniform: median at the geometric mean, log(eps) uniform on [log low, log high]
    assert np.median(e) == pytest.approx(math.sqrt(low * high), rel=0.1)
    assert np.mean(e < (low + high) / 2) == pytest.approx(
        math.log((low + high) / (2 * low)) / math.log(high / low), abs=0.03)
    ks = stats.kstest(np.log(e), stats.uniform(math.log(low), math.log(high / low)).cdf)
    assert ks.pvalue > 1e-3
    # the base env runs at the drawn value, and steps report it
    _, info = env.reset()
    assert env.unwrapped.eps == info["eps"]
    assert env.step(np.zeros(1, np.float32))[4]["eps"] == info["eps"]


def test_random_eps_uniform_shape() -> None:
    e = _draws(RandomEps(gym.make(TOY), 0.0, 0.1, "uniform"), 1, 3000)
    assert np.all((e >= 0.0) & (e <= 0.1))
    assert np.median(e) == pytest.approx(0.05, abs=0.005)
    assert stats.kstest(e, stats.uniform(0.0, 0.1).cdf).pvalue > 1e-3


def test_random_eps_seeded() -> None:
    a = _draws(RandomEps(gym.make(TOY), 1e-3, 3e-2), 42, 20)
    b = _draws(RandomEps(gym.make(TOY), 1e-3, 3e-2), 42, 20)
    c = _draws(RandomEps(gym.make(TOY), 1e-3, 3e-2), 43, 20)
    np.testing.assert_array_equal(a, b)
    assert not np.any(a == c)
    # the initial state is seeded too: same seed, same episode
    e1, e2 = RandomEps(gym.make(TOY), 1e-3, 3e-2), RandomEps(gym.make(TOY), 1e-3, 3e-2)
    np.testing.assert_array_equal(e1.reset(seed=9)[0], e2.reset(seed=9)[0])


@pytest.mark.parametrize("low, high, dist", [
    (0.0, 0.03, "loguniform"), (-1e-3, 0.03, "loguniform"), (0.03, 1e-3, "loguniform"),
    (0.01, 0.01, "uniform"), (-0.1, 0.1, "uniform"), (float("nan"), 0.1, "uniform"),
    (1e-3, float("inf"), "loguniform"),
])
def test_random_eps_rejects_bad_bounds(low: float, high: float, dist: str) -> None:
    with pytest.raises(InvalidParameterError, match="low"):
        RandomEps(gym.make(TOY), low, high, dist)


def test_random_eps_rejects_bad_dist_and_env() -> None:
    with pytest.raises(InvalidParameterError, match="dist"):
        RandomEps(gym.make(TOY), 1e-3, 1e-2, "normal")
    with pytest.raises(TypeError, match="slow-fast"):
        RandomEps(gym.make("CartPole-v1"), 1e-3, 1e-2)


def test_parse_eps_dist() -> None:
    assert parse_eps_dist("loguniform:1e-3:3e-2") == ("loguniform", 1e-3, 3e-2)
    assert parse_eps_dist("uniform:0:0.03") == ("uniform", 0.0, 0.03)
    for bad in ("loguniform", "normal:0:1", "uniform:0:x", "uniform:0:1:2", ""):
        with pytest.raises(InvalidParameterError, match="eps distribution"):
            parse_eps_dist(bad)


def test_make_env_with_eps_dist_draws_per_episode() -> None:
    env = make_env(TOY, None, "qp", eps_dist="uniform:0.01:0.02")
    seen = {env.reset(seed=s)[1]["eps"] for s in range(5)}
    assert len(seen) == 5 and all(0.01 <= e <= 0.02 for e in seen)
    with pytest.raises(InvalidParameterError, match="eps distribution"):
        make_env(TOY, None, "qp", eps_dist="lognormal:1:2")
    with pytest.raises(InvalidParameterError, match="sp_gym/Nope-v0"):
        make_env("sp_gym/Nope-v0")
    with pytest.raises(InvalidParameterError, match="filter"):
        make_env(TOY, 0.1, "lqr")


# ---------------------------------------------------------------------------------------------
# set_eps
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id, eps_from, eps_to, state", [
    (TOY, 0.1, 0.01, [0.3, 0.5]),
    (ARM, 0.02, 0.001, [0.3, 0.1, 0.0, 0.0, 0.0, 0.0]),
])
@pytest.mark.parametrize("filtered", [False, True])
def test_set_eps_matches_fresh_env(env_id: str, eps_from: float, eps_to: float,
                                   state: list[float], filtered: bool) -> None:
    def build(eps: float) -> Any:
        env = gym.make(env_id, eps=eps)
        return CBFSafetyFilter(env, method="qp") if filtered else env

    changed, fresh, old = build(eps_from), build(eps_to), build(eps_from)
    changed.unwrapped.set_eps(eps_to)
    assert changed.unwrapped.eps == eps_to
    trajs = []
    for env in (changed, fresh, old):
        _, info = env.reset(seed=1, options={"state": state})
        rng = np.random.default_rng(0)
        obs, eps_seen = [], {info["eps"]}
        for _ in range(25):
            a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            o, _, _, _, info = env.step(a)
            obs.append(o)
            eps_seen.add(info["eps"])
        trajs.append((np.array(obs), eps_seen))
    (o_changed, e_changed), (o_fresh, e_fresh), (o_old, e_old) = trajs
    assert e_changed == e_fresh == {eps_to} and e_old == {eps_from}
    np.testing.assert_array_equal(o_changed, o_fresh)
    assert not np.allclose(o_changed, o_old)  # the dynamics did change


def test_set_eps_keeps_state_mid_episode() -> None:
    env = gym.make(TOY, eps=0.1).unwrapped
    env.reset(options={"state": [0.3, 0.5]})
    env.step(np.array([1.0]))
    y = np.concatenate([env.x, env.z])
    env.set_eps(0.02)
    np.testing.assert_array_equal(np.concatenate([env.x, env.z]), y)
    assert env.step(np.array([1.0]))[4]["eps"] == 0.02
    for bad in (-0.1, float("nan"), float("inf"), "a"):
        with pytest.raises(InvalidParameterError, match="eps"):
            env.set_eps(bad)
    assert env.eps == 0.02


def test_exact_plant_rejects_set_eps() -> None:
    env = gym.make(PLANT, optimizer="exact").unwrapped
    assert env.eps == 0.0
    with pytest.raises(InvalidParameterError, match="exact"):
        env.set_eps(0.1)
    assert env.eps == 0.0
    env.set_eps(0.0)  # the eps -> 0 limit itself is fine
    with pytest.raises(InvalidParameterError, match="exact"):
        RandomEps(gym.make(PLANT, optimizer="exact"), 1e-3, 1e-2).reset(seed=0)


def test_linear_schedule_strings() -> None:
    lr = train_script.parse_schedule("learning_rate", "lin_3.0e-4")
    assert lr(1.0) == pytest.approx(3e-4) and lr(0.25) == pytest.approx(7.5e-5) and lr(0.0) == 0.0
    for bad in ("exp_3e-4", "lin_fast"):
        with pytest.raises(InvalidParameterError, match="lin_<value>"):
            train_script.parse_schedule("learning_rate", bad)


def test_periodic_evaluation_keeps_the_best_model(tmp_path: Path) -> None:
    hp = write_hp(tmp_path / "hp.yaml", "ppo")
    out = tmp_path / "run"
    argv = ["--env", TOY, "--algo", "ppo", "--filter", "qp", "--eps", "0.05", "--timesteps", "200",
            "--seed", "1", "--out", str(out), "--hyperparams", str(hp), "--eval-freq", "100",
            "--eval-episodes", "1", *FAST]
    with pytest.MonkeyPatch.context() as mp:
        # the toy's 2000-step episodes would make each evaluation slow: cut them short
        mp.setitem(sp_gym.ENV_IDS, TOY, sp_gym.ENV_IDS[TOY])
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        rc, model = train_inprocess(argv)
    assert rc == 0
    for name in ("best_model.zip", "best_vecnormalize.pkl", "best.json", "evaluations.npz"):
        assert (out / name).is_file(), name
    evals = np.load(out / "evaluations.npz")
    assert list(evals["timesteps"]) == [100, 200]
    best = json.loads((out / "best.json").read_text())
    means = evals["results"].mean(axis=1)
    assert best["mean_reward"] == pytest.approx(means.max())
    assert best["timesteps"] == int(evals["timesteps"][int(np.argmax(means))])
    # evaluate.py's default loads the best model and its own normalisation statistics
    best_model, config, transform = evaluate_script.load_run(out, "best")
    final_model, _, _ = evaluate_script.load_run(out, "final")
    assert evaluate_script.run_files(out, "best")[0] == out / "best_model.zip"
    assert config == read_config(out)
    obs = fixed_obs(2)
    from stable_baselines3.common.vec_env import VecNormalize

    stats = VecNormalize.load(str(out / "best_vecnormalize.pkl"), model.get_env().venv)
    np.testing.assert_allclose(transform(obs), stats.normalize_obs(obs), rtol=1e-6)
    # (the evaluation at step 200 runs before that rollout's update, so even a best model from
    # the last evaluation is not the final one; both must load and act)
    assert best_model.predict(obs, deterministic=True)[0].shape == final_model.predict(obs)[0].shape
    with pytest.raises(InvalidParameterError, match="which"):
        evaluate_script.load_run(out, "latest")
    # a fresh run into the same directory (--overwrite) that never evaluates drops the stale
    # best model
    rc, _ = train_inprocess([*(a if a != "100" else "1000" for a in argv), "--overwrite"])
    assert rc == 0 and not (out / "best_model.zip").exists() and not (out / "best.json").exists()
    assert evaluate_script.run_files(out, "best")[0] == out / "model.zip"


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_deterministic_predictor_is_predict_bit_for_bit(toy_runs: dict[str, Any],
                                                         algo: str) -> None:
    model = toy_runs[algo]["model"]
    predictor = callbacks_script.DeterministicPredictor(model)
    assert predictor._lean is (algo == "ppo")  # SAC's actor goes to its own predict
    assert predictor.num_timesteps == model.num_timesteps  # stands in for the model
    import copy

    assert copy.copy(predictor).model is model  # (no recursion through __getattr__)
    model.policy.set_training_mode(True)
    predictor.eval_mode()
    assert not model.policy.training
    n_obs = model.observation_space.shape[0]
    import torch

    for obs in (fixed_obs(n_obs), fixed_obs(n_obs, 1), 30.0 * fixed_obs(n_obs)):
        got, state = predictor.predict(obs, deterministic=True)
        want, _ = model.predict(obs, deterministic=True)
        assert state is None and got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    if algo == "ppo":  # means beyond the action box: the clipping is compared too
        bias = model.policy.action_net.bias
        with torch.no_grad():
            bias += 1.0
        try:
            obs = fixed_obs(n_obs)
            got = predictor.predict(obs, deterministic=True)[0]
            assert np.abs(got).max() == 1.0
            np.testing.assert_array_equal(got, model.predict(obs, deterministic=True)[0])
        finally:
            with torch.no_grad():
                bias -= 1.0
    # one unbatched observation and stochastic actions: the model's own predict
    one = fixed_obs(n_obs, 1)[0]
    np.testing.assert_array_equal(predictor.predict(one, deterministic=True)[0],
                                  model.predict(one, deterministic=True)[0])
    torch.manual_seed(5)
    a = predictor.predict(fixed_obs(n_obs), deterministic=False)[0]
    torch.manual_seed(5)
    np.testing.assert_array_equal(a, model.predict(fixed_obs(n_obs), deterministic=False)[0])


def test_periodic_evaluation_predicts_through_the_lean_path(tmp_path: Path) -> None:
    """The callback's evaluation calls :class:`DeterministicPredictor` and gets SB3's
    ``evaluate_policy`` results of the model itself, episode by episode."""
    from stable_baselines3.common.evaluation import evaluate_policy

    calls: list[int] = []
    lean_predict = callbacks_script.DeterministicPredictor.predict

    def counted(self: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return lean_predict(self, *args, **kwargs)

    hp = write_hp(tmp_path / "hp.yaml", "ppo")
    out = tmp_path / "run"
    argv = ["--env", TOY, "--algo", "ppo", "--filter", "qp", "--eps", "0.05", "--timesteps",
            "100", "--seed", "2", "--out", str(out), "--hyperparams", str(hp), "--eval-freq",
            "100", "--eval-episodes", "2", "--checkpoint-freq", "0", "--eval-worker", "off",
            *FAST]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        mp.setattr(callbacks_script.DeterministicPredictor, "predict", counted)
        rc, _ = train_inprocess(argv)
        assert rc == 0 and len(calls) == 2 * 20
        # the same evaluation with SB3's own predict: the best model, the evaluation env
        # rebuilt with the statistics it was evaluated with
        args = SimpleNamespace(**{**read_config(out)["args"], "resume": False})
        from stable_baselines3.common.vec_env import VecNormalize

        best, _, _ = evaluate_script.load_run(out, "best")
        eval_env = VecNormalize.load(str(out / "best_vecnormalize.pkl"),
                                     train_script.make_vec_env(
                                         args, yaml.safe_load(hp.read_text())[TOY], out,
                                         training=False))
        eval_env.training, eval_env.norm_reward = False, False
        rewards, lengths = evaluate_policy(best, eval_env, n_eval_episodes=2,
                                           deterministic=True, return_episode_rewards=True)
    evals = np.load(out / "evaluations.npz")
    assert list(evals["ep_lengths"][0]) == lengths == [20, 20]
    assert list(evals["results"][0]) == rewards


def _eval_run(tmp_path: Path, name: str, worker: str, seed: int = 4) -> Path:
    """A toy run with four evaluations of two 20-step episodes, ``--eval-worker worker``."""
    hp = tmp_path / "hp.yaml"
    if not hp.exists():
        write_hp(hp, "ppo")
    out = tmp_path / name
    argv = ["--env", TOY, "--algo", "ppo", "--filter", "qp", "--eps", "0.05", "--timesteps",
            "400", "--seed", str(seed), "--out", str(out), "--hyperparams", str(hp),
            "--eval-freq", "100", "--eval-episodes", "2", "--checkpoint-freq", "0",
            "--eval-worker", worker, *FAST]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        assert train_inprocess(argv)[0] == 0
    return out


def _assert_same_evaluations(a: Path, b: Path, algo: str = "ppo") -> None:
    """The two runs' evaluation outputs are the same, bit for bit (the model zips hold save
    times, so their parameters are compared)."""

    ea, eb = np.load(a / "evaluations.npz"), np.load(b / "evaluations.npz")
    assert ea.files == eb.files
    for key in ea.files:
        np.testing.assert_array_equal(ea[key], eb[key], err_msg=key)
    assert json.loads((a / "best.json").read_text()) == json.loads((b / "best.json").read_text())
    for name in ("best_model.zip", "model.zip"):
        np.testing.assert_equal(_params(a / name, algo), _params(b / name, algo), err_msg=name)
    if not (a / "best_vecnormalize.pkl").exists():  # no normalisation: nothing more to compare
        assert not (b / "best_vecnormalize.pkl").exists()
    else:
        _assert_same_statistics(a, b)
    # the logger's eval rows: the same values under the same steps
    def rows(run: Path) -> list[tuple[str, str]]:
        with (run / "progress.csv").open() as fh:
            return [(r["time/total_timesteps"], r["eval/mean_reward"])
                    for r in csv.DictReader(fh) if r.get("eval/mean_reward")]
    assert rows(a) == rows(b) and len(rows(a)) == len(ea["timesteps"])


def _assert_same_statistics(a: Path, b: Path) -> None:
    """The two runs' ``best_vecnormalize.pkl`` hold the same statistics and last observation."""
    import pickle

    sa = pickle.loads((a / "best_vecnormalize.pkl").read_bytes()).__dict__
    sb = pickle.loads((b / "best_vecnormalize.pkl").read_bytes()).__dict__
    assert sa.keys() == sb.keys()
    for key in ("obs_rms", "ret_rms"):
        for attr in ("mean", "var", "count"):
            np.testing.assert_array_equal(getattr(sa[key], attr), getattr(sb[key], attr))
    np.testing.assert_array_equal(sa["old_obs"], sb["old_obs"])  # the last evaluation step's


def test_evaluation_worker_gives_the_in_process_results(tmp_path: Path) -> None:
    """With ``--eval-worker on`` the evaluations run in the forked worker (none in this
    process) and give the in-process run's files, bit for bit; the worker is gone after."""
    import multiprocessing

    calls: list[int] = []
    lean_predict = callbacks_script.DeterministicPredictor.predict

    def counted(self: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(os.getpid())
        return lean_predict(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(callbacks_script.DeterministicPredictor, "predict", counted)
        on = _eval_run(tmp_path, "on", "on")
        assert calls == []  # the parent never evaluated (the child's calls stay in the child)
        off = _eval_run(tmp_path, "off", "off")
        assert len(calls) == 4 * 2 * 20 and set(calls) == {os.getpid()}
    assert list(np.load(on / "evaluations.npz")["timesteps"]) == [100, 200, 300, 400]
    _assert_same_evaluations(on, off)
    assert read_config(on)["eval_worker"] is True and read_config(off)["eval_worker"] is False
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize(("how", "at"), [("raise", 1), ("exit", 1), ("exit", 3)])
def test_evaluation_worker_failure_falls_back_in_process(tmp_path: Path, how: str,
                                                         at: int) -> None:
    """A worker that raises or dies at its ``at``-th evaluation: a RuntimeWarning, training
    finishes, and every evaluation is recorded (run in this process from the failure on; a
    failure at the first gives exactly the in-process run)."""
    evaluate = callbacks_script.ResumableEvalCallback._evaluate_snapshot
    count = [0]

    def failing(self: Any, *args: Any) -> Any:  # runs in the worker only
        count[0] += 1
        if count[0] == at:
            if how == "exit":
                os._exit(3)
            raise RuntimeError("injected evaluation failure")
        return evaluate(self, *args)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(callbacks_script.ResumableEvalCallback, "_evaluate_snapshot", failing)
        with pytest.warns(RuntimeWarning, match="evaluation worker failed") as record:
            broken = _eval_run(tmp_path, "broken", "on")
    message = next(str(w.message) for w in record if w.category is RuntimeWarning
                   and "evaluation worker failed" in str(w.message))
    assert ("injected evaluation failure" in message) if how == "raise" else (
        "exit code 3" in message)
    off = _eval_run(tmp_path, "off", "off")
    evals, ref = np.load(broken / "evaluations.npz"), np.load(off / "evaluations.npz")
    np.testing.assert_array_equal(evals["timesteps"], [100, 200, 300, 400])
    # the evaluations before the failure are the worker's, i.e. the in-process ones
    np.testing.assert_array_equal(evals["results"][:at - 1], ref["results"][:at - 1])
    if at == 1:
        _assert_same_evaluations(broken, off)
    else:  # the rest ran on this process's evaluation env, from its first reset
        assert np.isfinite(evals["results"]).all() and (evals["ep_lengths"] == 20).all()
    np.testing.assert_equal(_params(broken / "model.zip"), _params(off / "model.zip"))


def test_evaluation_worker_that_cannot_start_evaluates_in_process(tmp_path: Path) -> None:
    def no_fork(self: Any) -> None:
        raise OSError("no fork here")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(callbacks_script.ResumableEvalCallback, "_start_worker", no_fork)
        with pytest.warns(RuntimeWarning, match="could not start the evaluation worker"):
            failed = _eval_run(tmp_path, "failed", "on")
    _assert_same_evaluations(failed, _eval_run(tmp_path, "off", "off"))


def test_evaluation_worker_with_sac(tmp_path: Path) -> None:
    """Off-policy models (SAC: actor, critics and target critics in the state dict; no
    normalisation) evaluate in the worker with the in-process results."""
    hp = write_hp(tmp_path / "hp.yaml", "sac")
    runs = {}
    for worker in ("on", "off"):
        out = tmp_path / worker
        argv = ["--env", TOY, "--algo", "sac", "--filter", "qp", "--eps", "0.05",
                "--timesteps", "200", "--seed", "5", "--out", str(out), "--hyperparams",
                str(hp), "--eval-freq", "100", "--eval-episodes", "2", "--checkpoint-freq", "0",
                "--eval-worker", worker, *FAST]
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
            assert train_inprocess(argv)[0] == 0
        runs[worker] = out
    on, off = runs["on"], runs["off"]
    assert read_config(on)["eval_worker"] is True
    assert list(np.load(on / "evaluations.npz")["timesteps"]) == [100, 200]
    _assert_same_evaluations(on, off, "sac")


def test_eval_worker_resolution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    import torch

    available = callbacks_script.eval_worker_available
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    monkeypatch.delitem(sys.modules, "ray", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert available() == (True, "forked evaluation worker")
    monkeypatch.setattr(sys, "platform", "darwin")
    assert available() == (False, "fork is not safe on darwin")
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert available() == (False, "only 1 CPU available")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    assert available() == (False, "torch uses 2 threads")
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    import multiprocessing

    monkeypatch.setattr(multiprocessing.current_process(), "daemon", True)
    assert available()[0] is False and "daemonic" in available()[1]
    monkeypatch.setattr(multiprocessing.current_process(), "daemon", False)
    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(is_initialized=lambda: True))
    assert available() == (False, "running inside Ray")
    # --eval-worker: off and no evaluation never fork; on forks even where auto would not
    def resolve(mode: str, eval_freq: int = 100) -> tuple[bool, str]:
        return train_script.resolve_eval_worker(
            SimpleNamespace(eval_worker=mode, eval_freq=eval_freq))
    assert resolve("auto") == (False, "running inside Ray")
    assert resolve("on") == (True, "--eval-worker on")
    assert resolve("off") == (False, "--eval-worker off")
    assert resolve("on", eval_freq=0) == (False, "no periodic evaluation")

    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    assert available() == (False, "this platform cannot fork")
    with pytest.raises(InvalidParameterError, match="--eval-worker off"):
        resolve("on")
    bad = tmp_path / "bad"
    with pytest.raises(InvalidParameterError, match="os.fork"):
        train_script.run(["--env", TOY, "--out", str(bad), "--eval-worker", "on", *FAST])
    assert not bad.exists()  # refused before anything was written
    with pytest.raises(SystemExit):  # argparse: an unknown mode
        train_script.build_parser().parse_args(["--out", str(tmp_path), "--eval-worker", "yes"])


def test_eval_arguments_are_validated(tmp_path: Path) -> None:
    for bad in (["--eval-freq", "-1"], ["--eval-episodes", "0"]):
        with pytest.raises(InvalidParameterError, match="eval"):
            train_script.run(["--env", TOY, "--out", str(tmp_path / "r"), *bad, *FAST])


def test_yaml_eval_freq_is_the_default_cadence(tmp_path: Path) -> None:
    hp_file = tmp_path / "hp.yaml"
    hp_file.write_text(yaml.safe_dump({TOY: {**PPO_HP, "eval_freq": 100}}))
    base = ["--env", TOY, "--algo", "ppo", "--filter", "qp", "--eps", "0.05", "--seed", "1",
            "--timesteps", "200", "--hyperparams", str(hp_file), "--eval-episodes", "1", *FAST]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        assert train_inprocess([*base, "--out", str(tmp_path / "yaml")])[0] == 0
        # the command line's --eval-freq wins over the yaml's
        cli = ["--out", str(tmp_path / "cli"), "--eval-freq", "200"]
        assert train_inprocess([*base, *cli])[0] == 0
    assert list(np.load(tmp_path / "yaml" / "evaluations.npz")["timesteps"]) == [100, 200]
    assert list(np.load(tmp_path / "cli" / "evaluations.npz")["timesteps"]) == [200]
    # config.json records the cadence used, and eval_freq never reaches the algorithm
    assert read_config(tmp_path / "yaml")["args"]["eval_freq"] == 100
    assert read_config(tmp_path / "cli")["args"]["eval_freq"] == 200
    assert "eval_freq" in common_script.NON_ALGO_KEYS
    for bad in (-5, "often", 2.5, True):
        hp_file.write_text(yaml.safe_dump({TOY: {**PPO_HP, "eval_freq": bad}}))
        with pytest.raises(InvalidParameterError, match="eval_freq"):
            train_script.run([*base, "--out", str(tmp_path / "bad")])
        assert not (tmp_path / "bad").exists()  # refused before anything was written


def test_resume_keeps_the_evaluation_history(tmp_path: Path) -> None:
    hp = write_hp(tmp_path / "hp.yaml", "ppo")
    out = tmp_path / "run"
    base = ["--env", TOY, "--algo", "ppo", "--filter", "qp", "--eps", "0.05", "--seed", "1",
            "--out", str(out), "--hyperparams", str(hp), "--eval-freq", "100",
            "--eval-episodes", "1", "--checkpoint-freq", "100", *FAST]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        assert train_inprocess([*base, "--timesteps", "200"])[0] == 0
        first = np.load(out / "evaluations.npz")["results"].copy()
        assert train_inprocess([*base, "--timesteps", "400", "--resume"])[0] == 0
    evals = np.load(out / "evaluations.npz")
    assert list(evals["timesteps"]) == [100, 200, 300, 400]
    np.testing.assert_array_equal(evals["results"][:2], first)  # the earlier results, unchanged
    assert not list(out.glob("evaluations.partial*"))  # written atomically, nothing left over
    best = json.loads((out / "best.json").read_text())
    assert best["mean_reward"] == pytest.approx(evals["results"].mean(axis=1).max())
