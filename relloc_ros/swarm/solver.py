"""The per-pair solve, picklable for worker processes: ``pipeline.solve_window`` plus its CPU time (no rclpy)."""

from __future__ import annotations

import time

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window
from relloc_ros.estimation import pipeline

__all__ = ["start_kernels", "solve_timed"]


def start_kernels() -> str:
    """Start loading or compiling the kernels in this process's background (numpy path meanwhile); the state."""
    kernels.start_warm_up()
    return kernels.state()


def solve_timed(method: str, w: Window, noise: NoiseModel, constraints: str,
                refine: bool) -> tuple[pipeline.WindowResult, float]:
    """``pipeline.solve_window(method, w, noise, constraints, refine)`` and the CPU time of its thread (s)."""
    cpu0 = time.thread_time()
    res = pipeline.solve_window(method, w, noise, constraints=constraints, refine=refine)
    return res, time.thread_time() - cpu0
