"""The one decorator of the core's compiled kernels: numba, cached on disk by the sources.

Every numeric loop of the core (strapdown, error model, filter, aiding, the Navigator's
sample loop and outputs, the static detector's statistic) is written once, in the subset of
Python that numba compiles, and decorated with :func:`kernel`. ``NUMBA_DISABLE_JIT=1`` runs
the very same source as plain Python, for debugging.

numba keys a cached function by its own source file only, so a kernel that calls one in
another module would keep the old callee after that module changed. The cache therefore
lives in a directory named by a digest of all the package's sources: any change starts a
new cache, which the next run fills (a minute of compilation, then about a second to load).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., Any])

_PACKAGE = Path(__file__).resolve().parent
_CACHE_DIR: list[str] = []


def sources_digest() -> str:
    """A digest of the package's Python sources (16 hex digits)."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> str:
    """Where the compiled kernels are cached: ``$INALIGN_CACHE_DIR``, else the package's
    ``__pycache__`` when it is writable, else the user's cache directory; a subdirectory
    named by :func:`sources_digest` in each case."""
    if not _CACHE_DIR:
        root = os.environ.get("INALIGN_CACHE_DIR")
        if not root:
            pycache = _PACKAGE / "__pycache__"
            if os.access(_PACKAGE, os.W_OK) and (
                not pycache.exists() or os.access(pycache, os.W_OK)
            ):
                root = str(pycache)
            else:
                xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
                root = str(Path(xdg) / "inalign")
        _CACHE_DIR.append(str(Path(root) / f"numba-{sources_digest()}"))
    return _CACHE_DIR[0]


def kernel(func: F) -> F:
    """``func`` compiled by numba (no Python objects, the interpreter lock released, IEEE
    arithmetic for division by zero), cached on disk in :func:`cache_dir`."""
    config: Any = numba.config  # its settings are made at import: untyped
    saved = config.CACHE_DIR
    config.CACHE_DIR = cache_dir()
    try:
        compiled: Any = numba.njit(cache=True, nogil=True, error_model="numpy")(func)
    finally:
        config.CACHE_DIR = saved
    return cast(F, compiled)
