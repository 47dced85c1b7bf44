"""Instantiating compiled-kernel templates so that numba can cache them on disk.

The integrator's stepper and the filter's stage feedback combine kernels chosen at run time
(a system's dynamics, a feedback law, a barrier, a nominal). Numba never caches closures, and
recompiling the stepper costs seconds in every process (every ``SubprocVecEnv`` worker, every
``sp-gym`` run). So each combination is written out once as a small generated module, in which
the chosen kernels are module globals imported by name, into ``$SP_GYM_CACHE_DIR`` (default
``~/.cache/sp_gym/kernels``); numba then caches its machine code next to it and later processes
load it in milliseconds. Where a kernel cannot be imported by name (defined in a function, or in
the ``__main__`` of ``python -c`` or a notebook) or the cache directory is not writable, the
template is executed in memory instead (compiled, not cached); without numba it runs as plain
Python.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib
import importlib.util
import math
import os
import sys
import tempfile
import types
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sp_gym._cache import (
    GENERATED_PREFIX,
    cache_writable,
    dependency_digest,
    memo_normalized_source,
    module_file,
)
from sp_gym._jit import (
    HAVE_NUMBA,
    cache_dir,
    is_compiled,
    njit_inline_nocache,
    njit_nocache,
    unliteral,
)

PREFIX = GENERATED_PREFIX
_MARKER = "# --- template body ---"
_FORMAT = 2  # bump when the generated-file layout changes


@functools.cache
def _template_body(template: str) -> str:
    """The template's source after the marker, without docstrings and comments.

    Normalised (:func:`sp_gym._cache.normalized_source`, memoised on disk) so that the
    generated module, whose name is the digest of its source, changes exactly when the
    template's code does.
    """
    spec = importlib.util.find_spec(template)
    if spec is None or spec.origin is None:
        raise ImportError(f"template module {template!r} not found")
    text = Path(spec.origin).read_text()
    if _MARKER not in text:
        raise ValueError(f"template {template!r} lacks the marker {_MARKER!r}")
    return memo_normalized_source(text.split(_MARKER, 1)[1]) + "\n"


@functools.cache
def template_imports(template: str) -> tuple[str, ...]:
    """The modules that a template's body imports itself (e.g. :mod:`sp_gym._layout`).

    A template imports its shared constants (``from sp_gym._layout import ...``) rather than
    having them injected: numba freezes the imported module globals as constants, as it would
    literals. These modules are dependencies of every instance (see :func:`instantiate`).
    """
    mods: list[str] = []
    for node in ast.parse(_template_body(template)).body:
        if isinstance(node, ast.Import):
            mods.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mods.append(node.module)
    return tuple(sorted(set(mods)))


def load_generated(name: str) -> types.ModuleType:
    """Import a generated module by name from the cache directory."""
    if name in sys.modules:
        return sys.modules[name]
    path = cache_dir() / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"generated kernel module {name!r} not found at {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def resolve(ref: str) -> Any:
    """The object named ``"module:qualname"`` (generated modules included)."""
    mod_name, _, qual = ref.partition(":")
    module = (load_generated(mod_name) if mod_name.startswith(PREFIX)
              else importlib.import_module(mod_name))
    obj: Any = module
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def reference(obj: Any) -> str | None:
    """A ``"module:qualname"`` under which ``obj`` can be imported again in this process, else
    ``None``.

    Objects of a script's ``__main__`` count where the script is a file (its code keys the
    generated modules that use them, :func:`sp_gym._cache.module_file`), so that a system
    written in a script is cached like one imported as a module; not under ``python -c`` or
    in a notebook. A fresh interpreter cannot import them: see :func:`portable_reference`.
    """
    func = getattr(obj, "py_func", obj)
    mod, qual = getattr(func, "__module__", None), getattr(func, "__qualname__", None)
    if not mod or not qual or "<locals>" in qual:
        return None
    if mod == "__main__" and module_file("__main__") is None:
        return None
    ref = f"{mod}:{qual}"
    try:
        return ref if resolve(ref) is obj else None
    except (ImportError, AttributeError):
        return None


def portable_reference(obj: Any) -> str | None:
    """:func:`reference`, where another, fresh interpreter can import it too (a worker of
    :class:`~sp_gym.envs._parallel.ProcessBatchStepper`): not an object of ``__main__``, nor of
    a generated module that imports one (its ``USES_MAIN``)."""
    ref = reference(obj)
    if ref is None:
        return None
    return ref if not _uses_main(ref) else None


#: The names of a script run as the main program (``__mp_main__``: re-imported by
#: ``multiprocessing``'s spawn): no fresh interpreter can import them.
_MAIN_MODULES = ("__main__", "__mp_main__")


def _uses_main(ref: str) -> bool:
    mod = ref.partition(":")[0]
    return mod in _MAIN_MODULES or (
        mod.startswith(PREFIX) and getattr(sys.modules.get(mod), "USES_MAIN", True))


def _identity(func: Callable[..., Any]) -> Callable[..., Any]:
    return func


def instantiate(template: str, bindings: Mapping[str, Any], constants: Mapping[str, Any],
                shared: Mapping[str, str]) -> Any:
    """Bind a template's free names and return the resulting module (or namespace).

    Args:
        template: dotted name of the template module (its source after the marker is used).
        bindings: free name -> kernel object (a numba dispatcher, or a Python function).
        constants: free name -> int/float literal.
        shared: free name -> ``"module:qualname"`` of objects every instance imports (kernels
            shared by every instance; constants are better imported by the template's body
            itself, see :func:`template_imports`).
    """
    body = _template_body(template)
    compiled = HAVE_NUMBA and all(is_compiled(v) for v in bindings.values())
    refs = {name: reference(obj) for name, obj in bindings.items()} if compiled else {}
    if compiled and all(refs.values()):
        # What the instance calls: the modules of its bindings and shared names, and those of
        # its own imports (the header's and the body's); their code (and imports, transitively)
        # is in the dependency digest.
        deps = {ref.partition(":")[0] for ref in (*refs.values(), *shared.values())
                if ref is not None}
        deps.update(("sp_gym._jit", "sp_gym._codegen", *template_imports(template)))
        lines = [
            f"# generated by sp_gym._codegen from {template}: do not edit",
            f"# dependency digest {dependency_digest(tuple(sorted(deps)))}",
            "import math",
            "import numpy as np",
            "from sp_gym._jit import njit as jit",
            "from sp_gym._jit import njit_inline as jit_inline",
            "from sp_gym._jit import unliteral",
            "from sp_gym._codegen import resolve as _resolve",
        ]
        lines += [f"{name} = _resolve({ref!r})" for name, ref in sorted({**refs, **shared}.items())]
        lines += [f"{name} = {value!r}" for name, value in sorted(constants.items())]
        # whether it imports a script's __main__ (directly or through a generated module)
        uses_main = any(_uses_main(ref) for ref in (*refs.values(), *shared.values())
                        if ref is not None)
        lines.append(f"USES_MAIN = {uses_main!r}")
        source = "\n".join(lines) + "\n" + body
        digest = hashlib.sha256(f"{_FORMAT}\n{source}".encode()).hexdigest()[:20]
        name = f"{PREFIX}{template.rsplit('.', 1)[-1].strip('_')}_{digest}"
        if name in sys.modules:
            return sys.modules[name]
        try:
            if not cache_writable():
                raise OSError("cache directory unusable")
            directory = cache_dir()
            path = directory / f"{name}.py"
            if not path.exists() or path.read_text() != source:
                fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
                with os.fdopen(fd, "w") as fh:
                    fh.write(source)
                os.replace(tmp, path)
            return load_generated(name)
        except OSError:
            pass  # unwritable cache: fall through to an in-memory (uncached) instance
    namespace: dict[str, Any] = {
        "math": math, "np": np, "jit": njit_nocache if compiled else _identity,
        "jit_inline": njit_inline_nocache if compiled else _identity,
        "unliteral": unliteral if compiled else _identity,
        "__name__": f"{template}_instance",
    }
    namespace.update({name: resolve(ref) for name, ref in shared.items()})
    namespace.update(bindings)
    namespace.update(constants)
    exec(compile(body, f"<{template} instance>", "exec"), namespace)  # noqa: S102
    return types.SimpleNamespace(**namespace, __sp_gym_compiled__=compiled)


def is_compiled_module(mod: Any) -> bool:
    """Whether an instance from :func:`instantiate` holds compiled kernels."""
    if isinstance(mod, types.ModuleType):
        return True
    return bool(getattr(mod, "__sp_gym_compiled__", False))
