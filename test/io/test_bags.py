"""Recorded runs: bag reading/writing, the sample bags, offline evaluation, bad bags, record/replay over DDS.

Tests marked ``ros`` use DDS on loopback with a domain of their own (conftest);
the others need no ROS middleware.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window
from relloc_ros.estimation import pipeline
from relloc_ros.experiments import evaluate
from relloc_ros.io.bag_errors import BagError, BagTopicError, BagTypeError
from relloc_ros.io.bag_reader import BagReader, read_config
from relloc_ros.io.bag_writer import BagWriter, range_msg, string_msg, twist_msg, write_window_bag
from relloc_ros.io.topics import CONFIG_KEY, CONTRACT_TYPES, stamp_ns_of, typestore
from relloc_ros.sim.scenario import make_scenario, simulate

ROOT = Path(__file__).resolve().parents[2]
BAGS = ROOT / "bags"
SAMPLE_TOPICS = ("/range", "/bearing", "/uav1/twist", "/uav2/twist", "/ground_truth")
INPUTS = ["range", "bearing", "uav1/twist", "uav2/twist"]


def _config(sc, **kw) -> dict:
    return {"p1_initial_m": sc.p1_m[0].tolist(), "p2_initial_m": sc.p2_m[0].tolist(), **kw}


def _synthetic_bag(path: Path, name: str = "s2", seed: int = 1, storage: str = "mcap", **cfg) -> tuple:
    sc = make_scenario(name)
    w = simulate(sc, NoiseModel.from_db(-20), np.random.default_rng(seed))
    write_window_bag(path, w, sc.v1_mps, sc.v2_mps, sc.pose, _config(sc, **cfg), storage=storage)
    return sc, w


def _fields(msg) -> list[str]:
    return [k for k, f in msg.__dataclass_fields__.items() if not k.startswith("__") and "ClassVar" not in str(f.type)]


def _assert_same(a, b, where: str) -> int:
    """Compare a rosbags message with an mcap_ros2 decoded one, field by field; returns the leaves compared."""
    if hasattr(a, "__dataclass_fields__"):
        return sum(_assert_same(getattr(a, k), getattr(b, k), f"{where}.{k}") for k in _fields(a))
    if isinstance(a, list | tuple | np.ndarray) and not isinstance(a, str | bytes):
        assert len(a) == len(b), where
        return sum(_assert_same(x, y, f"{where}[{i}]") for i, (x, y) in enumerate(zip(a, b, strict=True)))
    if isinstance(a, float):
        assert (a == b) or (np.isnan(a) and np.isnan(b)), f"{where}: {a!r} != {b!r}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"
    return 1


def _to_dict(msg):
    if hasattr(msg, "__dataclass_fields__"):
        return {k: _to_dict(getattr(msg, k)) for k in _fields(msg)}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, list):
        return [_to_dict(x) for x in msg]
    return msg


def _write_with_mcap_ros2(src: Path, dst: Path) -> int:
    """Copy a bag into a bare .mcap written by mcap-ros2-support's writer (zstd chunks, its own CRCs)."""
    from mcap_ros2.writer import Writer

    n = 0
    with BagReader(src) as r, open(dst, "wb") as f:
        w = Writer(f)
        schemas = {t: w.register_msgdef(m, r.msgdef(t)) for t, m in r.topics.items()}
        for m in r.messages():
            w.write_message(m.topic, schemas[m.topic], _to_dict(m.msg), log_time=m.stamp_ns, publish_time=m.stamp_ns)
            n += 1
        w.finish()
    return n


def _rows(ev) -> np.ndarray:
    return np.array([[*r.pose.phi_rad, *r.pose.t_m] for r in ev.rows])


# ---------------------------------------------------------------- reading / writing
def test_writer_reader_roundtrip_and_config(tmp_path):
    sc, w = _synthetic_bag(tmp_path / "b", method="sdr_toa_aoa")
    with BagReader(tmp_path / "b") as r:
        assert r.topics == {t: CONTRACT_TYPES[t.lstrip("/")] for t in SAMPLE_TOPICS}
        assert r.counts == dict.fromkeys(SAMPLE_TOPICS, 50) and r.message_count == 250
        assert r.duration_ns == int(round(sc.stamps_s[-1] * 1e9))
        cfg = read_config(r)
        assert cfg["method"] == "sdr_toa_aoa" and np.allclose(cfg["p1_initial_m"], sc.p1_m[0])
        ranges = [m.msg.range for m in r.messages(["/range"])]
        stamps = [stamp_ns_of(m.msg.header) for m in r.messages(["/range"])]
        assert "float32 range" in r.msgdef("/range") and "MSG: std_msgs/Header" in r.msgdef("/range")
    np.testing.assert_allclose(ranges, w.d_m, rtol=1e-6)
    assert np.all(np.diff(stamps) == 200_000_000)
    with pytest.raises(BagTopicError, match="no topic"):
        with BagReader(tmp_path / "b") as r:
            list(r.messages(["/nope"]))


def test_writer_refuses_existing_path_and_aborts_on_error(tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "exists")
    with pytest.raises(RuntimeError):
        with BagWriter(tmp_path / "partial") as w:
            w.write("/range", 1, range_msg(1, 5.0))
            raise RuntimeError("boom")
    assert not (tmp_path / "partial").exists()
    with pytest.raises(BagTypeError, match="unknown message type"):
        with BagWriter(tmp_path / "t") as w:
            w.add_topic("/x", "no_pkg/msg/Nothing")


def test_header_stamp_from_cdr():
    from relloc_ros.ros.bag import header_stamp_ns

    data = typestore().serialize_cdr(range_msg(1_234_567_891_000_000_123, 3.0), "sensor_msgs/msg/Range")
    assert header_stamp_ns(bytes(data)) == 1_234_567_891_000_000_123
    assert header_stamp_ns(b"\x00\x01") is None


# ---------------------------------------------------------------- the sample bags
@pytest.mark.parametrize("name", ["s1", "s2", "s3", "s4"])
def test_sample_bags_small_complete_and_configured(name):
    bag = BAGS / name
    assert sum(f.stat().st_size for f in bag.iterdir()) < 1_000_000
    assert (bag / f"{name}.mcap").exists() and (bag / "metadata.yaml").exists()
    with BagReader(bag) as r:
        assert r.counts == dict.fromkeys(SAMPLE_TOPICS, 50)
        assert all(r.msgdef(t) for t in SAMPLE_TOPICS)
        cfg = read_config(r)
        truth = [m.msg for m in r.messages(["/ground_truth"])]
    sc = make_scenario(name)
    assert cfg["trajectory"] == name and cfg["noise_db"] == -20.0 and cfg["samples"] == 50
    np.testing.assert_allclose(cfg["p1_initial_m"], sc.p1_m[0])
    np.testing.assert_allclose(cfg["p2_initial_m"], sc.p2_m[0], atol=1e-12)
    p = truth[0].pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], sc.pose.t_m)


@pytest.mark.parametrize("name", ["s1", "s2", "s3", "s4"])
def test_sample_bags_decode_with_mcap_ros2_field_by_field(name):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = BAGS / name
    with BagReader(bag) as r:
        ours = list(r.messages())
    with open(bag / f"{name}.mcap", "rb") as f:
        theirs = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=True))
    assert len(theirs) == len(ours) == 250
    leaves = 0
    for m, (schema, channel, rec, decoded) in zip(ours, theirs, strict=True):
        assert (channel.topic, schema.name, rec.log_time) == (m.topic, m.msgtype, m.stamp_ns)
        assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
        leaves += _assert_same(m.msg, decoded, m.topic)
    assert leaves > 250 * 8


def test_evaluate_sample_bags_against_truth():
    for name in ("s2", "s3", "s4"):
        ev = evaluate.evaluate_bag(BAGS / name)
        assert ev.settings.method == "sdr_toa_aoa" and len(ev.rows) == 2 and ev.rejections == {}
        for r in ev.rows:
            assert r.confident, (name, r.status, r.message)
            assert r.err_t_m < 5 * r.sigma_t_m and r.err_rot_rad < 5 * r.sigma_rot_rad, (name, r)
    s1 = evaluate.evaluate_bag(BAGS / "s1")  # parallel straight tracks: unobservable by nature
    assert s1.rows and not any(r.confident for r in s1.rows)
    assert {r.status for r in s1.rows} <= {"unobservable", "ambiguous", "failed"}


# ---------------------------------------------------------------- evaluation
def test_evaluate_equals_the_core_on_the_same_samples(tmp_path):
    sc, w = _synthetic_bag(tmp_path / "b", method="sdr_toa_aoa", window_size=25)
    ev = evaluate.evaluate_bag(tmp_path / "b")
    noise = NoiseModel.from_db(-20)
    d32 = w.d_m.astype(np.float32).astype(float)  # sensor_msgs/Range carries float32
    assert len(ev.rows) == 2
    for k, row in enumerate(ev.rows):
        sl = slice(25 * k, 25 * k + 25)
        direct = pipeline.solve_window("sdr_toa_aoa", Window(sc.p1_m[sl], sc.p2_m[sl], d32[sl], w.u[sl]), noise)
        np.testing.assert_allclose(row.pose.R, direct.pose.R, atol=1e-6)
        np.testing.assert_allclose(row.pose.t_m, direct.pose.t_m, atol=1e-5)
        assert row.err_t_m == pytest.approx(np.linalg.norm(direct.pose.t_m - sc.pose.t_m), abs=1e-5)


def test_evaluate_cli_csv_and_overrides(tmp_path, capsys):
    _synthetic_bag(tmp_path / "b")
    out = tmp_path / "out" / "e.csv"
    assert evaluate.main([str(tmp_path / "b"), "--csv", str(out), "--window-size", "10", "--method", "sdr_toa"]) == 0
    text = capsys.readouterr().out
    assert "method sdr_toa, N = 10" in text and "RMS error" in text
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == list(evaluate.CSV_FIELDS) and len(lines) == 1 + 5
    assert evaluate.main([str(tmp_path / "b"), "--method", "nope"]) == 1
    assert "unknown method 'nope'" in capsys.readouterr().err


def test_evaluate_defaults_are_the_estimator_node_defaults():
    pytest.importorskip("rclpy")
    from relloc_ros.ros.params import ESTIMATOR_PARAMS

    node = {p.name: p.default for p in ESTIMATOR_PARAMS}
    for k, v in evaluate.DEFAULTS.items():
        assert node[k] == v, k


@pytest.mark.ros
def test_evaluate_builds_the_same_assembler_as_the_node(ros_context):
    from rclpy.parameter import Parameter

    from relloc_ros.ros.estimator import EstimatorNode

    params = {"method": "sdr_toa_aoa", "window_size": 12, "window_stride": 3, "p1_initial_m": [1.0, 2.0, 3.0],
              "p2_initial_m": [4.0, 5.0, 6.0], "sync_tolerance_s": 0.03, "match_timeout_s": 2.0,
              "max_waiting_ranges": 50, "bearing_unit_tolerance": 2e-3, "bearing_frame": "uav2"}  # fmt: skip
    est = EstimatorNode(
        "cmp", context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]
    )
    try:
        assert est.assembler.config == evaluate.settings_from(params, {}).assembler_config()
    finally:
        est.destroy_node()


def test_sqlite3_bags_dir_and_bare_db3(tmp_path):
    _synthetic_bag(tmp_path / "m", storage="mcap")
    _synthetic_bag(tmp_path / "q", storage="sqlite3")
    assert (tmp_path / "q" / "q.db3").exists()
    ref = _rows(evaluate.evaluate_bag(tmp_path / "m"))
    np.testing.assert_allclose(_rows(evaluate.evaluate_bag(tmp_path / "q")), ref, atol=1e-12)
    bare = tmp_path / "bare.db3"
    shutil.copy(tmp_path / "q" / "q.db3", bare)  # no metadata.yaml: the configuration must come from flags
    with BagReader(tmp_path / "m") as r:
        cfg = read_config(r)
    ev = evaluate.evaluate_bag(bare, {"p1_initial_m": cfg["p1_initial_m"], "p2_initial_m": cfg["p2_initial_m"]})
    np.testing.assert_allclose(_rows(ev), ref, atol=1e-12)


def test_bag_from_another_writer_is_read_and_estimated(tmp_path, capsys):
    dst = tmp_path / "other.mcap"
    assert _write_with_mcap_ros2(BAGS / "s3", dst) == 250
    with BagReader(dst) as r:  # zstd-compressed chunks with CRCs, no metadata.yaml
        assert r.counts == dict.fromkeys(SAMPLE_TOPICS, 50) and r.custom_data == {}
    from relloc_ros.ros.bag import plan_replay

    assert plan_replay(dst)[1] == 250
    with BagReader(BAGS / "s3") as r:
        cfg = read_config(r)
    ref = evaluate.evaluate_bag(BAGS / "s3")
    flags = ["--p1-initial-m", *map(str, cfg["p1_initial_m"]), "--p2-initial-m", *map(str, cfg["p2_initial_m"])]
    assert evaluate.main([str(dst), "--method", "sdr_toa_aoa", *flags, "--csv", str(tmp_path / "o.csv")]) == 0
    assert "2 windows, 2 confident" in capsys.readouterr().out
    got = np.loadtxt(tmp_path / "o.csv", delimiter=",", skiprows=1, usecols=range(6, 12))
    np.testing.assert_allclose(got, _rows(ref), atol=1e-6)
    assert evaluate.main([str(dst)]) == 1  # no initial positions in a foreign bag
    assert "carries no p1_initial_m" in capsys.readouterr().err


# ---------------------------------------------------------------- bad bags: clear error, exit 1, nothing written
def _truncated(tmp: Path) -> Path:
    _synthetic_bag(tmp / "b")
    f = tmp / "b" / "b.mcap"
    f.write_bytes(f.read_bytes()[: f.stat().st_size * 2 // 3])
    return tmp / "b"


def _truncated_bare(tmp: Path) -> Path:
    _synthetic_bag(tmp / "b")
    out = tmp / "cut.mcap"
    out.write_bytes((tmp / "b" / "b.mcap").read_bytes()[:5000])
    return out


def _flipped(tmp: Path) -> Path:
    _synthetic_bag(tmp / "b")
    f = tmp / "b" / "b.mcap"
    data = bytearray(f.read_bytes())
    data[len(data) // 3] ^= 0x5A
    f.write_bytes(bytes(data))
    return tmp / "b"


def _garbage(tmp: Path) -> Path:
    f = tmp / "junk.mcap"
    f.write_bytes(b"not an mcap file at all" * 10)
    return f


def _no_metadata(tmp: Path) -> Path:
    _synthetic_bag(tmp / "b")
    (tmp / "b" / "metadata.yaml").unlink()
    return tmp / "b"


def _missing_topics(tmp: Path) -> Path:
    with BagWriter(tmp / "b", custom_data={CONFIG_KEY: json.dumps({"p1_initial_m": [0, 0, 0]})}) as w:
        for k in range(10):
            w.write("/range", k, range_msg(k, 5.0 + k))
    return tmp / "b"


def _wrong_type(tmp: Path) -> Path:
    cfg = {"p1_initial_m": [0, 0, 0], "p2_initial_m": [0, 0, 0]}
    with BagWriter(tmp / "b", custom_data={CONFIG_KEY: json.dumps(cfg)}) as w:
        for k in range(10):
            w.write("/range", k, string_msg("5.0"))
            w.write("/uav1/twist", k, twist_msg(k, np.ones(3), "map"))
            w.write("/uav2/twist", k, twist_msg(k, np.ones(3), "uav2"))
    return tmp / "b"


BAD_BAGS = {
    "truncated": (_truncated, "truncated or corrupt"),
    "truncated_bare": (_truncated_bare, "truncated or corrupt"),
    "flipped_byte": (_flipped, "checksum"),
    "garbage": (_garbage, "magic"),
    "no_metadata": (_no_metadata, "no metadata.yaml"),
    "missing_topics": (_missing_topics, "lacks required topic"),
    "wrong_type": (_wrong_type, "has type 'std_msgs/msg/String', expected 'sensor_msgs/msg/Range'"),
}


@pytest.mark.parametrize("case", sorted(BAD_BAGS))
def test_bad_bag_evaluate_clear_error_and_nothing_written(case, tmp_path, capsys):
    make, phrase = BAD_BAGS[case]
    bag = make(tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    csv_path = tmp_path / "out.csv"
    assert evaluate.main([str(bag), "--csv", str(csv_path)]) == 1
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err.startswith("evaluate: error:") and phrase in cap.err, cap.err
    assert str(bag) in cap.err
    assert not csv_path.exists() and sorted(p.name for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize("case", sorted(BAD_BAGS))
def test_bad_bag_replay_clear_error_before_publishing(case, tmp_path, capsys):
    pytest.importorskip("rclpy")
    from relloc_ros.ros.bag import replay_main

    make, phrase = BAD_BAGS[case]
    bag = make(tmp_path)
    assert replay_main([str(bag), "--rate", "0"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("replay: error:") and phrase in err, err


def test_replay_topic_filter_must_exist(tmp_path, capsys):
    pytest.importorskip("rclpy")
    from relloc_ros.ros.bag import replay_main

    _synthetic_bag(tmp_path / "b")
    assert replay_main([str(tmp_path / "b"), "--topics", "range", "relative_pose"]) == 1
    assert "lacks required topic(s) ['/relative_pose']" in capsys.readouterr().err


def test_record_refuses_existing_output_and_bad_config(tmp_path, capsys, ros_domain_id):
    pytest.importorskip("rclpy")
    from relloc_ros.ros.bag import record_main

    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "keep.txt").write_text("x")
    assert record_main(["-o", str(tmp_path / "old"), "--duration", "0.1"]) == 1
    assert "exists already" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "old").iterdir()] == ["keep.txt"]
    assert record_main(["-o", str(tmp_path / "new"), "--config", "{not json", "--duration", "0.1"]) == 1
    assert "not JSON" in capsys.readouterr().err and not (tmp_path / "new").exists()
    assert record_main(["-o", str(tmp_path / "new"), "--topics", "nope"]) == 1
    assert "not a contract topic" in capsys.readouterr().err and not (tmp_path / "new").exists()


# ---------------------------------------------------------------- over DDS
def _sub_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.ros
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_record_subprocess_closes_bag_on_signal(signum, tmp_path, ros_context, spin_until):
    from geometry_msgs.msg import TwistStamped
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Range

    from relloc_ros.ros.conversions import qos_profile, range_msg, twist_msg

    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "relloc_ros.ros.bag", "record", "-o", str(out), "--config", '{"p1_initial_m": [1,2,3]}'],
        env=_sub_env(), cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        node = rclpy_node(ros_context, "feeder")
        qos = qos_profile("reliable", "keep_last", 100)
        p_range = node.create_publisher(Range, "range", qos)
        p_tw = node.create_publisher(TwistStamped, "uav1/twist", qos)
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        assert spin_until(ex, lambda: p_range.get_subscription_count() and p_tw.get_subscription_count(), 30.0)
        time.sleep(0.5)
        n = 40
        for k in range(n):
            p_range.publish(range_msg(1_000_000_000 + k, 10.0 + k, "uav1", 0.1, 500.0))
            p_tw.publish(twist_msg(1_000_000_000 + k, [k, 0.0, 0.0], "map"))
        from rclpy.duration import Duration

        assert p_range.wait_for_all_acked(Duration(seconds=5)) and p_tw.wait_for_all_acked(Duration(seconds=5))
        time.sleep(0.5)
        proc.send_signal(signum)
        assert proc.wait(timeout=20) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    with BagReader(out) as r:
        assert r.counts["/range"] == n and r.counts["/uav1/twist"] == n
        assert [m.msg.range for m in r.messages(["/range"])] == [10.0 + k for k in range(n)]
        assert read_config(r) == {"p1_initial_m": [1, 2, 3]}
        assert r.verify() == 2 * n


def rclpy_node(ctx, name: str, **kw):
    from rclpy.node import Node

    return Node(name, context=ctx, **kw)


def _estimator(ctx, ns: str, cfg: dict, name: str = "est"):
    from rclpy.parameter import Parameter

    from relloc_ros.ros.estimator import EstimatorNode

    params = {
        "method": "sdr_toa_aoa", "window_size": 25, "p1_initial_m": cfg["p1_initial_m"],
        "p2_initial_m": cfg["p2_initial_m"], "qos_reliability": "reliable", "qos_history": "keep_all",
    }  # fmt: skip
    return EstimatorNode(
        name, context=ctx, namespace=ns, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]
    )


class _Spinner:
    """Spin an executor in a thread (the replay publishes from the test thread)."""

    def __init__(self, ex):
        self.ex, self.stop = ex, False
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self.stop:
            self.ex.spin_once(timeout_sec=0.02)

    def join(self):
        self.stop = True
        self.t.join(5)


def _poses(msgs) -> np.ndarray:
    from relloc_ros.ros.conversions import pose_from_msg

    return np.array([[*pose_from_msg(m.pose.pose).phi_rad, *pose_from_msg(m.pose.pose).t_m] for m in msgs])


@pytest.mark.ros
def test_simulator_record_replay_estimator_equals_live_run(tmp_path, ros_context, spin_until):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from relloc_ros.ros.bag import Recorder, Replayer, plan_replay
    from relloc_ros.ros.simulator import SimulatorNode

    ns = "/bagtest"
    sc = make_scenario("s2")
    cfg = _config(sc)
    sim_params = {"trajectory": "s2", "samples": 50, "speedup": 10.0, "seed": 7, "start_stamp_ns": 10**18}
    rec = Recorder(tmp_path / "live", config=json.dumps(cfg), log_time="header", context=ros_context, namespace=ns)
    est = _estimator(ros_context, ns, cfg)
    sim = SimulatorNode(
        "sim",
        context=ros_context,
        namespace=ns,
        parameter_overrides=[Parameter(k, value=v) for k, v in sim_params.items()],
    )
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    ex.add_node(est)

    def matched() -> bool:
        subs = all(p.get_subscription_count() >= (1 if k == "truth" else 2) for k, p in sim._pubs.items())
        return subs and est._pose_pub.get_subscription_count() >= 1

    assert spin_until(ex, matched, 30.0)
    time.sleep(0.3)
    ex.add_node(sim)
    assert spin_until(ex, lambda: sim.done and rec.counts[f"{ns}/relative_pose"] >= 2, 60.0)
    ex.remove_node(sim)
    bag = rec.close()
    with BagReader(bag) as r:
        live = [m.msg for m in r.messages([f"{ns}/relative_pose"])]
        assert all(r.counts[f"{ns}/{t}"] == 50 for t in INPUTS)

    # offline evaluation on the recorded bag = the live estimator's output
    ev = evaluate.evaluate_bag(bag, {"namespace": ns, "method": "sdr_toa_aoa"})
    live_rows = np.array([[*r.pose.phi_rad, *r.pose.t_m] for r in ev.rows])
    assert len(live) == 2 and all(r.confident for r in ev.rows)
    assert [stamp_ns_of(m.header) for m in live] == [r.last_stamp_ns for r in ev.rows]

    # replay (inputs only, as fast as possible) into a fresh estimator
    est2 = _estimator(ros_context, ns, cfg, "est2")
    got: list = []
    sink = rclpy_node(ros_context, "sink", namespace=ns)
    sink.create_subscription(PoseWithCovarianceStamped, "relative_pose", got.append, 10)
    ex2 = SingleThreadedExecutor(context=ros_context)
    ex2.add_node(est2)
    ex2.add_node(sink)
    topics, count = plan_replay(bag, INPUTS, ns)
    assert count == 200
    rep = Replayer(bag, topics, rate=0.0, context=ros_context, namespace=ns)
    spinner = _Spinner(ex2)
    try:
        rep.wait_for_subscribers(2, 20.0)  # est (idle now) and est2
        time.sleep(0.3)
        assert rep.play() == 200 and rep.wait_acked(10.0)
        deadline = time.monotonic() + 30
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        spinner.join()
    assert len(got) == 2 and est2.assembler.rejections == {}
    np.testing.assert_array_equal(_poses(got), _poses(live))
    np.testing.assert_array_equal([m.pose.covariance for m in got], [m.pose.covariance for m in live])
    np.testing.assert_allclose(live_rows, _poses(live), atol=1e-9)
    for n in (rep, est2, sink, rec, est, sim):
        n.destroy_node()


@pytest.mark.ros
def test_replay_cli_foreign_bag_rate0_loop_into_estimator(tmp_path, ros_context, spin_until):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor

    dst = tmp_path / "other.mcap"
    _write_with_mcap_ros2(BAGS / "s4", dst)
    with BagReader(BAGS / "s4") as r:
        cfg = read_config(r)
    ref = evaluate.evaluate_bag(BAGS / "s4")
    est = _estimator(ros_context, "/", cfg)
    got: list = []
    sink = rclpy_node(ros_context, "sink")
    sink.create_subscription(PoseWithCovarianceStamped, "relative_pose", got.append, 10)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(est)
    ex.add_node(sink)
    proc = subprocess.Popen(
        [sys.executable, "-m", "relloc_ros.ros.bag", "replay", str(dst), "--rate", "0", "--loop", "2",
         "--topics", *INPUTS, "--wait-timeout", "30"],
        env=_sub_env(), cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert spin_until(
            ex, lambda: proc.poll() is not None and len(got) >= 2 and est.assembler.received["range"] >= 100, 60.0
        )
        assert proc.wait(timeout=10) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert est.assembler.received == dict.fromkeys(["range", "bearing", "twist1", "twist2"], 100)  # 2 loops, no loss
    assert (
        est.assembler.rejections.get("duplicate_stamp", 0) + est.assembler.rejections.get("out_of_order_stamp", 0)
        == 200
    )
    np.testing.assert_allclose(_poses(got), _rows(ref), atol=1e-9)
    est.destroy_node()
    sink.destroy_node()


def test_evaluate_ros_params_for_the_estimator(capsys):
    assert evaluate.main([str(BAGS / "s2"), "--ros-params", "--window-size", "10"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("--ros-args ") and "-p method:=sdr_toa_aoa" in out and "-p window_size:=10" in out
    assert "-p p1_initial_m:=[15.0,42.10367746201974,47.72789228047704]" in out
