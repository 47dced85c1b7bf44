"""LeanPPO against SB3's PPO: the same policy calls, rollouts and training, bit for bit."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

th = pytest.importorskip("torch")
sb3 = pytest.importorskip("stable_baselines3")

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

from sp_gym.sb3 import make_sb3_vec_env  # noqa: E402
from sp_gym.training.lean_ppo import LeanPPO, rollout_step  # noqa: E402

ARM = "sp_gym/ArmMotor-v0"


def _arm_venv(n_envs: int = 2) -> Any:
    # short episodes, so that rollouts cross episode ends (truncation bootstrap, resets)
    return make_sb3_vec_env(ARM, n_envs=n_envs, eps=0.005, filter="qp", seed=0,
                            intervention_penalty=1.0, violation_penalty=100.0,
                            max_episode_steps=40)


class _Record(BaseCallback):
    """Records what the rollout loop shows callbacks at every step."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[Any, ...]] = []

    def _on_step(self) -> bool:
        if self.n_calls == 40:  # mid-rollout after a training phase, as the eval fallback does
            copy.deepcopy(self.model.policy)
        loc = self.locals
        self.seen.append((loc["clipped_actions"].copy(), loc["rewards"].copy(),
                          loc["dones"].copy(), [sorted(i) for i in loc["infos"]],
                          loc["values"].clone(), loc["log_probs"].clone()))
        return True

    def _on_rollout_end(self) -> None:  # the policy's distribution as the rollout left it
        dist = self.model.policy.action_dist.distribution
        self.seen.append((dist.loc.clone(), dist.scale.clone()))


def _train(cls: type, make_env: Any, steps: int, **kw: Any) -> tuple[Any, _Record]:
    th.manual_seed(0)
    model = cls("MlpPolicy", make_env(), seed=0, n_steps=32, batch_size=32, n_epochs=2,
                device="cpu", **kw)
    rec = _Record()
    model.learn(steps, callback=rec)
    assert any(len(x) == 2 for x in rec.seen)  # a rollout ended
    return model, rec


def _assert_same_run(a: Any, b: Any, ra: _Record, rb: _Record) -> None:
    assert a.num_timesteps == b.num_timesteps
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert th.equal(sa[k], sb[k]), k
    for k in ("observations", "actions", "rewards", "returns", "advantages", "values",
              "log_probs", "episode_starts"):
        np.testing.assert_array_equal(getattr(a.rollout_buffer, k),
                                      getattr(b.rollout_buffer, k), err_msg=k)
    assert len(ra.seen) == len(rb.seen) > 0
    for x, y in zip(ra.seen, rb.seen):
        for u, v in zip(x, y):
            if isinstance(u, th.Tensor):
                assert th.equal(u, v)
            elif isinstance(u, np.ndarray):
                np.testing.assert_array_equal(u, v)
            else:
                assert u == v


@pytest.mark.parametrize("policy_kwargs", [
    {"net_arch": [64, 64]},  # the recipe's
    {"net_arch": {"pi": [32], "vf": [16, 16]}, "activation_fn": th.nn.ReLU,
     "share_features_extractor": False, "log_std_init": -0.5},
])
def test_same_run_as_ppo_on_the_arm(policy_kwargs: dict[str, Any]) -> None:
    # two updates of 2 x 32 steps through the filter, episodes of 40 steps
    a, ra = _train(sb3.PPO, _arm_venv, 128, policy_kwargs=policy_kwargs)
    assert rollout_step(a.policy) is not None  # LeanPPO takes its own path here
    b, rb = _train(LeanPPO, _arm_venv, 128, policy_kwargs=policy_kwargs)
    assert any(x[2].any() for x in ra.seen if len(x) > 2)  # an episode ended (bootstrap)
    _assert_same_run(a, b, ra, rb)


def test_same_run_on_pendulum_with_one_dim_actions() -> None:
    def make() -> Any:
        return make_vec_env("Pendulum-v1", n_envs=3, seed=1)

    a, ra = _train(sb3.PPO, make, 96, policy_kwargs={"net_arch": [8]})
    b, rb = _train(LeanPPO, make, 96, policy_kwargs={"net_arch": [8]})
    _assert_same_run(a, b, ra, rb)


@pytest.mark.parametrize("case", ["sde", "inplace_relu", "hook", "subclass"])
def test_uncovered_policies_take_sb3s_loop(case: str) -> None:
    kw: dict[str, Any] = {}
    if case == "sde":
        kw = {"use_sde": True}
    elif case == "inplace_relu":
        kw = {"policy_kwargs": {"activation_fn": lambda: th.nn.ReLU(inplace=True)}}
    model = LeanPPO("MlpPolicy", _arm_venv(), seed=0, n_steps=32, batch_size=32, n_epochs=1,
                    device="cpu", **kw)
    if case == "hook":
        model.policy.action_net.register_forward_hook(lambda *a: None)
    if case == "subclass":
        from stable_baselines3.common.policies import ActorCriticPolicy

        class Mine(ActorCriticPolicy):
            pass

        model.policy.__class__ = Mine
    assert rollout_step(model.policy) is None
    model.learn(64)  # SB3's own loop
    assert model.num_timesteps == 64


def test_rollout_step_equals_the_policy_call() -> None:
    model = LeanPPO("MlpPolicy", _arm_venv(4), seed=3, device="cpu",
                    policy_kwargs={"net_arch": [16, 16], "activation_fn": th.nn.ELU})
    step = rollout_step(model.policy)
    assert step is not None
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(4, 6)).astype(np.float32))
    model.policy.set_training_mode(False)
    with th.no_grad():
        th.manual_seed(5)
        want = model.policy(obs)
        th.manual_seed(5)
        got = step(obs)
    assert isinstance(got[0], np.ndarray) and got[0].dtype == np.float32
    got = (th.from_numpy(got[0]), got[1], got[2])
    for w, g in zip(want, got):
        assert w.shape == g.shape and th.equal(w, g)


@pytest.mark.parametrize("n_actions", [1, 2, 3, 7])
def test_rollout_step_equals_the_policy_call_for_any_action_dim(n_actions: int) -> None:
    # one and two action dimensions sum log_prob in numpy, more in torch
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    th.manual_seed(n_actions)
    policy = ActorCriticPolicy(spaces.Box(-np.inf, np.inf, (5,), np.float32),
                               spaces.Box(-1.0, 1.0, (n_actions,), np.float32),
                               lambda _: 3e-4, net_arch=[16, 16], log_std_init=-0.3)
    step = rollout_step(policy)
    assert step is not None
    obs = th.as_tensor(np.random.default_rng(n_actions).normal(size=(9, 5)).astype(np.float32))
    policy.set_training_mode(False)
    for seed in range(3):
        with th.no_grad():
            th.manual_seed(seed)
            want = policy(obs)
            th.manual_seed(seed)
            got = step(obs)
        assert isinstance(got[0], np.ndarray)
        np.testing.assert_array_equal(want[0].numpy(), got[0])
        assert th.equal(want[1], got[1]) and th.equal(want[2], got[2])


def _policy(n_actions: int = 2, log_std_init: float = 0.0) -> Any:
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    th.manual_seed(0)
    policy = ActorCriticPolicy(spaces.Box(-np.inf, np.inf, (5,), np.float32),
                               spaces.Box(-1.0, 1.0, (n_actions,), np.float32),
                               lambda _: 3e-4, net_arch=[8], log_std_init=log_std_init)
    policy.set_training_mode(False)
    return policy


@pytest.mark.parametrize("case", ["log_std_-50", "log_std_50", "inf_mean", "huge_mean"])
def test_rollout_step_equals_the_policy_call_off_the_numpy_path(case: str) -> None:
    # where numpy's float32 arithmetic could warn (torch is silent), the call takes torch's:
    # the same bits as SB3's call, NaN included, and no numpy warning
    policy = _policy(log_std_init={"log_std_-50": -50.0, "log_std_50": 50.0}.get(case, 0.0))
    with th.no_grad():
        if case == "inf_mean":
            policy.action_net.bias[0] = float("inf")
        if case == "huge_mean":
            policy.action_net.bias[1] = 3e38
    step = rollout_step(policy)
    assert step is not None
    obs = th.as_tensor(np.random.default_rng(1).normal(size=(6, 5)).astype(np.float32))
    with th.no_grad(), np.errstate(all="raise"):
        th.manual_seed(2)
        want = policy(obs)
        th.manual_seed(2)
        got = step(obs)
    np.testing.assert_array_equal(want[0].numpy(), got[0])
    for w, g in zip(want[1:], got[1:]):
        np.testing.assert_array_equal(w.numpy(), g.numpy())


def test_rollout_step_refuses_what_sb3_refuses() -> None:
    policy = _policy()
    step = rollout_step(policy)
    assert step is not None
    obs = th.zeros((3, 5))
    with pytest.raises(RuntimeError, match="no_grad"):
        step(obs)
    with th.no_grad():
        policy.action_net.bias[0] = float("nan")
        with pytest.raises(ValueError):  # SB3's own call: Normal's argument check
            policy(obs)
        with pytest.raises(ValueError):
            step(obs)


def test_zip_is_a_ppo_zip(tmp_path: Path) -> None:
    model = LeanPPO("MlpPolicy", _arm_venv(), seed=0, n_steps=32, batch_size=32, n_epochs=1,
                    device="cpu")
    model.learn(64)
    model.save(tmp_path / "m.zip")
    back = sb3.PPO.load(tmp_path / "m.zip", device="cpu")
    for k, v in model.policy.state_dict().items():
        assert th.equal(v, back.policy.state_dict()[k])
    again = LeanPPO.load(tmp_path / "m.zip", device="cpu")
    assert type(again) is LeanPPO and again.num_timesteps == 64


def test_train_uses_lean_ppo() -> None:
    from sp_gym.training import train

    assert train.algo_class("ppo") is LeanPPO
    assert train.algo_class("sac") is sb3.SAC
