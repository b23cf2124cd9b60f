"""The one switch between the numpy path and the compiled kernels, and the kernels' state.

Every caller that has a compiled twin asks :func:`use_compiled` once per call; nothing
else decides. The back end is one of

* ``"auto"`` (default; ``RELLOC_ROS_BACKEND`` overrides it): the kernels when they are
  ready; loaded synchronously when this machine's cache holds them (about a second);
  otherwise the numpy path, until :func:`start_warm_up` (the estimator node calls it at
  start) has compiled them in a background thread. No call ever waits for the compiler.
* ``"numba"``: the kernels, compiled on first use if the cache is cold (tests, benchmarks).
* ``"numpy"``: the reference path only.

Both paths give the same statuses and the same poses to the tolerance stated in
docs/design.md, so a window's answer does not depend on whether the kernels are compiled
yet. Without numba (or with ``RELLOC_ROS_NO_NUMBA=1``) the state is ``unavailable`` and
the numpy path runs.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from relloc_ros.kernels.cache import NUMBA, cache_dir

__all__ = [
    "BACKENDS",
    "BACKEND_ENV",
    "STATES",
    "backend",
    "set_backend",
    "use_backend",
    "use_compiled",
    "state",
    "last_error",
    "warm_up",
    "start_warm_up",
]

BACKENDS = ("auto", "numba", "numpy")
BACKEND_ENV = "RELLOC_ROS_BACKEND"
UNAVAILABLE, COLD, LOADING, COMPILING, READY, FAILED = "unavailable", "cold", "loading", "compiling", "ready", "failed"
#: What :func:`state` can return (``/diagnostics`` reports it as ``kernels``); ``loading``: from a warm cache.
STATES = (UNAVAILABLE, COLD, LOADING, COMPILING, READY, FAILED)


def _initial_backend() -> str:
    name = os.environ.get(BACKEND_ENV, "auto").strip().lower() or "auto"
    if name not in BACKENDS:
        raise ValueError(f"{BACKEND_ENV} must be one of {BACKENDS}, got {name!r}")
    return name


class _Kernels:
    """Process-wide state (guarded by ``lock``)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.ready_event = threading.Event()
        self.backend = _initial_backend()
        self.state = COLD if NUMBA else UNAVAILABLE
        self.error = ""


_K = _Kernels()


def backend() -> str:
    """The selected back end: ``"auto"``, ``"numba"`` or ``"numpy"``."""
    return _K.backend


def set_backend(name: str) -> None:
    """Select the back end (see the module docstring).

    Raises:
        ValueError: ``name`` not in :data:`BACKENDS`.
    """
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    _K.backend = name


@contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Run a block on back end ``name``, then restore the previous one."""
    previous = _K.backend
    set_backend(name)
    try:
        yield
    finally:
        _K.backend = previous


def state() -> str:
    """``unavailable`` (no numba), ``cold``, ``loading`` (warm cache), ``compiling``, ``ready`` or ``failed``."""
    return _K.state


def last_error() -> str:
    """Why compiling failed (empty unless :func:`state` is ``failed``)."""
    return _K.error


def _marker() -> str:
    """The file that says this machine's cache holds every kernel (CPU name and features in its name)."""
    import hashlib

    import llvmlite.binding as llvm

    cpu = llvm.get_host_cpu_name() + llvm.get_host_cpu_features().flatten()
    return str(cache_dir() / f"ready-{hashlib.sha256(cpu.encode()).hexdigest()[:16]}")


def cache_is_warm() -> bool:
    """The kernel cache of this installation was filled on this CPU."""
    return NUMBA and os.path.exists(_marker())


def use_compiled() -> bool:
    """Whether the caller runs its compiled twin now (never waits for the compiler in ``auto``)."""
    k = _K
    if k.backend == "numpy" or k.state == UNAVAILABLE:
        return False
    if k.state == READY:
        return True
    if k.state == COLD and (k.backend == "numba" or cache_is_warm()):
        warm_up()
    elif k.backend == "numba" and k.state in (LOADING, COMPILING):
        k.ready_event.wait()
    return k.state == READY


#: The kernel modules in two build groups of about equal compile time (about 5 minutes each into an empty cache
#: on the slower 2-core machine), each after the modules it calls (certified calls polish and certificate, laplace
#: calls lm), so two processes can fill an empty cache side by side without compiling the same kernel twice.
BUILD_GROUPS = (("ipm", "polish", "certificate", "certified", "dof4"),
                ("lm", "laplace", "grid", "canonical", "publish", "routes"))


def compile_modules(names: tuple[str, ...] | list[str]) -> None:
    """Compile (or load from the cache) the kernels of the named modules of this package on a tiny problem.

    Raises:
        ValueError: a name that is not one of :data:`BUILD_GROUPS`' modules.
    """
    import importlib

    known = {n for group in BUILD_GROUPS for n in group}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown kernel modules {unknown}; known: {sorted(known)}")
    for name in names:
        importlib.import_module(f"relloc_ros.kernels.{name}").warm_up()


def _compile_all() -> None:
    """Compile (or load from the cache) every kernel on a tiny problem."""
    compile_modules([n for group in BUILD_GROUPS for n in group])


def warm_up() -> str:
    """Compile or load every kernel now, in this thread; returns the new :func:`state`.

    A no-op when they are ready or numba is unavailable; waits when another thread is compiling.
    """
    k = _K
    with k.lock:
        if k.state in (READY, UNAVAILABLE, FAILED):
            return k.state
        mine = _claim()
    if not mine:  # another thread is loading or compiling
        k.ready_event.wait()
        return k.state
    _build()
    return k.state


def _claim() -> bool:
    """Under the lock: move a cold (or failed) state to loading / compiling; True when the caller is to build."""
    k = _K
    if k.state in (LOADING, COMPILING, READY, UNAVAILABLE):
        return False
    k.state, k.error = (LOADING if cache_is_warm() else COMPILING), ""
    return True


def _build() -> None:
    """Compile or load every kernel (the caller claimed the build), then mark the state and the cache."""
    k = _K
    try:
        _compile_all()
    except Exception as exc:  # noqa: BLE001 - a compiler failure leaves the numpy path running
        with k.lock:
            k.state, k.error = FAILED, f"{type(exc).__name__}: {exc}"
    else:
        try:
            with open(_marker(), "w", encoding="utf-8") as f:
                f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        except OSError:  # a read-only cache still works for this process
            pass
        with k.lock:
            k.state = READY
    k.ready_event.set()


def start_warm_up() -> threading.Thread | None:
    """Load or compile the kernels in a daemon thread (numpy path meanwhile); None if nothing to do.

    The state is ``loading`` or ``compiling`` when this returns.
    """
    if _K.backend == "numpy":
        return None
    with _K.lock:
        if _K.state != COLD or not _claim():
            return None
    thread = threading.Thread(target=_build, name="relloc_ros-kernels", daemon=True)
    thread.start()
    return thread
