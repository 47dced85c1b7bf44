"""rl-zoo3 drop-in: hyperparameter files for ``python -m rl_zoo3.train`` and their helpers.

The files shipped here (``ppo.yaml``, ``sac.yaml``, ``td3.yaml``) are rl-zoo3 configuration files
(``n_timesteps``, ``n_envs``, ``normalize``, ``env_kwargs``, ``env_wrapper``, ``callback`` and
the algorithm's keywords) that train through the reduced-order CBF filter::

    python -m rl_zoo3.train --algo ppo --env sp_gym/ArmMotor-v0 --gym-packages sp_gym \\
        --conf-file "$(python -m sp_gym.training.zoo ppo)"

``python -m sp_gym.training.zoo ALGO`` prints the path of ``ALGO``'s file (:func:`conf_file`).
Each env's ``env_wrapper`` list builds the stack of ``sp-gym train`` on the single env that
rl-zoo3 makes: ``CBFSafetyFilter`` -> ``SafetyMonitor`` -> ``RescaleAction`` to ``[-1, 1]`` ->
``SafetyPenalty`` -> :func:`outer_monitor`. rl-zoo3 (through SB3's ``make_vec_env``) puts SB3's
``Monitor`` directly on the env, *inside* ``env_wrapper``, where the ``safety/*`` keys of
:class:`sp_gym.wrappers.SafetyMonitor` do not exist yet (``monitor_kwargs: info_keywords``
fails with ``KeyError: 'safety/violation'``); :func:`outer_monitor`, last in the list, moves that
``Monitor`` outside the stack, so its ``monitor.csv`` gets the
:data:`~sp_gym.wrappers.MONITOR_INFO_KEYS` columns and its episode rewards are the shaped
training rewards, as in ``sp-gym train``. The ``callback``
:class:`sp_gym.training.callbacks.SafetyStatsCallback` logs the windowed violation and
intervention rates (``safety/*`` in rl-zoo3's logger, e.g. TensorBoard with ``-tb``).

The algorithm's keywords are those of ``sp_gym/training/hyperparams/ALGO.yaml``
(``tests/test_zoo.py`` checks that the two agree). Differences from ``sp-gym train``: rl-zoo3
steps single envs in a ``DummyVecEnv`` (the slow path; ``sp-gym train --vec native`` steps
the batch in one compiled call), seeds env ``i`` with ``seed + i`` (``sp-gym train``:
``seed + 1000 i``), evaluates on the training env's wrappers with its own ``EvalCallback``
(``--eval-freq``) and saves into ``logs/ALGO/ENV_N/``; ``eps`` is the ``env_kwargs`` entry.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sp_gym.errors import InvalidParameterError
from sp_gym.wrappers.safety_monitor import MONITOR_INFO_KEYS

__all__ = ["ZOO_DIR", "conf_file", "outer_monitor"]

#: Folder of the rl-zoo3 configuration files (package data).
ZOO_DIR = Path(__file__).resolve().parent
ZOO_ALGOS = ("ppo", "sac", "td3")


def conf_file(algo: str = "ppo") -> Path:
    """Path of the shipped rl-zoo3 configuration file of ``algo`` (for ``--conf-file``).

    Example:
        >>> conf_file("ppo").name
        'ppo.yaml'
    """
    if algo not in ZOO_ALGOS:
        raise InvalidParameterError(f"no rl-zoo3 file for algo {algo!r}; choose one of "
                                    f"{ZOO_ALGOS}")
    return ZOO_DIR / f"{algo}.yaml"


def outer_monitor(env: Any, info_keywords: Sequence[str] | None = None) -> Any:
    """Move SB3's ``Monitor`` that rl-zoo3 put under ``env``'s wrappers to the outside.

    Use as the last entry of rl-zoo3's ``env_wrapper`` list. The ``Monitor`` is taken out of
    the wrapper chain (it never steps there) and a new one wraps ``env``, writing to the same
    ``monitor.csv`` (started afresh, with the new columns) with the same ``reset_keywords``
    and ``allow_early_resets``.

    Args:
        env: the wrapped env (SB3's ``Monitor`` somewhere below it).
        info_keywords: keys of the episode's last ``info`` logged per episode; default: the
            inner ``Monitor``'s (rl-zoo3's ``monitor_kwargs: info_keywords``), else
            :data:`sp_gym.wrappers.MONITOR_INFO_KEYS`.

    Returns:
        ``Monitor(env)`` with nothing of the old ``Monitor`` left in the chain.
    """
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    parent, inner = None, env
    while isinstance(inner, gym.Wrapper) and not isinstance(inner, Monitor):
        parent, inner = inner, inner.env
    if not isinstance(inner, Monitor):
        raise InvalidParameterError(
            "outer_monitor: no stable_baselines3 Monitor under the env's wrappers (rl-zoo3 puts "
            "one there); use it as the last entry of rl-zoo3's env_wrapper list, or wrap the "
            "env in SB3's Monitor(env, info_keywords=MONITOR_INFO_KEYS) yourself")
    if parent is None:  # the Monitor is the env itself: nothing above it
        stack = inner.env
    else:
        parent.env = inner.env
        stack = env
    filename = None
    if inner.results_writer is not None:
        filename = inner.results_writer.file_handler.name
        inner.results_writer.close()
    keys = tuple(info_keywords) if info_keywords is not None else (
        tuple(inner.info_keywords) or MONITOR_INFO_KEYS)
    return Monitor(stack, filename, allow_early_resets=inner.allow_early_resets,
                   reset_keywords=inner.reset_keywords, info_keywords=keys,
                   override_existing=True)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sp_gym.training.zoo [ALGO]``: print the path of ALGO's rl-zoo3 file."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) > 1 or (args and args[0] in ("-h", "--help")):
        print(f"usage: python -m sp_gym.training.zoo [{'|'.join(ZOO_ALGOS)}]\n"
              "print the path of the algo's rl-zoo3 hyperparameter file (default ppo)")
        return 0 if args and args[0] in ("-h", "--help") else 2
    try:
        print(conf_file(args[0] if args else "ppo"))
    except InvalidParameterError as exc:
        print(f"python -m sp_gym.training.zoo: error: {exc}", file=sys.stderr)
        return 2
    return 0
