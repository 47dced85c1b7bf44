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
step when they do not (e.g. a slow policy in between). Both sides poll through a ``select.poll``
object made once per socket (about 1 us a poll; ``Connection.poll`` took about 8 us).

**Timeout.** The parent waits at most ``SP_GYM_WORKER_TIMEOUT`` seconds (environment variable,
or the vector env's ``worker_timeout`` argument; default 60, ``inf`` for no limit) for a
worker's reply, counted from the end of the spin, so that a worker that stopped answering (e.g.
``SIGSTOP``, a debugger, a starved core) cannot hang ``step()`` forever:
:class:`~sp_gym.errors.WorkerTimeoutError` names the worker's pid and the ways out. A worker
that died gives :class:`~sp_gym.errors.WorkerError` (its pid and exit code), and the workers are
stopped.

**Resynchronising.** Every message carries a sequence number that its reply echoes. An exchange
cut short (``KeyboardInterrupt`` or any exception while the parent waits or steps its own slice,
raised at once, or a timeout) leaves the stepper *dirty*: replies may still be on their way
and workers may still write the shared arrays. The next :meth:`ProcessBatchStepper.step`,
:meth:`~ProcessBatchStepper.bind` or an
explicit :meth:`~ProcessBatchStepper.sync` (the vector env's ``reset`` calls it before it writes
any state) first sends every worker a ``sync`` message and discards every reply older than its
answer; a worker answers in order, so after that nothing is in flight and nothing writes the
arrays. The state of the interrupted step itself is undefined, which is why the vector env
refuses ``step`` until ``reset``. Only an interrupt that lands *inside* the read of a reply (a
window of microseconds, against the milliseconds of the wait) can leave a message half read;
then the byte stream cannot be trusted, the workers are stopped, and the env must be rebuilt.

A stepper cannot be copied or pickled (:class:`~sp_gym.errors.NotCopyableError`): its sockets,
processes and shared memory belong to one object, and a copy closing them would break the
original.
"""

from __future__ import annotations

import ctypes
import math
import os
import select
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

from sp_gym.errors import (
    InvalidParameterError,
    NotCopyableError,
    WorkerError,
    WorkerTimeoutError,
)

_START_TIMEOUT = 120.0  # seconds for a worker interpreter to start and connect
_DEFAULT_TIMEOUT = 60.0  # seconds to wait for a worker's reply (SP_GYM_WORKER_TIMEOUT)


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


def check_timeout(value: Any, source: str = "worker_timeout") -> float:
    """A reply timeout in seconds: a number > 0 (``inf``: wait for ever); ``source`` names the
    setting in the error."""
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = math.nan
    if isinstance(value, bool) or not seconds > 0.0:  # NaN fails the comparison too
        raise InvalidParameterError(
            f"{source} must be a number of seconds > 0 (e.g. 60, or inf to wait for ever), "
            f"got {value!r}")
    return seconds


def _timeout_seconds(value: float | None = None) -> float:
    """The reply timeout: ``value`` if given, else ``SP_GYM_WORKER_TIMEOUT`` (default 60 s)."""
    if value is not None:
        return check_timeout(value)
    raw = os.environ.get("SP_GYM_WORKER_TIMEOUT")
    if raw is None:
        return _DEFAULT_TIMEOUT
    return check_timeout(raw, "the environment variable SP_GYM_WORKER_TIMEOUT")


def _poller(conn: Connection) -> select.poll:
    """A ``select.poll`` object watching ``conn`` for input (made once: a poll through it costs
    about 1 us, ``Connection.poll`` builds a selector on every call and costs about 8 us)."""
    poller = select.poll()
    poller.register(conn.fileno(), select.POLLIN)
    return poller


def _ready(poller: select.poll, seconds: float) -> bool:
    """Whether input arrives within ``seconds`` of polling without blocking (end of file, i.e.
    a peer that has gone, counts as input: the read then raises)."""
    if poller.poll(0):
        return True
    if seconds > 0.0:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            if poller.poll(0):
                return True
    return False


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


def _attach(spec: dict[str, tuple[str, tuple[int, ...], str]]
            ) -> tuple[list[SharedMemory], dict[str, np.ndarray]]:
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
    """Worker loop. Messages ``(kind, seq, *args)``: ``("bind", seq, [(ref, keys), ...], spec)``
    and ``("sync", seq)`` (reply ``("ok", seq)``), ``("step", seq, lo, hi)`` (reply
    ``("ok", seq, compute seconds)``), ``("close", seq)``; a failure replies
    ``("error", seq, traceback)``. Replies echo ``seq`` so that the parent can tell a stale one
    (of an exchange it gave up on) from the answer it waits for."""
    from sp_gym import _codegen

    blocks: list[SharedMemory] = []
    calls: list[tuple[Any, list[tuple[np.ndarray, bool]]]] = []
    spin = _spin_seconds()
    poller = _poller(conn)
    while True:
        try:
            _ready(poller, spin)
            msg = conn.recv()
        except (EOFError, OSError):  # the parent has gone
            break
        seq = msg[1]
        try:
            if msg[0] == "step":
                _, _, lo, hi = msg
                t0 = time.perf_counter()
                _run_calls(calls, lo, hi)
                conn.send(("ok", seq, time.perf_counter() - t0))
            elif msg[0] == "sync":
                conn.send(("ok", seq))
            elif msg[0] == "bind":
                _, _, refs, spec = msg
                calls = []
                for shm in blocks:
                    shm.close()
                blocks, arrays = _attach({k: v[:3] for k, v in spec.items()})
                calls = [(_codegen.resolve(ref), [(arrays[k], spec[k][3]) for k in keys])
                         for ref, keys in refs]
                conn.send(("ok", seq))
            elif msg[0] == "close":
                break
        except Exception:  # reported to the parent, which raises
            try:
                conn.send(("error", seq, traceback.format_exc()))
            except OSError:  # the parent has gone
                break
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
    """Ask every worker to exit (killed after 5 s: e.g. a stopped or busy one), close the
    sockets and release the shared blocks. The finalizer of :class:`ProcessBatchStepper`."""
    for conn in conns:
        try:
            conn.send(("close", -1))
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
        timeout: seconds to wait for a worker's reply before :class:`WorkerTimeoutError`
            (``None``: ``SP_GYM_WORKER_TIMEOUT``, default 60; ``inf``: no limit). Settable later
            as the attribute ``timeout``.

    Use :meth:`array` to allocate the shared batch arrays, :meth:`bind` to hand the workers the
    kernels (each by its ``"module:qualname"``, e.g. in the kernel cache, with the same kernel
    compiled in this process) and the arrays they take, :meth:`step` to run one batched step,
    :meth:`close` to stop the workers and free the shared memory (also done when the object is
    collected). After an interrupted exchange :meth:`sync` (run by the next step or bind, or
    called directly) waits until no worker is busy any more (see the module docstring).
    """

    def __init__(self, workers: int, num_envs: int, timeout: float | None = None) -> None:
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
        #: seconds to wait for a worker's reply (after the spin) before WorkerTimeoutError
        self.timeout = _timeout_seconds(timeout)
        self._seq = 0  # sequence number of the last exchange (echoed by the replies)
        #: an exchange was cut short: replies may be in flight, workers may still be stepping
        self._dirty = False
        self._reading = False  # inside the read of a reply (an interrupt there breaks the stream)
        self._stopped: str | None = None  # why the workers were stopped, once they are
        self._pollers: list[select.poll] = []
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
        env["SP_GYM_COMPILE"] = "foreground"  # a worker steps at once: no uncompiled twins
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
                self._pollers = [_poller(conn) for conn in self._conns]
            except (OSError, EOFError, KeyError) as exc:  # socket.timeout included
                _shutdown(self._procs, self._conns, [])
                raise WorkerError(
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
        buf = shm.buf
        assert buf is not None, "a new shared-memory block is mapped"
        raw = (ctypes.c_char * nbytes).from_buffer(buf)
        arr = np.frombuffer(raw, dtype=dtype,  # type: ignore[call-overload]
                            count=int(np.prod(shape))).reshape(shape)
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
        self._check_running()
        if self._dirty:
            self.sync()
        self._local = None
        self._run("bind", [(refs, spec)] * (self.workers - 1))
        self._local = [(fn, [(self._arrays[k], self._specs[k][3]) for k in ks])
                       for _, fn, ks in calls]

    @property
    def processes(self) -> tuple[subprocess.Popen[bytes], ...]:
        """The worker processes (``k - 1`` of them; this process steps the first slice)."""
        return tuple(self._procs)

    @property
    def shared_memory_names(self) -> tuple[str, ...]:
        """The names of the shared-memory blocks this stepper made and has not yet released
        (all are released by :meth:`close`)."""
        return tuple(shm.name for shm in self._live_blocks)

    @property
    def slices(self) -> list[tuple[int, int]]:
        """The ``(lo, hi)`` env ranges of the next step: this process's first, then each
        worker's."""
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
            self._check_running()
            raise WorkerError("sp_gym vector-env workers have no kernels yet: call bind() first")
        if self._dirty:
            self.sync()
        times = self._run("step", self._slices[1:], local=self._local)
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

    @property
    def stopped(self) -> bool:
        """Whether the workers are stopped (closed, or after a failure): the stepper is done."""
        return self._stopped is not None

    def _check_running(self) -> None:
        """Raise :class:`WorkerError` (saying why) if the workers are stopped."""
        if self._stopped is not None:
            raise WorkerError(f"sp_gym vector-env workers are stopped ({self._stopped}); "
                              "build a new vector env")

    def sync(self) -> None:
        """Wait until every worker has answered everything sent to it, discarding the replies of
        an exchange that was cut short (no-op unless one was): afterwards no worker is busy and
        none writes the shared arrays. Raises like a step: :class:`WorkerTimeoutError` if a
        worker still does not answer (the stepper stays dirty: call again), or
        :class:`WorkerError` if one died (the workers are then stopped). Does nothing once the
        workers are stopped (no worker is left to write the arrays)."""
        if not self._dirty or self._stopped is not None:
            return
        self._run("sync", [()] * (self.workers - 1))

    def _run(self, what: str, args: list[tuple[Any, ...]], local: Any = None) -> list[float]:
        """Send ``(what, seq, *args[i])`` to worker ``i``, run ``local`` (this process's slice)
        while they work, and wait for every reply (at most ``timeout`` seconds after the spin);
        raise on any failure. Returns the compute seconds of this process's slice and of each
        worker's (``nan`` where a reply carries none).

        The stepper is dirty from the first send until the last reply is in, so an exception
        that cuts the exchange short (an interrupt, a timeout, a failure of this process's own
        slice, raised at once instead of after the replies) leaves it dirty for :meth:`sync`;
        replies with an older ``seq`` than this exchange's are stale and skipped. After a
        failure reply or a dead worker the workers are stopped: the env that owns this stepper
        must be rebuilt. Worker ``i`` (``1 <= i < workers``) steps slice ``i``; slice 0 is this
        process's.
        """
        self._seq += 1
        seq = self._seq
        self._dirty = True
        errors = []
        sent = []
        for i, (conn, a) in enumerate(zip(self._conns, args)):
            try:
                conn.send((what, seq, *a))
                sent.append(i)
            except (OSError, ValueError):
                errors.append(self._died(i))
        times = [math.nan] * self.workers
        if local is not None:  # an exception here leaves the replies to sync() (still dirty)
            lo, hi = self._slices[0]
            t0 = time.perf_counter()
            _run_calls(local, lo, hi)
            times[0] = time.perf_counter() - t0
        deadline = math.nan  # set when a wait outlasts the spin
        try:
            for i in sent:
                conn = self._conns[i]
                while True:
                    if not _ready(self._pollers[i], self._spin):
                        if deadline != deadline:  # NaN: the first blocking wait of this exchange
                            deadline = time.monotonic() + self.timeout
                        if not self._wait(i, deadline):
                            raise self._timed_out(i, what)
                    self._reading = True
                    try:
                        reply = conn.recv()
                    except (EOFError, OSError):
                        reply = None
                    self._reading = False
                    if reply is None or reply[1] == seq:
                        break
                    # else a stale reply (of an exchange cut short before): skip it
                if reply is None:
                    errors.append(self._died(i))
                elif reply[0] != "ok":
                    errors.append(f"worker {i + 1} (pid {self._procs[i].pid}):\n{reply[2]}")
                elif len(reply) > 2:
                    times[i + 1] = float(reply[2])
        except BaseException:
            if self._reading:  # part of a reply may have been read: the stream is lost
                self._reading = False
                self._stop("an interrupt landed while a reply was being read, so the message "
                           "stream to the workers could not be trusted any more")
            raise
        self._dirty = False
        if errors:
            self._stop(f"a worker failed during {what}")
            raise WorkerError(f"sp_gym vector-env worker failed during {what}: "
                              + "\n".join(errors))
        return times

    def _wait(self, i: int, deadline: float) -> bool:
        """Block until worker ``i``'s reply (or its end of file) is there or ``deadline``
        (``time.monotonic``) has passed; whether it is there."""
        if math.isinf(deadline):
            return bool(self._pollers[i].poll())
        remaining = deadline - time.monotonic()
        return remaining > 0.0 and bool(self._pollers[i].poll(math.ceil(remaining * 1e3)))

    def _died(self, i: int) -> str:
        """The error line of worker ``i``, which has gone (its socket closed)."""
        proc = self._procs[i]
        try:
            code = proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            code = None
        return (f"worker {i + 1} (pid {proc.pid}) died (exit code {code}"
                + (f", signal {-code}" if code is not None and code < 0 else "") + ")")

    def _timed_out(self, i: int, what: str) -> WorkerTimeoutError:
        """The error for worker ``i`` not answering within ``timeout``."""
        pid = self._procs[i].pid
        return WorkerTimeoutError(
            f"sp_gym vector-env worker {i + 1} (pid {pid}) did not answer within "
            f"{self.timeout:g} s during {what}: it is stopped (e.g. SIGSTOP, a debugger) or "
            f"starved of CPU. The envs' states are now undefined: call reset() (it waits for the "
            f"worker again, up to the same timeout; `kill -CONT {pid}` resumes a stopped one), "
            "or close() the env and build a new one. To wait longer pass worker_timeout=... "
            "(seconds, inf for no limit) to the vector env or set SP_GYM_WORKER_TIMEOUT.")

    def _stop(self, why: str) -> None:
        """Stop the workers for good, remembering ``why`` for later calls' errors."""
        if self._stopped is None:
            self._stopped = why
        self.close()

    def __reduce_ex__(self, protocol: Any) -> Any:
        """Refuse copying and pickling (``copy``, ``deepcopy``, ``pickle`` all come here): a
        copy would share this stepper's sockets, processes and shared memory, and closing it
        (or its collection) would break the original."""
        raise NotCopyableError(
            "a ProcessBatchStepper (the worker processes of a vector env with workers > 1) "
            "cannot be copied or pickled: its processes, sockets and shared memory belong to "
            "one object; build a new vector env with the same arguments instead")

    def close(self) -> None:
        """Stop the workers and free the shared memory (idempotent)."""
        if self._stopped is None:
            self._stopped = "closed"
        self._dirty = False
        self._local = None  # drop this object's own views first, so the blocks can be unmapped
        self._arrays.clear()
        self._finalizer()


if __name__ == "__main__":  # pragma: no cover
    _main()
