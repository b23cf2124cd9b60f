"""Shared test set-up: DDS stays on this machine, one ROS domain per test, logs in a tmp dir.

The environment is set when this file is imported, i.e. before any test module
imports rclpy or relloc_ros (back end ``RELLOC_ROS_BACKEND=numba`` unless set; with
``RELLOC_ROS_NO_NUMBA=1`` the numpy path). Fixtures:

- ``ros_domain_id``: a fresh domain id (1..100) for this test, also put in ``ROS_DOMAIN_ID``.
- ``ros_context``: an initialised ``rclpy.context.Context`` on that domain, shut down afterwards.
  Create nodes with ``context=ros_context`` and executors with ``context=ros_context``.
- ``spin_until``: ``spin_until(executor, predicate, timeout_s=20.0) -> bool`` spins until the predicate holds.
"""

from __future__ import annotations

import itertools
import os
import sys
import tempfile
import time

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# the compiled kernels unless the caller chose (scripts/run.sh test runs the suite on both back ends)
os.environ.setdefault("RELLOC_ROS_BACKEND", "numba")
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="relloc_ros_log_"))
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
_DOMAIN_IDS = itertools.cycle([(os.getpid() * 7 + k) % 100 + 1 for k in range(100)])
os.environ["ROS_DOMAIN_ID"] = str(next(_DOMAIN_IDS))


@pytest.fixture(autouse=True, scope="session")
def _ros_environment():
    """Re-assert the session environment (in case a test module changed it)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    yield


@pytest.fixture
def ros_domain_id(monkeypatch) -> int:
    """A domain id of this test's own, exported as ``ROS_DOMAIN_ID``."""
    domain_id = next(_DOMAIN_IDS)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain_id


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
