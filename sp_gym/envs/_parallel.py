"""Stepping a native vector env's batch in worker processes (``workers=k``).

The compiled stepper is single-threaded by design: numba ``prange`` and BLAS/torch intra-op
threads ran 4-40x slower at times on the shared 2-core machines this suite is developed on. So
parallelism is across *processes*: the batch arrays (states ``Y``, actions ``A``, per-env
contexts ``CTX``, the ``active`` mask, the output rows ``OUT`` and the rewards ``R``) live in
shared memory, and each worker process steps a contiguous slice of the envs with the same
generated stepper (imported by name from the kernel cache, so it runs the very same machine
code), then computes that slice's rewards with the env's compiled reward kernel where it has
one. The slices follow each process's measured speed
(:meth:`ProcessBatchStepper.step`): on these shared machines one core is often slower than the
other for seconds at a time, and an equal split made every step wait for it. The parent process
is one of the ``k`` workers: it steps the first slice itself while ``k - 1`` worker processes
step the others, so no core waits idle for the slowest reply and one wake-up latency leaves the
critical path. Everything
else (autoreset, ``info``) stays in the parent. A step costs two small socket messages per
worker process on top of the compute.

**Waiting.** Between steps a worker polls its socket for up to ``SP_GYM_WORKER_SPIN`` seconds
(environment variable, default ``0.002``; ``0`` turns it off) before it blocks, and the parent
polls likewise for the replies. A blocked worker woken by the parent was often placed by the
scheduler on the parent's own core while the parent went on computing its slice, and the two
then shared one core for milliseconds: here the parent's slice ran at about 60% speed in up to
half of all steps. Polling keeps each process on its core while steps follow each other closely
(sweeps, evaluation, benchmarks) and costs at most the spin time of an otherwise idle core per
step when they do not (e.g. a slow policy in between).
"""

from __future__ import annotations

import ctypes
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
import weakref
from multiprocessing.connection import Client, Connection, Listener
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import numpy as np

from sp_gym.errors import InvalidParameterError

_START_TIMEOUT = 120.0  # seconds for a worker interpreter to start and connect


def _spin_seconds() -> float:
    """``SP_GYM_WORKER_SPIN``: seconds to poll before blocking (see the module docstring)."""
    raw = os.environ.get("SP_GYM_WORKER_SPIN", "0.002")
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0.0):
        raise InvalidParameterError(
            f"the environment variable SP_GYM_WORKER_SPIN must be a finite number of seconds "
            f">= 0 (e.g. 0.002, or 0 to block at once), got {raw!r}")
    return value


def _poll(conn: Connection, seconds: float) -> None:
    """Poll ``conn`` for up to ``seconds`` (return early when a message is there)."""
    if seconds > 0.0:
        end = time.perf_counter() + seconds
        while not conn.poll(0) and time.perf_counter() < end:
            pass


def _attach_untracked(name: str) -> SharedMemory:
    """Map an existing block without handing it to this process's resource tracker.

    The parent owns (and unlinks) every block; a tracked attachment would be "cleaned up" again
    by the worker's tracker at exit, with warnings about leaked or missing segments.
    """
    try:
        return SharedMemory(name=name, track=False)  # type: ignore[call-arg]  # Python >= 3.13
    except TypeError:
        from multiprocessing import resource_tracker

        shm = SharedMemory(name=name)
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
        return shm


def _attach(spec: dict[str, tuple[str, tuple[int, ...], str]]) -> tuple[list[SharedMemory], dict[str, np.ndarray]]:
    blocks, arrays = [], {}
    for key, (name, shape, dtype) in spec.items():
        shm = _attach_untracked(name)
        blocks.append(shm)
        arrays[key] = np.ndarray(shape, dtype=dtype, buffer=shm.buf)
    return blocks, arrays


def _run_calls(calls: list[tuple[Any, list[tuple[np.ndarray, bool]]]], lo: int, hi: int) -> None:
    """Run each bound ``fn(*arrays)`` on the env slice ``[lo, hi)`` (whole arrays passed as
    they are), in order."""
    for fn, args in calls:
        fn(*(a if whole else a[lo:hi] for a, whole in args))


def _worker(conn: Connection) -> None:  # pragma: no cover - runs in the child process
    """Worker loop: ``("bind", [(ref, keys), ...], spec)``, ``("step", lo, hi)`` (replies with
    its compute time), ``("close",)``."""
    from sp_gym import _codegen

    blocks: list[SharedMemory] = []
    calls: list[tuple[Any, list[tuple[np.ndarray, bool]]]] = []
    spin = _spin_seconds()
    while True:
        try:
            _poll(conn, spin)
            msg = conn.recv()
        except (EOFError, OSError):  # the parent has gone
            break
        try:
            if msg[0] == "step":
                _, lo, hi = msg
                t0 = time.perf_counter()
                _run_calls(calls, lo, hi)
                conn.send(("ok", time.perf_counter() - t0))
            elif msg[0] == "bind":
                _, refs, spec = msg
                calls = []
                for shm in blocks:
                    shm.close()
                blocks, arrays = _attach({k: v[:3] for k, v in spec.items()})
                calls = [(_codegen.resolve(ref), [(arrays[k], spec[k][3]) for k in keys])
                         for ref, keys in refs]
                conn.send(("ok",))
            elif msg[0] == "close":
                break
        except Exception:  # reported to the parent, which raises
            conn.send(("error", traceback.format_exc()))
    calls = []
    for shm in blocks:
        shm.close()


def _main() -> None:  # pragma: no cover - runs in the child process
    address, authkey = sys.argv[1], bytes.fromhex(sys.stdin.readline().strip())
    conn = Client(address, family="AF_UNIX", authkey=authkey)
    conn.send(os.getpid())
    try:
        _worker(conn)
    finally:
        conn.close()


def _shutdown(procs: list[Any], conns: list[Connection], blocks: list[SharedMemory]) -> None:
    for conn in conns:
        try:
            conn.send(("close",))
        except (OSError, ValueError):
            pass
    for proc in procs:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
    for conn in conns:
        conn.close()
    for shm in blocks:
        _release(shm)


def _release(shm: SharedMemory) -> None:
    """Unlink a block and unmap it unless array views of it are still alive.

    Unlinking frees the name at once; the memory goes with the last mapping. The parent's
    arrays hold a buffer export of their block (see :meth:`ProcessBatchStepper.array`), so
    ``close`` refuses (``BufferError``) while any view lives instead of unmapping memory under
    it; such blocks are retried by :func:`_sweep`.
    """
    try:
        shm.unlink()
    except FileNotFoundError:
        pass
    try:
        shm.close()
    except BufferError:
        _STILL_MAPPED.append(shm)


class _Block(SharedMemory):
    """A shared-memory block whose collection does not complain about live array views.

    At interpreter exit a vector env that was never closed still has arrays over its blocks;
    :class:`SharedMemory`'s ``__del__`` then printed a ``BufferError`` traceback per block.
    The mapping goes with the process anyway (the name is unlinked by :func:`_release`).
    """

    def __del__(self) -> None:
        try:
            self.close()
        except BufferError:
            pass


_STILL_MAPPED: list[SharedMemory] = []


def _sweep() -> None:
    """Unmap released blocks whose views have been collected since."""
    for shm in list(_STILL_MAPPED):
        try:
            shm.close()
        except BufferError:
            continue
        _STILL_MAPPED.remove(shm)


class ProcessBatchStepper:
    """Runs bound compiled batch kernels (the stepper ``step_batch(Y, A, CTX, active, OUT)``,
    then e.g. a reward kernel) on ``workers`` slices of the envs in parallel.

    Args:
        workers: number of processes that step the batch (>= 2): this one (the first slice)
            and ``workers - 1`` worker processes (the others). Each worker is a fresh interpreter
            (``python -m sp_gym.envs._parallel``) connected over a local socket with a random
            key: no state of the parent leaks into it, it is safe beside threads, and, unlike
            ``multiprocessing``'s spawn, it never re-imports the caller's ``__main__`` (no
            ``if __name__ == "__main__"`` guard needed).
        num_envs: batch size; the envs are split into contiguous, near-equal slices.

    Use :meth:`array` to allocate the shared batch arrays, :meth:`bind` to hand the workers the
    kernels (each by its ``"module:qualname"``, e.g. in the kernel cache, with the same kernel
    compiled in this process) and the arrays they take, :meth:`step` to run one batched step,
    :meth:`close` to stop the workers and free the shared memory (also done when the object is
    collected).
    """

    def __init__(self, workers: int, num_envs: int) -> None:
        assert workers >= 2, "use the in-process stepper for a single worker"
        assert num_envs >= workers, "at least one env per worker"
        _sweep()
        self.workers = workers
        self.num_envs = num_envs
        #: seconds per env of each slice (exponential moving average); sets the next split
        self._cost = [1.0] * workers
        self._balanced = False
        self._slices = self._split(self._cost)
        self._local: Any = None  # [(kernel, [(array, whole)])] of this process, set by bind
        self._arrays: dict[str, np.ndarray] = {}
        self._spin = _spin_seconds()  # checked here, so that a bad value fails in this process
        self._conns: list[Connection] = []
        self._procs: list[subprocess.Popen[bytes]] = []
        self._blocks: dict[str, SharedMemory] = {}
        self._specs: dict[str, tuple[str, tuple[int, ...], str, bool]] = {}
        self._live_blocks: list[SharedMemory] = []  # every block made, released at close
        authkey = os.urandom(32)
        self._sockdir = tempfile.mkdtemp(prefix="sp_gym-")
        address = os.path.join(self._sockdir, "stepper.sock")
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # importable from a plain checkout too
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        with Listener(address, family="AF_UNIX", authkey=authkey) as listener:
            listener._listener._socket.settimeout(_START_TIMEOUT)  # type: ignore[attr-defined]
            for _ in range(workers - 1):
                proc = subprocess.Popen(
                    [sys.executable, "-m", "sp_gym.envs._parallel", address],
                    stdin=subprocess.PIPE, env=env)
                assert proc.stdin is not None
                proc.stdin.write(authkey.hex().encode() + b"\n")
                proc.stdin.close()
                self._procs.append(proc)
            try:
                for _ in range(workers - 1):
                    self._conns.append(listener.accept())
                by_pid = {proc.pid: proc for proc in self._procs}
                self._procs[:] = [by_pid[conn.recv()] for conn in self._conns]
            except (OSError, EOFError, KeyError) as exc:  # socket.timeout included
                _shutdown(self._procs, self._conns, [])
                raise RuntimeError(
                    f"sp_gym vector-env workers did not start within {_START_TIMEOUT:.0f} s "
                    f"({exc!r}; exit codes {[p.poll() for p in self._procs]}); "
                    "check that `python -m sp_gym.envs._parallel` runs in this environment"
                ) from exc
        os.rmdir(self._sockdir)
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns,
                                           self._live_blocks)

    def array(self, key: str, shape: tuple[int, ...], dtype: Any = np.float64,
              whole: bool = False) -> np.ndarray:
        """A zeroed array ``key`` in shared memory: a batch array whose leading axis is the env
        (each process gets its slice), or with ``whole=True`` one passed whole (parameters)."""
        nbytes = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
        shm = _Block(create=True, size=nbytes)
        self._live_blocks.append(shm)
        old = self._blocks.get(key)
        self._blocks[key] = shm
        # numpy keeps no buffer export of a plain buffer object, so unmapping it would leave
        # the array dangling; a ctypes view holds the export for as long as the array lives
        raw = (ctypes.c_char * nbytes).from_buffer(shm.buf)
        arr = np.frombuffer(raw, dtype=dtype, count=int(np.prod(shape))).reshape(shape)
        arr[...] = 0
        self._arrays[key] = arr
        self._specs[key] = (shm.name, tuple(shape), np.dtype(dtype).str, bool(whole))
        if old is not None:  # the workers map it until the next bind; POSIX keeps it valid
            try:
                old.unlink()
            except FileNotFoundError:
                pass
        return arr

    def bind(self, calls: list[tuple[str, Any, tuple[str, ...]]]) -> None:
        """Hand every worker the kernels to run per step, in order, and the shared arrays.

        Each call is ``(ref, kernel, keys)``: the kernel's ``"module:qualname"`` (what the
        workers import), the same kernel in this process (which runs the first slice), and the
        keys of the arrays it takes, in order (see :meth:`array`).
        """
        keys = {k for _, _, ks in calls for k in ks}
        missing = sorted(keys - set(self._blocks))
        assert not missing, f"allocate {missing} with array() first"
        spec = {k: self._specs[k] for k in keys}
        refs = [(ref, tuple(ks)) for ref, _, ks in calls]
        self._local = None
        self._run("bind", [("bind", refs, spec)] * (self.workers - 1))
        self._local = [(fn, [(self._arrays[k], self._specs[k][3]) for k in ks])
                       for _, fn, ks in calls]

    @property
    def slices(self) -> list[tuple[int, int]]:
        """The ``(lo, hi)`` env ranges of the next step: this process's first, then each worker's."""
        return list(self._slices)

    def _split(self, cost: list[float]) -> list[tuple[int, int]]:
        """Contiguous slices with sizes proportional to ``1 / cost`` (equal expected times),
        at least one env each. (Plain Python: numpy's call overhead on arrays of ``workers``
        elements cost more than the rest of the balancing.)"""
        n, k = self.num_envs, self.workers
        speed = [1.0 / c for c in cost]
        total = sum(speed)
        edges = [0] * (k + 1)
        acc = 0.0
        for i in range(1, k):
            acc += speed[i - 1]
            edges[i] = int(round(n * acc / total))
        edges[k] = n
        for i in range(1, k):  # at least one env per slice (num_envs >= workers)
            edges[i] = max(edges[i], edges[i - 1] + 1)
        for i in range(k - 1, 0, -1):
            edges[i] = min(edges[i], edges[i + 1] - 1)
        return [(edges[i], edges[i + 1]) for i in range(k)]

    def step(self) -> None:
        """One batched step of every env slice (blocks until all workers are done).

        **Load balancing.** Each slice's compute time per env is tracked (a moving average over
        steps) and the next step's split gives each process a share proportional to its speed,
        so that a process slowed for a while (a busy core, cache placement) does not hold every
        step up. Each env is stepped by exactly one process with the same code, so the results
        do not depend on the split.
        """
        if self._local is None:
            raise RuntimeError("sp_gym vector-env workers are stopped (closed, or after a failure); "
                               "build a new vector env")
        times = self._run("step", [("step", a, b) for a, b in self._slices[1:]], local=self._local)
        measured = [t / (b - a) for t, (a, b) in zip(times, self._slices)]
        if all(math.isfinite(c) and c > 0.0 for c in measured):
            # bounded against one-off outliers (e.g. a slice whose envs were all inactive)
            mid = sorted(measured)[len(measured) // 2]
            measured = [min(max(c, 0.25 * mid), 4.0 * mid) for c in measured]
            if self._balanced:
                measured = [0.7 * c + 0.3 * m for c, m in zip(self._cost, measured)]
            self._cost = measured
            self._balanced = True
            self._slices = self._split(self._cost)

    def _run(self, what: str, messages: list[tuple[Any, ...]], local: Any = None) -> list[float]:
        """Send one message to each worker process, run ``local`` (this process's slice) while
        they work, and wait for every reply; raise on any failure. Returns the compute seconds
        of this process's slice and of each worker's (``nan`` where a reply carries none).

        After a failure the workers are stopped: the env that owns this stepper must be rebuilt.
        Worker ``i`` (``1 <= i < workers``) steps slice ``i``; slice 0 is this process's.
        """
        errors = []
        sent = []
        for i, (conn, msg) in enumerate(zip(self._conns, messages)):
            try:
                conn.send(msg)
                sent.append(i)
            except (OSError, ValueError):
                errors.append(f"worker {i + 1} died (exit code {self._procs[i].poll()})")
        local_error: BaseException | None = None
        times = [math.nan] * self.workers
        if local is not None:
            lo, hi = self._slices[0]
            try:
                t0 = time.perf_counter()
                _run_calls(local, lo, hi)
                times[0] = time.perf_counter() - t0
            except BaseException as exc:  # the replies are collected first, then it is re-raised
                local_error = exc
        for i in sent:
            conn = self._conns[i]
            try:
                _poll(conn, self._spin)
                reply = conn.recv()
            except (EOFError, OSError):
                errors.append(f"worker {i + 1} died (exit code {self._procs[i].poll()})")
                continue
            if reply[0] != "ok":
                errors.append(f"worker {i + 1}:\n{reply[1]}")
            elif len(reply) > 1:
                times[i + 1] = float(reply[1])
        if local_error is not None:
            raise local_error
        if errors:
            self.close()
            raise RuntimeError(f"sp_gym vector-env worker failed during {what}: " + "\n".join(errors))
        return times

    def close(self) -> None:
        """Stop the workers and free the shared memory (idempotent)."""
        self._local = None  # drop this object's own views first, so the blocks can be unmapped
        self._arrays.clear()
        self._finalizer()


if __name__ == "__main__":  # pragma: no cover
    _main()
