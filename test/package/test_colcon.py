"""``colcon build`` of a copy of the package in a tmp workspace: ament_python type, executables, ament index."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ("package.xml", "setup.py", "setup.cfg", "resource", "relloc_ros", "bags", "config")
EXECUTABLES = ("estimator", "simulator", "demo", "record", "replay", "evaluate", "evaluate_odom", "experiments",
               "swarm_estimator", "swarm_simulator", "swarm_demo")


def _colcon() -> str | None:
    here = Path(sys.executable).parent / "colcon"
    return str(here) if here.exists() else shutil.which("colcon")


pytestmark = pytest.mark.skipif(
    _colcon() is None or importlib.util.find_spec("colcon_ros") is None,
    reason="colcon-core / colcon-ros not installed (pip install colcon-core colcon-ros colcon-python-setup-py)",
)


def _copy_package(src_dir: Path) -> None:
    dst = src_dir / "relloc_ros"
    dst.mkdir(parents=True)
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, dst / name, symlinks=False, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        elif p.exists():
            shutil.copy2(p, dst / name)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("colcon_ws")
    _copy_package(ws / "src")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = subprocess.run(
        [_colcon(), "--log-base", str(ws / "log"), "build", "--base-paths", "src"],
        cwd=ws, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws


def test_package_is_identified_as_ament_python(workspace):
    code = (
        "from colcon_core.package_identification import identify, get_package_identification_extensions\n"
        "import catkin_pkg.package\n"
        "catkin_pkg.package.parse_package('src/relloc_ros/package.xml')\n"
        "d = identify(get_package_identification_extensions(), 'src/relloc_ros')\n"
        "print(d.type, d.name)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=workspace, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ros.ament_python", "relloc_ros"]


def test_executables_installed_where_ros2_run_looks(workspace):
    lib = workspace / "install" / "relloc_ros" / "lib" / "relloc_ros"
    for exe in EXECUTABLES:
        assert (lib / exe).is_file() and os.access(lib / exe, os.X_OK), f"missing {lib / exe}"


def test_ament_index_resolves_the_prefix(workspace):
    prefix = workspace / "install" / "relloc_ros"
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    code = (
        "from ament_index_python.packages import get_package_prefix, get_package_share_directory\n"
        "print(get_package_prefix('relloc_ros')); print(get_package_share_directory('relloc_ros'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(prefix), str(prefix / "share" / "relloc_ros")]
    assert (prefix / "share" / "relloc_ros" / "package.xml").is_file()
    assert (prefix / "share" / "relloc_ros" / "config" / "estimator.yaml").is_file()


@pytest.mark.ros
def test_installed_demo_runs(workspace, ros_domain_id, tmp_path):
    """The installed ``demo`` executable (what ``ros2 run relloc_ros demo`` starts) estimates and exits 0."""
    prefix = workspace / "install" / "relloc_ros"
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env = dict(
        os.environ,
        AMENT_PREFIX_PATH=f"{prefix}{os.pathsep}{sys.prefix}",
        PYTHONPATH=str(site),
        ROS_DOMAIN_ID=str(ros_domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
    )
    env.pop("RELLOC_ROS_BACKEND", None)  # the installed node as a user starts it: back end "auto"
    code = "import relloc_ros; print(relloc_ros.__file__)"
    where = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True)
    assert where.stdout.strip().startswith(str(site)), where.stdout + where.stderr
    # The fresh install compiles the numba kernels cold before the first window is solved (~30 s on an idle
    # 2-core machine, about a minute under load): the demo gets a generous deadline.
    out = subprocess.run(
        [str(prefix / "lib" / "relloc_ros" / "demo"), "--windows", "1", "--speedup", "20", "--timeout", "180"],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "window 1" in out.stdout and "error" in out.stdout
