"""Shared pieces of the training and evaluation scripts (run from a checkout)."""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import sp_gym
from sp_gym.errors import InvalidParameterError, SPGymError
from sp_gym.registry import check_env_id

ALGOS = ("ppo", "sac", "td3")
HYPERPARAMS = Path(__file__).with_name("hyperparams")
#: yaml keys read by the scripts; everything else goes to the SB3 algorithm's constructor.
NON_ALGO_KEYS = ("n_envs", "normalize", "policy", "action_noise_std", "env_kwargs",
                 "train_env_kwargs", "train_eps_factors", "intervention_penalty",
                 "violation_penalty", "eval_freq")


class MissingRunFileError(SPGymError, FileNotFoundError):
    """A file a run directory should hold is missing (``config.json``, a model, its
    normalisation statistics). Both an :class:`sp_gym.errors.SPGymError` (the scripts report it
    as a one-line error) and a ``FileNotFoundError``."""


def run_cli(prog: str, run: Callable[[Sequence[str] | None], int],
            argv: Sequence[str] | None = None) -> int:
    """Run a script's ``run(argv)``; bad user input (any :class:`sp_gym.errors.SPGymError`)
    becomes one line ``<prog>: error: <message>`` on stderr and exit status 2 (argparse's
    convention), without a traceback. argparse's own errors exit 2 by themselves. Kernels are
    compiled in the foreground (:func:`sp_gym._background.prefer_foreground`)."""
    from sp_gym._background import prefer_foreground

    prefer_foreground()
    try:
        return run(argv)
    except SPGymError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def check_eps(eps: float) -> None:
    """``--eps`` must be finite and >= 0."""
    if not math.isfinite(eps) or eps < 0:
        raise InvalidParameterError(f"--eps must be a finite number >= 0, got {eps}")


def env_kwargs(hp: dict[str, Any], key: str = "env_kwargs") -> dict[str, Any]:
    """The ``env_kwargs`` (or ``train_env_kwargs``) block of a hyperparameter set: keywords for
    ``gym.make``."""
    kw = hp.get(key) or {}
    if not isinstance(kw, dict):
        raise InvalidParameterError(f"{key} must be a mapping, got {kw!r}")
    return dict(kw)


def load_hyperparams(algo: str, env_id: str, path: str | None = None) -> dict[str, Any]:
    """The per-env block of ``hyperparams/<algo>.yaml`` (or of ``path``); for an env the
    shipped file has no block for (one registered with :func:`sp_gym.registry.register_env`),
    :func:`sp_gym.registry.default_hyperparams`."""
    if algo not in ALGOS:
        raise InvalidParameterError(f"unknown algo {algo!r}; choose one of {ALGOS}")
    check_env_id(env_id)
    file = Path(path) if path else HYPERPARAMS / f"{algo}.yaml"
    if not file.is_file():
        raise InvalidParameterError(f"--hyperparams {file}: no such file")
    try:
        data = yaml.safe_load(file.read_text())
    except yaml.YAMLError as exc:
        raise InvalidParameterError(f"--hyperparams {file} is not valid yaml: "
                                    f"{' '.join(str(exc).split())}") from None
    if not isinstance(data, dict) or not isinstance(data.get(env_id), dict):
        if path is None:  # the shipped files: an env registered since gets the defaults
            return sp_gym.registry.default_hyperparams(algo, env_id)
        raise InvalidParameterError(f"{file} has no hyperparameters for {env_id!r}")
    return dict(data[env_id])


def read_config(path: Path) -> dict[str, Any]:
    """A run's ``config.json``; :class:`InvalidParameterError` naming the file where it is not a
    JSON object."""
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidParameterError(f"{path} is not valid JSON ({exc}); is it a run's "
                                    "config.json?") from None
    if not isinstance(data, dict):
        raise InvalidParameterError(f"{path} is not a run's config.json (not a JSON object)")
    return data


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a crash never leaves a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON, atomically."""
    atomic_write(path, json.dumps(data, indent=2, default=float) + "\n")


def set_torch_threads(n: int) -> None:
    """``torch.set_num_threads(n)``; ``n`` must be >= 1."""
    import torch

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InvalidParameterError(f"--threads must be an integer >= 1, got {n!r}")

    torch.set_num_threads(int(n))


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators."""
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
