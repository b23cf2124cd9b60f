"""Where the compiled kernels live on disk: a per-user cache keyed by version and kernel source.

numba caches next to the source file (``__pycache__``) by default, so a new install path
(every ``colcon build``) or a read-only prefix means compiling again at every start. The
decorator :func:`kernel` keeps the compiled code in one writable per-user directory instead::

    $RELLOC_ROS_CACHE_DIR                                   (if set), else
    ${XDG_CACHE_HOME:-~/.cache}/relloc_ros/kernels-<version>-<hash>/<module>/

``<hash>`` covers the text of every kernel source file (a kernel calling a kernel of another
file is stale when either changes) and the Python / numba versions; numba's own index adds
the CPU. The same sources compiled from a checkout, a pip install or a colcon install share
one cache. Where that directory cannot be written, numba's own locations are used, and
where none can, the kernels compile in memory at every start (still correct, only slower).

This module imports numpy and numba only (no project module).
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["NUMBA", "DISABLE_ENV", "kernel", "cache_dir", "kernel_sources"]

#: Set to 1 to run without the compiled kernels even where numba is installed.
DISABLE_ENV = "RELLOC_ROS_NO_NUMBA"
#: Overrides the cache directory (the ``kernels-<version>-<hash>`` folder is made inside it).
CACHE_ENV = "RELLOC_ROS_CACHE_DIR"

#: The kernels package: every compiled kernel lives in one of its files.
KERNEL_DIR = Path(__file__).resolve().parent


def _numba_importable() -> bool:
    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return False
    try:
        import numba  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the installation
        return False
    return True


#: numba is installed and not disabled by :data:`DISABLE_ENV`.
NUMBA = _numba_importable()


def kernel_sources() -> list[Path]:
    """The kernel source files of this installation."""
    return sorted(KERNEL_DIR.glob("*.py"))


def _version() -> str:
    from relloc_ros.version import __version__

    return __version__


def _sources_hash() -> str:
    h = hashlib.sha256()
    for f in kernel_sources():
        h.update(f.name.encode())
        h.update(f.read_bytes() if f.exists() else b"")
    h.update(sys.version.encode())
    if NUMBA:
        import numba

        h.update(numba.__version__.encode())
    h.update(platform.machine().encode())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """``$RELLOC_ROS_CACHE_DIR``, else ``${XDG_CACHE_HOME:-~/.cache}/relloc_ros``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "relloc_ros"


_CACHE_DIR: Path | None = None


def cache_dir() -> Path:
    """This installation's kernel cache directory (not created here)."""
    global _CACHE_DIR
    if _CACHE_DIR is None:
        _CACHE_DIR = cache_root() / f"kernels-{_version()}-{_sources_hash()}"
    return _CACHE_DIR


if NUMBA:
    from numba import njit
    from numba.core.caching import (
        CompileResultCacheImpl,
        FunctionCache,
        UserProvidedCacheLocator,
    )

    class _KernelLocator(UserProvidedCacheLocator):
        """numba's user-provided locator pointed at :func:`cache_dir` (one folder per module)."""

        def __init__(self, py_func, py_file):
            super().__init__(py_func, py_file)
            self._cache_path = str(cache_dir() / Path(py_file).stem)

        @classmethod
        def from_function(cls, py_func, py_file):
            if not os.path.exists(py_file):
                return None
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError:
                return None
            return self

    class _KernelCacheImpl(CompileResultCacheImpl):
        _locator_classes = [_KernelLocator, *CompileResultCacheImpl._locator_classes]

    class _KernelCache(FunctionCache):
        _impl_class = _KernelCacheImpl

    def kernel(func: Callable) -> Callable:
        """``numba.njit`` with the compiled code cached in :func:`cache_dir`."""
        dispatcher = njit(cache=False)(func)
        try:
            dispatcher._cache = _KernelCache(func)
        except RuntimeError:  # no writable location at all: compile in memory
            pass
        return dispatcher

else:  # pragma: no cover - depends on the installation

    def kernel(func: Callable) -> Callable:
        """Stand-in without numba: the function stays plain Python (the numpy path runs instead)."""
        return func
