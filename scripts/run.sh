#!/usr/bin/env bash
# One entry point that does all set-up on a fresh machine, then runs a job.
#   bash scripts/run.sh demo   # the demo on the embedded default scenario
#   bash scripts/run.sh test   # ruff + the test suite
#   bash scripts/run.sh bench  # the benchmarks (prints figures)
#   bash scripts/run.sh exec CMD...  # any command inside the prepared venv
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
venv=${RELLOC_VENV:-$here/.venv}
stamp="$venv/.relloc_installed"
if [ ! -x "$venv/bin/python" ] || [ "$here/setup.py" -nt "$stamp" ]; then
  echo "[run.sh] preparing $venv (pinned versions from setup.py)" >&2
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip 'setuptools<80' wheel
  "$venv/bin/python" -m pip install -q -e "$here[ros,test]"
  # compile the numba kernels once into the per-user cache (python -m relloc_ros.kernels --status)
  "$venv/bin/python" -m relloc_ros.kernels >&2
  touch "$stamp"
fi
# DDS stays on this machine; a per-run domain unless the caller chose one.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}
export ROS_LOG_DIR=${ROS_LOG_DIR:-$here/.cache/ros_log}
export AMENT_PREFIX_PATH=${AMENT_PREFIX_PATH:-$venv}
export PATH="$venv/bin:$PATH"
job=${1:-demo}
[ $# -gt 0 ] && shift
cd "$here"
case "$job" in
  demo)
    if [ -f relloc_ros/ros/demo.py ]; then exec python -m relloc_ros.ros.demo "$@"; fi
    exec python -m relloc_ros.experiments.demo_cli "$@" ;;
  test)
    # the suite on both back ends: compiled kernels, then the numpy reference path
    ruff check relloc_ros test benchmarks scripts
    echo "[run.sh] tests, compiled kernels (RELLOC_ROS_BACKEND=numba)" >&2
    RELLOC_ROS_BACKEND=numba python -m pytest -q "$@"
    echo "[run.sh] tests, numpy path (RELLOC_ROS_NO_NUMBA=1)" >&2
    RELLOC_ROS_NO_NUMBA=1 exec python -m pytest -q "$@" ;;
  bench)
    for b in benchmarks/bench_*.py; do echo "== $b"; python "$b" "$@"; done ;;
  exec)
    exec "$@" ;;
  *)
    echo "usage: bash scripts/run.sh {demo|test|bench|exec CMD...}" >&2; exit 2 ;;
esac
