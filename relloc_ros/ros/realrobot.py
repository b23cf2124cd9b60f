"""The estimator node's real-robot inputs and outputs: odometry topics, the 4-DoF mode, the fused track.

With ``motion_source:=odom`` the node subscribes ``uav1/odom`` and ``uav2/odom`` (nav_msgs/Odometry,
remappable) instead of the twists and takes each UAV's position and attitude from the pose (no
integration) through :class:`relloc_ros.io.odometry.OdomAssembler`. With ``dof:=4`` windows are solved by
:func:`relloc_ros.estimation.dof4.solve_window_4dof` (with ``odom_calibrate`` under the odometry calibration
learnt across windows, :mod:`relloc_ros.estimation.odom_calib`). With odometry and 4 DoF the node also keeps a
:class:`relloc_ros.estimation.track.FusedTrack` of the confident windows and publishes it on ``relative_pose_fused``,
and, on every ``uav2/odom`` message once the track exists, ``peer_pose``: UAV 2's current pose in UAV 1's
odometry frame (PoseWithCovarianceStamped, the fused transform predicted to the message's stamp and
composed with its pose). Output ``frame_id``: UAV 1's odometry ``header.frame_id`` (``global_frame``
until one arrived).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, Vector3Stamped
from nav_msgs.msg import Odometry

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import matrix_xyzw
from relloc_ros.core.types import NS_PER_S
from relloc_ros.estimation.dof4 import Dof4Config, Solution4
from relloc_ros.estimation.odom_calib import OdomCalibConfig, OdomCalibration, solve_window_calibrated
from relloc_ros.estimation.pipeline import WindowResult
from relloc_ros.estimation.track import FusedTrack, TrackConfig, peer_pose
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel
from relloc_ros.ros.conversions import (
    ParamSpec,
    in_range,
    int_at_least,
    is_bool,
    one_of,
    pose_with_covariance_msg,
    stamp_to_ns,
    vec3,
)

__all__ = ["REALROBOT_PARAMS", "RealRobotIO", "calibration_from_params", "dof4_config_from_params",
           "odom_hygiene_from_params",
           "track_config_from_params"]


def _dof(v: object) -> str | None:
    return None if v in (4, 6) and isinstance(v, int) else f"{v!r} must be 4 or 6"


def _nan_or_range(v: object) -> str | None:
    return None if isinstance(v, float) and (np.isnan(v) or abs(v) < 1e3) else f"{v!r} must be a float (nan = free)"


REALROBOT_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("motion_source", "twist", "UAV motion input: twist (uav1/twist, uav2/twist, dead reckoned) or odom "
              "(uav1/odom, uav2/odom nav_msgs/Odometry poses)", one_of(("twist", "odom"))),
    ParamSpec("dof", 6, "6 (full rotation) or 4 (gravity-aligned: yaw about the common z-axis and t)", _dof),
    ParamSpec("range_bias", False, "4-DoF: estimate a constant range bias with the pose", is_bool),
    ParamSpec("bias_prior_std_m", 0.2, "4-DoF: prior std of the range bias about 0 (m); 0 = no prior",
              in_range(0.0)),
    ParamSpec("tz_prior_m", 0.0, "4-DoF: prior mean of the height offset tz between the odometry frames (m); "
              "nan = tz free (needs 3-D motion)", _nan_or_range),
    ParamSpec("tz_prior_std_m", 0.05, "4-DoF: prior std of tz (m)", in_range(0.0, lo_open=True)),
    ParamSpec("lever1_m", [0.0, 0.0, 0.0], "UAV 1's antenna in its body axes (m); needs motion_source odom", vec3()),
    ParamSpec("lever2_m", [0.0, 0.0, 0.0], "UAV 2's antenna in its body axes (m); needs motion_source odom", vec3()),
    ParamSpec("odom_scale_error", 0.1, "odometry model: std of the distance scale error per window", in_range(0.0)),
    ParamSpec("odom_scale_mean", 0.0, "odometry model: prior mean of the scale error (-0.09 = over-reads 10 %)",
              in_range(-0.5, 0.5)),
    ParamSpec("odom_heading_drift_rad_per_s", 0.007, "odometry model: std of the heading drift rate (rad/s)",
              in_range(0.0)),
    ParamSpec("odom_floor_std_m", 0.02, "odometry model: independent per-sample position std (m)", in_range(0.0)),
    ParamSpec("odom_walk_std_m_per_sqrt_s", 0.02,
              "odometry model: residual position random walk per UAV (m/sqrt(s)); widens the covariance",
              in_range(0.0)),
    ParamSpec("odom_max_speed_mps", 0.0, "odometry model: platform top speed (m/s); faster odometry steps are "
              "glitches that widen the covariance (0 = no limit)", in_range(0.0)),
    ParamSpec("odom_model", True, "4-DoF: estimate and marginalise the odometry scale / drift errors (when the "
              "odometry messages carry no covariance)", is_bool),
    ParamSpec("odom_calibrate", False, "4-DoF with odom and the odometry model: learn each UAV's persistent "
              "odometry scale error across windows and solve the next window under it", is_bool),
    ParamSpec("odom_scale_window_std", 0.05, "odometry calibration: std of a window's scale error about the "
              "persistent one (below odom_scale_error)", in_range(0.0, lo_open=True)),
    ParamSpec("dof4_bearings", False, "4-DoF with odom: use bearings (subscribes bearing, geometry_msgs/"
              "Vector3Stamped)", is_bool),
    ParamSpec("bearing_frame_mode", "peer", "who measures the bearing: peer (UAV 2, unit vector UAV 1 -> UAV 2 in "
              "UAV 2's odometry axes) or observer (UAV 1, in its body axes)", one_of(("peer", "observer"))),
    ParamSpec("aoa_fov_deg", 360.0, "full AoA field of view about the measuring body's x axis (deg); bearings "
              "outside are dropped", in_range(0.0, 360.0, lo_open=True)),
    ParamSpec("odom_sync_tolerance_s", 0.06, "max distance from a range's stamp to the nearer odometry pose (s)",
              in_range(0.0, 10.0)),
    ParamSpec("odom_max_gap_s", 1.0, "a gap beyond this (s) between two odometry poses of a UAV breaks its track (no "
              "window spans it); a stamp this far behind its stream's last one is a clock reset",
              in_range(0.0, 3600.0, lo_open=True)),
    ParamSpec("odom_jump_tolerance_m", 0.5, "an odometry pose farther than max_speed_mps * dt + this (m) from the "
              "previous one is a pose jump: rejected, or a track break when the next pose continues from it",
              in_range(0.0)),
    ParamSpec("odom_max_rate_rad_s", 30.0, "an odometry pose turned more than this (rad/s) * dt + 0.05 rad from the "
              "previous one is a pose jump (as odom_jump_tolerance_m)", in_range(0.0, lo_open=True)),
    ParamSpec("track_yaw_rate_std_rad", 0.015, "fused track: heading drift of each odometry (rad/sqrt(s))",
              in_range(0.0)),
    ParamSpec("track_t_rate_std_m", 0.02, "fused track: position drift (m/sqrt(s))", in_range(0.0)),
    ParamSpec("track_reset_after", 3, "fused track: consecutive gated windows that restart it", int_at_least(1)),
)


def dof4_config_from_params(p: Mapping[str, object]) -> Dof4Config:
    """The 4-DoF model options from the node's parameter names (shared with the offline evaluation)."""
    tz = float(p["tz_prior_m"])
    bstd = float(p["bias_prior_std_m"])
    model = OdomErrorModel(float(p["odom_scale_error"]), float(p["odom_heading_drift_rad_per_s"]),
                           float(p["odom_floor_std_m"]), float(p["odom_scale_mean"]),
                           float(p["odom_walk_std_m_per_sqrt_s"]), float(p["odom_max_speed_mps"]))
    return Dof4Config(bias=bool(p["range_bias"]), bias_prior_std_m=bstd if bstd > 0 else None,
                      tz_prior_m=None if np.isnan(tz) else tz, tz_prior_std_m=float(p["tz_prior_std_m"]),
                      lever1_m=tuple(float(x) for x in p["lever1_m"]), lever2_m=tuple(float(x) for x in p["lever2_m"]),
                      odom_model=model if bool(p["odom_model"]) and p["motion_source"] == "odom" else None,
                      bearings=bool(p["dof4_bearings"]), bearing_frame_mode=str(p["bearing_frame_mode"]),
                      aoa_fov_rad=float(np.radians(float(p["aoa_fov_deg"]))))


def track_config_from_params(p: Mapping[str, object], window_size: int, stride: int) -> TrackConfig:
    """The fused track's options (overlapping windows count with ``stride / window_size`` of their information)."""
    return TrackConfig(float(p["track_yaw_rate_std_rad"]), float(p["track_t_rate_std_m"]),
                       information_scale=min(1.0, stride / window_size), reset_after=int(p["track_reset_after"]),
                       max_speed_mps=float(p["odom_max_speed_mps"]),
                       odom_walk_std_m_per_sqrt_s=float(p["odom_walk_std_m_per_sqrt_s"]))


def calibration_from_params(p: Mapping[str, object], cfg4: Dof4Config, window_size: int,
                            stride: int) -> OdomCalibration | None:
    """The odometry calibration across windows (``odom_calibrate``), or None (off, or no odometry model).

    Raises:
        ValueError: ``odom_scale_window_std`` not below ``odom_scale_error``.
    """
    if not bool(p["odom_calibrate"]) or cfg4.odom_model is None:
        return None
    return OdomCalibration(cfg4.odom_model, OdomCalibConfig(float(p["odom_scale_window_std"]),
                                                            information_scale=min(1.0, stride / window_size)))


def odom_hygiene_from_params(p: Mapping[str, object]) -> dict[str, float | int]:
    """The odometry assembler's stream-hygiene fields from the node's parameter names (s, m, m/s)."""
    return {"max_speed_mps": float(p["max_speed_mps"]), "jump_tolerance_m": float(p["odom_jump_tolerance_m"]),
            "max_rate_rad_s": float(p["odom_max_rate_rad_s"]),
            "max_gap_ns": int(round(float(p["odom_max_gap_s"]) * NS_PER_S)),
            "max_stamp_lead_ns": int(round(float(p["max_stamp_lead_s"]) * NS_PER_S))}


def _odom_arrays(msg: Odometry) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return (stamp_to_ns(msg.header.stamp), np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]),
            np.asarray(msg.pose.covariance, float))


class RealRobotIO:
    """Odometry subscriptions, the 4-DoF solve and the fused track of an estimator node (see the module docstring).

    Args:
        node: the estimator node (its lock guards the assembler; ``on_window`` is called with the lock held).
        p: the node's parameter values.
        window_size, stride: the window settings.
        on_odom: called after each odometry message was added (the node collects windows there).
    """

    def __init__(self, node, p: Mapping[str, object], window_size: int, stride: int, qos, on_odom) -> None:
        self.node = node
        self.odom = p["motion_source"] == "odom"
        self.dof = int(p["dof"])
        self.cfg4 = dof4_config_from_params(p)
        if (np.any(self.cfg4.lever1_m) or np.any(self.cfg4.lever2_m) or self.cfg4.bearings) and not self.odom:
            raise ValueError("lever1_m / lever2_m / dof4_bearings need motion_source odom")
        self.frame_id = str(p["global_frame"])
        self.track = FusedTrack(track_config_from_params(p, window_size, stride)) if self.dof == 4 else None
        self.calibration = calibration_from_params(p, self.cfg4, window_size, stride) if self.dof == 4 else None
        self._on_odom = on_odom
        self._last_p1: np.ndarray | None = None
        self.assembler: OdomAssembler | None = None
        if self.odom:
            cfg = OdomAssemblerConfig(window_size=window_size, window_stride=int(p["window_stride"]),
                                      sync_tolerance_ns=int(round(float(p["odom_sync_tolerance_s"]) * NS_PER_S)),
                                      max_waiting=int(p["max_waiting_ranges"]),
                                      need_bearing=(self.cfg4.bearings and self.dof == 4)
                                      or (self.dof == 6 and node._need_bearing),
                                      bearing_unit_tol=float(p["bearing_unit_tolerance"]),
                                      **odom_hygiene_from_params(p))
            self.assembler = OdomAssembler(cfg, on_reject=node._on_reject)
            if cfg.need_bearing and not node._need_bearing:
                node.create_subscription(Vector3Stamped, "bearing", node._on_bearing, qos)
            node.create_subscription(Odometry, "uav1/odom", self._on_odom1, qos)
            node.create_subscription(Odometry, "uav2/odom", self._on_odom2, qos)
            self.fused_pub = node.create_publisher(PoseWithCovarianceStamped, "relative_pose_fused", 10)
            self.peer_pub = node.create_publisher(PoseWithCovarianceStamped, "peer_pose", 10)

    # ------------------------------------------------------------------ inputs
    def _on_odom1(self, msg: Odometry) -> None:
        s, p, q, c = _odom_arrays(msg)
        with self.node._lock:
            if msg.header.frame_id:
                self.frame_id = msg.header.frame_id
            if self.assembler.add_odom(1, s, p, q, c) is None:
                self._last_p1 = p
            self._on_odom()

    def _on_odom2(self, msg: Odometry) -> None:
        s, p, q, c = _odom_arrays(msg)
        with self.node._lock:
            ok = self.assembler.add_odom(2, s, p, q, c) is None
            self._on_odom()
            track = self.track
            if not ok or track is None or track.x is None or s <= track.stamp_ns:
                return
            if self._last_p1 is not None:
                track.set_positions(self._last_p1, p)
            x, P = track.predicted(s)
            R2 = matrix_xyzw(q / np.linalg.norm(q))
            frame = self.frame_id
        pose, cov = peer_pose(x, P, p, R2)
        self._publish(self.peer_pub, pose, cov, frame, s)

    # ------------------------------------------------------------------ solve
    def solve(self, w, noise: NoiseModel) -> WindowResult | None:
        """The 4-DoF answer of a window (None when ``dof`` is 6: the node runs the 6-DoF pipeline)."""
        if self.dof != 4:
            return None
        return solve_window_calibrated(w, noise, self.cfg4, self.calibration)

    def after_window(self, res: WindowResult, w) -> None:
        """Every solved window: the track watches its odometry for glitches; a confident 4-DoF window is fused
        and the fused transform published."""
        if self.track is None:
            return
        if w.stamps_ns is not None:
            with self.node._lock:
                self.track.observe_odometry(w.stamps_ns, w.p1_m, w.p2_m)
        if not res.confident or not np.all(np.isfinite(res.cov_ros)):
            return
        sol = Solution4.of(res)
        mid = int(w.stamps_ns[w.n // 2]) if w.stamps_ns is not None else 0
        with self.node._lock:
            self.track.set_positions(w.p1_m[w.n // 2], w.p2_m[w.n // 2])
            try:
                self.track.update(mid, sol.yaw_rad, sol.t_m, sol.cov)
            except ValueError as exc:
                self.node._warn("track", f"fused track refused a window: {exc}")
                return
            pose, cov, frame = self.track.pose(), self.track.cov_ros(), self.frame_id
        if self.odom:
            self._publish(self.fused_pub, pose, cov, frame, mid)

    def output_frame(self) -> str:
        """``frame_id`` of the published poses."""
        return self.frame_id

    def diagnostics(self) -> dict[str, object]:
        """Values for ``/diagnostics``."""
        out: dict[str, object] = {"motion_source": "odom" if self.odom else "twist", "dof": self.dof}
        if self.track is not None:
            out.update({"track_updates": self.track.updates, "track_gated": self.track.gated,
                        "track_resets": self.track.resets})
        if self.calibration is not None:
            c = self.calibration
            out.update({"odom_calibration_updates": c.updates, "odom_calibration_gated": c.gated,
                        "odom_scale_uav1": round(float(c.K[0]), 4), "odom_scale_uav2": round(float(c.K[2]), 4)})
        if self.assembler is not None:
            out.update({f"odom_rejected.{k}": v for k, v in self.assembler.rejections.items()})
        return out

    def _publish(self, pub, pose, cov: np.ndarray, frame: str, stamp_ns: int) -> None:
        try:
            pub.publish(pose_with_covariance_msg(pose, cov, frame, stamp_ns))
        except Exception as exc:  # noqa: BLE001 - context shut down
            self.node.get_logger().debug(f"publish failed: {exc}")
