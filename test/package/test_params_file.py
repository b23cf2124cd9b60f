"""config/estimator.yaml: every estimator parameter with its default, and ``--params-file`` reaches the node."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
rclpy = pytest.importorskip("rclpy")

from rclpy.context import Context  # noqa: E402
from rclpy.exceptions import InvalidParameterValueException  # noqa: E402

from relloc_ros.ros.estimator import EstimatorNode  # noqa: E402
from relloc_ros.ros.params import ESTIMATOR_PARAMS  # noqa: E402

PARAMS_FILE = Path(__file__).resolve().parents[2] / "config" / "estimator.yaml"
NODE_KEY = "/**/relloc_estimator"
_NAMESPACES = (f"/params_file_{k}" for k in itertools.count())

#: Values that differ from every default (one per kind: string, int, float, float array, bool, frame id).
CHANGED = {
    "method": "sdr_toa_aoa",
    "window_size": 37,
    "noise_db": -30.0,
    "p1_initial_m": [1.5, -2.5, 3.25],
    "refine": False,
    "bearing_frame": "uav2",
}


def _file_params(path: Path) -> dict[str, object]:
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == [NODE_KEY]
    return doc[NODE_KEY]["ros__parameters"]


def _write_copy(tmp_path: Path, **changes: object) -> Path:
    """A copy of config/estimator.yaml with ``changes`` applied (same keys, same layout otherwise)."""
    doc = yaml.safe_load(PARAMS_FILE.read_text())
    doc[NODE_KEY]["ros__parameters"].update(changes)
    out = tmp_path / "estimator.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _start(params_file: Path, domain_id: int, namespace: str):
    """rclpy initialised with ``--ros-args --params-file`` (as ``ros2 run`` passes it) and an EstimatorNode in it."""
    ctx = Context()
    rclpy.init(args=["estimator", "--ros-args", "--params-file", str(params_file)], context=ctx, domain_id=domain_id)
    try:
        return ctx, EstimatorNode(context=ctx, namespace=namespace)
    except BaseException:
        ctx.try_shutdown()
        raise


def test_file_lists_every_parameter_with_its_default_and_type():
    params = _file_params(PARAMS_FILE)
    assert list(params) == [s.name for s in ESTIMATOR_PARAMS]
    for spec in ESTIMATOR_PARAMS:
        value = params[spec.name]
        assert value == spec.default, spec.name
        assert type(value) is type(spec.default), f"{spec.name}: {type(value).__name__} in the file"
        if isinstance(value, list):
            assert [type(x) for x in value] == [type(x) for x in spec.default], spec.name


def test_changed_values_must_differ_from_the_defaults():
    defaults = {s.name: s.default for s in ESTIMATOR_PARAMS}
    for name, value in CHANGED.items():
        assert value != defaults[name] and type(value) is type(defaults[name]), name


@pytest.mark.ros
@pytest.mark.parametrize("namespace", ["", "ns"])
def test_estimator_takes_the_params_file(tmp_path, ros_domain_id, namespace):
    path = _write_copy(tmp_path, **CHANGED)
    ctx, node = _start(path, ros_domain_id, next(_NAMESPACES) if namespace else "/")
    try:
        for name, value in CHANGED.items():
            assert node.get_parameter(name).value == value, name
        untouched = {s.name: s.default for s in ESTIMATOR_PARAMS if s.name not in CHANGED}
        for name, value in untouched.items():
            assert node.get_parameter(name).value == value, name
        cfg = node.assembler.config
        assert cfg.window_size == CHANGED["window_size"]
        assert list(cfg.p1_initial_m) == CHANGED["p1_initial_m"]
        assert cfg.need_bearing  # sdr_toa_aoa from the file
        assert cfg.expected_bearing_frame == "uav2"
    finally:
        node.destroy_node()
        ctx.try_shutdown()


@pytest.mark.ros
def test_a_refused_value_in_the_file_stops_the_node(tmp_path, ros_domain_id):
    path = _write_copy(tmp_path, window_size=3)
    with pytest.raises(InvalidParameterValueException, match="window_size.*>= 6"):
        _start(path, ros_domain_id, "/")
