"""The optional compiled (numba) back end: one switch, its state and its on-disk cache.

``python -m relloc_ros.kernels`` compiles every kernel into the per-user cache (set-up does
this); ``python -m relloc_ros.kernels --status`` prints where the cache is and its state.
"""

from relloc_ros.kernels.backend import (
    BACKENDS,
    STATES,
    backend,
    cache_is_warm,
    last_error,
    set_backend,
    start_warm_up,
    state,
    use_backend,
    use_compiled,
    warm_up,
)
from relloc_ros.kernels.cache import NUMBA, cache_dir, kernel

__all__ = [
    "BACKENDS",
    "NUMBA",
    "STATES",
    "backend",
    "cache_dir",
    "cache_is_warm",
    "kernel",
    "last_error",
    "set_backend",
    "start_warm_up",
    "state",
    "use_backend",
    "use_compiled",
    "warm_up",
]
