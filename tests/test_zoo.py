"""Tests of the rl-zoo3 drop-in (:mod:`sp_gym.training.zoo`).

* :func:`outer_monitor` on a stub env whose wrapper adds an episode-end key above SB3's
  ``Monitor`` (as rl-zoo3 stacks them): the key reaches ``monitor.csv`` and
  ``info["episode"]``, the inner ``Monitor`` is gone from the chain, bad use raises;
* the shipped files agree with ``sp_gym/training/hyperparams`` (the algorithm's keywords,
  ``n_envs``, ``normalize``, the penalties) and list the filter stack in ``sp-gym train``'s
  order; ``python -m sp_gym.training.zoo`` prints their paths;
* ``python -m rl_zoo3.train --algo ppo --env sp_gym/ArmMotor-v0 -n 4096 --conf-file ...
  -params n_envs:4`` in a subprocess (4 envs, so that each ends an episode): the filter ran
  (interventions in the monitor logs, the callback's
  ``safety/intervention_rate`` logged) and the saved model and normalisation load.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml

from sp_gym.errors import InvalidParameterError
from sp_gym.training.common import NON_ALGO_KEYS, load_hyperparams
from sp_gym.training.zoo import ZOO_ALGOS, conf_file, outer_monitor
from sp_gym.wrappers import MONITOR_INFO_KEYS

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.monitor import Monitor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: keys of a zoo file that are rl-zoo3's own (not the algorithm's constructor keywords)
ZOO_KEYS = ("n_timesteps", "n_envs", "normalize", "env_kwargs", "env_wrapper", "callback",
            "noise_type", "noise_std")


class CountEnv(gym.Env):
    """Episodes of 3 steps; reward = the step index (1, 2, 3)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.k = 0
        return np.zeros(1, np.float32), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self.k += 1
        return np.full(1, self.k, np.float32), float(self.k), self.k == 3, False, {}


class EpisodeKey(gym.Wrapper):
    """Adds ``info["ep_key"] = 10 * episode number`` at episode end (like SafetyMonitor)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episodes = 0

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, rew, term, trunc, info = self.env.step(action)
        if term or trunc:
            self.episodes += 1
            info["ep_key"] = 10 * self.episodes
        return obs, rew, term, trunc, info


def test_outer_monitor_logs_keys_of_the_wrappers_above(tmp_path: Path) -> None:
    inner = Monitor(CountEnv(), str(tmp_path / "0"), info_keywords=("ep_key",))
    env = outer_monitor(EpisodeKey(inner))
    assert isinstance(env, Monitor) and isinstance(env.env, EpisodeKey)
    assert isinstance(env.env.env, CountEnv)  # the inner Monitor is out of the chain
    assert env.info_keywords == ("ep_key",)  # the inner Monitor's monitor_kwargs carried over
    episodes = []
    for _ in range(2):
        env.reset()
        done = False
        while not done:
            _, _, term, trunc, info = env.step(np.zeros(1))
            done = term or trunc
        episodes.append(info["episode"])
    env.close()
    assert [(e["r"], e["l"], e["ep_key"]) for e in episodes] == [(6.0, 3, 10), (6.0, 3, 20)]
    lines = (tmp_path / "0.monitor.csv").read_text().splitlines()
    rows = list(csv.DictReader(lines[1:]))
    assert [(float(r["r"]), int(r["l"]), int(r["ep_key"])) for r in rows] == [
        (6.0, 3, 10), (6.0, 3, 20)]


def test_outer_monitor_defaults_and_errors() -> None:
    env = outer_monitor(EpisodeKey(Monitor(CountEnv())))
    assert env.info_keywords == MONITOR_INFO_KEYS and env.results_writer is None
    env = outer_monitor(Monitor(CountEnv()), info_keywords=("x",))  # the Monitor outermost
    assert isinstance(env.env, CountEnv) and env.info_keywords == ("x",)
    with pytest.raises(InvalidParameterError, match="no stable_baselines3 Monitor"):
        outer_monitor(EpisodeKey(CountEnv()))
    with pytest.raises(InvalidParameterError, match="'a2c'"):
        conf_file("a2c")


def _wrapper_names(block: dict[str, Any]) -> list[str]:
    return [next(iter(w)) if isinstance(w, dict) else w for w in block["env_wrapper"]]


def _wrapper_kwargs(block: dict[str, Any], name: str) -> dict[str, Any]:
    for w in block["env_wrapper"]:
        if isinstance(w, dict) and name in w:
            return dict(w[name] or {})
    return {}


@pytest.mark.parametrize("algo", ZOO_ALGOS)
def test_zoo_files_agree_with_train_hyperparams(algo: str) -> None:
    data = yaml.safe_load(conf_file(algo).read_text())
    assert data, f"{conf_file(algo)} is empty"
    for env_id, block in data.items():
        hp = load_hyperparams(algo, env_id)
        algo_kw = {k: v for k, v in block.items() if k not in ZOO_KEYS and k != "policy"}
        assert block["policy"] == hp.get("policy", "MlpPolicy")
        assert algo_kw == {k: v for k, v in hp.items() if k not in NON_ALGO_KEYS}, env_id
        assert block["n_envs"] == hp.get("n_envs", 1)
        assert block["normalize"] == hp.get("normalize", False)
        assert block.get("noise_std") == hp.get("action_noise_std")
        assert float(block["n_timesteps"]) > 0
        env_kw = dict(block.get("env_kwargs") or {})
        assert env_kw.pop("eps", 0.005) == 0.005  # sp-gym train's default --eps
        assert env_kw == {**(hp.get("env_kwargs") or {}), **(hp.get("train_env_kwargs") or {})}
        names = _wrapper_names(block)
        penalty = bool(hp.get("intervention_penalty") or hp.get("violation_penalty"))
        assert names == (["sp_gym.wrappers.CBFSafetyFilter", "sp_gym.wrappers.SafetyMonitor",
                          "gymnasium.wrappers.RescaleAction"]
                         + (["sp_gym.wrappers.SafetyPenalty"] if penalty else [])
                         + ["sp_gym.training.zoo.outer_monitor"]), env_id
        assert _wrapper_kwargs(block, "sp_gym.wrappers.CBFSafetyFilter") == {"method": "qp"}
        assert _wrapper_kwargs(block, "gymnasium.wrappers.RescaleAction") == {
            "min_action": -1.0, "max_action": 1.0}
        if penalty:
            assert _wrapper_kwargs(block, "sp_gym.wrappers.SafetyPenalty") == {
                "intervention": hp.get("intervention_penalty", 0.0),
                "violation": hp.get("violation_penalty", 0.0)}
        assert [next(iter(c)) if isinstance(c, dict) else c for c in block["callback"]] == [
            "sp_gym.training.callbacks.SafetyStatsCallback"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_conf_file_printed_by_module() -> None:
    for algo in ZOO_ALGOS:
        res = subprocess.run([sys.executable, "-m", "sp_gym.training.zoo", algo],
                             capture_output=True, text=True, env=_env(), check=True)
        assert Path(res.stdout.strip()) == conf_file(algo) and conf_file(algo).is_file()
    res = subprocess.run([sys.executable, "-m", "sp_gym.training.zoo", "a2c"],
                         capture_output=True, text=True, env=_env())
    assert res.returncode == 2 and "a2c" in res.stderr


def test_rl_zoo3_trains_ppo_through_the_filter(tmp_path: Path) -> None:
    pytest.importorskip("rl_zoo3")
    import stable_baselines3 as sb3
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "sp_gym/ArmMotor-v0",
           "--gym-packages", "sp_gym", "-n", "4096", "--conf-file", str(conf_file("ppo")),
           "-f", str(tmp_path / "logs"), "--seed", "0", "--eval-freq", "-1",
           "--device", "cpu", "-params", "n_envs:4"]  # 4 envs: an episode ends in 4096 steps
    res = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=tmp_path,
                         timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "safety/" in res.stdout and "intervention_rate" in res.stdout  # the callback logged
    run = tmp_path / "logs" / "ppo" / "sp_gym-ArmMotor-v0_1"
    monitors = sorted(run.glob("*.monitor.csv"))
    assert len(monitors) == 4
    rows = []
    for m in monitors:
        lines = m.read_text().splitlines()
        header = lines[1].split(",")
        assert header[:3] == ["r", "l", "t"] and header[3:] == list(MONITOR_INFO_KEYS)
        rows += list(csv.DictReader(lines[1:]))
    assert len(rows) == 4  # 4096 steps = one 1000-step episode per env
    assert all(int(r["l"]) == int(r["safety/episode_steps"]) == 1000 for r in rows)
    # the filter corrected the random policy's input, and the penalty shaped the reward
    assert sum(int(r["safety/interventions"]) for r in rows) > 0
    model = sb3.PPO.load(run / "sp_gym-ArmMotor-v0.zip", device="cpu")
    assert model.observation_space.shape == (6,) and model.action_space.shape == (2,)
    venv = VecNormalize.load(str(run / "sp_gym-ArmMotor-v0" / "vecnormalize.pkl"),
                             DummyVecEnv([lambda: gym.make("sp_gym/ArmMotor-v0")]))
    assert venv.obs_rms.count > 4096
