"""The safe-RL adapter (:class:`sp_gym.wrappers.SafeRLCost`) and the intervention count of the
safety monitors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stub_envs import ScriptedCostEnv

from sp_gym.wrappers import (
    MONITOR_INFO_KEYS,
    SAFE_RL_INFO_KEYS,
    CBFSafetyFilter,
    SafeRLCost,
    SafetyMonitor,
)

REWARDS = [1.0, -0.5, 2.0, 0.25]
COSTS = [0.0, 1.0, 1.0, 0.0]


@pytest.mark.parametrize("truncate", [False, True])
def test_costs_and_episode_stats_of_a_scripted_env(truncate):
    env = SafeRLCost(ScriptedCostEnv(REWARDS, COSTS, truncate=truncate))
    obs, info = env.reset(seed=0)
    assert obs.shape == (1,) and info == {}
    for t, (r, c) in enumerate(zip(REWARDS, COSTS, strict=True)):
        out = env.step(np.zeros(1))
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        assert (reward, cost) == (r, c)
        assert isinstance(cost, float)
        last = t == len(REWARDS) - 1
        assert (terminated, truncated) == ((last and not truncate), (last and truncate))
        if not last:
            assert not set(SAFE_RL_INFO_KEYS) & set(info)
            assert env.episode_stats() == {"EpRet": sum(REWARDS[:t + 1]),
                                           "EpCost": sum(COSTS[:t + 1]), "EpLen": t + 1}
    assert info["EpRet"] == 2.75 and info["EpCost"] == 2.0 and info["EpLen"] == 4
    # reset starts the next episode's sums afresh
    env.reset()
    *_, info = env.step(np.zeros(1))
    assert env.episode_stats() == {"EpRet": 1.0, "EpCost": 0.0, "EpLen": 1}


def test_missing_cost_raises():
    env = SafeRLCost(ScriptedCostEnv(REWARDS, COSTS, with_cost=False))
    env.reset()
    with pytest.raises(KeyError, match="info\\['cost'\\]"):
        env.step(np.zeros(1))


def test_cost_is_the_envs_violation_signal_on_toy():
    """On a real env the cost is ``info["cost"]``, and ``EpCost`` is the monitor's number of
    violating steps."""
    env = SafeRLCost(SafetyMonitor(gym.make("sp_gym/Toy-v0", max_episode_steps=40)))
    env.reset(seed=1)
    costs = []
    while True:
        _, _, cost, term, trunc, info = env.step(env.action_space.high)  # drive into the limit
        assert cost == info["cost"]
        costs.append(cost)
        if term or trunc:
            break
    assert info["EpCost"] == sum(costs) == info["safety/violating_steps"] > 0
    assert info["EpLen"] == info["safety/episode_steps"] == 40


def test_monitor_counts_interventions():
    env = SafetyMonitor(CBFSafetyFilter(gym.make("sp_gym/Toy-v0", max_episode_steps=30)))
    assert "safety/interventions" in MONITOR_INFO_KEYS
    env.reset(seed=0)
    n = 0
    for _ in range(30):
        _, _, term, trunc, info = env.step(env.action_space.high)
        n += int(info["filter/intervened"])
    assert trunc and info["safety/interventions"] == n > 0
    # unfiltered: no interventions to count
    env = SafetyMonitor(gym.make("sp_gym/Toy-v0", max_episode_steps=5))
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(env.action_space.high)
    assert info["safety/interventions"] == 0
