"""The SB3 adapter of the native vector env (:mod:`sp_gym.sb3`) and ``train.py --vec``.

The reference is what ``train.py`` built before the native path existed: single envs (the
:func:`sp_gym.evaluation.make_env` stack, ``SafetyPenalty``, SB3 ``Monitor``) in a
``DummyVecEnv``, built here by ``train.py``'s own ``make_vec_env`` with ``--vec dummy``. With the
same seeds the native stack (``--vec native``) must give the same transitions bit for bit:
observations, rewards, dones, ``terminal_observation``, ``TimeLimit.truncated``, the per-step
safety keys and the episode statistics.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from sp_gym.errors import InvalidParameterError
from sp_gym.sb3 import make_sb3_vec_env, split_infos
from sp_gym.wrappers import MONITOR_INFO_KEYS

ROOT = Path(__file__).resolve().parents[1]
train_script = importlib.import_module("sp_gym.training.train")
common = importlib.import_module("sp_gym.training.common")

ARM = "sp_gym/ArmMotor-v0"
TOY = "sp_gym/Toy-v0"
HORIZON = 30  # short episodes: several ends (truncations) within a test
#: per-step keys compared between the stacks (the filter's status is a name in the single env)
STEP_KEYS = ("cost", "min_margin", "min_margin_constraint", "h", "eps", "nonfinite", "penalty",
             "filter/intervened", "filter/correction", "filter/evals", "filter/fallbacks",
             "TimeLimit.truncated")


def train_args(vec: str, filter: str = "qp", env: str = ARM, seed: int = 3) -> argparse.Namespace:
    return train_script.build_parser().parse_args(
        ["--env", env, "--filter", filter, "--eps", "0.005", "--seed", str(seed),
         "--out", "unused", "--vec", vec])


def train_hp(n_envs: int = 3, env: str = ARM) -> dict[str, Any]:
    hp = common.load_hyperparams("ppo", env)
    hp["n_envs"] = n_envs
    # env kwargs that change the reward and (training envs only) the initial states: the
    # bit-for-bit comparison shows that they reach the native envs as the single ones
    hp["env_kwargs"] = {"max_episode_steps": HORIZON, "target_bonus": 0.5, "bonus_width": 0.2}
    # (a mixture of two start distributions, as the shipped arm recipe trains on)
    hp["train_env_kwargs"] = {"init_noise": [0.3, 0.2], "wide_start_prob": 0.5,
                              "wide_init_noise": [1.0, 0.5]}
    return hp


def build(vec: str, tmp_path: Path, filter: str = "qp", n_envs: int = 3, env: str = ARM,
          training: bool = True, per_step_info: bool = True) -> Any:
    """``train.py``'s training (or evaluation) envs for ``--vec vec``; the native training env
    with ``per_step_info`` (``train.py``'s is ``False``: see
    ``test_train_stack_gives_info_keys_at_episode_ends_only``)."""
    args = train_args(vec, filter, env)
    venv = train_script.make_vec_env(args, train_hp(n_envs, env), tmp_path / vec, training)
    if type(venv).__name__ == "SB3VecEnv":
        assert venv.per_step_info is False  # train.py's
        venv.per_step_info = per_step_info
    return venv


def rollout(venv: Any, steps: int, seed: int | None, action_seed: int = 0) -> list[Any]:
    """``(obs, rewards, dones, infos)`` of every step (and the reset's observations) under the
    same random actions in ``[-1, 1]`` (SB3's clipped policy outputs)."""
    rng = np.random.default_rng(action_seed)
    if seed is not None:
        venv.seed(seed)  # as SB3's algorithms do in their constructor
    trace: list[Any] = [venv.reset().copy()]
    for _ in range(steps):
        actions = rng.uniform(-1.0, 1.0, (venv.num_envs, *venv.action_space.shape))
        obs, rew, done, infos = venv.step(actions.astype(np.float32))
        trace.append((obs.copy(), rew.copy(), done.copy(), infos))
    return trace


def assert_same_traces(a: list[Any], b: list[Any]) -> int:
    """Bit-for-bit equality of two rollouts; returns the number of episode ends."""
    np.testing.assert_array_equal(a[0], b[0])
    ends = 0
    for t, ((oa, ra, da, ia), (ob, rb, db, ib)) in enumerate(zip(a[1:], b[1:], strict=True)):
        assert oa.dtype == ob.dtype == np.float32
        assert ra.dtype == rb.dtype == np.float32
        np.testing.assert_array_equal(oa, ob, err_msg=f"obs at step {t}")
        np.testing.assert_array_equal(ra, rb, err_msg=f"rewards at step {t}")
        np.testing.assert_array_equal(da, db, err_msg=f"dones at step {t}")
        for i, (x, y) in enumerate(zip(ia, ib, strict=True)):
            for key in STEP_KEYS:
                assert (key in x) == (key in y), (t, i, key)
                if key in x:
                    np.testing.assert_array_equal(x[key], y[key], err_msg=f"{key} t={t} env {i}")
            np.testing.assert_array_equal(x["filter/applied"] if "filter/applied" in x else x["u"],
                                          y["filter/applied"] if "filter/applied" in y else y["u"])
            assert ("terminal_observation" in x) == bool(da[i]) == ("terminal_observation" in y)
            if da[i]:
                ends += 1
                np.testing.assert_array_equal(x["terminal_observation"],
                                              y["terminal_observation"])
                assert x["terminal_observation"].dtype == y["terminal_observation"].dtype
                for key in MONITOR_INFO_KEYS:
                    assert x[key] == y[key] or (x[key] != x[key] and y[key] != y[key]), \
                        (t, i, key, x[key], y[key])
                ex, ey = x["episode"], y["episode"]
                assert (ex["r"], ex["l"]) == (ey["r"], ey["l"])
                keys = MONITOR_INFO_KEYS
                assert {k: ex[k] for k in keys} == {k: ey[k] for k in keys}
            else:
                assert not any(k in x or k in y for k in MONITOR_INFO_KEYS + ("episode",))
    return ends


# -- equivalence with train.py's DummyVecEnv of single envs --------------------------------------

@pytest.mark.parametrize("filter", ["none", "qp"])
@pytest.mark.parametrize("seed", [11, None], ids=["seeded", "factory-seeds"])
def test_native_matches_dummy_bit_for_bit(filter, seed, tmp_path):
    dummy, native = build("dummy", tmp_path, filter), build("native", tmp_path, filter)
    assert type(native).__name__ == "SB3VecEnv"
    assert type(dummy).__name__ == "DummyVecEnv"
    assert native.observation_space == dummy.observation_space
    assert native.action_space == dummy.action_space
    steps = 2 * HORIZON + 7
    ends = assert_same_traces(rollout(dummy, steps, seed), rollout(native, steps, seed))
    assert ends == 2 * 3  # every env ended (truncated) twice
    # a second reset continues the generators on both sides (no reseeding)
    np.testing.assert_array_equal(dummy.reset(), native.reset())
    dummy.close()
    native.close()


@pytest.mark.parametrize("vec", ["native", "dummy"])
def test_train_eps_factors_spread_the_training_envs(vec, tmp_path):
    """``train_eps_factors: [lo, hi]``: env ``i`` trains at its own eps, log-spaced from
    ``lo * --eps`` to ``hi * --eps``; the evaluation env stays at ``--eps``."""
    args = train_args(vec)
    hp = {**train_hp(3), "train_eps_factors": [0.4, 4.0]}
    venv = train_script.make_vec_env(args, hp, tmp_path / vec, True)
    want = [0.002, 0.002 * 10 ** 0.5, 0.02]
    np.testing.assert_allclose(np.ravel(venv.get_attr("eps")), want, rtol=1e-12)
    assert train_script.train_eps(args, hp) == pytest.approx(want, rel=1e-12)
    evaluation = train_script.make_vec_env(args, hp, tmp_path / vec, False)
    assert np.ravel(evaluation.get_attr("eps")).tolist() == [0.005]
    venv.close()
    evaluation.close()


def test_train_eps_factors_checked_and_off_under_eps_dist():
    args = train_args("dummy")
    for bad in ([0.4], [4.0, 0.4], [0.0, 1.0], ["a", 1.0], 3.0, [1.0, float("inf")]):
        with pytest.raises(InvalidParameterError, match="train_eps_factors"):
            train_script.train_eps(args, {"n_envs": 2, "train_eps_factors": bad})
    assert train_script.train_eps(args, {"n_envs": 2}) is None
    args.eps_dist = "loguniform:0.001:0.03"
    assert train_script.train_eps(args, {"n_envs": 2, "train_eps_factors": [0.4, 4.0]}) is None
    args.eps_dist, args.eps = None, 0.0  # the reduced model
    assert train_script.train_eps(args, {"n_envs": 2, "train_eps_factors": [0.4, 4.0]}) == [
        0.0, 0.0]


def test_train_stack_gives_info_keys_at_episode_ends_only(tmp_path):
    """``per_step_info=False`` (train.py's): the same transitions; an env whose episode ended
    gets the same ``infos[i]`` as with ``True``, the others ``TimeLimit.truncated`` alone."""
    full = rollout(build("native", tmp_path, "qp"), 2 * HORIZON + 7, seed=3)
    lean = rollout(build("native", tmp_path, "qp", per_step_info=False), 2 * HORIZON + 7,
                   seed=3)
    ends = 0
    for (oa, ra, da, ia), (ob, rb, db, ib) in zip(full[1:], lean[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        for x, y, d in zip(ia, ib, da, strict=True):
            if d:
                ends += 1
                assert x.keys() == y.keys() and "safety/violation" in y and "episode" in y
                x["episode"].pop("t"), y["episode"].pop("t")  # (wall clock)
                for key in x:
                    np.testing.assert_array_equal(x[key], y[key], err_msg=key)
            else:
                assert y == {"TimeLimit.truncated": False} and len(x) > 10
    assert ends == 2 * 3


def test_native_matches_dummy_under_vecnormalize(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    a = VecNormalize(build("dummy", tmp_path, "qp"), gamma=0.99)
    b = VecNormalize(build("native", tmp_path, "qp"), gamma=0.99)
    ta, tb = rollout(a, HORIZON + 3, seed=5), rollout(b, HORIZON + 3, seed=5)
    for (oa, ra, _, _), (ob, rb, _, _) in zip(ta[1:], tb[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)


def test_evaluation_env_matches(tmp_path):
    """``training=False``: one env, the evaluation seed offset and env kwargs, no monitor file;
    a ``DummyVecEnv`` under either ``--vec`` (faster for one env), whose transitions are the
    native stack's with the same seed."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    hp = train_hp()
    for vec in ("dummy", "native"):
        venv = build(vec, tmp_path, training=False)
        assert type(venv) is DummyVecEnv and venv.num_envs == 1
        native = make_sb3_vec_env(ARM, 1, eps=0.005, filter="qp",
                                  intervention_penalty=hp["intervention_penalty"],
                                  violation_penalty=hp["violation_penalty"],
                                  seed=[3 + train_script.EVAL_SEED_OFFSET], **hp["env_kwargs"])
        assert_same_traces(rollout(venv, HORIZON + 2, None), rollout(native, HORIZON + 2, None))
        assert not list((tmp_path / vec / "monitor").glob("*.csv"))


def test_workers_give_the_same_transitions(tmp_path):
    one = make_sb3_vec_env(ARM, 4, eps=0.005, filter="qp", seed=2, max_episode_steps=HORIZON)
    two = make_sb3_vec_env(ARM, 4, eps=0.005, filter="qp", seed=2, max_episode_steps=HORIZON,
                           workers=2)
    try:
        assert two.unwrapped_vector_env.workers == 2
        ends = assert_same_traces(rollout(one, HORIZON + 4, 9), rollout(two, HORIZON + 4, 9))
        assert ends == 4
    finally:
        one.close()
        two.close()


def test_same_step_autoreset_matches_next_step(tmp_path):
    """The native env's ``same_step`` mode: the terminal observation is what ``next_step``
    returns at the end, the new episode's first observation what its autoreset step returns."""
    kw = {"num_envs": 2, "vectorization_mode": "vector_entry_point", "eps": 0.01,
          "max_episode_steps": 5}
    nxt = gym.make_vec(TOY, **kw)
    same = gym.make_vec(TOY, autoreset_mode="same_step", **kw)
    assert same.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    np.testing.assert_array_equal(nxt.reset(seed=4)[0], same.reset(seed=4)[0])
    a = np.full((2, 1), 0.3)
    for _ in range(4):
        o1, r1, *_ = nxt.step(a)
        o2, r2, *_ = same.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
    o1, _, _, trunc1, _ = nxt.step(a)
    o2, _, _, trunc2, info = same.step(a)
    assert trunc1.all() and trunc2.all()
    np.testing.assert_array_equal(info["final_obs"], o1)
    assert info["_final_obs"].all()
    o1_new, _, _, _, info1 = nxt.step(a)  # NEXT_STEP's autoreset step (the reset info)
    np.testing.assert_array_equal(o2, o1_new)
    np.testing.assert_array_equal(info["reset_min_margin"], info1["min_margin"])
    np.testing.assert_array_equal(info["reset_min_margin_constraint"],
                                  info1["min_margin_constraint"])
    _, _, term, trunc, info = same.step(a)  # the new episode's first step is a real step
    assert not (term | trunc).any() and "final_obs" not in info


def test_autoreset_mode_is_checked():
    with pytest.raises(InvalidParameterError, match="autoreset_mode"):
        gym.make_vec(TOY, num_envs=1, vectorization_mode="vector_entry_point",
                     autoreset_mode="disabled")


# -- the SB3 VecEnv API ---------------------------------------------------------------------------

def test_sb3_rejects_next_step_env():
    from sp_gym.sb3 import SB3VecEnv

    venv = gym.make_vec(TOY, num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(InvalidParameterError, match="same_step"):
        SB3VecEnv(venv)
    with pytest.raises(TypeError, match="native vector env"):
        SB3VecEnv(gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync"))


def test_vec_check_nan_and_short_ppo_learn():
    import stable_baselines3 as sb3
    import torch
    from stable_baselines3.common.vec_env import VecCheckNan, VecNormalize

    torch.set_num_threads(1)
    venv = make_sb3_vec_env(ARM, 2, eps=0.005, filter="qp", intervention_penalty=1.0,
                            violation_penalty=100.0, seed=0, max_episode_steps=50)
    checked = VecCheckNan(VecNormalize(venv), raise_exception=True)
    model = sb3.PPO("MlpPolicy", checked, n_steps=64, batch_size=64, n_epochs=1, seed=0,
                    policy_kwargs={"net_arch": [8]}, verbose=0)
    model.learn(256)
    assert model.num_timesteps == 256
    ep = list(model.ep_info_buffer)
    assert len(ep) == 4  # 128 steps per env: 2 episodes of 50 each
    assert all(e["l"] == 50 and "safety/violation" in e for e in ep)
    checked.close()


def test_get_set_attr_env_method_and_wrapped():
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.wrappers import VectorCBFSafetyFilter

    venv = make_sb3_vec_env(TOY, 3, eps=0.02, filter="qp", seed=0)
    assert venv.get_attr("eps") == [0.02, 0.02, 0.02]
    assert venv.get_attr("eps", indices=[1]) == [0.02]
    assert venv.get_attr("render_mode") == [None] * 3
    assert venv.get_attr("method") == ["qp"] * 3  # the filter wrapper's attribute
    dt = venv.get_attr("dt")
    assert dt == [venv.unwrapped_vector_env.dt] * 3
    with pytest.raises(AttributeError, match="no_such_attr"):
        venv.get_attr("no_such_attr")
    venv.set_attr("tag", "x")
    assert venv.get_attr("tag") == ["x"] * 3
    with pytest.raises(InvalidParameterError, match="indices=None"):
        venv.set_attr("tag", "y", indices=[0])
    venv.set_attr("eps", 0.03, indices=[2])  # a per-env array: one entry
    assert venv.get_attr("eps") == [0.02, 0.02, 0.03]
    venv.reset()
    success = venv.env_method("success")
    assert len(success) == 3 and all(isinstance(s, (bool, np.bool_)) for s in success)
    with pytest.raises(InvalidParameterError, match="indices=None"):
        venv.env_method("success", indices=[0])
    assert venv.env_is_wrapped(Monitor) == [True] * 3
    assert venv.env_is_wrapped(VectorCBFSafetyFilter) == [True] * 3
    assert venv.env_is_wrapped(VecNormalize) == [False] * 3
    quiet = make_sb3_vec_env(TOY, 2, filter="none", episode_stats=False)
    assert quiet.env_is_wrapped(Monitor) == [False, False]
    assert quiet.env_is_wrapped(VectorCBFSafetyFilter) == [False, False]


def test_seeding():
    def first_obs(seed: int | None, n: int = 2) -> np.ndarray:
        venv = make_sb3_vec_env(TOY, n, filter="none")
        if seed is not None:
            venv.seed(seed)
        return venv.reset()

    np.testing.assert_array_equal(first_obs(5), first_obs(5))
    assert not np.array_equal(first_obs(5), first_obs(6))
    # SB3's convention: env i gets seed + i, so env 1 of seed 5 is env 0 of seed 6
    np.testing.assert_array_equal(first_obs(5)[1], first_obs(6)[0])
    venv = make_sb3_vec_env(TOY, 2, filter="none")
    venv.seed(5)
    a = venv.reset()
    b = venv.reset()  # the seeds are used once
    assert not np.array_equal(a, b)
    with pytest.raises(InvalidParameterError, match="options"):
        venv.set_options({"state": np.zeros(2)})
        venv.reset()


def test_monitor_file(tmp_path):
    import csv
    import json

    venv = make_sb3_vec_env(TOY, 2, filter="qp", seed=0, max_episode_steps=10,
                            monitor_file=str(tmp_path / "native"))
    trace = rollout(venv, 25, None)
    venv.close()
    lines = (tmp_path / "native.monitor.csv").read_text().splitlines()
    assert json.loads(lines[0].lstrip("#"))["env_id"] == TOY  # SB3 Monitor's header
    rows = list(csv.DictReader(lines[1:]))
    assert len(rows) == 4 and {r["l"] for r in rows} == {"10"}
    assert set(MONITOR_INFO_KEYS) <= set(rows[0])
    episodes = [info["episode"] for _, _, _, infos in trace[1:] for info in infos
                if "episode" in info]
    assert [float(r["r"]) for r in rows] == [e["r"] for e in episodes]


def test_split_infos_masks():
    info = {"a": np.array([1.0, 2.0]), "_a": np.array([True, False]), "b": np.ones((2, 3)),
            "c": 7, "final_obs": np.zeros((2, 1)), "_final_obs": np.array([True, True])}
    infos = split_infos(info, 2)
    assert infos[0]["a"] == 1.0 and "a" not in infos[1]
    assert infos[1]["b"].shape == (3,) and infos[1]["c"] == 7
    assert all("final_obs" not in d for d in infos)


def test_bad_arguments():
    with pytest.raises(InvalidParameterError, match="n_envs"):
        make_sb3_vec_env(TOY, 0)
    with pytest.raises(InvalidParameterError, match="autoreset_mode"):
        make_sb3_vec_env(TOY, 1, autoreset_mode="next_step")
    with pytest.raises(InvalidParameterError, match="workers"):
        make_sb3_vec_env(TOY, 1, workers=2)
    with pytest.raises(InvalidParameterError, match="3 eps values for n_envs=2"):
        make_sb3_vec_env(TOY, 2, eps=[0.1, 0.2, 0.3])
    venv = make_sb3_vec_env(TOY, 2, eps=[0.1, 0.2])  # one per env
    assert np.ravel(venv.get_attr("eps")).tolist() == [0.1, 0.2]
    venv.close()


# -- train.py --vec -----------------------------------------------------------------------------

def test_train_vec_default_and_eps_dist():
    assert train_script.resolve_vec(train_args("native")) == "native"
    assert train_script.resolve_vec(train_args("dummy")) == "dummy"
    args = train_script.build_parser().parse_args(["--out", "x"])
    assert args.vec is None and train_script.resolve_vec(args) == "native"
    args = train_script.build_parser().parse_args(["--out", "x", "--eps-dist",
                                                   "loguniform:1e-3:1e-2"])
    assert train_script.resolve_vec(args) == "dummy"
    args.vec = "native"
    with pytest.raises(InvalidParameterError, match="--vec dummy"):
        train_script.resolve_vec(args)


def test_train_native_and_dummy_train_the_same_model(tmp_path, capsys):
    """Same seeds, same transitions: ``--vec native`` and ``--vec dummy`` learn the same
    weights (and record ``vec`` in config.json)."""
    import json

    import stable_baselines3 as sb3
    import torch
    import yaml

    hp = {"n_envs": 2, "normalize": True, "policy": "MlpPolicy", "n_steps": 32, "batch_size": 32,
          "n_epochs": 2, "gamma": 0.98, "policy_kwargs": "dict(net_arch=[8])",
          "env_kwargs": {"max_episode_steps": 20}, "intervention_penalty": 0.5,
          "violation_penalty": 10.0}
    hp_file = tmp_path / "hp.yaml"
    hp_file.write_text(yaml.safe_dump({TOY: hp}))
    params = {}
    for vec in ("native", "dummy"):
        out = tmp_path / vec
        rc = train_script.main(["--env", TOY, "--filter", "qp", "--eps", "0.05", "--seed", "1",
                                "--out", str(out), "--hyperparams", str(hp_file),
                                "--timesteps", "128", "--eval-freq", "0", "--checkpoint-freq",
                                "0", "--no-progress-bar", "--vec", vec])
        assert rc == 0, capsys.readouterr().err
        config = json.loads((out / "config.json").read_text())
        assert config["vec"] == config["args"]["vec"] == vec
        monitors = sorted(p.name for p in (out / "monitor").glob("*.monitor.csv"))
        assert monitors == (["native.monitor.csv"] if vec == "native"
                            else ["0.monitor.csv", "1.monitor.csv"])
        params[vec] = sb3.PPO.load(str(out / "model.zip")).policy.state_dict()
    for key, value in params["native"].items():
        assert torch.equal(value, params["dummy"][key]), key


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_off_policy_algorithms_learn_on_the_native_env(algo):
    """SAC and TD3 (``n_envs`` 1, replay buffer with ``terminal_observation``) run on it."""
    import stable_baselines3 as sb3
    import torch

    torch.set_num_threads(1)
    venv = make_sb3_vec_env(TOY, 1, eps=0.02, filter="qp", seed=0, max_episode_steps=40)
    cls = {"sac": sb3.SAC, "td3": sb3.TD3}[algo]
    model = cls("MlpPolicy", venv, learning_starts=50, batch_size=32, train_freq=8,
                gradient_steps=1, buffer_size=1000, policy_kwargs={"net_arch": [8]}, seed=0)
    model.learn(120)
    assert model.num_timesteps == 120 and model.replay_buffer.size() == 120
    assert len(model.ep_info_buffer) == 3  # episodes of 40 steps


def test_module_imports_without_sb3():
    """``import sp_gym.sb3`` (and the core package) works without stable-baselines3; using
    the adapter then says what to install."""
    import subprocess

    code = ("import sys; sys.modules['stable_baselines3'] = None; sys.modules['torch'] = None\n"
            "import sp_gym, sp_gym.sb3, sp_gym.wrappers\n"
            "try:\n    sp_gym.sb3.SB3VecEnv\nexcept ImportError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert "ERR sp_gym.sb3 needs stable-baselines3: pip install 'sp_gym[train]'" in out.stdout


def test_vector_penalty_needs_the_filter_for_interventions():
    from sp_gym.wrappers import VectorSafetyPenalty

    with pytest.raises(TypeError, match="VectorCBFSafetyFilter"):
        make_sb3_vec_env(TOY, 2, filter="none", intervention_penalty=1.0)
    with pytest.raises(InvalidParameterError, match="violation"):
        VectorSafetyPenalty(gym.make_vec(TOY, num_envs=1, vectorization_mode="vector_entry_point"),
                            violation=-1.0)
    venv = make_sb3_vec_env(TOY, 2, filter="none", violation_penalty=2.0, seed=0)
    venv.reset()
    _, rew, _, infos = venv.step(np.ones((2, 1), dtype=np.float32))
    assert all(info["penalty"] == 2.0 * info["cost"] for info in infos)


# ---------------------------------------------------------------------------------------------
# LeanVecNormalize: SB3's VecNormalize, the same numbers bit for bit
# ---------------------------------------------------------------------------------------------

def _scripted_vec_env(n: int = 4, dim: int = 5, steps: int = 200, seed: int = 0) -> Any:
    """An SB3 VecEnv replaying random float32 observations over six orders of magnitude,
    rewards, and episode ends carrying ``terminal_observation``; it records the actions."""
    from stable_baselines3.common.vec_env import VecEnv

    rng = np.random.default_rng(seed)
    scale = np.logspace(-3, 3, dim)
    obs = (rng.normal(size=(steps + 1, n, dim)) * scale + scale).astype(np.float32)
    rew = rng.normal(size=(steps, n)).astype(np.float32) * 10
    dones = rng.random((steps, n)) < 0.1

    class Scripted(VecEnv):
        def __init__(self) -> None:
            super().__init__(n, gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32),
                             gym.spaces.Box(-1, 1, (1,), np.float32))
            self.t = 0
            self.actions: list[np.ndarray] = []

        def reset(self) -> np.ndarray:
            self.t = 0
            return obs[0].copy()

        def step_async(self, actions: np.ndarray) -> None:
            self.actions.append(actions)

        def step_wait(self) -> Any:
            t = self.t
            self.t += 1
            infos: list[dict[str, Any]] = [{} for _ in range(n)]
            for i in np.flatnonzero(dones[t]):
                infos[i]["terminal_observation"] = obs[t + 1, i] * 2 + 1
            return obs[t + 1].copy(), rew[t].copy(), dones[t].copy(), infos

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [None] * n

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            pass

        def env_method(self, *args: Any, **kwargs: Any) -> list[Any]:
            return [None] * n

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            return [False] * n

    return Scripted()


def _assert_same_stats(a: Any, b: Any, returns: bool = True) -> None:
    assert a.norm_obs == b.norm_obs
    for name in ("obs_rms", "ret_rms")[0 if a.norm_obs else 1:]:
        ra, rb = getattr(a, name), getattr(b, name)
        assert ra.count == rb.count
        np.testing.assert_array_equal(ra.mean, rb.mean)
        np.testing.assert_array_equal(ra.var, rb.var)
    if returns:
        np.testing.assert_array_equal(a.returns, b.returns)


@pytest.mark.parametrize("kwargs, n", [({}, 4), ({"norm_reward": False}, 4),
                                       ({"norm_obs": False}, 4), ({"training": False}, 4),
                                       ({"clip_obs": 0.5, "gamma": 0.9}, 4),
                                       # batch sizes across numpy's pairwise-sum branches
                                       ({}, 1), ({}, 3), ({}, 9), ({}, 17), ({}, 130)])
def test_lean_vec_normalize_matches_sb3_bit_for_bit(kwargs, n, monkeypatch):
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym._jit import HAVE_NUMBA
    from sp_gym.sb3 import LeanVecNormalize, lean_vec_normalize

    compiled = []  # which steps took the one-call kernel
    original = LeanVecNormalize._compiled_step

    def spy(self, *args):
        out = original(self, *args)
        compiled.append(out is not None)
        return out

    monkeypatch.setattr(LeanVecNormalize, "_compiled_step", spy)
    ref = VecNormalize(_scripted_vec_env(n), **kwargs)
    lean = lean_vec_normalize(VecNormalize(_scripted_vec_env(n), **kwargs))
    assert type(lean) is LeanVecNormalize and isinstance(lean, VecNormalize)
    np.testing.assert_array_equal(ref.reset(), lean.reset())
    ends = 0
    for _ in range(200):
        a = np.zeros((n, 1), np.float32)
        (oa, ra, da, ia), (ob, rb, db, ib) = ref.step(a), lean.step(a)
        assert oa.dtype == ob.dtype and ra.dtype == rb.dtype
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        for x, y in zip(ia, ib, strict=True):
            assert x.keys() == y.keys()
            if "terminal_observation" in x:
                ends += 1
                np.testing.assert_array_equal(x["terminal_observation"],
                                              y["terminal_observation"])
        np.testing.assert_array_equal(ref.get_original_obs(), lean.get_original_obs())
        np.testing.assert_array_equal(ref.get_original_reward(), lean.get_original_reward())
        _assert_same_stats(ref, lean)
    assert ends > 10 * n
    # the kernel where it applies (numba compiled; else numpy's calls)
    assert len(compiled) == 200
    applies = HAVE_NUMBA and all(kwargs.get(k, True)
                                 for k in ("training", "norm_obs", "norm_reward"))
    assert all(compiled) if applies else not any(compiled)
    probe = np.linspace(-5, 5, 20, dtype=np.float32).reshape(4, 5)
    np.testing.assert_array_equal(ref.normalize_obs(probe), lean.normalize_obs(probe))
    assert lean.normalize_obs(probe) is not probe


def test_lean_vec_normalize_on_the_arm_stack(tmp_path):
    """On the training stack itself (terminal observations at the horizon included)."""
    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.sb3 import lean_vec_normalize

    a = VecNormalize(build("native", tmp_path, "qp"), gamma=0.99)
    b = lean_vec_normalize(VecNormalize(build("native", tmp_path, "qp"), gamma=0.99))
    ta, tb = rollout(a, HORIZON + 3, seed=5), rollout(b, HORIZON + 3, seed=5)
    for (oa, ra, da, ia), (ob, rb, db, ib) in zip(ta[1:], tb[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        for x, y in zip(ia, ib, strict=True):
            if "terminal_observation" in x:
                np.testing.assert_array_equal(x["terminal_observation"],
                                              y["terminal_observation"])
    _assert_same_stats(a, b)
    a.close()
    b.close()


def test_lean_vec_normalize_saves_a_plain_vec_normalize(tmp_path):
    """``save`` writes a file that SB3 loads as its own ``VecNormalize`` (no sp_gym class in
    the pickle); :func:`lean_vec_normalize` turns it back, statistics intact."""
    import pickle

    from stable_baselines3.common.vec_env import VecNormalize

    from sp_gym.sb3 import LeanVecNormalize, lean_vec_normalize

    lean = lean_vec_normalize(VecNormalize(_scripted_vec_env()))
    lean.reset()
    for _ in range(50):
        lean.step(np.zeros((4, 1), np.float32))
    path = tmp_path / "vecnormalize.pkl"
    lean.save(str(path))
    assert b"sp_gym" not in path.read_bytes()
    loaded = VecNormalize.load(str(path), _scripted_vec_env())
    assert type(loaded) is VecNormalize
    _assert_same_stats(lean, loaded, returns=False)  # (set_venv zeroes the returns)
    assert type(lean_vec_normalize(loaded)) is LeanVecNormalize
    assert type(pickle.loads(pickle.dumps(lean))) is VecNormalize
    with pytest.raises(TypeError, match="needs an SB3 VecNormalize, got list"):
        lean_vec_normalize([])


@pytest.mark.parametrize("env_id, filter_method", [
    ("sp_gym/ArmMotor-v0", "none"), ("sp_gym/ArmMotor-v0", "qp"), ("sp_gym/Toy-v0", "none"),
    ("sp_gym/Toy-v0", "qp"), ("sp_gym/PlantOptimizer-v0", "none")])
def test_sb3_env_checker_passes_on_the_training_stack(env_id: str, filter_method: str) -> None:
    # SB3's check_env on each env of the training stack (--vec dummy builds exactly these;
    # the native SB3VecEnv steps the same transitions, test_native_matches_dummy_bit_for_bit),
    # with every checker warning an error: spaces, reset/step signatures, dtypes, the [-1, 1]
    # action space SB3 recommends
    import warnings

    from stable_baselines3.common.env_checker import check_env

    from sp_gym.evaluation import make_env
    from sp_gym.wrappers import SafetyPenalty

    env = make_env(env_id, eps=0.01, filter=filter_method)
    if filter_method != "none":
        env = SafetyPenalty(env, intervention=1.0, violation=100.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        check_env(env, warn=True, skip_render_check=True)
