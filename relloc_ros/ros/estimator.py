"""The estimator node: ranges, bearings and twists in; ``relative_pose`` and ``/diagnostics`` out.

Subscribes (relative names; push the node into a namespace per UAV pair):
``range`` (sensor_msgs/Range), ``bearing`` (geometry_msgs/Vector3Stamped, only
for ``pipeline.BEARING_METHODS``), ``uav1/twist`` and ``uav2/twist`` (geometry_msgs/TwistStamped).
Publishes ``relative_pose`` (geometry_msgs/PoseWithCovarianceStamped: UAV 2
local -> global, stamp of the window's last sample, covariance = CRLB at the
estimate in ROS order with the rotation perturbation on the left about the
global axes) and ``/diagnostics`` (diagnostic_msgs/DiagnosticArray).

Threads: the subscriptions only feed the :class:`~relloc_ros.io.assembler.SampleAssembler`
(cheap); complete windows go into a bounded queue (``queue_size``) served by one
worker thread that solves and publishes. When the queue is full the OLDEST
pending window is dropped (the newest data is the most useful for a live pose)
and counted (``windows_dropped``). Reception never waits for a solve.

A window whose result is not confident (status unobservable / ambiguous /
inconsistent / failed) publishes nothing on ``relative_pose``; its status and message go to
diagnostics at WARN (unobservable, ambiguous, inconsistent) or ERROR (failed, or an exception
in the solver, which is caught, counted and survived).
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Range

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation import pipeline
from relloc_ros.io.assembler import Rejection, SampleAssembler, StampedWindow, config_from_params
from relloc_ros.ros.conversions import (
    declare_validated,
    noise_from_params,
    param_values,
    pose_with_covariance_msg,
    qos_profile,
    run_node,
    stamp_to_ns,
    vector3_to_array,
)
from relloc_ros.ros.params import ESTIMATOR_PARAMS, diagnostic_level
from relloc_ros.ros.realrobot import RealRobotIO

__all__ = ["EstimatorNode", "WindowReport", "main"]




@dataclass(frozen=True)
class WindowReport:
    """What happened to one window: its last stamp, status ("ok", ..., "error"), message, published or not."""

    last_stamp_ns: int
    status: str
    message: str
    published: bool


@dataclass
class _Pending:
    window: StampedWindow
    arrival_s: float  # perf_counter when the window's last sample arrived


class EstimatorNode(Node):
    """Relative pose estimator (see the module docstring).

    Attributes:
        assembler: the sample assembler (its ``rejections`` are the counted bad inputs).
        stats: counters shown in diagnostics.
        latencies_s: recent latencies, last sample's arrival -> pose published (s).
        last_result: the last :class:`~relloc_ros.estimation.pipeline.WindowResult` (or None).
        reports: the last 1000 :class:`WindowReport` (one per solved or failed window), oldest first.
    """

    def __init__(self, node_name: str = "relloc_estimator", **kwargs):
        super().__init__(node_name, **kwargs)
        declare_validated(self, ESTIMATOR_PARAMS)
        p = param_values(self, ESTIMATOR_PARAMS)
        self._method = str(p["method"])
        self._need_bearing = self._method in getattr(pipeline, "BEARING_METHODS", ("sdr_toa_aoa",))
        cfg = config_from_params(p, self._need_bearing)
        self._lock = threading.Lock()
        self.assembler = SampleAssembler(cfg, on_reject=self._on_reject)
        self._global_frame = str(p["global_frame"])
        self._queue: deque[_Pending] = deque()
        self._queue_size = int(p["queue_size"])
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self._last_warn_s: dict[str, float] = {}
        self._unwarned: dict[str, int] = {}
        self.latencies_s: deque[float] = deque(maxlen=10_000)
        self.last_result: pipeline.WindowResult | None = None
        self.reports: deque[WindowReport] = deque(maxlen=1000)
        self.stats: dict[str, object] = {
            "windows_queued": 0,
            "windows_solved": 0,
            "windows_published": 0,
            "windows_not_confident": 0,
            "windows_dropped": 0,
            "solver_errors": 0,
            "last_status": "waiting",
            "last_message": "no window yet",
            "samples_used": 0,
            "solve_time_s": float("nan"),
            "tightness_eig_ratio": float("nan"),
            "fisher_cond": float("nan"),
            "latency_s": float("nan"),
            "sdr_phi_rad": "",
            "sdr_t_m": "",
            "path": "",
            "certified": False,
            "refined": False,
            "ambiguity_gap_nats": float("inf"),
            "laplace_ratio": float("nan"),
            "laplace_ratio_outer": float("nan"),
            "covariance_inflation": float("nan"),
            "candidates": "",
            "consistency_chi2": float("nan"),
            "consistency_dof": 0,
            "outliers_last_window": 0,
            "outlier_stamps_ns": "",
            "outliers_removed_total": 0,
        }
        self._reported = {"rejected": 0, "dropped": 0, "errors": 0}

        qos = qos_profile(str(p["qos_reliability"]), str(p["qos_history"]), int(p["qos_depth"]))
        # real-robot inputs: with motion_source odom the odometry assembler replaces the twist assembler
        self.real = RealRobotIO(self, p, cfg.window_size, cfg.stride, qos, self._collect_windows)
        if self.real.odom:
            self.assembler = self.real.assembler
        self.create_subscription(Range, "range", self._on_range, qos)
        if not self.real.odom:
            self.create_subscription(TwistStamped, "uav1/twist", self._on_twist1, qos)
            self.create_subscription(TwistStamped, "uav2/twist", self._on_twist2, qos)
        if self._need_bearing:
            self.create_subscription(Vector3Stamped, "bearing", self._on_bearing, qos)
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "relative_pose", 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(float(p["diagnostics_period_s"]), self.publish_diagnostics)
        kernels.start_warm_up()  # compiled kernels load or compile in the background; numpy path until ready
        self._worker = threading.Thread(target=self._work, name=f"{node_name}_solver", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"method {self._method}, N = {cfg.window_size}, stride {cfg.stride}, "
            f"noise {self._noise().level_db:.1f} dB, QoS {p['qos_reliability']}/{p['qos_history']}/{p['qos_depth']}, "
            f"kernels {kernels.state()} (backend {kernels.backend()})"
        )

    # ---------------------------------------------------------------- inputs
    def _on_range(self, msg: Range) -> None:
        with self._lock:
            self.assembler.add_range(stamp_to_ns(msg.header.stamp), msg.range, msg.min_range, msg.max_range)
            self._collect_windows()

    def _on_bearing(self, msg: Vector3Stamped) -> None:
        with self._lock:
            self.assembler.add_bearing(stamp_to_ns(msg.header.stamp), vector3_to_array(msg.vector), msg.header.frame_id)
            self._collect_windows()

    def _on_twist1(self, msg: TwistStamped) -> None:
        with self._lock:
            self.assembler.add_twist1(stamp_to_ns(msg.header.stamp), vector3_to_array(msg.twist.linear))
            self._collect_windows()

    def _on_twist2(self, msg: TwistStamped) -> None:
        with self._lock:
            self.assembler.add_twist2(stamp_to_ns(msg.header.stamp), vector3_to_array(msg.twist.linear))
            self._collect_windows()

    def _collect_windows(self) -> None:
        """Move complete windows into the solver queue (lock held); drop the oldest when full."""
        while (w := self.assembler.pop_window()) is not None:
            if len(self._queue) >= self._queue_size:
                old = self._queue.popleft()
                self.stats["windows_dropped"] += 1
                self._warn("window_dropped", f"solver busy: dropped the window ending at {old.window.last_stamp_ns} ns")
            self._queue.append(_Pending(w, time.perf_counter()))
            self.stats["windows_queued"] += 1
            self._wake.notify()

    def _on_reject(self, r: Rejection) -> None:
        self._warn(r.reason, f"rejected {r.stream} at {r.stamp_ns} ns: {r.reason}: {r.detail}")

    def _warn(self, key: str, text: str) -> None:
        """A warning per key at most every ``warn_throttle_s``; the ones held back are counted in the next."""
        now = time.monotonic()
        period = float(self.get_parameter("warn_throttle_s").value)
        last = self._last_warn_s.get(key)
        if last is not None and now - last < period:
            self._unwarned[key] = self._unwarned.get(key, 0) + 1
            return
        held = self._unwarned.pop(key, 0)
        self._last_warn_s[key] = now
        self.get_logger().warning(text + (f" (+{held} more since the last warning)" if held else ""))

    # ----------------------------------------------------------------- solver
    def _noise(self) -> NoiseModel:
        return noise_from_params(lambda name: self.get_parameter(name).value)

    def _work(self) -> None:
        while True:
            with self._wake:
                while not self._queue and not self._stop:
                    self._wake.wait(0.5)
                if self._stop:
                    return
                job = self._queue.popleft()
            self._solve(job)

    def _solve(self, job: _Pending) -> None:
        w = job.window
        try:
            res = self.real.solve(w, self._noise()) or pipeline.solve_window(
                self._method, w, self._noise(),
                constraints=str(self.get_parameter("constraints").value),
                refine=bool(self.get_parameter("refine").value),
                robust=bool(self.get_parameter("robust").value),
                outlier_sigma=float(self.get_parameter("outlier_sigma").value),
            )
        except Exception as exc:  # noqa: BLE001 - a solver failure must not stop the node
            with self._lock:
                self.stats["solver_errors"] += 1
                self.stats["last_status"] = "error"
                self.stats["last_message"] = f"{type(exc).__name__}: {exc}"
                self.stats["samples_used"] = w.n
                self.reports.append(WindowReport(w.last_stamp_ns, "error", str(self.stats["last_message"]), False))
            self.get_logger().error(f"window ending at {w.last_stamp_ns} ns: solver raised {type(exc).__name__}: {exc}")
            self.publish_diagnostics()
            return
        published = False
        cov_ok = bool(np.all(np.isfinite(res.cov_ros)))
        if res.confident and cov_ok:
            msg = pose_with_covariance_msg(res.pose, res.cov_ros, self.real.output_frame(), w.last_stamp_ns)
            try:
                self._pose_pub.publish(msg)
                published = True
            except Exception as exc:  # noqa: BLE001 - context shut down while solving
                self.get_logger().debug(f"publish failed: {exc}")
        self.real.after_window(res, w)  # every window: the track watches the odometry, fuses the confident ones
        latency = time.perf_counter() - job.arrival_s
        with self._lock:
            self.last_result = res
            self.stats["windows_solved"] += 1
            self.stats["samples_used"] = w.n
            self.stats["solve_time_s"] = res.solve_time_s
            self.stats["tightness_eig_ratio"] = res.sdr.eig_ratio
            self.stats["fisher_cond"] = res.bound.cond
            self.stats.update(_answer_details(res))
            self.stats["outliers_removed_total"] += int(res.outliers_removed)
            if published:
                self.stats["windows_published"] += 1
                self.stats["latency_s"] = latency
                self.latencies_s.append(latency)
                self.stats["last_status"], self.stats["last_message"] = res.status, res.message
            else:
                self.stats["windows_not_confident"] += 1
                status = res.status if res.status != "ok" else "failed"
                message = res.message or ("covariance not finite" if not cov_ok else "not published")
                self.stats["last_status"], self.stats["last_message"] = status, message
            self.reports.append(WindowReport(w.last_stamp_ns, str(self.stats["last_status"]),
                                             str(self.stats["last_message"]), published))
        if not published and (not res.confident or not cov_ok):
            self._warn("not_confident", f"window ending at {w.last_stamp_ns} ns not published: {res.status}: "
                                        f"{self.stats['last_message']}")
        self.publish_diagnostics()

    # ------------------------------------------------------------ diagnostics
    def diagnostic_status(self) -> DiagnosticStatus:
        """The current health as one DiagnosticStatus (level OK / WARN / ERROR)."""
        with self._lock:
            st = dict(self.stats)
            rej = dict(self.assembler.rejections)
            accepted, pending = self.assembler.accepted, self.assembler.pending
            breaks = self.assembler.track_breaks  # twist or odometry: segments no window spans
            reasons = self.assembler.reasons
            n_rej = self.assembler.rejected_total
            new_rej = n_rej - self._reported["rejected"]
            new_drop = st["windows_dropped"] - self._reported["dropped"]
            new_err = st["solver_errors"] - self._reported["errors"]
            self._reported = {"rejected": n_rej, "dropped": st["windows_dropped"], "errors": st["solver_errors"]}
        level, text = diagnostic_level(st["last_status"], st["last_message"], new_rej, new_drop, new_err)
        s = DiagnosticStatus(level=level, name=f"{self.get_fully_qualified_name()}: relative pose",
                             message=text, hardware_id=self.get_fully_qualified_name())
        values = {
            "method": self._method,
            "status": st["last_status"],
            "status_message": st["last_message"],
            "samples_used": st["samples_used"],
            "samples_accepted": accepted,
            "samples_waiting": pending,
            "rejected_total": n_rej,
            **{f"rejected.{r}": rej.get(r, 0) for r in reasons},
            "windows_solved": st["windows_solved"],
            "windows_published": st["windows_published"],
            "windows_not_confident": st["windows_not_confident"],
            "windows_dropped": st["windows_dropped"],
            "solver_errors": st["solver_errors"],
            "solve_time_s": f"{st['solve_time_s']:.6f}",
            "tightness_eig_ratio": f"{st['tightness_eig_ratio']:.3e}",
            "fisher_cond": f"{st['fisher_cond']:.3e}",
            "latency_s": f"{st['latency_s']:.6f}",
            **{k: st[k] for k in ("sdr_phi_rad", "sdr_t_m", "path", "certified", "refined", "candidates")},
            "ambiguity_gap_nats": f"{st['ambiguity_gap_nats']:.3g}",
            "laplace_ratio": f"{st['laplace_ratio']:.3g}",
            "laplace_ratio_outer": f"{st['laplace_ratio_outer']:.3g}",
            "covariance_inflation": f"{st['covariance_inflation']:.3g}",
            **self.real.diagnostics(),
            "consistency_chi2": f"{st['consistency_chi2']:.4g}",
            "consistency_dof": st["consistency_dof"],
            "outliers_last_window": st["outliers_last_window"],
            "outlier_stamps_ns": st["outlier_stamps_ns"],
            "outliers_removed_total": st["outliers_removed_total"],
            "track_breaks": breaks,
            "kernels": kernels.state(),
        }
        if kernels.last_error():
            values["kernels_error"] = kernels.last_error()
        s.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        return s

    def publish_diagnostics(self) -> None:
        """Publish :meth:`diagnostic_status` on ``/diagnostics``."""
        arr = DiagnosticArray(status=[self.diagnostic_status()])
        arr.header.stamp = self.get_clock().now().to_msg()
        try:
            self._diag_pub.publish(arr)
        except Exception as exc:  # noqa: BLE001 - context shut down
            self.get_logger().debug(f"diagnostics publish failed: {exc}")

    def destroy_node(self) -> None:
        """Stop the solver thread, then destroy the node."""
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=30.0)
        super().destroy_node()


def _vec_text(v: np.ndarray, digits: int) -> str:
    return "[" + ", ".join(f"{x:.{digits}f}" for x in v) + "]"


def _answer_details(res: pipeline.WindowResult) -> dict[str, object]:
    """Diagnostics of one answer: the raw SDR pose, how it was obtained, the Laplace check, the ambiguity candidates.

    ``candidates`` lists every likelihood minimum kept for an ambiguous window,
    ``"phi_rad [...] t_m [...]"`` separated by ``"; "``, best first.
    """
    cands = "; ".join(f"phi_rad {_vec_text(c.phi_rad, 4)} t_m {_vec_text(c.t_m, 3)}" for c in res.candidates)
    return {
        "sdr_phi_rad": _vec_text(res.sdr.phi_rad, 4),
        "sdr_t_m": _vec_text(res.sdr.t_m, 3),
        "path": res.path,
        "certified": bool(res.certificate.certified),
        "refined": bool(res.refined),
        "ambiguity_gap_nats": float(res.ambiguity_gap_nats),
        "laplace_ratio": float(res.laplace_ratio),
        "laplace_ratio_outer": float(res.laplace_ratio_outer),
        "covariance_inflation": float(res.covariance_inflation),
        "candidates": cands,
        "consistency_chi2": float(res.consistency_chi2),
        "consistency_dof": int(res.consistency_dof),
        "outliers_last_window": int(res.outliers_removed),
        "outlier_stamps_ns": ", ".join(str(x) for x in res.outlier_stamps_ns),
    }


def main(args: list[str] | None = None) -> int:
    """``ros2 run relloc_ros estimator [--ros-args -p method:=sdr_toa_aoa ...]``."""
    return run_node("estimator", EstimatorNode, lambda executor, node: executor.spin(), args)


if __name__ == "__main__":
    sys.exit(main())
