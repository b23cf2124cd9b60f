"""Regenerate the sample bags ``bags/s1`` .. ``bags/s4``: simulator -> DDS -> record, one run per trajectory.

    python scripts/make_bags.py                 # all four, into bags/
    python scripts/make_bags.py --only s2 --out /tmp/bags

Each run starts ``record`` (``python -m relloc_ros.ros.bag record``) and then the
``simulator`` node as separate processes on a private ROS domain (loopback
only), 50 samples at 5 Hz stamps, -20 dB, eta 0.3, published 10x faster than
real time; when the simulator has exited, the recorder gets SIGINT and closes
the bag. Log times are the header stamps (``--log-time header``), so a bag
replays at the true 5 Hz and its content does not depend on the machine's speed.
The run configuration (the estimator's parameter names: initial positions,
noise model, suggested method and window; plus trajectory, seed, truth) is
stored as JSON in ``metadata.yaml`` ``custom_data['relloc.config']``.
A bag that does not hold exactly 50 messages per topic is an error (exit 1).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relloc_ros.io.bag_errors import BagError  # noqa: E402
from relloc_ros.io.bag_reader import BagReader  # noqa: E402
from relloc_ros.sim.scenario import DEFAULT_PHI_RAD, make_scenario  # noqa: E402

TOPICS = ("range", "bearing", "uav1/twist", "uav2/twist", "ground_truth")
SEEDS = {"s1": 11, "s2": 12, "s3": 13, "s4": 14}
SAMPLES, RATE_HZ, NOISE_DB, ETA, SPEEDUP = 50, 5.0, -20.0, 0.3, 10.0
START_STAMP_NS = 1_750_000_000 * 1_000_000_000


def run_config(trajectory: str, seed: int) -> dict:
    """The JSON run configuration stored in the bag."""
    sc = make_scenario(trajectory, n_samples=SAMPLES, rate_hz=RATE_HZ)
    return {
        "p1_initial_m": sc.p1_m[0].tolist(),
        "p2_initial_m": sc.p2_m[0].tolist(),
        "method": "sdr_toa_aoa",
        "window_size": 25,
        "noise_db": NOISE_DB,
        "mu": 0.0,
        "d_ref_m": 1.0,
        "eta": ETA,
        "trajectory": trajectory,
        "seed": seed,
        "samples": SAMPLES,
        "rate_hz": RATE_HZ,
        "truth_phi_rad": [float(x) for x in DEFAULT_PHI_RAD],
        "truth_t_m": sc.pose.t_m.tolist(),
        "start_stamp_ns": START_STAMP_NS,
        "generator": "scripts/make_bags.py (simulator -> record)",
    }


def _env(log_dir: str) -> dict:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 100))
    env["ROS_LOG_DIR"] = log_dir
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def record_one(trajectory: str, out_dir: Path, timeout_s: float = 60.0) -> Path:
    """Record one trajectory into ``out_dir/<trajectory>`` (replaced); returns the bag path.

    Raises:
        RuntimeError: a process failed, or the bag does not hold SAMPLES messages per topic.
    """
    seed = SEEDS[trajectory]
    cfg = run_config(trajectory, seed)
    tmp = Path(tempfile.mkdtemp(prefix=f"relloc_bag_{trajectory}_"))
    bag = tmp / trajectory
    env = _env(str(tmp / "log"))
    rec = subprocess.Popen(
        [sys.executable, "-m", "relloc_ros.ros.bag", "record", "-o", str(bag), "--config", json.dumps(cfg),
         "--log-time", "header", "--topics", *TOPICS],
        env=env, cwd=ROOT,
    )  # fmt: skip
    try:
        params = {
            "trajectory": trajectory, "samples": SAMPLES, "rate_hz": RATE_HZ, "speedup": SPEEDUP,
            "noise_db": NOISE_DB, "eta": ETA, "seed": seed, "start_stamp_ns": START_STAMP_NS,
            "wait_for_subscribers": 1,
        }  # fmt: skip
        ros_args = [x for k, v in params.items() for x in ("-p", f"{k}:={v}")]
        sim = subprocess.run(
            [sys.executable, "-m", "relloc_ros.ros.simulator", "--ros-args", *ros_args],
            env=env, cwd=ROOT, timeout=timeout_s,
        )  # fmt: skip
        if sim.returncode != 0:
            raise RuntimeError(f"simulator for {trajectory} exited with {sim.returncode}")
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
        rc = rec.wait(timeout=30)
    if rc != 0:
        raise RuntimeError(f"record for {trajectory} exited with {rc}")
    with BagReader(bag) as r:
        counts = r.counts
        r.verify()
    bad = {t: c for t, c in counts.items() if c != SAMPLES}
    if bad or len(counts) != len(TOPICS):
        raise RuntimeError(f"bag {bag} has counts {counts}; expected {SAMPLES} on each of {TOPICS}")
    dest = out_dir / trajectory
    if dest.exists():
        shutil.rmtree(dest)
    out_dir.mkdir(parents=True, exist_ok=True)
    shutil.move(str(bag), str(dest))
    # rosbag2 names the storage file after the directory; it was recorded as <tmp>/<trajectory>, so it matches.
    shutil.rmtree(tmp, ignore_errors=True)
    return dest


def main(argv: list[str] | None = None) -> int:
    """Regenerate the bags; prints each bag's size and message counts."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bags")
    ap.add_argument("--only", nargs="+", choices=sorted(SEEDS), default=sorted(SEEDS))
    a = ap.parse_args(argv)
    for trajectory in a.only:
        try:
            bag = record_one(trajectory, a.out)
        except (RuntimeError, subprocess.TimeoutExpired, BagError) as err:
            print(f"make_bags: error: {err}", file=sys.stderr)
            return 1
        size = sum(f.stat().st_size for f in bag.iterdir())
        print(f"{bag}: {size / 1024:.1f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
