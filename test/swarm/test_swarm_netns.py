"""Two estimator processes in two network namespaces (veth, private addresses) discover each other.

Runs ``scripts/swarm_netns.py``; skipped with its reason where network namespaces cannot be created
(not root, no CAP_SYS_ADMIN, no iproute2). Traffic stays on the veth pair the script creates.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")
pytestmark = pytest.mark.ros
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "swarm_netns.py"


def test_two_estimators_in_two_network_namespaces_exchange_poses():
    # generous limits (a loaded machine discovers slowly); the script returns as soon as both sides hold both
    r = subprocess.run([sys.executable, str(SCRIPT), "--timeout", "150"], capture_output=True, text=True, timeout=300)
    if r.returncode == 3:
        pytest.skip(r.stdout.strip())
    assert r.returncode == 0, r.stdout + r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("EXCHANGED")]
    assert len(lines) == 2 and any("ego 0" in ln for ln in lines) and any("ego 1" in ln for ln in lines), r.stdout
