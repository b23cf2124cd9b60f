"""Shared test set-up: DDS stays on this machine, one ROS domain per test, logs in a tmp dir.

The environment is set when this file is imported, i.e. before any test module
imports rclpy or relloc_ros (back end ``RELLOC_ROS_BACKEND=numba`` unless set; with
``RELLOC_ROS_NO_NUMBA=1`` the numpy path). Fixtures:

- ``ros_domain_id``: a domain id (1..100) of this test's own, also put in ``ROS_DOMAIN_ID``: claimed with a
  lock file (``$TMPDIR/relloc_ros_domains/<id>.lock``) for the test's duration, so two test runs on one
  machine never share a domain.
- ``ros_context``: an initialised ``rclpy.context.Context`` on that domain, shut down afterwards.
  Create nodes with ``context=ros_context`` and executors with ``context=ros_context``.
- ``spin_until``: ``spin_until(executor, predicate, timeout_s=20.0) -> bool`` spins until the predicate holds.
- ``backend``: parametrised over the compiled kernels and the numpy path (``relloc_ros.kernels.use_backend``);
  a test that takes it runs once per back end (the compiled run is skipped without numba).
"""

from __future__ import annotations

import fcntl
import os
import random
import sys
import tempfile
import time

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# the compiled kernels unless the caller chose (scripts/run.sh test runs the suite on both back ends)
os.environ.setdefault("RELLOC_ROS_BACKEND", "numba")
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="relloc_ros_log_"))
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
_LOCK_DIR = os.path.join(tempfile.gettempdir(), "relloc_ros_domains")


def _claim_domain() -> tuple[int, int]:
    """A ROS domain id no other process on this machine holds, and the lock's file descriptor."""
    os.makedirs(_LOCK_DIR, exist_ok=True)
    for _ in range(200):
        for domain_id in random.sample(range(1, 101), 100):
            fd = os.open(os.path.join(_LOCK_DIR, f"{domain_id}.lock"), os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            return domain_id, fd
        time.sleep(0.1)
    raise RuntimeError(f"no free ROS domain id in 1..100 (locks in {_LOCK_DIR})")


def _release_domain(fd: int) -> None:
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


_SESSION_DOMAIN, _SESSION_LOCK = _claim_domain()  # held for the whole session (the default domain)
os.environ["ROS_DOMAIN_ID"] = str(_SESSION_DOMAIN)


@pytest.fixture(autouse=True, scope="session")
def _ros_environment():
    """Re-assert the session environment (in case a test module changed it)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    yield


@pytest.fixture
def ros_domain_id(monkeypatch):
    """A domain id of this test's own (no other process holds it), exported as ``ROS_DOMAIN_ID``."""
    domain_id, fd = _claim_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    yield domain_id
    _release_domain(fd)


@pytest.fixture
def ros_context(ros_domain_id):
    """An initialised rclpy Context on this test's domain; shut down after the test."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


@pytest.fixture
def spin_until():
    """``spin_until(executor, predicate, timeout_s=20.0) -> bool``: spin until ``predicate()`` is true."""

    def _spin(executor, predicate, timeout_s: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            executor.spin_once(timeout_sec=0.05)
        return bool(predicate())

    return _spin


@pytest.fixture(params=["numba", "numpy"])
def backend(request):
    """Run the test on one back end (``"numba"``: compiled kernels, skipped without numba; ``"numpy"``)."""
    from relloc_ros import kernels

    if request.param == "numba" and not kernels.NUMBA:
        pytest.skip("numba not installed or RELLOC_ROS_NO_NUMBA set")
    with kernels.use_backend(request.param):
        yield request.param
