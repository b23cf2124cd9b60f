"""The per-pair solve, picklable for worker processes: ``pipeline.solve_window`` plus its CPU time (no rclpy)."""

from __future__ import annotations

import time

from .. import fastipm, fastlm, laplace, pipeline
from ..noise import NoiseModel
from ..scenario import Window

__all__ = ["warm_up", "solve_timed"]


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel the methods use."""
    fastipm.warm_up()
    fastlm.warm_up()
    laplace.warm_up()


def solve_timed(method: str, w: Window, noise: NoiseModel, constraints: str,
                refine: bool) -> tuple[pipeline.WindowResult, float]:
    """``pipeline.solve_window(method, w, noise, constraints, refine)`` and the CPU time of its thread (s)."""
    cpu0 = time.thread_time()
    res = pipeline.solve_window(method, w, noise, constraints=constraints, refine=refine)
    return res, time.thread_time() - cpu0
