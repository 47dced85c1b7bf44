"""The examples in the public docstrings run and print what they say."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "sp_gym.safety.filters",
    "sp_gym.wrappers.safety_filter",
    "sp_gym.wrappers.safety_monitor",
    "sp_gym.wrappers.random_eps",
    "sp_gym.wrappers.safe_rl",
    "sp_gym.sb3",
    "sp_gym.training.zoo",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str) -> None:
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0
