"""The one table of sp_gym environments: ids, entry points, horizons, systems, defaults.

Every env, built-in or a researcher's own, is registered here by one call to
:func:`register_env`; everything that needs a list of envs derives from this table:

* gymnasium's registry (``gym.make``, ``gym.make_vec(..., vectorization_mode=
  "vector_entry_point")``): :func:`register_env` registers the id with gymnasium, with the
  native vector env :class:`sp_gym.envs.vector.SlowFastVectorEnv` as its vector entry point
  (``"sp_gym.registry:make_vector_<id>"``, a :class:`VectorEntryPoint`; no per-env factory to
  write);
* :data:`ENV_IDS` (also ``sp_gym.ENV_IDS``): ``id -> (entry point, vector entry point,
  max_episode_steps)`` of every registered env, the ids the evaluation and training tools accept;
* :data:`ENVS`: ``id -> EnvEntry`` with the system class and the env's training
  hyperparameter defaults (:func:`default_hyperparams`, used where the shipped hyperparameter
  files have no block for the env);
* the test suite's per-env tables (``tests/conftest.py``) and its contract tests, which are
  parametrised over this table.

Importing this module is light (no numba, no gymnasium env code): entry points are
``"module:attribute"`` strings, imported on first use.

Example::

    from sp_gym.registry import register_env

    register_env("my_lab/Cart-v0", entry_point="my_lab.cart:CartEnv",
                 system="my_lab.cart:CartSystem", max_episode_steps=500)
"""

from __future__ import annotations

import copy
import difflib
import importlib
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sp_gym.errors import InvalidParameterError

if TYPE_CHECKING:
    from sp_gym.envs.base import SlowFastEnv

__all__ = [
    "ALGOS", "DEFAULT_HYPERPARAMS_FROM", "ENVS", "ENV_IDS", "EnvEntry", "VectorEntryPoint",
    "check_env_id", "check_filter", "default_hyperparams", "load", "register_builtins",
    "register_env", "supports_cbf_filter", "unregister_env",
]

#: The algorithms the training tools know (``sp_gym.training``).
ALGOS: tuple[str, ...] = ("ppo", "sac", "td3")
#: Whose block of the shipped hyperparameter files an env without its own gets (see
#: :func:`default_hyperparams`): the toy's, a small MLP tuned on a low-dimensional system with
#: normalised observations and rewards (PPO), so a sensible start for a new one.
DEFAULT_HYPERPARAMS_FROM = "sp_gym/Toy-v0"


def load(ref: str | Any) -> Any:
    """The object an entry point names: ``"module:attribute"`` is imported; anything else
    (a class) is returned as is."""
    if not isinstance(ref, str):
        return ref
    module, sep, name = ref.partition(":")
    if not sep or not module or not name:
        raise InvalidParameterError(
            f"entry point must be 'module:attribute' (e.g. 'my_lab.cart:CartEnv'), got {ref!r}")
    obj: Any = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


class VectorEntryPoint:
    """The vector entry point of a registered env: builds its native vector env.

    ``VectorEntryPoint("pkg.mod:MyEnv")(num_envs=8, eps=[...], **kwargs)`` is
    ``SlowFastVectorEnv(MyEnv, num_envs=8, eps=[...], **kwargs)``: the same kernels and the
    same generated stepper as the single env, so a new env needs no vector code of its own.
    Picklable and comparable (two entry points of the same env are equal).

    Args:
        entry_point: the single env class, or its ``"module:Class"``.
    """

    def __init__(self, entry_point: str | type) -> None:
        self.entry_point = entry_point

    def __call__(self, num_envs: int = 1, max_episode_steps: int | None = None,
                 **kwargs: Any) -> Any:
        from sp_gym.envs.vector import make_vector

        return make_vector(self.entry_point, num_envs=num_envs,
                           max_episode_steps=max_episode_steps, **kwargs)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, VectorEntryPoint) and other.entry_point == self.entry_point

    def __hash__(self) -> int:
        return hash((VectorEntryPoint, self.entry_point))

    def __repr__(self) -> str:
        return f"VectorEntryPoint({self.entry_point!r})"


@dataclass(frozen=True)
class EnvEntry:
    """One registered env.

    Attributes:
        id: the gymnasium id, ``"namespace/Name-vN"``.
        entry_point: the env class (a :class:`sp_gym.envs.SlowFastEnv` subclass) or its
            ``"module:Class"``.
        system: the :class:`sp_gym.systems.base.SlowFastSystem` subclass the env steps, or its
            ``"module:Class"`` (the contract tests and the docs read it).
        max_episode_steps: the truncation horizon (gymnasium's ``TimeLimit``; the envs never
            truncate themselves).
        hyperparams: per-algorithm (``"ppo"``, ``"sac"``, ``"td3"``) training defaults for this
            env, used where the hyperparameter file has no block for it.
        builtin: registered by sp_gym itself.
    """

    id: str
    entry_point: str | type
    system: str | type
    max_episode_steps: int
    hyperparams: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    builtin: bool = False

    @property
    def vector_entry_point(self) -> str:
        """The gymnasium vector entry point, ``"sp_gym.registry:make_vector_<id>"``: a
        :class:`VectorEntryPoint` under a module attribute of this module (a string, so the spec
        stays JSON-serialisable, ``EnvSpec.to_json``)."""
        return f"{__name__}:{_vector_name(self.id)}"

    def env_class(self) -> type[SlowFastEnv]:
        """The env class (imported)."""
        return load(self.entry_point)

    def system_class(self) -> type:
        """The system class (imported)."""
        return load(self.system)


def _vector_name(env_id: str) -> str:
    return "make_vector_" + re.sub(r"[^0-9A-Za-z]", "_", env_id)


#: ``make_vector_<id>`` -> :class:`VectorEntryPoint` of every registered env (module attributes,
#: see :func:`__getattr__`).
_VECTOR_FACTORIES: dict[str, VectorEntryPoint] = {}


def __getattr__(name: str) -> VectorEntryPoint:
    """``make_vector_<id>``: the vector entry point of a registered env (PEP 562)."""
    factory = _VECTOR_FACTORIES.get(name)
    if factory is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return factory


#: Every registered env, by id (built-ins first, then in registration order).
ENVS: dict[str, EnvEntry] = {}
#: ``id -> (entry point, vector entry point, max_episode_steps)`` of every registered env (the
#: same dict object as ``sp_gym.ENV_IDS``; kept in step with :data:`ENVS`).
ENV_IDS: dict[str, tuple[str | type, str, int]] = {}


def register_env(id: str, entry_point: str | type, *, system: str | type,
                 max_episode_steps: int,
                 hyperparams: Mapping[str, Mapping[str, Any]] | None = None,
                 _builtin: bool = False) -> EnvEntry:
    """Register an sp_gym env: here, with gymnasium, and so with every tool that lists envs.

    Args:
        id: gymnasium id, e.g. ``"my_lab/Cart-v0"``.
        entry_point: the env class or ``"module:Class"`` (a string keeps it importable by
            worker processes and keeps registration free of imports).
        system: the system class the env steps, or ``"module:Class"``.
        max_episode_steps: truncation horizon (a positive integer).
        hyperparams: optional per-algorithm training defaults (see :func:`default_hyperparams`).

    Returns:
        The new :class:`EnvEntry`.

    Raises:
        InvalidParameterError: a malformed id, horizon or hyperparameter table, or the id of a
            built-in env (or of one registered with gymnasium directly). Registering an id that
            :func:`register_env` registered before replaces it, with a warning (as gymnasium
            does), so that importing a module again is harmless.
    """
    from gymnasium.envs.registration import register, registry

    if not isinstance(id, str) or "/" not in id or not id.rsplit("-v", 1)[-1].isdigit():
        raise InvalidParameterError(
            f"env id must look like 'namespace/Name-v0', got {id!r}")
    if id in ENVS and ENVS[id].builtin or id in registry and id not in ENVS:
        raise InvalidParameterError(
            f"env id {id!r} is already registered (by sp_gym or directly with gymnasium); "
            "pick a new id or version")
    if id in ENVS:  # as gymnasium does: a module imported again (or reloaded) re-registers
        import gymnasium as gym

        gym.logger.warn(f"sp_gym.registry: overriding the registered env {id!r}")
        unregister_env(id)
    if (isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int)
            or max_episode_steps < 1):
        raise InvalidParameterError(
            f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
    hp = {} if hyperparams is None else {str(k): dict(v) for k, v in dict(hyperparams).items()}
    unknown = sorted(set(hp) - set(ALGOS))
    if unknown:
        raise InvalidParameterError(
            f"hyperparams has unknown algorithm(s) {unknown}; use some of {list(ALGOS)}")
    if isinstance(entry_point, str) and ":" not in entry_point:
        raise InvalidParameterError(
            f"entry_point must be 'module:Class' or a class, got {entry_point!r}")
    entry = EnvEntry(id, entry_point, system, max_episode_steps, hp, _builtin)
    name = _vector_name(id)
    if name in _VECTOR_FACTORIES:
        raise InvalidParameterError(
            f"env id {id!r} maps to the vector entry point {name!r} of another registered id; "
            "pick an id that differs in more than punctuation")
    _VECTOR_FACTORIES[name] = VectorEntryPoint(entry_point)
    register(id=id, entry_point=entry_point,  # type: ignore[arg-type]
             vector_entry_point=entry.vector_entry_point,
             max_episode_steps=max_episode_steps)
    ENVS[id] = entry
    ENV_IDS[id] = (entry_point, entry.vector_entry_point, max_episode_steps)
    return entry


def unregister_env(id: str) -> None:
    """Remove a registered env (here and from gymnasium's registry); built-ins cannot be."""
    from gymnasium.envs.registration import registry

    entry = ENVS.get(id)
    if entry is None:
        raise InvalidParameterError(f"env id {id!r} is not registered; registered: {sorted(ENVS)}")
    if entry.builtin:
        raise InvalidParameterError(f"{id!r} is a built-in sp_gym env and stays registered")
    del ENVS[id]
    del ENV_IDS[id]
    _VECTOR_FACTORIES.pop(_vector_name(id), None)
    registry.pop(id, None)


def check_env_id(env_id: Any, option: str | None = "--env") -> EnvEntry:
    """The :class:`EnvEntry` of a registered env; else the error every tool reports.

    Args:
        env_id: the id to look up.
        option: the command-line option the id came from (``"--env"``, ``"env"`` in a study
            file), named in the hint; ``None`` for the Python API (the hint quotes the id).

    Raises:
        InvalidParameterError: ``unknown env 'ArmMotor-v0'; did you mean --env
            sp_gym/ArmMotor-v0? (registered: [...])``. The suggestion is the registered id with
            the same name up to the namespace and case, else the closest by
            :func:`difflib.get_close_matches`; without one the hint lists the ids.
    """
    entry = ENVS.get(env_id) if isinstance(env_id, str) else None
    if entry is not None:
        return entry
    ids = sorted(ENVS)
    name = str(env_id).rsplit("/", 1)[-1].lower()
    close = ([i for i in ids if i.rsplit("/", 1)[-1].lower() == name]
             or difflib.get_close_matches(str(env_id), ids, n=1, cutoff=0.6))
    if close:
        hint = f"did you mean {option} {close[0]}?" if option else f"did you mean {close[0]!r}?"
    else:
        hint = f"use one of them with {option}" if option else "use one of them"
    raise InvalidParameterError(f"unknown env {env_id!r}; {hint} (registered: {ids})")


def supports_cbf_filter(env_id: str) -> bool:
    """Whether a registered env accepts :class:`sp_gym.wrappers.CBFSafetyFilter` (its class's
    ``supports_cbf_filter``; ``sp_gym/PlantOptimizer-v0``'s fast system is itself the filter).
    Imports the env class; compiles nothing."""
    return bool(check_env_id(env_id, None).env_class().supports_cbf_filter)


def check_filter(env_id: str, filter: str, option: str | None = "--filter") -> None:
    """Raise :class:`InvalidParameterError` when ``filter`` (a method name, ``"none"`` for no
    filter) is a CBF filter and the env does not support the filter wrapper; the message names
    ``option`` (the command-line option or study key the filter came from) and the fix."""
    if filter != "none" and not supports_cbf_filter(env_id):
        where, fix = ((f"{option} {filter}", f"{option} none") if option
                      else (f"filter {filter!r}", "filter 'none'"))
        raise InvalidParameterError(
            f"{where}: {env_id} does not support the CBF filter wrapper (its fast system is the "
            f"filter); use {fix} (and the env keyword optimizer='exact' for the CBF-QP "
            "baseline)")


def default_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The training hyperparameters of ``env_id`` for ``algo`` where a file has no block.

    The env's own (``register_env(..., hyperparams=...)``) if it registered some for ``algo``,
    else the block of :data:`DEFAULT_HYPERPARAMS_FROM` in the shipped
    ``sp_gym/training/hyperparams/<algo>.yaml`` (a fresh copy either way).
    """
    if algo not in ALGOS:
        raise InvalidParameterError(f"unknown algo {algo!r}; choose one of {list(ALGOS)}")
    own = check_env_id(env_id, None).hyperparams.get(algo)
    if own is not None:
        return copy.deepcopy(dict(own))
    from pathlib import Path

    import yaml

    file = Path(__file__).with_name("training") / "hyperparams" / f"{algo}.yaml"
    return dict(yaml.safe_load(file.read_text())[DEFAULT_HYPERPARAMS_FROM])


#: The built-in envs: ``(id, env entry point, system, max_episode_steps)``.
_BUILTINS: tuple[tuple[str, str, str, int], ...] = (
    ("sp_gym/Toy-v0", "sp_gym.envs.toy:ToyEnv", "sp_gym.systems.toy:ToySystem", 2000),
    ("sp_gym/ArmMotor-v0", "sp_gym.envs.arm_motor:ArmMotorEnv",
     "sp_gym.systems.arm:ArmSystem", 1000),
    ("sp_gym/PlantOptimizer-v0", "sp_gym.envs.plant_optimizer:PlantOptimizerEnv",
     "sp_gym.systems.optimizer:PlantOptimizerSystem", 1000),
)


def register_builtins() -> None:
    """Register sp_gym's own envs (``import sp_gym`` does; idempotent)."""
    from gymnasium.envs.registration import registry

    for env_id, entry_point, system, steps in _BUILTINS:
        if env_id in ENVS:
            continue
        registry.pop(env_id, None)  # (a reloaded sp_gym re-registers its own ids)
        register_env(env_id, entry_point, system=system, max_episode_steps=steps,
                     _builtin=True)
