"""The jitted functions compiled ahead of time (numba.pycc): one extension module, loaded without numba.

Importing numba costs more than a whole warm ``rtforce simulate`` may take (0.4-0.6 s of a 0.6 s
goal on the development VM), and under the CI guest's emulation about 9 s per process.
``rtforce compile`` (the README's install runs it) therefore also builds every signature the
commands compiled into one extension module, beside the compile cache's code in the same digest
folder (:mod:`rtforce.core.jit`): an edit of any jitted module, or a new numba, numpy or python,
is a new folder without the module, so the functions compile as before until the next
``rtforce compile``.

numba.pycc's exported functions convert their arguments without checking them (an int array
passed for a float64 one is reinterpreted; a float32 one can crash the process). Each call is
therefore matched first against the argument types it was built for, as numba's own dispatcher
would type them; a call that matches no built signature (or passes keywords) is handed to numba
(:meth:`AheadOfTimeFunction.jit`), which compiles it, as it would without this module.

The code is built for a generic x86-64 CPU: no instruction the host lacks, and, since numba does not
allow LLVM to fuse or reorder floating-point operations unless asked (fastmath), the same results
bit for bit as the functions compiled by numba at run time (tests/test_aot.py checks it).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import sysconfig
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FOLDER",
    "MODULE_NAME",
    "AheadOfTimeFunction",
    "build",
    "load",
    "module_files",
]

#: The folder (in a compile-cache digest folder) and the name of the extension module.
FOLDER = "aot"
MODULE_NAME = "rtforce_jitted_aot"
_FORMAT = 1
#: A python scalar passes where numba types it so (``numba.typeof(1.0)`` is float64, and so on).
_PYTHON_SCALARS = {"float64": float, "int64": int, "bool": bool}


def module_files(folder: Path) -> tuple[Path, Path]:
    """The extension module's file and its manifest (the exported names and their argument types)."""
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or importlib.machinery.EXTENSION_SUFFIXES[0]
    return folder / f"{MODULE_NAME}{suffix}", folder / f"{MODULE_NAME}.json"


class AheadOfTimeFunction:
    """A jitted function as compiled ahead of time; numba compiles what that does not cover.

    Called like numba's dispatcher. ``py_func`` is the python function, as on a dispatcher;
    ``variants`` the built signatures: (argument types as the manifest keeps them, compiled function).
    """

    def __new__(cls, *args: Any, **kwargs: Any) -> AheadOfTimeFunction:
        # each function's class has its own __call__, written for its signatures (made below)
        return super().__new__(type(cls.__name__, (cls,), {}))

    def __init__(
        self,
        py_func: Callable[..., Any],
        variants: Sequence[tuple[Sequence[ArgumentSpec], Callable[..., Any]]],
        switch_to_numba: Callable[[str], None],
    ) -> None:
        self.py_func = py_func
        self.variants = tuple((tuple(map(tuple, specs)), compiled) for specs, compiled in variants)
        #: numba's dispatcher, set (for every function at once) by ``switch_to_numba``
        self.dispatcher: Any = None
        self._switch_to_numba = switch_to_numba
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__module__ = py_func.__module__
        self.__doc__ = py_func.__doc__
        self.__wrapped__ = py_func
        type(self).__call__ = _matching_call(self.variants)

    def jit(self, why: str = "asked for") -> Any:
        """numba's dispatcher for the function. The first call imports numba and gives every
        function its dispatcher: numba compiles a caller only with its callees' dispatchers."""
        if self.dispatcher is None:
            self._switch_to_numba(why)
        return self.dispatcher

    def to_numba(self, args: Sequence[Any], kwargs: Mapping[str, Any]) -> Any:
        """A call no built signature matches: numba's dispatcher runs it."""
        why = f"{self.__module__}.{self.__qualname__}{_call_types(args, kwargs)}"
        return self.jit(why)(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<ahead-of-time {self.__module__}.{self.__qualname__}: {len(self.variants)} signature(s)>"


ArgumentSpec = Sequence[Any]
# numpy's flag bits (ndarray.flags.num): one attribute read checks contiguity, alignment, writeability
_C_CONTIGUOUS, _F_CONTIGUOUS, _ALIGNED, _WRITEABLE = 0x1, 0x2, 0x100, 0x400


def _matching_call(
    variants: Sequence[tuple[Sequence[ArgumentSpec], Callable[..., Any]]],
) -> Callable[..., Any]:
    """``__call__`` for these variants: the first whose argument types all match runs, else numba.

    Written as source and compiled once: a loop over per-argument checks cost 3 us a call, three
    times numba's own dispatch, and the plant emulator makes four such calls a tick.
    """
    names: dict[str, Any] = {"ndarray": np.ndarray}
    lines = ["def __call__(self, *args, **kwargs):", "    if not kwargs:", "        n = len(args)"]
    for index, (specs, compiled) in enumerate(variants):
        names[f"compiled{index}"] = compiled
        values = [f"a{i}" for i in range(len(specs))]
        checks = [
            _check_source(value, spec, f"v{index}_{i}", names)
            for i, (value, spec) in enumerate(zip(values, specs, strict=True))
        ]
        unpack = f"{', '.join(values)}, = args" if values else "pass"
        lines += [
            f"        if n == {len(specs)}:",
            f"            {unpack}",
            f"            if {' and '.join(checks) or 'True'}:",
            f"                return compiled{index}({', '.join(values)})",
        ]
    lines.append("    return self.to_numba(args, kwargs)")
    exec(compile("\n".join(lines), "<rtforce.core.aot matching call>", "exec"), names)
    return names["__call__"]


def _check_source(value: str, spec: ArgumentSpec, name: str, names: dict[str, Any]) -> str:
    """A python expression: whether ``value`` is what numba would type as ``spec``
    (see :func:`_argument_spec`); the constants it uses go into ``names``."""
    if spec[0] == "array":
        _, dtype_name, ndim, layout, readonly = spec
        names[name] = np.dtype(dtype_name)
        mask = _ALIGNED | _WRITEABLE | {"C": _C_CONTIGUOUS, "F": _F_CONTIGUOUS, "A": 0}[layout]
        wanted = mask & ~(_WRITEABLE if readonly else 0)
        return (f"(type({value}) is ndarray and ({value}.dtype is {name} or {value}.dtype == {name}) "
                f"and {value}.ndim == {int(ndim)} and {value}.flags.num & {mask} == {wanted})")  # fmt: skip
    if spec[0] == "scalar":
        accepted = {np.dtype(spec[1]).type}
        if spec[1] in _PYTHON_SCALARS:
            accepted.add(_PYTHON_SCALARS[spec[1]])
        names[name] = frozenset(accepted)
        return f"type({value}) in {name}"
    raise ValueError(f"unknown argument type {spec!r}")


def _call_types(args: Sequence[Any], kwargs: Mapping[str, Any]) -> str:
    def name(value: Any) -> str:
        if isinstance(value, np.ndarray):
            layout = "C" if value.flags.c_contiguous else "F" if value.flags.f_contiguous else "A"
            return f"{value.dtype}[{value.ndim}d {layout}]"
        return type(value).__name__

    described = [name(value) for value in args] + [f"{key}={name(value)}" for key, value in kwargs.items()]
    return f"({', '.join(described)})"


def load(folder: Path) -> dict[str, list[tuple[ArgumentSpec, Callable[..., Any]]]] | None:
    """The compiled functions of the module in ``folder``, by ``module.qualname``; None when there
    is no module, or it cannot be read or loaded (then numba compiles, as without it)."""
    module_file, manifest_file = module_files(folder)
    try:
        manifest = json.loads(manifest_file.read_text())
        if manifest.get("format") != _FORMAT:
            return None
        spec = importlib.util.spec_from_file_location(MODULE_NAME, module_file)
        if spec is None or spec.loader is None:
            return None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        functions = {
            name: [(variant["args"], getattr(module, variant["export"])) for variant in variants]
            for name, variants in manifest["functions"].items()
        }
        for variants in functions.values():  # every type known: an unknown one is a foreign manifest
            for specs, _ in variants:
                for arg in specs:
                    _check_source("a", arg, "v", {})
        return functions
    except (OSError, ImportError, ValueError, KeyError, TypeError, AttributeError, IndexError):
        return None


def build(dispatchers: Mapping[str, Any], folder: Path) -> tuple[int, list[str]]:
    """Compile every signature that the numba ``dispatchers`` (by ``module.qualname``) have compiled
    into the module in ``folder`` (written under a temporary name, then renamed into place).

    Returns the number of signatures built and the ``module.qualname`` of those that have none.
    A signature whose types a module cannot take (a keyword default, a literal) is left to numba.
    """
    from numba.pycc import CC

    functions: dict[str, list[dict[str, Any]]] = {}
    not_built: list[str] = []
    compiler = CC(MODULE_NAME)
    compiler.target_cpu = ""  # generic x86-64: see the module's docstring
    count = 0
    for name, dispatcher in sorted(dispatchers.items()):
        for signature in dispatcher.signatures:
            args = [_argument_spec(arg) for arg in signature]
            if any(arg is None for arg in args):
                continue
            # named by what it is: a manifest and a module of two builds cannot pair wrongly
            export = "f_" + hashlib.sha256(f"{name}{args}".encode()).hexdigest()[:16]
            result = dispatcher.overloads[signature].signature.return_type
            compiler.export(export, result(*signature))(dispatcher.py_func)
            functions.setdefault(name, []).append({"export": export, "args": args})
            count += 1
        if name not in functions:
            not_built.append(name)
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as scratch:
        compiler.output_dir = scratch
        compiler.compile()
        module_file, manifest_file = module_files(folder)
        built = Path(scratch) / module_file.name
        staged_manifest = Path(scratch) / manifest_file.name
        staged_manifest.write_text(json.dumps({"format": _FORMAT, "functions": functions}, indent=1))
        manifest_file.unlink(missing_ok=True)
        os.replace(built, module_file)
        os.replace(staged_manifest, manifest_file)  # last: a manifest never names a module not there
    return count, not_built


def _argument_spec(numba_type: Any) -> list[Any] | None:
    """A numba argument type as the manifest keeps it (``numba.typeof``'s answer for the value);
    None for a type the check cannot make."""
    from numba.core import types

    if isinstance(numba_type, types.Array) and isinstance(numba_type.dtype, (types.Number, types.Boolean)):
        if not numba_type.aligned:
            return None
        return ["array", str(np.dtype(str(numba_type.dtype))), numba_type.ndim, numba_type.layout,
                not numba_type.mutable]  # fmt: skip
    if isinstance(numba_type, (types.Float, types.Integer, types.Boolean)) and not isinstance(
        numba_type, types.Literal
    ):
        return ["scalar", str(np.dtype(str(numba_type)))]
    return None
