"""Faults of the pooled vector envs (``workers=k``): interrupted steps, stopped and dead workers,
copying.

An interrupted step must not desynchronise the parent from its workers: the env refuses ``step``
until ``reset``, and after ``reset`` every result equals the one-process env's bit for bit. A
worker that stops answering or dies gives a clear error within bounded time instead of a hang.
A pooled env refuses ``copy``/``deepcopy``/``pickle`` and stays intact.

Every test that could hang on a broken implementation runs under :func:`_guard` (a ``SIGALRM``
that fails the test), and every stopped worker is continued again (:func:`_stopped`).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from sp_gym.errors import (
    InvalidParameterError,
    NotCopyableError,
    ResetNeededError,
    SPGymError,
    WorkerError,
    WorkerTimeoutError,
)
from sp_gym.wrappers import VectorSafetyMonitor

ARM, TOY = "sp_gym/ArmMotor-v0", "sp_gym/Toy-v0"
N = 4
#: per-env eps of the arm batch (one env at eps = 0), and a short horizon so that the 30
#: compared steps include autoresets
KW: dict[str, Any] = {"eps": np.array([1e-3, 5e-3, 0.0, 0.02]), "max_episode_steps": 12}
TOY_KW: dict[str, Any] = {"max_episode_steps": 12}
STEPS = 30

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")


class Interrupt(Exception):
    """An exception other than KeyboardInterrupt, raised by a signal handler mid-step."""


def make_vec(env_id: str, num_envs: int, **kwargs: Any) -> Any:
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        **kwargs)


@contextlib.contextmanager
def _alarm(seconds: float, make_exc: Callable[[], BaseException]) -> Iterator[None]:
    """Raise ``make_exc()`` in this (the main) thread after ``seconds``, once; cancelled on
    exit (also when the body ends first)."""
    fired = []

    def handler(signum: int, frame: Any) -> None:
        if not fired:
            fired.append(True)
            raise make_exc()

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


def _guard(seconds: float = 30.0) -> contextlib.AbstractContextManager[None]:
    """Fail (instead of hanging the suite) if the body takes longer than ``seconds``."""
    return _alarm(seconds, lambda: AssertionError(f"hung for more than {seconds} s"))


@contextlib.contextmanager
def _stopped(pid: int) -> Iterator[None]:
    """``SIGSTOP`` the process ``pid`` for the body, ``SIGCONT`` it after."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(pid, signal.SIGCONT)


def _worker_pid(venv: Any) -> int:
    return venv.unwrapped.pool.processes[-1].pid


def _actions(venv: Any, seed: int = 3) -> np.ndarray:
    space = venv.single_action_space
    rng = np.random.default_rng(seed)
    return rng.uniform(space.low, space.high, size=(STEPS, venv.num_envs, *space.shape))


def assert_matches_one_process(venv: Any, env_id: str, **kwargs: Any) -> None:
    """``reset(seed=0)`` and :data:`STEPS` steps of ``venv`` equal a fresh ``workers=1`` env's
    bit for bit (observations, rewards, flags and the stepper's info)."""
    one = make_vec(env_id, venv.num_envs, **kwargs)
    actions = _actions(one)
    with _guard():
        o1, _ = one.reset(seed=0)
        o2, _ = venv.reset(seed=0)
        np.testing.assert_array_equal(o1, o2)
        ends = 0
        for t, A in enumerate(actions):
            r1, r2 = one.step(A), venv.step(A)
            for k, (a, b) in enumerate(zip(r1[:4], r2[:4])):
                np.testing.assert_array_equal(a, b, err_msg=f"step {t}, item {k}")
            for key in ("min_margin", "h", "u", "V"):
                np.testing.assert_array_equal(r1[4][key], r2[4][key], err_msg=f"step {t} {key}")
            ends += int(np.sum(r1[2] | r1[3]))
    assert ends > 0  # the comparison covered autoresets


def _warm(venv: Any) -> None:
    """A few steps, so that the workers are in their steady polling state, under the default
    timeout (a worker's first step loads its kernels from the cache: up to seconds on a busy
    machine, longer than the short timeouts of these tests)."""
    pool = venv.unwrapped.pool
    timeout = pool.__dict__.get("timeout")
    pool.timeout = 60.0
    try:
        venv.reset(seed=5)
        for A in _actions(venv, seed=1)[:3]:
            venv.step(A)
    finally:
        pool.timeout = timeout


def _recover(venv: Any, env_id: str, **kwargs: Any) -> None:
    """:func:`assert_matches_one_process` under the default timeout (see :func:`_warm`)."""
    venv.unwrapped.pool.timeout = 60.0
    assert_matches_one_process(venv, env_id, **kwargs)


# -- item 1: interrupted steps -----------------------------------------------------------------

@pytest.mark.parametrize("exc", [KeyboardInterrupt, Interrupt])
def test_interrupted_step_refuses_until_reset_then_matches_one_process(exc):
    venv = make_vec(ARM, N, workers=2, **KW)
    try:
        _warm(venv)
        A = _actions(venv)[0]
        # the worker is stopped, so the parent is certainly waiting for its reply when the
        # exception lands (as a Ctrl-C in a notebook would); the reply comes after SIGCONT
        with _stopped(_worker_pid(venv)), pytest.raises(exc), _alarm(0.3, exc):
            venv.step(A)
        with pytest.raises(ResetNeededError, match=r"interrupted step.*call reset\(\)"):
            venv.step(A)
        with pytest.raises(ResetNeededError):  # still, until reset
            venv.step(A)
        assert_matches_one_process(venv, ARM, **KW)
    finally:
        venv.close()


def test_reset_waits_for_a_worker_still_busy_with_the_interrupted_step():
    # the worker resumes (and writes its slice of the states) only after the parent has been
    # interrupted; reset must not let that late write land on the freshly reset states
    venv = make_vec(ARM, N, workers=2, **KW)
    pid = _worker_pid(venv)
    try:
        _warm(venv)
        os.kill(pid, signal.SIGSTOP)
        try:
            with pytest.raises(KeyboardInterrupt), _alarm(0.2, KeyboardInterrupt):
                venv.step(_actions(venv)[0])
        finally:
            threading.Timer(0.5, os.kill, (pid, signal.SIGCONT)).start()  # during the reset
        assert_matches_one_process(venv, ARM, **KW)
    finally:
        os.kill(pid, signal.SIGCONT)
        venv.close()


def test_stale_replies_are_discarded_by_their_sequence_number():
    # two exchanges cut short in a row (the second one in the reset's own wait): the late
    # replies of both are skipped, and the next exchange reads its own
    venv = make_vec(TOY, N, workers=2, **TOY_KW)
    pool = venv.unwrapped.pool
    pid = _worker_pid(venv)
    try:
        _warm(venv)
        with _stopped(pid):
            with pytest.raises(KeyboardInterrupt), _alarm(0.2, KeyboardInterrupt):
                venv.step(np.zeros((N, 1)))
            with pytest.raises(KeyboardInterrupt), _alarm(0.2, KeyboardInterrupt):
                venv.reset(seed=0)  # waits for the stopped worker; interrupted too
            assert pool._dirty
        with pytest.raises(ResetNeededError):
            venv.step(np.zeros((N, 1)))
        assert_matches_one_process(venv, TOY, **TOY_KW)
        assert not pool._dirty
    finally:
        venv.close()


def test_an_interrupt_in_this_processs_own_slice_is_raised_at_once():
    # the parent's slice (its first kernel) is interrupted while the worker is stopped: the
    # interrupt must come through now, not after waiting for the worker's reply
    venv = make_vec(ARM, N, workers=2, **KW)
    pool = venv.unwrapped.pool
    local = pool._local

    def interrupted(*arrays: np.ndarray) -> None:
        raise KeyboardInterrupt

    try:
        _warm(venv)
        pool._local = [(interrupted, [])] + local
        try:
            with _stopped(_worker_pid(venv)), _guard(20.0), pytest.raises(KeyboardInterrupt):
                venv.step(_actions(venv)[0])
        finally:
            pool._local = local
        with pytest.raises(ResetNeededError, match="KeyboardInterrupt"):
            venv.step(_actions(venv)[0])
        assert_matches_one_process(venv, ARM, **KW)
    finally:
        venv.close()


# -- item 1: a worker that stops answering, or dies --------------------------------------------

def test_a_stopped_worker_times_out_with_a_clear_error_then_reset_recovers(monkeypatch):
    monkeypatch.setenv("SP_GYM_WORKER_TIMEOUT", "0.5")
    venv = make_vec(ARM, N, workers=2, **KW)
    pid = _worker_pid(venv)
    try:
        assert venv.unwrapped.pool.timeout == 0.5
        _warm(venv)
        with _stopped(pid):
            t0 = time.monotonic()
            with _guard(20.0), pytest.raises(WorkerTimeoutError) as info:
                venv.step(_actions(venv)[0])
            assert time.monotonic() - t0 < 10.0
            msg = str(info.value)
            assert f"pid {pid}" in msg and "0.5 s" in msg
            for fix in ("reset()", "worker_timeout", "SP_GYM_WORKER_TIMEOUT", "kill -CONT"):
                assert fix in msg, fix
            assert isinstance(info.value, WorkerError) and isinstance(info.value, SPGymError)
            with pytest.raises(ResetNeededError, match="WorkerTimeoutError"):
                venv.step(_actions(venv)[0])
            # a reset while the worker is still stopped times out the same way
            with _guard(20.0), pytest.raises(WorkerTimeoutError, match=f"pid {pid}"):
                venv.reset(seed=0)
        _recover(venv, ARM, **KW)
    finally:
        venv.close()


def test_worker_timeout_argument():
    venv = make_vec(TOY, N, workers=2, worker_timeout=0.4, **TOY_KW)
    pid = _worker_pid(venv)
    try:
        assert venv.unwrapped.pool.timeout == 0.4
        _warm(venv)
        with _stopped(pid), _guard(20.0), pytest.raises(WorkerTimeoutError, match="0.4 s"):
            venv.step(np.zeros((N, 1)))
        _recover(venv, TOY, **TOY_KW)
    finally:
        venv.close()
    forever = make_vec(TOY, 2, workers=2, worker_timeout=math.inf)
    try:
        assert forever.unwrapped.pool.timeout == math.inf
        forever.reset(seed=0)
        forever.step(np.zeros((2, 1)))  # an unlimited wait works as before
    finally:
        forever.close()


@pytest.mark.parametrize("value", [0, -1.0, math.nan, "soon", True])
def test_bad_worker_timeout_is_a_clear_error(monkeypatch, value):
    with pytest.raises(InvalidParameterError, match="worker_timeout must be a number of seconds"):
        make_vec(TOY, 2, workers=2, worker_timeout=value)
    with pytest.raises(InvalidParameterError, match="worker_timeout"):
        make_vec(TOY, 2, worker_timeout=value)  # checked with one worker too
    monkeypatch.setenv("SP_GYM_WORKER_TIMEOUT", str(value))
    with pytest.raises(InvalidParameterError, match="SP_GYM_WORKER_TIMEOUT"):
        make_vec(TOY, 2, workers=2)


def test_a_worker_dying_mid_step_is_a_clear_error_not_a_hang():
    venv = make_vec(TOY, N, workers=2, **TOY_KW)
    proc = venv.unwrapped.pool.processes[-1]
    try:
        _warm(venv)
        os.kill(proc.pid, signal.SIGSTOP)  # so that it dies while the parent waits for it
        threading.Timer(0.3, os.kill, (proc.pid, signal.SIGKILL)).start()
        with _guard(20.0), pytest.raises(WorkerError, match=rf"pid {proc.pid}\) died.*signal 9"):
            venv.step(np.zeros((N, 1)))
        assert proc.wait(timeout=10) == -signal.SIGKILL
        with pytest.raises(WorkerError, match="workers are stopped.*build a new vector env"):
            venv.step(np.zeros((N, 1)))
        venv.reset(seed=0)  # no worker left to wait for: no hang
        with pytest.raises(WorkerError, match="workers are stopped"):
            venv.step(np.zeros((N, 1)))
    finally:
        venv.close()

class _RecvInterrupted:
    """A worker connection whose next ``recv`` is interrupted after it began to read (what a
    Ctrl-C landing between the reads of a reply's header and body does)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    def recv(self) -> Any:
        raise KeyboardInterrupt

    def __getattr__(self, name: str) -> Any:
        return getattr(self.conn, name)


def test_an_interrupt_inside_the_read_of_a_reply_stops_the_workers_with_a_clear_error():
    venv = make_vec(TOY, N, workers=2, **TOY_KW)
    pool = venv.unwrapped.pool
    procs = list(pool.processes)
    try:
        _warm(venv)
        conn = pool._conns[0]
        pool._conns[0] = _RecvInterrupted(conn)
        try:
            with _guard(20.0), pytest.raises(KeyboardInterrupt):
                venv.step(np.zeros((N, 1)))
        finally:
            pool._conns[0] = conn
        assert pool.stopped and all(p.poll() is not None for p in procs)
        with pytest.raises(WorkerError, match="workers are stopped.*interrupt landed while a "
                                              "reply was being read.*build a new vector env"):
            venv.step(np.zeros((N, 1)))
    finally:
        venv.close()


# -- item 7: copying a pooled env --------------------------------------------------------------

def _shm_names(venv: Any) -> list[str]:
    return [name.lstrip("/") for name in venv.unwrapped.pool.shared_memory_names]


@pytest.mark.parametrize("how", [copy.deepcopy, copy.copy, pickle.dumps])
def test_copying_a_pooled_env_is_refused_and_leaves_it_intact(how):
    venv = make_vec(ARM, N, workers=2, **KW)
    pool = venv.unwrapped.pool
    procs = list(pool.processes)
    names = _shm_names(venv)
    try:
        assert set(names) <= set(os.listdir("/dev/shm"))
        _warm(venv)
        # (a shallow copy of a wrapper only shares the env: nothing to refuse there)
        wrapped = [] if how is copy.copy else [VectorSafetyMonitor(venv)]
        for obj in (venv, venv.unwrapped, *wrapped, pool):
            with pytest.raises(NotCopyableError, match="cannot be copied or pickled") as info:
                how(obj)
            assert isinstance(info.value, TypeError)
        msg = str(info.value)
        assert "build a new vector env with the same arguments" in msg
        with pytest.raises(TypeError, match=r"workers=2 .*Build a new env with the same"):
            how(venv)
        assert all(p.poll() is None for p in procs)  # the workers still run
        assert_matches_one_process(venv, ARM, **KW)
    finally:
        venv.close()
    assert all(p.poll() is not None for p in procs)
    leaked = set(names) & set(os.listdir("/dev/shm"))
    assert not leaked, f"shared memory left after close: {sorted(leaked)}"


def test_a_closed_pooled_env_copies_as_a_one_process_env():
    venv = make_vec(TOY, N, workers=2, **TOY_KW)
    venv.reset(seed=0)
    venv.close()
    twin = copy.deepcopy(venv)
    A = np.linspace(-1.0, 1.0, N)[:, None]
    np.testing.assert_array_equal(venv.step(A)[0], twin.step(A)[0])
