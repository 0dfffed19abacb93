"""The compiled kernels built ahead of time: one extension module, loaded without numba.

numba compiles :mod:`inalign_core.filter_kernels` and the strapdown's ``mechanize`` when a
process first calls them, or loads them from its cache: either way a process that uses them
first imports numba and starts its compiler, about a second of every replay and node start.
:func:`build` (run by ``make setup``) has numba compile the same functions, with the
argument types the JIT compiles them for, into an extension module of their own
(``numba.pycc``), which :func:`load` imports in a millisecond. It is the same machine code
path as the JIT's (the same LLVM optimisations on the same functions, here for the host
CPU): the numbers are the same bit for bit (tested), and the functions release the
interpreter lock as the JIT's do (``nogil``).

An ahead-of-time function checks nothing about its arguments (a float32 array where it
expects float64 crashes the process), so each is called through :class:`Checked`, which
hands any call whose arguments are not exactly of the built types to numba's JIT instead.
The module's name carries a digest of this package's sources and of the Python and numpy
versions: after any change it is simply not found until ``make setup`` builds it again, and
the JIT runs meanwhile. ``INALIGN_NO_AOT=1`` turns it off (the JIT runs), ``INALIGN_NO_NUMBA=1``
turns it off with the JIT.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.machinery
import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

# The functions in the module: those of filter_kernels.Kernels and the strapdown's.
KERNELS = ("filter_epoch", "covariance_series", "outputs", "navigate", "glrt_windows", "mechanize")
HERE = Path(__file__).resolve().parent
DIRECTORY = HERE / "_compiled"
PREFIX = "inalign_kernels_"

# An argument's type as the module was built for it: ("array", dtype, ndim), ("tuple",
# [types]), ("int",), ("bool",) or ("float",).
Spec = list[Any]


def digest() -> str:
    """What the module is built from: this package's sources, the Python and numpy versions."""
    h = hashlib.sha256()
    for path in sorted(HERE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    h.update(sys.version.encode())
    h.update(np.__version__.encode())
    return h.hexdigest()[:16]


def module_name() -> str:
    return PREFIX + digest()


def module_path(directory: Path = DIRECTORY) -> Path:
    return directory / (module_name() + importlib.machinery.EXTENSION_SUFFIXES[0])


def _disabled() -> bool:
    return any(
        os.environ.get(name, "") not in ("", "0") for name in ("INALIGN_NO_NUMBA", "INALIGN_NO_AOT")
    )


class Checked:
    """An ahead-of-time function called only with arguments of the types it was built for;
    any other call goes to ``fallback()`` (numba's JIT of the same function)."""

    def __init__(
        self,
        name: str,
        fast: Callable[..., Any],
        specs: list[Spec],
        fallback: Callable[[], Callable[..., Any]],
    ) -> None:
        self.name = name
        self.fast = fast
        self.specs = specs
        self.fallback = fallback
        self.fallbacks = 0  # calls handed to the JIT
        self._check = _checker(specs)

    def __call__(self, *args: Any) -> Any:
        if self._check(args):
            return self.fast(*args)
        self.fallbacks += 1
        return self.fallback()(*args)


def _checker(specs: list[Spec]) -> Callable[[tuple[Any, ...]], bool]:
    """The test of a call's arguments against the built types, as one generated function.

    A node calls the kernels for every sample: one expression over all arguments costs a
    third of calling a test per argument (reading a dtype's name alone takes 5 us).
    """
    names: dict[str, Any] = {
        "_ndarray": np.ndarray,
        "_bools": (bool, np.bool_),
        "_ints": (int, np.integer),
        "_floats": (float, np.floating),
    }
    variables = [f"a{i}" for i in range(len(specs))]
    tests = [_test(spec, var, names) for spec, var in zip(specs, variables, strict=True)]
    source = (
        "def check(args):\n"
        f"    if len(args) != {len(specs)}:\n"
        "        return False\n"
        + (f"    {', '.join(variables)}, = args\n" if specs else "")
        + f"    return {' and '.join(tests) or 'True'}\n"
    )
    exec(source, names)  # our own expression over the built types
    check: Callable[[tuple[Any, ...]], bool] = names["check"]
    return check


def _test(spec: Spec, var: str, names: dict[str, Any]) -> str:
    """A Python expression true when ``var`` is of the built type ``spec``."""
    kind = spec[0]
    if kind == "array":
        dtype = f"_dtype{len(names)}"
        names[dtype] = np.dtype(spec[1])
        # numpy's built-in dtypes are single objects; equality covers any other instance.
        # carray: C-contiguous, aligned and writeable.
        return (
            f"(isinstance({var}, _ndarray) and {var}.ndim == {int(spec[2])} and "
            f"({var}.dtype is {dtype} or ({var}.dtype == {dtype} and {var}.dtype.isnative))"
            f" and {var}.flags.carray)"
        )
    if kind == "tuple":
        members = spec[1]
        parts = [_test(member, f"{var}[{i}]", names) for i, member in enumerate(members)]
        return (
            f"(isinstance({var}, tuple) and len({var}) == {len(members)}"
            + "".join(f" and {part}" for part in parts)
            + ")"
        )
    if kind == "bool":
        return f"isinstance({var}, _bools)"
    if kind == "int":
        return f"(isinstance({var}, _ints) and not isinstance({var}, _bools))"
    if kind == "float":
        return f"isinstance({var}, _floats)"
    raise ValueError(f"unknown argument type {spec!r}")


def _matches(value: Any, spec: Spec) -> bool:
    return _checker([spec])((value,))


_LOADED: list[tuple[ModuleType, dict[str, list[Spec]]] | None] = []


def load() -> tuple[ModuleType, dict[str, list[Spec]]] | None:
    """The built module and its argument types, or None (not built for these sources, or
    turned off)."""
    if not _LOADED:
        _LOADED.append(None if _disabled() else _import(module_path()))
    return _LOADED[0]


def _import(path: Path) -> tuple[ModuleType, dict[str, list[Spec]]] | None:
    name = path.name.split(".")[0]
    specs_path = path.with_name(name + ".json")
    if not path.is_file() or not specs_path.is_file():
        return None
    try:
        specs = json.loads(specs_path.read_text())
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            return None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except (OSError, ImportError, ValueError):
        return None
    if not all(hasattr(module, name) and name in specs for name in KERNELS):
        return None
    return module, specs


def checked(name: str, fallback: Callable[[], Callable[..., Any]]) -> Checked | None:
    """The built ``name`` behind its argument check, or None without a built module."""
    loaded = load()
    if loaded is None:
        return None
    module, specs = loaded
    return Checked(name, getattr(module, name), specs[name], fallback)


def _spec(numba_type: Any) -> Spec:
    types = importlib.import_module("numba").types

    if isinstance(numba_type, types.Array):
        if numba_type.layout != "C" or not numba_type.mutable:
            raise ValueError(f"unsupported argument type {numba_type}")
        return ["array", str(numba_type.dtype), numba_type.ndim]
    if isinstance(numba_type, types.BaseTuple):
        members: Any = numba_type
        return ["tuple", [_spec(t) for t in members]]
    if isinstance(numba_type, types.Boolean):
        return ["bool"]
    if isinstance(numba_type, types.Integer):
        return ["int"]
    if isinstance(numba_type, types.Float):
        return ["float"]
    raise ValueError(f"unsupported argument type {numba_type}")


def build(directory: Path = DIRECTORY) -> Path:
    """Compile the kernels into ``directory`` (the module for these sources); returns its
    path. Needs numba, a C compiler and Python's headers; takes about half a minute (the
    JIT's cache is filled on the way)."""
    from inalign_core import filter_kernels, strapdown

    numba = strapdown.numba_module()
    if numba is None:
        raise RuntimeError("numba is not installed (or INALIGN_NO_NUMBA is set)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc is deprecated, still there in 0.6x
        pycc = importlib.import_module("numba.pycc")
        pycc_compiler: Any = importlib.import_module("numba.pycc.compiler")
    jit = filter_kernels.jit_kernels()
    mechanize = strapdown.jit_mechanize()
    # Each compiled (or loaded) for the argument types of the calls from Python; those the
    # kernels make of each other add other signatures to the same dispatchers.
    calls = filter_kernels.exercise(jit, mechanize)
    functions = {name: getattr(jit, name) for name in KERNELS if name != "mechanize"}
    functions["mechanize"] = mechanize
    target = module_path(directory)
    name = target.name.split(".")[0]
    directory.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".build-", dir=directory))
    try:
        cc = pycc.CC(name, source_module=filter_kernels)
        cc.output_dir = str(staging)
        cc.target_cpu = "host"
        specs: dict[str, list[Spec]] = {}
        for kernel, dispatcher in functions.items():
            argtypes = tuple(numba.typeof(a) for a in calls[kernel])
            signature = dispatcher.overloads[argtypes].signature
            specs[kernel] = [_spec(t) for t in signature.args]
            cc.export(kernel, signature)(dispatcher.py_func)
        # The exported functions release the interpreter lock as the JIT's (nogil) do:
        # pycc has no option for it, its compile flags are set here for the build.
        flags_class = pycc_compiler.Flags

        class ReleasingFlags(flags_class):  # type: ignore[misc, valid-type]
            def __init__(self, *args: Any, **kwargs: Any) -> None:
                super().__init__(*args, **kwargs)
                self.release_gil = True

        pycc_compiler.Flags = ReleasingFlags
        try:
            cc.compile()
        finally:
            pycc_compiler.Flags = flags_class
        built = staging / cc.output_file
        (staging / f"{name}.json").write_text(json.dumps(specs))
        for old in directory.glob(PREFIX + "*"):
            with contextlib.suppress(OSError):
                old.unlink()
        os.replace(staging / f"{name}.json", target.with_name(f"{name}.json"))
        os.replace(built, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def main() -> int:
    """``python -m inalign_core.aot``: build the module (``make setup`` runs this)."""
    started = time.perf_counter()
    path = module_path()
    if _import(path) is not None:
        print(f"ahead-of-time kernels: {path.name} (up to date)")
        return 0
    try:
        path = build()
    except Exception as error:  # no numba, no compiler: the JIT runs instead
        print(f"ahead-of-time kernels not built ({error}); numba's JIT runs instead")
        return 0
    print(f"ahead-of-time kernels: {path.name} ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
