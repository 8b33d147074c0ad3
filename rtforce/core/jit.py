"""numba's ``njit`` for the laws, the drive and the simulator, with an on-disk cache keyed on their source.

numba's own cache keys a compiled function on its own file only: a caller cached before an edit of
a helper it calls from another module keeps the old helper. Here every cached function is keyed on
one digest of the source of all of :data:`JITTED_MODULES` (and of this module) and of the installed
python ABI, numpy, numba and llvmlite. The digest names the cache folder, so an edit of any of those
modules compiles afresh into a new folder; the folders not used recently are pruned
(:data:`KEPT_FOLDERS` are kept).

The folder: ``$NUMBA_CACHE_DIR/rtforce/<digest>`` when ``NUMBA_CACHE_DIR`` is set, else
``$XDG_CACHE_HOME/rtforce/numba/<digest>`` (``XDG_CACHE_HOME`` defaults to ``~/.cache``).
``RTFORCE_NUMBA_CACHE=0`` turns the cache off. A folder that cannot be written, or an entry that
cannot be read, means a compile, never an error. Processes that compile at once are safe: every
file is written under a temporary name and renamed into place, and each signature has its own
data file, so a race loses at most an index entry (that signature compiles again next time).

Other data kept between runs beside the compiled code (the stability gate's certificate store,
:mod:`rtforce.stability.store`) lives in a sub-folder, :func:`data_folder`: it goes with its
digest folder when that is pruned, and is off when the cache is.

numba itself is imported on the first :func:`njit`, unless ``rtforce compile`` built the functions
ahead of time for this digest (:mod:`rtforce.core.aot`): then it is imported only if a call needs
a signature the module lacks. :func:`cache_state` answers without it.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import os
import shutil
import sys
import sysconfig
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rtforce.core.files import replace_atomically

__all__ = [
    "AOT_ENV",
    "CACHE_ENV",
    "JITTED_MODULES",
    "KEPT_FOLDERS",
    "ahead_of_time_folder",
    "ahead_of_time_state",
    "cache_folder",
    "cache_state",
    "data_folder",
    "has_cached_code",
    "module_origin",
    "njit",
    "sources_digest",
    "write_atomically",
]

CACHE_ENV = "RTFORCE_NUMBA_CACHE"
#: ``RTFORCE_AOT=0``: ignore the module compiled ahead of time (numba compiles, from its cache).
AOT_ENV = "RTFORCE_AOT"
#: Every module that defines a function with :func:`njit`: their source is the cache's key.
JITTED_MODULES: tuple[str, ...] = (
    "rtforce.core.drive",
    "rtforce.core.physics",
    "rtforce.laws",
    "rtforce.metrics",
    "rtforce.safety_monitor",
    "rtforce.simulate",
    "rtforce.stiffness",
)
#: Digest folders kept when a new one is made (the most recently used; about 0.5 MB each).
KEPT_FOLDERS = 8
#: The installed packages whose build the compiled code depends on (beyond python itself).
_COMPILER_PACKAGES = ("numba", "llvmlite", "numpy")
_OFF_VALUES = frozenset({"0", "false", "no", "off"})
_ahead_of_time_functions: list[Any] = []  # every AheadOfTimeFunction made, for _switch_to_numba
_numba_only = False  # set by _switch_to_numba
#: The call that made this process leave the module compiled ahead of time for numba (None: none did).
numba_switch_reason: str | None = None


def njit(function: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(function)``, cached on disk under :func:`cache_folder` unless that is None.

    Where ``rtforce compile`` built this digest's module ahead of time (:mod:`rtforce.core.aot`),
    the function comes from it instead and numba is not imported, unless a call needs a signature
    that the module does not have.

    ``function`` must be defined in one of :data:`JITTED_MODULES` (ValueError otherwise), so that
    an edit of its module changes the cache's key.
    """
    if function.__module__ not in JITTED_MODULES:
        raise ValueError(
            f"{function.__module__}.{function.__qualname__}: a jitted function's module must be listed "
            f"in {__name__}.JITTED_MODULES, which the compile cache is keyed on"
        )
    compiled = None if _numba_only else _ahead_of_time()
    if compiled is None:
        return _numba_dispatcher(function)
    from rtforce.core.aot import AheadOfTimeFunction

    wrapper = AheadOfTimeFunction(
        function, compiled.get(f"{function.__module__}.{function.__qualname__}", ()), _switch_to_numba
    )
    _ahead_of_time_functions.append(wrapper)
    return wrapper


def ahead_of_time_state() -> str:
    """ "loaded" (this process runs the module compiled ahead of time), "numba" (it compiles with
    numba: there is no module for this digest, or it is off, or a call needed numba) or "unused"
    (no jitted function made yet)."""
    if _numba_only or (_ahead_of_time.cache_info().currsize and _ahead_of_time() is None):
        return "numba"
    return "loaded" if _ahead_of_time_functions else "unused"


def ahead_of_time_folder() -> Path | None:
    """Where ``rtforce compile`` puts the module compiled ahead of time (None: cache off)."""
    from rtforce.core.aot import FOLDER

    return data_folder(FOLDER)


@functools.cache
def _ahead_of_time() -> dict[str, Any] | None:
    """This digest's module compiled ahead of time, by function, or None (none, or turned off)."""
    if os.environ.get(AOT_ENV, "").strip().lower() in _OFF_VALUES:
        return None
    folder = ahead_of_time_folder()
    if folder is None or not folder.is_dir():
        return None
    from rtforce.core.aot import load

    compiled = load(folder)
    if compiled is not None:
        cache_folder()  # marked as used, so that the pruning keeps it
    return compiled


def _switch_to_numba(why: str) -> None:
    """Leave the module compiled ahead of time for numba, in the whole process: every function gets
    its dispatcher, and the jitted modules' globals name the dispatchers, which numba needs to
    compile a caller. A function made after this is numba's from the start."""
    global _numba_only, numba_switch_reason
    _numba_only, numba_switch_reason = True, why
    for wrapper in _ahead_of_time_functions:
        if wrapper.dispatcher is None:
            wrapper.dispatcher = _numba_dispatcher(wrapper.py_func)
    from rtforce.core.aot import AheadOfTimeFunction

    for name in JITTED_MODULES:
        module = sys.modules.get(name)
        for attribute, value in list(vars(module).items()) if module is not None else ():
            if isinstance(value, AheadOfTimeFunction):
                setattr(module, attribute, value.jit())


def _numba_dispatcher(function: Callable[..., Any]) -> Any:
    import numba

    dispatcher = numba.njit(function)
    folder = cache_folder()
    if folder is not None:
        try:
            cache = _numba_classes().function_cache(function, folder)
        except RuntimeError:  # numba: "no locator available", the folder cannot be written
            return dispatcher
        dispatcher._cache = cache  # what Dispatcher.enable_caching does with numba's own cache
    return dispatcher


def has_cached_code(function: Any) -> bool:
    """Whether a function made by :func:`njit` has compiled code: ahead of time, in this process
    or in the cache.

    A function that only other compiled functions call is not loaded when they load from the
    cache (their code includes it), so its own signatures stay empty: its cache index answers.
    """
    from rtforce.core.aot import AheadOfTimeFunction

    if isinstance(function, AheadOfTimeFunction):
        if function.variants:
            return True
        function = function.dispatcher
        if function is None:
            return False
    if function.signatures:
        return True
    cache = getattr(function, "_cache", None)
    index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
    return index is not None and os.path.exists(index)


@functools.cache
def cache_folder() -> Path | None:
    """This process's cache folder (created, marked as used), or None: cache off or unusable."""
    folder = _cache_location()
    if folder is None:
        return None
    try:
        is_new = not folder.is_dir()
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)  # the pruning keeps the folders used last
    except OSError:
        return None
    if is_new:
        _prune(folder.parent, keep=folder)
    return folder


def data_folder(name: str) -> Path | None:
    """``<cache folder>/<name>`` (not made), for data kept between runs beside the compiled code;
    None when the cache is off or has no folder. Read from the environment at each call (unlike
    :func:`cache_folder`), and numba is not imported."""
    folder = _cache_location()
    return None if folder is None else folder / name


def write_atomically(path: Path, text: str) -> None:
    """Write a data file of the cache (:func:`rtforce.core.files.replace_atomically`), its folder
    made if needed; a failure leaves no file and raises nothing: the data is then made again by
    whoever reads it next."""
    with contextlib.suppress(OSError):
        path.parent.mkdir(parents=True, exist_ok=True)
        replace_atomically(path, text)


def cache_state() -> str:
    """Whether the laws must compile: "compiled" (every one of :data:`JITTED_MODULES` has code in
    the cache), "empty" (some must compile) or "off" (no cache: turned off, or no folder for it).

    A cheap look at the folder: numba is not imported.
    """
    folder = _cache_location()
    if folder is None:
        return "off"
    stems = {name.rpartition(".")[2] for name in JITTED_MODULES}
    try:
        compiled = all(any(folder.glob(f"*/{stem}.*.nbc")) for stem in stems)
    except OSError:
        compiled = False
    return "compiled" if compiled else "empty"


def _cache_location() -> Path | None:
    """Where the cache folder is (not made), or None: turned off or nowhere to put it."""
    if os.environ.get(CACHE_ENV, "").strip().lower() in _OFF_VALUES:
        return None
    root, digest = _cache_root(), _source_digest()
    if root is None or digest is None:
        return None
    return root / digest


def _cache_root() -> Path | None:
    numba_folder = os.environ.get("NUMBA_CACHE_DIR")
    if numba_folder:
        return Path(numba_folder) / "rtforce"
    user_folder = os.environ.get("XDG_CACHE_HOME")
    if not user_folder:
        try:
            user_folder = str(Path.home() / ".cache")
        except RuntimeError:  # no home folder
            return None
    return Path(user_folder) / "rtforce" / "numba"


@functools.cache
def _source_digest() -> str | None:
    """sha256 of the jitted modules' source and of the installs that compile them; None if unreadable."""
    modules = (__name__, "rtforce.core.aot", *JITTED_MODULES)  # these two: how the functions compile
    # the interpreter's ABI (cpython-311-x86_64-linux-gnu), not its patch release: numba's own
    # cache and an extension module both serve any 3.11.x; the service's Debian python shares it
    abi = sysconfig.get_config_var("EXT_SUFFIX") or sys.implementation.cache_tag
    digest = sources_digest(f"{abi}\0{sys.platform}\0", _COMPILER_PACKAGES, modules)
    return None if digest is None else digest[:32]


def sources_digest(seed: str, packages: Sequence[str], modules: Sequence[str]) -> str | None:
    """sha256 of ``seed``, of the installs of ``packages`` and of the source of ``modules``; None
    when one cannot be found or read. Nothing is imported to find them: an install is its package
    file's size and modification time (a new version, or a rebuild, is a new digest). Not its
    path: the same files seen at another path (a bind mount, the CI guest's /opt/rtforce) compile
    to the same code, and share it."""
    digest = hashlib.sha256(seed.encode())
    try:
        for name in packages:
            stat = module_origin(name).stat()
            digest.update(f"{name}\0{stat.st_size}\0{stat.st_mtime_ns}\0".encode())
        for name in modules:
            digest.update(name.encode() + b"\0" + module_origin(name).read_bytes() + b"\0")
    except (ImportError, OSError, ValueError):
        return None
    return digest.hexdigest()


def module_origin(module_name: str) -> Path:
    """The file a module would be loaded from, without importing it (its parents are imported)."""
    spec = importlib.util.find_spec(module_name)
    if spec is None or not spec.origin or not spec.has_location:
        raise ImportError(f"no source file for {module_name}", name=module_name)
    return Path(spec.origin)


def _prune(root: Path, keep: Path) -> None:
    """Remove the digest folders beyond the KEPT_FOLDERS used last (a folder in use is re-made)."""
    try:
        folders = sorted(
            (path for path in root.iterdir() if path.is_dir() and path != keep),
            key=lambda path: path.stat().st_mtime,
            reverse=True,
        )
    except OSError:
        return
    for stale in folders[KEPT_FOLDERS - 1 :]:
        shutil.rmtree(stale, ignore_errors=True)


@functools.cache
def _numba_classes() -> Any:
    """numba's cache classes, adapted; defined on first use so that importing this module is light.

    Returns a namespace with ``function_cache(py_func, folder)`` (the cache a dispatcher uses)
    and ``KeyedDataFile`` (the index and data files).
    """
    import types

    from numba.core.caching import (
        CompileResultCacheImpl,
        FunctionCache,
        IndexDataCacheFile,
        _CacheLocator,
        _SourceFileBackedLocatorMixin,
    )
    from numba.core.runtime import rtsys

    class FolderLocator(_SourceFileBackedLocatorMixin, _CacheLocator):
        """numba's locator for a source file, with the cache under ``folder``."""

        folder: Path  # set by cache_impl's subclass

        def __init__(self, py_func: Callable[..., Any], py_file: str) -> None:
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(self.folder / self.get_suitable_cache_subpath(py_file))

        def get_cache_path(self) -> str:
            return self._cache_path

    @functools.cache
    def cache_impl(folder: Path) -> type:
        """numba's cache implementation whose only locator puts the files under ``folder``."""
        locator = type("FolderLocator", (FolderLocator,), {"folder": folder})
        return type("FolderCacheImpl", (CompileResultCacheImpl,), {"_locator_classes": [locator]})

    class KeyedDataFile(IndexDataCacheFile):
        """numba's index and data files, with a data file named by the signature's key.

        numba numbers the data files in order: two processes that compile two signatures at once
        would both write number 1, and the index could then name the other signature's code.
        """

        def save(self, key: Any, data: Any) -> None:
            base = self._index_name.removesuffix(".nbi")
            name = f"{base}.{hashlib.sha256(repr(key).encode()).hexdigest()[:16]}.nbc"
            self._save_data(name, data)  # first: an index entry never names a file not written yet
            overloads = self._load_index()
            overloads[key] = name
            self._save_index(overloads)

    class FolderFunctionCache(FunctionCache):
        """numba's function cache under ``folder``; a failure to read or write is a miss."""

        def __init__(self, py_func: Callable[..., Any], folder: Path) -> None:
            self._impl_class = cache_impl(folder)
            self._function_name = f"{py_func.__module__}.{py_func.__qualname__}"
            super().__init__(py_func)
            self._cache_file = KeyedDataFile(
                self._cache_path, self._impl.filename_base, self._impl.locator.get_source_stamp()
            )

        def load_overload(self, sig: Any, target_context: Any) -> Any:
            """The cached code for ``sig``, or None (a miss: the dispatcher compiles).

            numba's own ``load_overload`` first refreshes the target context: it imports and
            installs every typing and lowering registry (with scipy.linalg, for numba's BLAS
            check), about 0.15 s of a warm start, which only a compile uses (numba's compiler
            refreshes the context itself). Loaded code needs only numba's runtime (NRT).
            """
            try:
                rtsys.initialize(target_context)
                return self._load_overload(sig, target_context)
            except Exception as err:  # an unreadable entry (truncated, foreign) is a miss: compile
                warnings.warn(
                    f"numba cache: cannot load {self._function_name}: {err!r}", RuntimeWarning, stacklevel=2
                )
                return None

        def save_overload(self, sig: Any, data: Any) -> None:
            try:
                super().save_overload(sig, data)
            except OSError as err:
                warnings.warn(
                    f"numba cache: cannot save {self._function_name}: {err!r}", RuntimeWarning, stacklevel=2
                )

    return types.SimpleNamespace(function_cache=FolderFunctionCache, KeyedDataFile=KeyedDataFile)
