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
if [ ! -x "$venv/bin/python" ] || [ "$here/setup.py" -nt "$stamp" ] || [ "$here/constraints.txt" -nt "$stamp" ]; then
  echo "[run.sh] preparing $venv (versions pinned in constraints.txt)" >&2
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip 'setuptools<80' wheel
  "$venv/bin/python" -m pip install -q -c "$here/constraints.txt" -e "$here[ros,test]"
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
    # the suite on both back ends: the compiled kernels and the numpy reference path
    ruff check relloc_ros test benchmarks scripts
    if [ "$(nproc)" -lt 2 ]; then  # one usable CPU: one after the other
      echo "[run.sh] tests, compiled kernels (RELLOC_ROS_BACKEND=numba)" >&2
      RELLOC_ROS_BACKEND=numba python -m pytest -q "$@"
      echo "[run.sh] tests, numpy path (RELLOC_ROS_NO_NUMBA=1)" >&2
      RELLOC_ROS_NO_NUMBA=1 exec python -m pytest -q "$@"
    fi
    # two CPUs or more: both runs side by side (each is one pytest process; every DDS test claims a ROS domain
    # of its own, test/conftest.py), each run's output printed when it ends
    echo "[run.sh] tests on both back ends side by side: compiled kernels (RELLOC_ROS_BACKEND=numba)" \
         "and the numpy path (RELLOC_ROS_NO_NUMBA=1)" >&2
    logs=$(mktemp -d)
    RELLOC_ROS_BACKEND=numba python -m pytest -q "$@" > "$logs/numba" 2>&1 & pid_numba=$!
    RELLOC_ROS_NO_NUMBA=1 python -m pytest -q -p no:cacheprovider "$@" > "$logs/numpy" 2>&1 & pid_numpy=$!
    trap 'kill $pid_numba $pid_numpy 2>/dev/null; rm -rf "$logs"' INT TERM
    rc_numba=0; wait $pid_numba || rc_numba=$?
    echo "[run.sh] tests, compiled kernels (RELLOC_ROS_BACKEND=numba): exit $rc_numba" >&2; cat "$logs/numba"
    rc_numpy=0; wait $pid_numpy || rc_numpy=$?
    echo "[run.sh] tests, numpy path (RELLOC_ROS_NO_NUMBA=1): exit $rc_numpy" >&2; cat "$logs/numpy"
    rm -rf "$logs"
    [ "$rc_numba" -eq 0 ] && [ "$rc_numpy" -eq 0 ] ;;
  bench)
    for b in benchmarks/bench_*.py; do echo "== $b"; python "$b" "$@"; done ;;
  exec)
    exec "$@" ;;
  *)
    echo "usage: bash scripts/run.sh {demo|test|bench|exec CMD...}" >&2; exit 2 ;;
esac
