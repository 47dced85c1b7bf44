"""The on-disk cache of sp_gym's compiled kernels: keys, integrity, locking, messages.

Numba's own cache keys a kernel on its file's modification time and its bytecode. That is stale
as soon as a kernel inlines or calls kernels of another file (the arm's dynamics inline
:func:`sp_gym._fastmath.sincos`; a generated stepper calls everything), it crashes every later
process on a truncated cache file, and where its directory is unwritable it silently falls back
to ``__pycache__`` next to the sources. So sp_gym's kernels use their own cache (installed by the
decorators of :mod:`sp_gym._jit`):

* **Key.** A kernel of module ``M`` is cached under :func:`dependency_digest` of ``M``: a digest
  of the *code* (the AST without docstrings; comments are not in it) of ``M`` and of every sp_gym
  module that ``M`` imports, transitively, plus the Python, numba, llvmlite and numpy versions.
  The same holds for kernels in a user's own files (``cache_dir()/numba/user/<file>-<path
  hash>/``), whose closure also follows their imports of sp_gym and of other user modules.
  Editing a docstring, a comment or a module outside that closure recompiles nothing; editing an
  imported helper recompiles exactly the modules that import it. A generated module (see
  :mod:`sp_gym._codegen`) is named after the digest of its own normalised source, which records
  the dependency digest of everything it binds, so its key is its content.
* **Integrity.** Each data file carries a checksum and the index key it was saved under; a
  truncated or corrupt index or data file is reported on one line (naming the file), removed,
  and the kernel recompiled.
* **Unwritable directory.** One warning; the kernels are compiled in memory (never loaded from
  numba's fallback locations, which are keyed on timestamps and can hold stale machine code).
* **Concurrency.** A cache miss takes an exclusive lock (``fcntl.flock``) on the kernel's lock
  file and looks again before compiling, so several processes starting cold at once compile each
  kernel once; the others load the result.
* **Messages.** The first compilation of a process for a given subject (set by the envs and
  wrappers with :func:`compile_subject`) prints one line on stderr.
* **Background.** :func:`install` also hands each dispatcher's calls without machine code to
  :mod:`sp_gym._background`, which in its default mode runs a cold kernel uncompiled while
  another process compiles it into this cache.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import json
import os
import pickle
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sp_gym import _background

#: Bump when the layout of cache entries or the meaning of the key changes.
CACHE_FORMAT = 2
#: Module-name prefix of the generated kernel modules (see :mod:`sp_gym._codegen`).
GENERATED_PREFIX = "sp_gym_generated_"

_ROOT = Path(__file__).resolve().parent  # the sp_gym package directory
_PACKAGE = _ROOT.name


def cache_dir() -> Path:
    """Where compiled kernels are cached: ``$SP_GYM_CACHE_DIR``, default
    ``~/.cache/sp_gym/kernels``."""
    env = os.environ.get("SP_GYM_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sp_gym" / "kernels"


def warn(message: str) -> None:
    """One line on stderr, prefixed ``sp_gym: warning:`` (cache problems are never fatal)."""
    print(f"sp_gym: warning: {message}", file=sys.stderr, flush=True)


@functools.cache
def _writable(directory: str) -> bool:
    try:
        os.makedirs(directory, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".probe-")
        os.close(fd)
        os.unlink(probe)
        return True
    except OSError as exc:
        warn(f"kernel cache directory {directory} is not usable ({exc.strerror or exc}); "
             "compiling kernels in memory in every process (set SP_GYM_CACHE_DIR)")
        return False


def cache_writable() -> bool:
    """Whether :func:`cache_dir` can be created and written (warns once per directory if not)."""
    return _writable(str(cache_dir()))


# --- keys -----------------------------------------------------------------------------------

def _strip_docstrings(tree: ast.AST) -> ast.AST:
    """``tree`` with the docstring of every module, class and function removed (in place)."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
    return tree


def normalized_source(source: str) -> str:
    """``source`` without docstrings and comments (``ast.unparse``): the same code, the same
    text."""
    return ast.unparse(_strip_docstrings(ast.parse(source)))


def memo_normalized_source(source: str) -> str:
    """:func:`normalized_source`, memoised on disk like :func:`_facts`
    (``cache_dir()/sources/<sha256 of source>.py``, headed by that digest; a memo without its
    header is recomputed): ``ast.unparse`` of a template cost about 45 ms of every warm start.
    """
    digest = hashlib.sha256(source.encode()).hexdigest()[:40]
    header = f"# normalized source {digest} format {CACHE_FORMAT}\n"
    memo = cache_dir() / "sources" / f"{digest}.py"
    try:
        text = memo.read_text()
        if text.startswith(header):
            return text[len(header):]
    except (OSError, ValueError):
        pass
    text = normalized_source(source)
    _write_memo(memo, header + text)
    return text


def _write_memo(memo: Path, text: str) -> None:
    """Write a memo under ``cache_dir()/sources`` atomically (a reader sees all of it or none);
    nothing where the cache directory is unusable (the memo is only an optimisation)."""
    if not cache_writable():
        return
    try:
        memo.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=memo.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, memo)
    except OSError:
        pass


def _docstring_free_dump(tree: ast.AST) -> str:
    return ast.dump(_strip_docstrings(tree), include_attributes=False)


def _compute_facts(raw: bytes, filename: str) -> dict[str, Any]:
    """What the key needs of one source file: its code digest, imports, definitions' lines."""
    try:
        tree = ast.parse(raw, filename=filename)
    except (SyntaxError, ValueError):
        return {"code": "raw:" + hashlib.sha256(raw).hexdigest(), "imports": [], "starts": {}}
    imports: list[list[Any]] = []
    starts: dict[str, list[int]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.extend([alias.name, 0, []] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            imports.append([node.module or "", node.level, [a.name for a in node.names]])
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            starts.setdefault(node.name, []).append(first)
    code = hashlib.sha256(_docstring_free_dump(tree).encode()).hexdigest()
    return {"code": code, "imports": imports,
            "starts": {name: sorted(lines) for name, lines in starts.items()}}


def _valid_facts(facts: Any) -> bool:
    return (isinstance(facts, dict) and isinstance(facts.get("code"), str)
            and isinstance(facts.get("imports"), list) and isinstance(facts.get("starts"), dict))


@functools.cache
def _facts(path: Path) -> dict[str, Any]:
    """:func:`_compute_facts` of ``path``, memoised on disk under the digest of its bytes.

    Parsing every module of a kernel's closure in every process cost about half a second of a
    warm start; the memo (``cache_dir()/sources/<sha256 of the file>.json``) is keyed on the
    file's exact content, so it cannot go stale; an unreadable memo is recomputed.
    """
    try:
        raw = path.read_bytes()
    except OSError:
        return {"code": "missing", "imports": [], "starts": {}}
    memo = cache_dir() / "sources" / f"{hashlib.sha256(raw).hexdigest()[:40]}.json"
    try:
        facts = json.loads(memo.read_text())
        if _valid_facts(facts) and facts.get("format") == CACHE_FORMAT:
            return facts
    except (OSError, ValueError):
        pass
    facts = {"format": CACHE_FORMAT, **_compute_facts(raw, str(path))}
    _write_memo(memo, json.dumps(facts))
    return facts


def code_digest(path: Path) -> str:
    """Digest of a source file's code: its AST without docstrings (comments are not in it)."""
    return str(_facts(path)["code"])


def _package_file(modname: str) -> Path | None:
    """The file of an sp_gym module (``sp_gym.x.y`` -> ``.../x/y.py`` or its ``__init__.py``)."""
    if modname != _PACKAGE and not modname.startswith(_PACKAGE + "."):
        return None
    base = _ROOT.joinpath(*modname.split(".")[1:])
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _is_user_file(path: Path) -> bool:
    """A source file outside the Python installation and its site-packages (user code)."""
    prefixes = {os.path.realpath(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    real = os.path.realpath(path)
    return not any(real.startswith(p + os.sep) for p in prefixes) and "site-packages" not in real


def module_file(modname: str) -> Path | None:
    """The source file of module ``modname``: sp_gym's own, or an imported user module's."""
    path = _package_file(modname)
    if path is not None:
        return path
    mod = sys.modules.get(modname)
    file = getattr(mod, "__file__", None)
    if file and file.endswith(".py") and _is_user_file(Path(file)):
        return Path(file).resolve()
    return None


#: Not followed by :func:`module_closure`: the cache machinery itself and its background compiler
#: (:mod:`sp_gym._background`), whose code never reaches a kernel (a change of the key's meaning
#: or the entries' layout bumps ``CACHE_FORMAT``).
_NOT_DEPENDENCIES = frozenset({f"{_PACKAGE}._cache", f"{_PACKAGE}._background"})


@functools.cache
def _imports(modname: str) -> tuple[str, ...]:
    """The modules imported anywhere in ``modname`` whose code can matter to its kernels.

    Every ``import``/``from ... import`` statement counts, also inside functions (conservative);
    ``from pkg import name`` counts as the submodule ``pkg.name`` where that exists, else as
    ``pkg``. Followed: sp_gym's modules and user modules (not the standard library or installed
    packages, whose versions that matter are in the key).
    """
    path = module_file(modname)
    if path is None:
        return ()
    is_pkg = path.name == "__init__.py"
    package = modname if is_pkg else modname.rpartition(".")[0]
    found: set[str] = set()
    for mod, level, names in _facts(path)["imports"]:
        if level:
            parts = package.split(".")
            base = ".".join(parts[:len(parts) - level + 1])
            mod = f"{base}.{mod}" if mod else base
        if not names:
            found.add(mod)
        for name in names:
            sub = f"{mod}.{name}"
            found.add(sub if module_file(sub) is not None else mod)
    return tuple(sorted(m for m in found if m and m != modname and m not in _NOT_DEPENDENCIES
                        and module_file(m) is not None))


@functools.cache
def module_closure(modname: str) -> tuple[str, ...]:
    """``modname`` and every module it imports, transitively (see :func:`_imports`), sorted."""
    seen: set[str] = set()
    todo = [modname]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        todo.extend(_imports(mod))
    return tuple(sorted(seen))


@functools.cache
def _versions() -> str:
    import llvmlite
    import numba
    import numpy

    return (f"format {CACHE_FORMAT}; python {sys.version}; numba {numba.__version__}; "
            f"llvmlite {llvmlite.__version__}; numpy {numpy.__version__}")


@functools.cache
def dependency_digest(modnames: tuple[str, ...]) -> str:
    """Cache key of kernels that depend on ``modnames``: the code of their import closure.

    A digest of :func:`code_digest` of every module in the union of their
    :func:`module_closure` (by module name) and of the Python, numba, llvmlite and numpy versions.
    """
    h = hashlib.sha256(_versions().encode())
    closure = sorted({m for name in modnames for m in module_closure(name)})
    for mod in closure:
        path = module_file(mod)
        h.update(f"\n{mod} {code_digest(path) if path is not None else 'no source'}".encode())
    for name in modnames:  # a module without a readable source file keys on its name alone
        if module_file(name) is None:
            h.update(f"\n{name} unknown".encode())
    return h.hexdigest()[:20]


def _generated_digest(path: Path) -> str:
    """Key of a generated module: its content (which records its dependencies) and versions."""
    h = hashlib.sha256(_versions().encode())
    h.update(path.read_bytes())
    return h.hexdigest()[:20]


# --- subjects and messages -----------------------------------------------------------------

_subject = "sp_gym"
_announced: set[str] = set()


def compile_subject(label: str) -> None:
    """Name what the kernels compiled from now on belong to (``"ArmMotor"``), for the message."""
    global _subject
    _subject = label


def current_subject() -> str:
    """What the kernels compiled now belong to (see :func:`compile_subject`)."""
    return _subject


def _announce(where: str | None = None) -> None:
    """On a cache miss: one line per subject and process saying what is compiled, and why once
    (``where``: why not into the cache, e.g. an unusable directory)."""
    if _subject in _announced:
        return
    _announced.add(_subject)
    how = f"once; cached in {cache_dir()}" if where is None else where
    print(f"sp_gym: compiling {_subject} kernels ({how}) ...", file=sys.stderr, flush=True)


def _announce_uncached() -> None:
    _announce("in memory: the cache directory is unusable")


# --- numba integration ---------------------------------------------------------------------

try:  # pragma: no cover - exercised by every import with numba
    from numba.core import caching as _caching
except ImportError:  # pragma: no cover
    _caching = None  # type: ignore[assignment]


def _owner(py_func: Callable[..., Any]) -> tuple[str, Path] | None:
    """``(cache subpath, source file)`` of a kernel cached by sp_gym, ``None`` for others."""
    try:
        file = Path(inspect.getfile(py_func)).resolve()
    except (TypeError, OSError):
        return None
    try:
        rel = file.relative_to(_ROOT).with_suffix("")
        return str(Path(_PACKAGE, rel)), file
    except ValueError:
        pass
    if file.stem.startswith(GENERATED_PREFIX) and file.parent == cache_dir().resolve():
        return str(Path("generated", file.stem)), file
    if file.suffix == ".py" and file.is_file() and _is_user_file(file):
        # a researcher's own kernels (e.g. a system of their own): one directory per source file
        tag = hashlib.sha256(str(file).encode()).hexdigest()[:12]
        return str(Path("user", f"{file.stem}-{tag}")), file
    return None


def _user_stamp(py_func: Callable[..., Any], file: Path) -> str | None:
    """Cache key of a kernel in a user file: the dependency digest of its module (its code and
    every sp_gym or user module it imports), ``None`` where the module cannot be resolved to
    that file (e.g. code run by ``exec``)."""
    modname = getattr(py_func, "__module__", None)
    if not modname or module_file(modname) != file:
        return None
    return dependency_digest((modname,))


def _disambiguator(py_func: Callable[..., Any], file: Path) -> str:
    """The ordinal of ``py_func`` among same-named definitions in its file (not a line number).

    Numba disambiguates by line number, which changes when a docstring above grows.
    """
    first = py_func.__code__.co_firstlineno
    starts = _facts(file)["starts"].get(py_func.__name__)
    if starts is None:
        return str(first)
    return str(sum(1 for s in starts if s < first))


class _Corrupt(Exception):
    """A cache file that could not be read back (truncated, corrupt, written by something else)."""

    def __init__(self, path: str, reason: object) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


if _caching is not None:
    _MAGIC = b"sp_gym-kernel-v2\n"

    class _KernelLocator(_caching._CacheLocator):
        """``cache_dir()/numba/<subpath>/<key>/``, keyed on the kernel's dependency digest."""

        def __init__(self, subpath: str, stamp: str, py_file: str) -> None:
            self._stamp = stamp
            self._py_file = py_file  # numba's "cannot cache" warning names it
            self._path = str(cache_dir() / "numba" / subpath / stamp)

        def get_cache_path(self) -> str:
            return self._path

        def get_source_stamp(self) -> str:
            return self._stamp

        def get_disambiguator(self) -> str:  # pragma: no cover - the impl sets the file name
            return "0"

        @classmethod
        def from_function(cls, py_func: Callable[..., Any], py_file: str) -> _KernelLocator | None:
            owner = _owner(py_func)
            if owner is None:
                return None
            subpath, file = owner
            if subpath.startswith("generated"):
                stamp = _generated_digest(file)
            elif subpath.startswith("user"):
                user_stamp = _user_stamp(py_func, file)
                if user_stamp is None:
                    return None
                stamp = user_stamp
            else:  # the module's name from its path (``__module__`` is "__main__" under -m)
                parts = Path(subpath).parts
                modname = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
                stamp = dependency_digest((modname,))
            return cls(subpath, stamp, str(file))

    class _KernelCacheImpl(_caching.CompileResultCacheImpl):
        """Numba's compile-result serialisation with sp_gym's locator only (no fallbacks)."""

        def __init__(self, py_func: Callable[..., Any]) -> None:  # no super(): no locator search
            self._lineno = py_func.__code__.co_firstlineno
            locator = _KernelLocator.from_function(py_func, inspect.getfile(py_func))
            if locator is None:
                raise RuntimeError(f"{py_func!r} is not an sp_gym kernel")
            self._locator = locator
            file = Path(inspect.getfile(py_func))
            self._disamb = _disambiguator(py_func, file.resolve())
            fullname = f"{file.stem}.{py_func.__qualname__}".replace("<", "").replace(">", "")
            self._filename_base = (f"{fullname}-{self._disamb}.py{sys.version_info[0]}"
                                   f"{sys.version_info[1]}{getattr(sys, 'abiflags', '')}")

    class _CheckedCacheFile(_caching.IndexDataCacheFile):
        """Index and data files that are verified on load (checksum and key of every entry)."""

        def _load_index(self) -> dict[Any, str]:
            try:
                return super()._load_index()
            except Exception as exc:  # noqa: BLE001 - anything unreadable is a corrupt entry
                raise _Corrupt(self._index_path, _reason(exc)) from exc

        def load(self, key: Any) -> Any:
            overloads = self._load_index()
            name = overloads.get(key)
            if name is None:
                return None
            path = self._data_path(name)
            try:
                with open(path, "rb") as fh:
                    raw = fh.read()
            except OSError:
                return None  # removed while the index still names it: a miss
            head = len(_MAGIC) + 32
            if not raw.startswith(_MAGIC) or len(raw) < head:
                raise _Corrupt(path, "truncated or not an sp_gym cache file")
            if hashlib.sha256(raw[head:]).digest() != raw[len(_MAGIC):head]:
                raise _Corrupt(path, "checksum mismatch (truncated or corrupt)")
            try:
                saved_key, data = pickle.loads(raw[head:])
            except Exception as exc:  # noqa: BLE001
                raise _Corrupt(path, _reason(exc)) from exc
            if saved_key != repr(key):
                raise _Corrupt(path, "entry saved under another key")
            return data

        def save(self, key: Any, data: Any) -> None:
            self._pending_key = repr(key)
            super().save(key, data)

        def _save_data(self, name: str, data: Any) -> None:
            payload = self._dump((self._pending_key, data))
            with self._open_for_write(self._data_path(name)) as fh:
                fh.write(_MAGIC + hashlib.sha256(payload).digest() + payload)

    def _reason(exc: BaseException) -> str:
        text = str(exc).splitlines()[0] if str(exc) else ""
        return f"{type(exc).__name__}: {text}" if text else type(exc).__name__

    def _discard(path: str) -> None:
        try:
            os.unlink(path)
        except OSError:
            pass

    class KernelCache(_caching.FunctionCache):
        """Numba function cache of one sp_gym kernel: verified, locked, never a crash.

        See the module docstring. :meth:`load_overload` returns ``None`` (compile) for a missing,
        stale or corrupt entry; on a miss it holds the kernel's lock until :meth:`release`
        (called when the dispatcher's compilation ends, also on error).
        """

        _impl_class = _KernelCacheImpl

        def __init__(self, py_func: Callable[..., Any]) -> None:
            super().__init__(py_func)
            self._cache_file = _CheckedCacheFile(
                cache_path=self._cache_path, filename_base=self._impl.filename_base,
                source_stamp=self._impl.locator.get_source_stamp())
            self._lock_path = os.path.join(self._cache_path, self._impl.filename_base + ".lock")
            self._lock_fd: int | None = None
            self.depth = 0  # nesting of the dispatcher's compile()

        def _try_load(self, sig: Any, target_context: Any) -> Any:
            key = self._index_key(sig, target_context.codegen())
            try:
                data = self._cache_file.load(key)
                if data is None:
                    return None
                try:
                    return self._impl.rebuild(target_context, data)
                except Exception as exc:  # noqa: BLE001
                    name = self._cache_file._load_index().get(key, "?")
                    raise _Corrupt(self._cache_file._data_path(name), _reason(exc)) from exc
            except _Corrupt as bad:
                warn(f"discarding corrupt kernel cache file {bad.path} ({bad.reason}); recompiling")
                _discard(bad.path)
                return None

        def load_overload(self, sig: Any, target_context: Any) -> Any:
            # numba's own load_overload refreshes the target context first: the first time in a
            # process that imports and installs every implementation numba has (0.4-0.8 s of a
            # warm start; numba.np.arraymath alone imports scipy.linalg). Machine code loaded
            # from the cache needs none of them, only the runtime (NRT) it links against; a
            # compilation refreshes the context itself, and a miss refreshes it here too.
            if not self._enabled:
                target_context.refresh()
                return None
            _init_runtime(target_context)
            data = self._try_load(sig, target_context)
            if data is None:
                target_context.refresh()
                self._acquire()
                data = self._try_load(sig, target_context)  # built meanwhile by another process?
                if data is None:
                    _announce()
            return data

        def holds(self, sig: Any, target_context: Any) -> bool:
            """Whether the index names an entry for ``sig`` (loads nothing, takes no lock)."""
            if not self._enabled:
                return False
            try:
                return self._index_key(sig, target_context.codegen()) in (
                    self._cache_file._load_index())
            except Exception:  # noqa: BLE001 - unreadable: load_overload reports and rebuilds
                return False

        def save_overload(self, sig: Any, data: Any) -> None:
            if not self._enabled:
                return
            try:
                try:
                    self._save_overload(sig, data)
                except _Corrupt as bad:  # the index went bad since we looked: start it afresh
                    _discard(bad.path)
                    self._save_overload(sig, data)
            except (OSError, _Corrupt) as exc:
                warn(f"could not save a compiled kernel to {self._cache_path} ({exc})")

        def _acquire(self) -> None:
            if self._lock_fd is not None:
                return
            try:
                import fcntl

                os.makedirs(self._cache_path, exist_ok=True)
                fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            except (ImportError, OSError):
                return  # no locking (another OS, odd file system): at worst compiled twice
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:
                os.close(fd)
                return
            self._lock_fd = fd

        def release(self) -> None:
            """Drop the kernel's lock (after a compilation, saved or failed)."""
            fd, self._lock_fd = self._lock_fd, None
            if fd is not None:
                os.close(fd)  # closing the descriptor releases the flock


def _init_runtime(target_context: Any) -> None:
    """Initialise numba's runtime (NRT: allocation, reference counts) for ``target_context``,
    as ``target_context.refresh()`` does before a compilation; idempotent."""
    from numba.core.runtime import rtsys

    rtsys.initialize(target_context)


def _compiled_already(disp: Any, sig: Any) -> bool:
    from numba.core import sigutils

    try:
        args, _ = sigutils.normalize_signature(sig)
    except Exception:  # noqa: BLE001 - let numba report a bad signature
        return False
    return tuple(args) in disp.overloads


def install(disp: Any) -> Any:
    """Give an uncached numba dispatcher sp_gym's disk cache (see the module docstring).

    sp_gym's own kernels and generated modules get a :class:`KernelCache`, built at their first
    compilation (so that importing sp_gym computes no keys for kernels a process never calls);
    where the cache directory is unusable, none: compiled in memory, with one warning, never
    loaded from numba's fallback locations. ``disp.compile`` is wrapped so that the kernel's lock,
    taken on a cache miss, is released when its outermost compilation ends (also on error).
    Kernels of a researcher's own files (decorated with sp_gym's decorators, e.g. a system of
    their own) get the same cache under ``user/``, keyed on their module's import closure, so an
    edit of an sp_gym helper they inline recompiles them too; only kernels whose source is not
    a file (``exec``) keep numba's own cache, as with ``cache=True``.
    """
    if _owner(disp.py_func) is None:
        disp.enable_caching()
        return disp
    compile_ = disp.compile
    cache: KernelCache | None = None
    uncached = False

    def get_cache() -> KernelCache | None:
        nonlocal cache, uncached
        if cache is None and not uncached:
            if cache_writable():
                try:
                    cache = KernelCache(disp.py_func)
                    disp._cache = cache
                except Exception as exc:  # noqa: BLE001 - a cache problem is never fatal
                    warn(f"no disk cache for {disp.py_func.__qualname__} ({_reason(exc)})")
                    uncached = True
            else:
                uncached = True
        return cache

    @functools.wraps(compile_)
    def compile(sig: Any) -> Any:
        cache = get_cache()
        if cache is None:
            if not _compiled_already(disp, sig):
                _announce_uncached()
            return compile_(sig)
        cache.depth += 1
        try:
            return compile_(sig)
        finally:
            cache.depth -= 1
            if cache.depth == 0:
                cache.release()

    def probe(sig: tuple[Any, ...]) -> bool | None:
        cache = get_cache()
        return None if cache is None else cache.holds(sig, disp.targetctx)

    disp.compile = compile
    disp._compile_for_args = _background.hook(disp, disp._compile_for_args, probe)
    return disp
