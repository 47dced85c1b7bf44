"""SafetyPenalty (training-time reward shaping) and the arm's target bonus."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import sp_gym  # noqa: F401  (registers the envs)
from sp_gym.errors import InvalidParameterError
from sp_gym.wrappers import CBFSafetyFilter, SafetyMonitor, SafetyPenalty

#: a start on the toy from which the reduced-order filter fails at large eps (see the experiments)
TOY_START = [0.5, 2.3625]


SINE = (3.0 * np.sin(np.arange(300) / 10.0))[:, None]


def _rollout(env: gym.Env, actions: np.ndarray, seed: int = 3) -> tuple[list[float], list[dict]]:
    env.reset(seed=seed, options={"state": TOY_START})
    rewards, infos = [], []
    for a in actions:
        _, r, _, _, info = env.step(a)
        rewards.append(float(r))
        infos.append(dict(info))
    return rewards, infos


@pytest.mark.parametrize("intervention,violation", [(0.3, 0.0), (0.0, 5.0), (0.7, 2.0)])
def test_penalty_is_subtracted_exactly_when_flagged(intervention: float, violation: float) -> None:
    # the toy at a large eps under an oscillating nominal: the filter intervenes on some steps
    # and the full system still violates on some (the reduced-order filter fails at this eps)
    actions = SINE
    plain = CBFSafetyFilter(gym.make("sp_gym/Toy-v0", eps=2.0))
    shaped = SafetyPenalty(CBFSafetyFilter(gym.make("sp_gym/Toy-v0", eps=2.0)),
                           intervention=intervention, violation=violation)
    r0, i0 = _rollout(plain, actions)
    r1, i1 = _rollout(shaped, actions)
    n_int = sum(i["filter/intervened"] for i in i0)
    n_cost = sum(i["cost"] > 0 for i in i0)
    assert 0 < n_int < len(actions) and n_cost > 0, "the scripted rollout must exercise both flags"
    for a, b, info, sinfo in zip(r0, r1, i0, i1):
        expected = intervention * info["filter/intervened"] + violation * (info["cost"] > 0)
        assert b == pytest.approx(a - expected, abs=1e-12)
        assert sinfo["penalty"] == pytest.approx(expected)
        # the safety information itself is untouched
        assert sinfo["cost"] == info["cost"]
        assert sinfo["filter/intervened"] == info["filter/intervened"]


def test_violation_penalty_works_without_a_filter() -> None:
    env = SafetyPenalty(gym.make("sp_gym/Toy-v0", eps=2.0), violation=1.0)
    _, infos = _rollout(env, SINE)
    assert any(i["cost"] > 0 for i in infos)
    assert all(i["penalty"] == (1.0 if i["cost"] > 0 else 0.0) for i in infos)


def test_monitor_statistics_are_unchanged_by_the_penalty() -> None:
    def make() -> gym.Env:
        env = gym.make("sp_gym/Toy-v0", eps=2.0, max_episode_steps=300)
        return SafetyMonitor(CBFSafetyFilter(env))

    a, b = make(), SafetyPenalty(make(), intervention=1.0, violation=1.0)
    _, ia = _rollout(a, SINE)
    _, ib = _rollout(b, SINE)
    keys = [k for k in ia[-1] if k.startswith("safety/")]
    assert keys and ia[-1]["safety/violation"]
    assert all(ia[-1][k] == ib[-1][k] for k in keys)


@pytest.mark.parametrize("kwargs,match", [
    ({"intervention": -0.1}, "intervention must be finite and >= 0"),
    ({"violation": math.nan}, "violation must be finite and >= 0"),
    ({"violation": "a lot"}, "violation must be a real number"),
])
def test_bad_weights_are_rejected(kwargs, match) -> None:
    with pytest.raises(InvalidParameterError, match=match):
        SafetyPenalty(CBFSafetyFilter(gym.make("sp_gym/Toy-v0")), **kwargs)


def test_intervention_penalty_needs_the_filter() -> None:
    with pytest.raises(TypeError, match="SafetyPenalty.*CBFSafetyFilter"):
        SafetyPenalty(gym.make("sp_gym/Toy-v0"), intervention=0.1)


def _arm_reward(y: np.ndarray, a: np.ndarray, bonus: float, sigma: float, w=(0.5, 1e-3)) -> float:
    e_sq = (y[0] - math.pi) ** 2 + y[1] ** 2
    return (bonus * math.exp(-e_sq / (2 * sigma**2))
            - (e_sq + w[0] * (y[2] ** 2 + y[3] ** 2) + w[1] * float(a @ a)))


@pytest.mark.parametrize("bonus,width", [(0.0, 0.1), (2.0, math.radians(10.0)), (2.5, 0.05)])
@pytest.mark.parametrize("start", [[math.pi, 0.0, 0, 0, 0, 0], [math.pi - 0.05, 0.03, 0.1, 0, 0, 0],
                                   [0.0, 0.0, 0, 0, 0, 0]])
def test_arm_reward_has_the_documented_target_bonus(bonus: float, width: float,
                                                    start: list[float]) -> None:
    env = gym.make("sp_gym/ArmMotor-v0", eps=1e-3, target_bonus=bonus, bonus_width=width)
    env.reset(seed=0, options={"state": start})
    a = np.array([3.0, -2.0], dtype=np.float32)
    _, r, _, _, _ = env.step(a)
    y = env.unwrapped.integrator.y
    assert r == pytest.approx(_arm_reward(y, a.astype(float), bonus, width), rel=1e-12, abs=1e-12)


def test_arm_default_reward_is_the_documented_one() -> None:
    env = gym.make("sp_gym/ArmMotor-v0", eps=1e-3)
    env.reset(seed=0, options={"state": [math.pi - 0.1, 0.05, 0.2, -0.1, 1.0, 0.0]})
    a = np.array([1.0, 2.0], dtype=np.float32)
    _, r, _, _, _ = env.step(a)
    y = env.unwrapped.integrator.y
    assert r == pytest.approx(_arm_reward(y, a.astype(float), 2.0, math.radians(10.0)), rel=1e-12)


@pytest.mark.parametrize("kwargs,match", [({"target_bonus": -1.0}, "target_bonus"),
                                          ({"bonus_width": 0.0}, "bonus_width"),
                                          ({"bonus_width": math.inf}, "bonus_width")])
def test_arm_target_bonus_is_validated(kwargs, match) -> None:
    with pytest.raises(InvalidParameterError, match=match):
        gym.make("sp_gym/ArmMotor-v0", **kwargs)
