"""Shared fixtures of the sp_gym test suite.

* headless rendering (SDL dummy drivers, set before pygame can be imported);
* the independent reference models (``tests/reference_models.py``) as the fixture ``rm``;
* the accuracy cases (system, initial state, piecewise-constant input sequence) and a
  session-wide cache of their reference solutions, so that the stiff (LSODA) / event-based
  reference runs once per case even when several test files compare against it;
* the per-env tables, derived from :mod:`sp_gym.registry` (:data:`BUILTIN_IDS`,
  :data:`CONTRACT_IDS`), and the worked example of ``docs/custom_system.md``
  (``examples/dc_motor_cart.py``) as the module-scoped fixture ``example``.
"""

from __future__ import annotations

import os

# Bytecode is written by this session's xdist workers and every process a test starts, even
# where PYTHONDONTWRITEBYTECODE=1 (set on this project's machines; this process itself: see
# `sys.dont_write_bytecode` below). The README's test command installs without byte-compiling
# (pip --no-compile: 81 s instead of 182 s for the test extras, torch's and Ray's thousands of
# modules), so the session writes the bytecode of what it imports, once (about 14 s for torch,
# SB3, Ray, scipy and the rest), and the processes after it load it; with the variable set each
# of them would compile its imports again (19 s against 7 s for that set).
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

# Must happen before anything imports pygame (check_env renders every render mode).
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# Kernels compile before their first call (sp_gym._background's foreground mode), as in the
# batch commands: the tests step envs thousands of times, and several count the compilations
# of their own process. tests/test_background.py tests the default background mode.
os.environ.setdefault("SP_GYM_COMPILE", "foreground")

import importlib
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

try:
    from tests import reference_models as _rm
except ImportError:  # pragma: no cover - depends on how pytest puts tests/ on sys.path
    import reference_models as _rm

import sp_gym
from sp_gym import registry

# pytest keeps its assertion-rewritten test modules as .pyc files in tests/__pycache__ unless
# bytecode writing is off. With PYTHONDONTWRITEBYTECODE=1 every run, and every xdist worker of a
# run, parsed and rewrote all test files again: about 4 s of each worker's 12 s collection.
# pytest reads the flag per module, after this conftest.
sys.dont_write_bytecode = False


@pytest.fixture(autouse=True)
def _sigint_unchanged(request: pytest.FixtureRequest) -> Iterator[None]:
    """A test must leave the process's SIGINT handler as it found it: an ignored SIGINT is
    inherited by every command a later test starts (the Ctrl-C tests then see no interrupt).
    One that does not is named in a warning, and the handler is put back."""
    import signal
    import warnings

    before = signal.getsignal(signal.SIGINT)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not before:
        signal.signal(signal.SIGINT, before)
        warnings.warn(f"{request.node.nodeid} left SIGINT's handler {after!r} (was {before!r}); "
                      "restored", stacklevel=1)


#: The built-in env ids (from the registry).
BUILTIN_IDS: tuple[str, ...] = tuple(i for i, e in registry.ENVS.items() if e.builtin)
#: The id the worked example registers (``examples/dc_motor_cart.py``; a test checks it).
EXAMPLE_ID = "my_lab/DCMotorCart-v0"
#: Every id the contract tests run on: the built-ins and the worked example.
CONTRACT_IDS: tuple[str, ...] = (*BUILTIN_IDS, EXAMPLE_ID)
EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"

#: Control period of every env (its default) and the accuracy horizon (s).
DT = 0.01
HORIZON = 1.0
#: The input is piecewise constant on pieces of HOLD control periods (50 ms): the env still steps
#: at its default dt = 0.01 with the env's default sub-steps, while the reference integrates 20
#: pieces instead of 100 (its cost is dominated by the per-piece stiff transient).
HOLD = 5
N_PIECES = round(HORIZON / (HOLD * DT))


@dataclass(frozen=True)
class AccuracyCase:
    """One accuracy scenario: a system, its env, a start state and a fixed input sequence."""

    name: str  # reference_models name: "arm", "toy", "plant"
    env_id: str
    substeps: int  # the env's default
    y0: tuple[float, ...]
    low: float
    high: float
    seed: int

    def system(self) -> Any:
        """The env's system at its default parameters (the class from the registry)."""
        return registry.ENVS[self.env_id].system_class()()

    def pieces(self, seed: int | None = None, n: int = N_PIECES) -> np.ndarray:
        """The ``(n, n_u)`` input pieces, uniform in ``[low, high]`` (fixed seed)."""
        rng = np.random.default_rng(self.seed if seed is None else seed)
        n_u = registry.ENVS[self.env_id].system_class().n_u
        return rng.uniform(self.low, self.high, size=(n, n_u))

    def actions(self, seed: int | None = None, hold: int = HOLD) -> np.ndarray:
        """The per-control-step actions (each piece repeated ``hold`` times)."""
        n = round(HORIZON / (hold * DT))
        return np.repeat(self.pieces(seed, n), hold, axis=0)


CASES: dict[str, AccuracyCase] = {
    # voltages in [-20, 20] V from rest slightly off the joint limit
    "arm": AccuracyCase("arm", "sp_gym/ArmMotor-v0", 5, (0.3, 0.1, 0.0, 0.0, 0.0, 0.0),
                        -20.0, 20.0, 0),
    "toy": AccuracyCase("toy", "sp_gym/Toy-v0", 2, (0.2, 0.1), -1.0, 1.0, 0),
    # pi_des in [-6, 2] from x = 0.3 (near the lower bound): the CBF constraint, and so the
    # multiplier, switches between active and inactive many times
    "plant": AccuracyCase("plant", "sp_gym/PlantOptimizer-v0", 2, (0.3, 0.0, 0.0),
                          -6.0, 2.0, 0),
}

_REFERENCE_CACHE: dict[tuple[Any, ...], tuple[np.ndarray, list[Any]]] = {}


def reference_solution(case: AccuracyCase, eps: float, seed: int | None = None,
                       hold: int = HOLD) -> tuple[np.ndarray, list[Any]]:
    """``(states at the piece boundaries, plant mode switches)`` of the reference (cached)."""
    key = (case.name, float(eps), seed, hold)
    if key not in _REFERENCE_CACHE:
        n = round(HORIZON / (hold * DT))
        pieces = case.pieces(seed, n)
        if case.name == "plant":
            out, switches = _rm.rollout("plant", np.array(case.y0), pieces, hold * DT, eps,
                                        return_switches=True)
        else:
            out, switches = _rm.rollout(case.name, np.array(case.y0), pieces, hold * DT, eps), []
        _REFERENCE_CACHE[key] = (out, switches)
    return _REFERENCE_CACHE[key]


def _import_example() -> ModuleType:
    """Import (or, after an earlier module unregistered it, reload) the worked example, which
    registers its env."""
    if str(EXAMPLES_DIR) not in sys.path:
        sys.path.insert(0, str(EXAMPLES_DIR))
    module = sys.modules.get("dc_motor_cart")
    if module is None:
        return importlib.import_module("dc_motor_cart")
    if module.ENV_ID not in registry.ENVS:
        module = importlib.reload(module)
    return module


@pytest.fixture(scope="module")
def example() -> Iterator[ModuleType]:
    """The worked example ``examples/dc_motor_cart.py``, its env registered for the module's
    tests and unregistered after (so that the tests of the built-in env list, e.g.
    ``sp_gym.ENV_IDS``, see the built-ins only)."""
    module = _import_example()
    try:
        yield module
    finally:
        if module.ENV_ID in registry.ENVS:
            registry.unregister_env(module.ENV_ID)


@pytest.fixture
def env_id_registered(request: pytest.FixtureRequest) -> Any:
    """``env_id_registered(env_id)``: ``env_id``, with the worked example registered first when
    it is the example's id (for tests parametrised over :data:`CONTRACT_IDS`)."""

    def get(env_id: str) -> str:
        if env_id == EXAMPLE_ID:
            request.getfixturevalue("example")
        assert env_id in sp_gym.ENV_IDS, env_id
        return env_id

    return get


@pytest.fixture(scope="session")
def rm() -> ModuleType:
    """The independent scipy reference models."""
    return _rm


@pytest.fixture(scope="session")
def cases() -> dict[str, AccuracyCase]:
    return CASES


@pytest.fixture(scope="session")
def reference() -> Any:
    """``reference(case, eps, seed=None, hold=HOLD) -> (states, switches)``, cached per session."""
    return reference_solution


def rel_error(y: np.ndarray, ref: np.ndarray) -> float:
    """Relative error in the Euclidean norm of the full state."""
    return float(np.linalg.norm(np.asarray(y) - np.asarray(ref)) / np.linalg.norm(ref))


@pytest.fixture(scope="session")
def relerr() -> Any:
    return rel_error


# --- the ``slow`` marker ---------------------------------------------------------------------
#: Whole modules that are slow by nature: stiff-solver references over many eps, fresh
#: processes that compile or load every kernel, training runs, Ray studies. ``pytest -m "not
#: slow"`` leaves them out (the fast development loop); CI runs everything.
SLOW_MODULES = frozenset({
    "test_integrator.py", "test_reference_models.py", "test_experiments.py",
    "test_kernel_cache.py", "test_reproduce_cli.py", "test_training.py",
    "test_train_hardening.py", "test_vector_faults.py", "test_zoo.py", "test_study.py",
})
#: Single slow tests in otherwise fast modules (several seconds each with a warm kernel cache:
#: stiff-solver references, worker processes, subprocesses, OSQP sweeps, rendering), as
#: ``module::function`` (every parametrisation of the function).
SLOW_TESTS = frozenset({
    "test_vector.py::test_violation_rates_vectorized_equals_sequential",
    "test_vector.py::test_workers_without_polling_give_the_same_results",
    "test_vector.py::test_an_unclosed_vector_env_with_workers_exits_quietly",
    "test_vector.py::test_workers_split_the_batch_and_close_frees_shared_memory",
    "test_vector.py::test_violation_rates_with_workers_match_one_process",
    "test_vector.py::test_workers_give_identical_results_with_filter_monitor_and_autoreset",
    "test_vector.py::test_worker_split_follows_the_measured_speed_and_results_do_not_depend_on_it",
    "test_vector.py::test_a_dead_worker_raises_a_clear_error",
    "test_arm_lanes.py::test_vector_env_rollouts_are_identical_with_and_without_lanes",
    "test_kernels.py::test_phi_functions_match_the_exact_series",
    "test_kernels.py::test_fused_stage_kernels_equal_the_separate_ones_bit_for_bit",
    "test_kernels.py::test_sincos_is_within_two_ulps_of_libm",
    "test_kernels.py::test_arm_angles_match_extended_precision",
    "test_kernels.py::test_python_calls_share_the_steppers_specialisation_of_each_kernel",
    "test_custom_system.py::test_a_script_system_in_a_vector_env_with_workers_steps_in_this_process",
    "test_filters.py::test_fused_filter_feedback_equals_the_unfused_one",
    "test_filters.py::test_osqp_random_box_feasible_or_least_violating",
    "test_filters.py::test_osqp_components_and_box_equal_brute_force",
    "test_envs.py::test_plant_exact_optimizer_is_the_qp",
    "test_envs.py::test_check_env",
    "test_envs.py::test_min_margin_is_taken_over_the_stages_of_the_step",
    "test_envs.py::test_rgb_array_render",
    "test_wrappers.py::test_full_closed_loop_matches_reference_with_fine_substeps",
    "test_wrappers.py::test_full_closed_loop_converges_to_reference_with_the_tolerance",
    "test_wrappers.py::test_subproc_vec_env",
    "test_wrappers.py::test_reduced_closed_loop_matches_reference",
    "test_hardening.py::test_projection_onto_halfspace_and_box_matches_enumeration",
    "test_hardening.py::test_cli_bad_input_is_one_line_without_traceback",
    "test_sb3.py::test_vec_check_nan_and_short_ppo_learn",
    "test_sb3.py::test_train_native_and_dummy_train_the_same_model",
    "test_sb3.py::test_workers_give_the_same_transitions",
    "test_sb3.py::test_module_imports_without_sb3",
    "test_systems.py::test_arm_constraints_end_effector_and_energy_match_reference",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests of :data:`SLOW_MODULES` and :data:`SLOW_TESTS` ``slow``."""
    for item in items:
        module = item.path.name
        name = f"{module}::{getattr(item, 'originalname', None) or item.name}"
        if module in SLOW_MODULES or name in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
