"""Shared pieces of the training and evaluation scripts (run from a checkout)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import sp_gym
from sp_gym.errors import InvalidParameterError

ALGOS = ("ppo", "sac", "td3")
HYPERPARAMS = Path(__file__).with_name("hyperparams")
#: yaml keys read by the scripts; everything else goes to the SB3 algorithm's constructor.
NON_ALGO_KEYS = ("n_envs", "normalize", "policy", "action_noise_std", "env_kwargs",
                 "train_env_kwargs", "intervention_penalty", "violation_penalty")


def env_kwargs(hp: dict[str, Any], key: str = "env_kwargs") -> dict[str, Any]:
    """The ``env_kwargs`` (or ``train_env_kwargs``) block of a hyperparameter set: keywords for
    ``gym.make``."""
    kw = hp.get(key) or {}
    if not isinstance(kw, dict):
        raise InvalidParameterError(f"{key} must be a mapping, got {kw!r}")
    return dict(kw)


def load_hyperparams(algo: str, env_id: str, path: str | None = None) -> dict[str, Any]:
    """The per-env block of ``hyperparams/<algo>.yaml`` (or of ``path``)."""
    if algo not in ALGOS:
        raise InvalidParameterError(f"unknown algo {algo!r}; choose one of {ALGOS}")
    if env_id not in sp_gym.ENV_IDS:
        raise InvalidParameterError(f"unknown env {env_id!r}; registered: {sorted(sp_gym.ENV_IDS)}")
    file = Path(path) if path else HYPERPARAMS / f"{algo}.yaml"
    data = yaml.safe_load(file.read_text())
    if env_id not in data:
        raise InvalidParameterError(f"{file} has no hyperparameters for {env_id!r}")
    return dict(data[env_id])


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a crash never leaves a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def write_json(path: Path, data: Any) -> None:
    atomic_write(path, json.dumps(data, indent=2, default=float) + "\n")


def set_torch_threads(n: int) -> None:
    import torch

    torch.set_num_threads(int(n))


def seed_everything(seed: int) -> None:
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
