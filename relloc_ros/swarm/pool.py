"""Solver worker processes fed over pipes: the same ``solve_window``, past the GIL of the node's process.

One :class:`SolverWorker` is one spawned process (no rclpy in it: it imports the core only) and one duplex
pipe. The caller sends jobs ``(job_id, (method, window, noise, constraints, refine))`` and receives
``(job_id, SolveOutcome | error text)`` in the order sent, after one start-up answer
(:meth:`SolverWorker.wait_started`: once the kernels are loaded from the cache, or while they compile).
It may keep jobs queued in the pipe while the worker solves, so the worker does not wait for the caller's
thread between windows. A send pickles a few kB; a receive blocks without the GIL. A
worker that dies is reported by :meth:`SolverWorker.recv` raising :class:`WorkerDied` and is replaced with
:meth:`SolverWorker.restart`.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection

from relloc_ros import kernels
from relloc_ros.core.errors import RellocError
from relloc_ros.swarm.solver import SolveOutcome, solve_outcome, start_kernels

__all__ = ["SolverWorker", "WorkerDied", "serve", "STARTED"]

#: Job id of a worker's first message (its kernels' state once it has imported the core).
STARTED = -1
#: Thread-count variables of the BLAS / OpenMP libraries a worker is started with (each to 1 unless set):
#: a window's matrices are a few dozen rows, and a worker's BLAS threads would only spin on the cores the other
#: workers and the node solve on (two workers, a burst of 90 TOA-AOA windows: 6-10 % less CPU per window).
SINGLE_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class WorkerDied(RellocError, RuntimeError):
    """The worker process exited (or its pipe broke) with jobs outstanding."""


def serve(conn: Connection) -> None:
    """A worker process's loop: solve every job received on ``conn`` and send its outcome; ``None`` ends it."""
    state = start_kernels()
    if state == "loading":  # from the cache: a second or less, then every window runs compiled
        state = kernels.warm_up()
    try:
        conn.send((STARTED, state))
    except (BrokenPipeError, OSError):
        return
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        job_id, args = job
        try:
            out: SolveOutcome | str = solve_outcome(*args)
        except Exception as exc:  # noqa: BLE001 - one window's failure is reported, the worker goes on
            out = f"{type(exc).__name__}: {exc}"
        try:
            conn.send((job_id, out))
        except (BrokenPipeError, OSError):
            return


class SolverWorker:
    """One solver process and its pipe (see the module docstring)."""

    def __init__(self, name: str = "relloc_swarm_solver"):
        self._name = name
        self._ctx = multiprocessing.get_context("spawn")
        self._start()

    def _start(self) -> None:
        self._conn, child = self._ctx.Pipe(duplex=True)
        self.process = self._ctx.Process(target=serve, args=(child,), name=self._name, daemon=True)
        with _single_threaded_children():
            self.process.start()
        child.close()

    @property
    def conn(self) -> Connection:
        """The pipe's end in this process (for ``multiprocessing.connection.wait``)."""
        return self._conn

    @property
    def pid(self) -> int | None:
        """The worker's process id."""
        return self.process.pid

    def wait_started(self) -> str:
        """Wait for the worker's start-up answer; the state of its kernels (``loading``, ``ready``, ...).

        Raises:
            WorkerDied: the worker exited first.
        """
        job_id, state = self.recv()
        if job_id != STARTED:
            raise WorkerDied(f"solver process {self.pid} answered {job_id!r} before starting")
        return str(state)

    def send(self, job_id: int, args: tuple) -> None:
        """Queue one job (``solve_outcome``'s arguments).

        Raises:
            WorkerDied: the pipe is broken.
        """
        try:
            self._conn.send((job_id, args))
        except (BrokenPipeError, EOFError, OSError) as exc:
            raise WorkerDied(f"solver process {self.pid} is gone ({exc})") from exc

    def recv(self) -> tuple[int, SolveOutcome | str]:
        """The next outcome ``(job_id, SolveOutcome or error text)``; blocks.

        Raises:
            WorkerDied: the worker exited before answering.
        """
        try:
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            raise WorkerDied(f"solver process {self.pid} exited (code {self.process.exitcode})") from exc

    def restart(self) -> None:
        """Replace a dead worker with a new process (outstanding jobs are lost)."""
        self.close(timeout_s=1.0)
        self._start()

    def close(self, timeout_s: float = 10.0) -> None:
        """Ask the worker to finish, wait up to ``timeout_s``, then kill it."""
        try:
            self._conn.send(None)
        except (BrokenPipeError, EOFError, OSError):
            pass
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(1.0)
        self._conn.close()


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """:data:`SINGLE_THREAD_VARS` set to 1 (those not set) while a child process is started, then removed: a
    spawned child copies the environment at its start, and this process's libraries are loaded already."""
    added = [v for v in SINGLE_THREAD_VARS if v not in os.environ]
    for v in added:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v in added:
            os.environ.pop(v, None)
