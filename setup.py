"""relloc_ros: ament_python package; also installs with pip (ROS from PyPI wheels via the ``ros`` extra).

Requirements here are compatible ranges; the exact versions the test suite runs with are
pinned in ``constraints.txt`` (``pip install -c constraints.txt -e .[ros,test]``, what
``scripts/run.sh`` does).
"""

import os
import re
import subprocess
import sys
from glob import glob

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py
from setuptools.command.develop import develop

PACKAGE = "relloc_ros"
#: The version, from its one home (relloc_ros/version.py).
_HERE = os.path.dirname(os.path.abspath(__file__))
with open(os.path.join(_HERE, PACKAGE, "version.py"), encoding="utf-8") as _f:
    VERSION = re.search(r'__version__ = "([^"]+)"', _f.read()).group(1)

INSTALL_REQUIRES = [
    "numpy>=2.0,<3",
    "scipy>=1.13,<2",
    "clarabel>=0.11,<1",
    "matplotlib>=3.8,<4",
    "pillow>=10,<14",  # the figures' PNG palette (relloc_ros/experiments/figures.py); matplotlib needs it too
    "rosbags>=0.11,<0.12",
    "tqdm>=4.60,<5",
    # compiled kernels (relloc_ros/kernels/ipm.py, fastlm.py, the Laplace probes); optional at run time:
    # without numba (or with RELLOC_ROS_NO_NUMBA=1) the numpy path runs
    "numba>=0.60,<1",
    "llvmlite>=0.43,<1",
]
EXTRAS = {
    # ROS 2 Jazzy from PyPI wheels; leave out in a workspace with ROS from apt.
    "ros": [
        "ros-jazzy-rclpy>=7.1,<8",
        "ros-jazzy-common-interfaces>=5.3,<6",
        "ros-jazzy-rmw-fastrtps-cpp>=8.4,<9",
    ],
    "test": [
        "pytest>=8,<10",
        "hypothesis>=6.100,<7",
        "ruff>=0.17,<0.18",
        "colcon-core>=0.21,<0.22",
        "colcon-ros>=0.5,<0.6",
        "colcon-python-setup-py>=0.2.9,<0.3",
        "colcon-bash>=0.5,<0.6",
        "catkin-pkg>=1.0,<2",
        # bag tests: reference MCAP reader / writer (the package itself reads and writes bags with rosbags)
        "mcap>=1.2,<2",
        "mcap-ros2-support>=0.5,<0.7",
        # benchmarks/bench_core.py: the cvxpy-rebuild baseline
        "cvxpy>=1.5,<2",
    ],
}



def _build_kernels(pythonpath: str) -> None:
    """Fill the per-user numba kernel cache (``python -m relloc_ros.kernels``), so the installed nodes start warm.

    Skipped with ``RELLOC_ROS_SKIP_KERNEL_BUILD=1``; a failure (no numba, no numpy in an isolated build
    environment) only prints a note: the package then compiles in the background at its first start.
    """
    if os.environ.get("RELLOC_ROS_SKIP_KERNEL_BUILD", "") not in ("", "0"):
        return
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([pythonpath, os.environ.get("PYTHONPATH", "")]))
    env.pop("RELLOC_ROS_BACKEND", None)
    proc = subprocess.run([sys.executable, "-m", "relloc_ros.kernels"], env=env, capture_output=True, text=True)
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    print(lines[-1] if lines else "relloc_ros kernels: not built", file=sys.stderr)


class BuildPyWithKernels(build_py):
    """``build_py``, then the kernel cache for the built sources (``colcon build``, ``pip install``)."""

    def run(self) -> None:
        """Build the modules, then compile their kernels."""
        super().run()
        _build_kernels(os.path.abspath(self.build_lib))


class DevelopWithKernels(develop):
    """``develop`` (``colcon build --symlink-install``), then the kernel cache for the source tree."""

    def run(self) -> None:
        """Link the sources, then compile their kernels."""
        super().run()
        _build_kernels(os.path.dirname(os.path.abspath(__file__)))


setup(
    name=PACKAGE,
    cmdclass={"build_py": BuildPyWithKernels, "develop": DevelopWithKernels},
    version=VERSION,
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/bags", sorted(glob("bags/*/*.mcap") + glob("bags/*/*.yaml"))),
        ("share/" + PACKAGE + "/config", sorted(glob("config/*.yaml"))),
    ],
    install_requires=INSTALL_REQUIRES,
    extras_require=EXTRAS,
    python_requires=">=3.10",
    zip_safe=True,
    maintainer="relloc_ros maintainers",
    maintainer_email="relloc@example.com",
    description="Relative pose of two UAVs from TOA/AOA: SDR estimators, CRLB, ROS 2 nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "estimator = relloc_ros.ros.estimator:main",
            "simulator = relloc_ros.ros.simulator:main",
            "demo = relloc_ros.ros.demo:main",
            "record = relloc_ros.ros.bag:record_main",
            "replay = relloc_ros.ros.bag:replay_main",
            "evaluate = relloc_ros.experiments.evaluate:main",
            "evaluate_odom = relloc_ros.experiments.evaluate_odom:main",
            "experiments = relloc_ros.experiments.figures:main",
            "demo_cli = relloc_ros.experiments.demo_cli:main",
            "swarm_estimator = relloc_ros.ros.swarm_estimator:main",
            "swarm_simulator = relloc_ros.ros.swarm_simulator:main",
            "swarm_demo = relloc_ros.ros.swarm_demo:main",
        ],
    },
)
