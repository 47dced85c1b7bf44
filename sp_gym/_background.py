"""Compiling kernels in the background while their first calls run uncompiled.

A cold kernel cache costs 20-75 s of numba compilation before an env's first step (the arm's
stepper alone takes most of a minute on a 2-core machine). In the default mode,
``SP_GYM_COMPILE=background``, a kernel called from Python that is neither compiled in this
process nor in the disk cache is

1. queued for compilation in a background process (:func:`_serve`), which
   compiles it into the disk cache (:mod:`sp_gym._cache`: keyed, checked and locked as always);
2. run meanwhile as its *pure twin*: the kernel's own Python function, with every kernel it
   calls replaced by that kernel's twin (and numba's stack intrinsics by plain arrays), i.e. the
   code ``SP_GYM_DISABLE_JIT=1`` runs: the same numbers, bit for bit (tested on every built-in
   env, filtered and not), tens of times slower (the arm behind ``qp`` under random actions:
   about 20 ms a step instead of 0.26 ms). Where plain Python raises but machine code gives inf
   or NaN (``math.sqrt(-1.0)``), the call's arrays are restored and the call is redone by the
   machine code, compiled in this process (one warning);
3. swapped for the compiled machine code at its first call after the background process has
   saved it (loaded from the cache in milliseconds), transparently to the caller.

The swap happens inside numba's dispatcher (its ``_compile_for_args``, which it calls only for
argument types it has no machine code for), so no call site knows about it and a warm cache
costs nothing. One line on stderr says what is compiled in the background and that it happens
once. The background process runs on until its queue is done, also after this process exits,
so the next process starts warm.

``SP_GYM_COMPILE=foreground`` compiles before the first call instead (numba's own behaviour).
sp_gym's batch commands (``sp-gym reproduce``, ``train``, ``evaluate``, studies) and the vector
env's worker processes use it: they step millions of times and need the machine code, and a
background compiler would compete with their own processes for the cores. Kernels that cannot be
compiled elsewhere (defined in a script's ``__main__``, in a closure, or without a usable cache
directory) or that have no pure twin (they use numba-only functions, e.g. the lane stepper's
``carray``) are compiled in the foreground as well.

:func:`wait_for_kernels` blocks until every queued compilation is done.
"""

from __future__ import annotations

import functools
import os
import pickle
import subprocess
import sys
import threading
import types
from collections.abc import Callable
from typing import Any

__all__ = ["MODE_ENV", "MODES", "compile_mode", "hook", "pending", "prefer_foreground",
           "wait_for_kernels"]

#: The environment variable that selects the mode, and its values (the first is the default).
MODE_ENV = "SP_GYM_COMPILE"
MODES = ("background", "foreground")


def compile_mode() -> str:
    """The compilation mode of this process: ``$SP_GYM_COMPILE``, default ``"background"``."""
    value = os.environ.get(MODE_ENV, "").strip().lower() or MODES[0]
    if value not in MODES:
        raise ValueError(f"{MODE_ENV}={os.environ.get(MODE_ENV)!r} is not a compilation mode; "
                         f"use one of {', '.join(MODES)} (unset: {MODES[0]})")
    return value


def prefer_foreground() -> None:
    """Compile in the foreground in this process and the processes it starts, unless the user
    chose a mode (``SP_GYM_COMPILE``): for sp_gym's batch commands (see the module docstring)."""
    os.environ.setdefault(MODE_ENV, "foreground")


# --- pure twins ----------------------------------------------------------------------------

def _identity(value: Any) -> Any:
    return value


@functools.cache
def _equivalents() -> dict[int, Any]:
    """numba-only callables of sp_gym's kernels -> what their pure twins call instead."""
    from sp_gym._jit import unliteral
    from sp_gym.systems._fused import py_stack_matrix, stack_matrix

    return {id(unliteral): _identity, id(stack_matrix): py_stack_matrix}


def _is_dispatcher(value: Any) -> bool:
    from sp_gym._jit import is_compiled

    return is_compiled(value)


def _numba_only(value: Any) -> bool:
    """Whether a global a kernel names is something only compiled code can use."""
    if id(value) in _equivalents() or _is_dispatcher(value):
        return False
    if isinstance(value, types.ModuleType):
        return value.__name__.split(".")[0] in ("numba", "llvmlite")
    owner = getattr(value, "__module__", None) or type(value).__module__ or ""
    return owner.split(".")[0] in ("numba", "llvmlite")


def _code_names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


_support: dict[int, bool] = {}


def has_twin(disp: Any) -> bool:
    """Whether ``disp`` and every kernel it calls run as Python (see the module docstring)."""
    key = id(disp)
    known = _support.get(key)
    if known is not None:
        return known
    _support[key] = True  # assumed while its callees are looked at (recursion)
    func = disp.py_func
    values = [func.__globals__[n] for n in _code_names(func.__code__) if n in func.__globals__]
    values += [cell.cell_contents for cell in func.__closure__ or ()]
    ok = not any(_numba_only(v) for v in values) and all(
        has_twin(v) for v in values if _is_dispatcher(v))
    _support[key] = ok
    return ok


_twins: dict[int, tuple[Any, types.FunctionType]] = {}
_namespaces: dict[int, tuple[dict[str, Any], dict[str, Any]]] = {}


def _twin_value(value: Any) -> Any:
    if _is_dispatcher(value):
        return twin(value)
    return _equivalents().get(id(value), value)


def twin(disp: Any) -> types.FunctionType:
    """The pure twin of the dispatcher ``disp`` (built once; see the module docstring).

    Its globals are a copy of the kernel's module globals in which every kernel is its twin;
    kernels of one module share one copy, so they call each other's twins.
    """
    entry = _twins.get(id(disp))
    if entry is not None:
        return entry[1]
    func = disp.py_func
    source = func.__globals__
    held = _namespaces.get(id(source))
    fresh = held is None
    namespace = dict(source) if held is None else held[1]
    if fresh:
        _namespaces[id(source)] = (source, namespace)
    cells = tuple(types.CellType(c.cell_contents) for c in func.__closure__ or ())
    result = types.FunctionType(func.__code__, namespace, func.__name__, func.__defaults__,
                                cells or None)
    result.__kwdefaults__ = func.__kwdefaults__
    result.__qualname__ = func.__qualname__
    result.__doc__ = func.__doc__
    _twins[id(disp)] = (disp, result)  # before the callees: they may call this one
    for cell in cells:
        cell.cell_contents = _twin_value(cell.cell_contents)
    if fresh:
        for name, value in source.items():
            if _is_dispatcher(value) or id(value) in _equivalents():
                namespace[name] = _twin_value(value)
    return result


# --- the background process ----------------------------------------------------------------

_PENDING, _READY, _FAILED = "pending", "ready", "failed"

_lock = threading.Condition()
_jobs: dict[tuple[int, Any], str] = {}
#: Job number -> (dispatcher, its key in _jobs); holding the dispatcher keeps its id valid.
_queued: list[tuple[Any, tuple[int, Any]]] = []
_worker: subprocess.Popen[bytes] | None = None
_announced: set[str] = set()


def _announce(subject: str) -> None:
    if subject in _announced:
        return
    _announced.add(subject)
    from sp_gym._cache import cache_dir

    print(f"sp_gym: compiling {subject} kernels in the background (once; cached in "
          f"{cache_dir()}); running them uncompiled until then ...", file=sys.stderr, flush=True)


def _start_worker() -> subprocess.Popen[bytes]:
    from sp_gym._cache import cache_dir

    env = {**os.environ, MODE_ENV: "foreground", "SP_GYM_CACHE_DIR": str(cache_dir()),
           "PYTHONPATH": os.pathsep.join(p or os.getcwd() for p in sys.path)}
    # (not ``-m sp_gym._background``: runpy's two more frames under the compilation made the
    # toy's stepper compile in 46-52 s instead of 29 s, 1.07M page faults against 0.13M:
    # CPython 3.11 maps and unmaps a 16 KiB chunk of its frame stack each time a recursion
    # crosses a chunk's edge, and numba's deep copies of its IR recurse across one there)
    proc = subprocess.Popen(  # noqa: S603 - our own interpreter and module
        [sys.executable, "-c", "from sp_gym._background import _serve; _serve()"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    threading.Thread(target=_read_replies, args=(proc,), name="sp_gym-background-compile",
                     daemon=True).start()
    return proc


def _read_replies(proc: subprocess.Popen[bytes]) -> None:
    assert proc.stdout is not None
    for raw in proc.stdout:
        status, number, reason = (raw.decode().strip().split(" ", 2) + ["", ""])[:3]
        if not number.isdigit() or int(number) >= len(_queued):
            continue
        disp, key = _queued[int(number)]
        with _lock:
            _jobs[key] = _READY if status == "ok" else _FAILED
            _lock.notify_all()
        if status != "ok":
            from sp_gym._cache import warn

            name = disp.py_func.__qualname__
            warn(f"background compilation of {name} failed ({reason or 'no reason given'}); "
                 "compiling it in this process at its next call")
    proc.wait()
    global _worker
    with _lock:
        lost = [k for k, state in _jobs.items() if state == _PENDING]
        for key in lost:
            _jobs[key] = _FAILED
        if _worker is proc:
            _worker = None
        _lock.notify_all()
    if lost:
        from sp_gym._cache import warn

        warn(f"the background compiler stopped (exit status {proc.returncode}); compiling "
             f"{len(lost)} kernel(s) in this process at their next call")


def _submit(disp: Any, sig: tuple[Any, ...], ref: str, subject: str) -> bool:
    """Queue ``disp`` at ``sig`` for the background process; ``False`` where it cannot be."""
    global _worker
    key = (id(disp), sig)
    try:
        payload = pickle.dumps(sig).hex()
    except Exception:  # noqa: BLE001 - an argument type numba cannot pickle: compile here
        return False
    with _lock:
        number = len(_queued)
        try:
            if _worker is None:
                _worker = _start_worker()
            assert _worker.stdin is not None
            _worker.stdin.write(f"{number} {ref} {payload}\n".encode())
            _worker.stdin.flush()
        except OSError:
            return False
        _queued.append((disp, key))
        _jobs[key] = _PENDING
    _announce(subject)
    return True


def _forget_after_fork() -> None:
    """In a forked child: the background process and its reader thread are the parent's, so
    the child's kernels are looked at afresh at their next call (loaded if the parent's
    compilation is done by then, else queued with a background process of the child's own)."""
    global _worker, _lock
    _lock = threading.Condition()
    _worker = None
    _jobs.clear()
    _queued.clear()


os.register_at_fork(after_in_child=_forget_after_fork)


def pending() -> int:
    """How many kernels are still being compiled in the background."""
    with _lock:
        return sum(1 for state in _jobs.values() if state == _PENDING)


def wait_for_kernels(timeout: float | None = None) -> bool:
    """Block until every kernel queued for background compilation is compiled (or has failed:
    then it is compiled in this process at its next call). ``True`` if none is pending."""
    with _lock:
        return _lock.wait_for(lambda: not any(s == _PENDING for s in _jobs.values()), timeout)


def hook(disp: Any, compile_for_args: Callable[..., Any],
         probe: Callable[[tuple[Any, ...]], bool | None]) -> Callable[..., Any]:
    """The ``_compile_for_args`` of an sp_gym kernel's dispatcher (see the module docstring).

    Numba's dispatcher calls it for argument types it has no machine code for, and calls what
    it returns: the compiled entry point (``compile_for_args``, numba's own), or in the
    background mode while the kernel is being compiled elsewhere, its pure twin.
    ``probe(sig)`` says whether the disk cache holds ``sig`` (``None``: no usable cache).
    """

    def compile_or_twin(*args: Any, **kws: Any) -> Any:
        if kws or compile_mode() != "background":
            return compile_for_args(*args, **kws)
        try:
            sig = tuple(disp.typeof_pyval(a) for a in args)
        except Exception:  # noqa: BLE001 - numba reports untypeable arguments itself
            return compile_for_args(*args)
        state = _jobs.get((id(disp), sig))
        if state is None:
            state = _consider(disp, sig, probe)
        if state == _PENDING:
            return _guarded(disp, sig)
        return compile_for_args(*args)

    return compile_or_twin


#: What plain Python raises where machine code gives inf or NaN (``math.sqrt(-1.0)``,
#: ``math.exp(1e3)``); numba's Python error model raises ``ZeroDivisionError`` itself.
_PYTHON_ONLY_ERRORS = (OverflowError, ValueError)
_fallen_back: set[int] = set()


def _guarded(disp: Any, sig: tuple[Any, ...]) -> Callable[..., Any]:
    """The twin of ``disp`` for one call, as the machine code would run it: numpy's
    floating-point warnings off (compiled code raises none), and where Python raises on a
    domain or range error, the arrays restored and the call redone by the machine code,
    compiled here (waiting for the background process if it holds the kernel's lock)."""
    import numpy as np

    pure = twin(disp)

    def call(*args: Any) -> Any:
        saved = [(a, a.copy()) for a in args if isinstance(a, np.ndarray) and a.flags.writeable]
        try:
            with np.errstate(all="ignore"):
                return pure(*args)
        except _PYTHON_ONLY_ERRORS as exc:
            for array, copy in saved:
                array[...] = copy
            if id(disp) not in _fallen_back:
                _fallen_back.add(id(disp))
                from sp_gym._cache import _reason, warn

                warn(f"{disp.py_func.__qualname__} uncompiled raised {_reason(exc)} where its "
                     "machine code gives inf or NaN; compiling it in this process")
            disp.compile(sig)
            return disp(*args)

    return call


def _consider(disp: Any, sig: tuple[Any, ...],
              probe: Callable[[tuple[Any, ...]], bool | None]) -> str:
    """First call of ``disp`` at ``sig`` without machine code: queue it, or compile here."""
    from sp_gym import _cache, _codegen

    if probe(sig) is not False or not has_twin(disp):
        return _READY  # cached (load it), no usable cache, or no twin: numba's own path
    ref = _codegen.portable_reference(disp)
    if ref is None or not _submit(disp, sig, ref, _cache.current_subject()):
        return _READY
    return _PENDING


# --- the worker ----------------------------------------------------------------------------

def _serve() -> None:
    """The background process: compile each ``number ref signature`` line read from stdin into
    the disk cache, and answer ``ok number`` or ``error number reason`` on stdout."""
    from sp_gym import _codegen

    out = sys.stdout
    for line in sys.stdin:
        number, ref, payload = line.split()
        try:
            _codegen.resolve(ref).compile(pickle.loads(bytes.fromhex(payload)))  # noqa: S301
            reply = f"ok {number}"
        except Exception as exc:  # noqa: BLE001 - reported; the parent compiles it itself
            text = str(exc).splitlines()[0] if str(exc) else ""
            reply = f"error {number} {type(exc).__name__}" + (f": {text}" if text else "")
        try:
            out.write(reply + "\n")
            out.flush()
        except OSError:
            pass  # the parent is gone: go on filling the cache for the next process
