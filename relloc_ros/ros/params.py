"""The estimator node's parameters (specs with defaults, descriptions and checks) and its diagnostics level.

Shared by the single-pair estimator, the swarm estimator and the parameter file
(``scripts/make_params_file.py`` writes ``config/estimator.yaml`` from :data:`ESTIMATOR_PARAMS`).
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus

from relloc_ros.estimation import pipeline
from relloc_ros.ros.conversions import (
    QOS_HISTORY,
    QOS_RELIABILITY,
    ParamSpec,
    in_range,
    int_at_least,
    is_bool,
    one_of,
    vec3,
)
from relloc_ros.ros.realrobot import REALROBOT_PARAMS

__all__ = ["ESTIMATOR_PARAMS", "SIMULATOR_PARAMS", "diagnostic_level"]


def _window_stride(v: object) -> str | None:
    return None if isinstance(v, int) and v >= 0 else f"{v!r} must be an integer >= 0 (0 = window_size)"


def _frame(v: object) -> str | None:
    return None if isinstance(v, str) and v.strip() and " " not in v else f"{v!r} must be a non-empty frame id"


ESTIMATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("method", "sdr_toa", "estimator, one of relloc_ros.estimation.pipeline.PIPELINE_METHODS: sdr_toa, "
              "sdr_toa_raw, sdr_toa_aoa, joint_toa_aoa (these two need bearings: BEARING_METHODS)",
              one_of(lambda: pipeline.PIPELINE_METHODS)),
    ParamSpec("window_size", 25, "samples per window N (>= 6)", int_at_least(6)),
    ParamSpec("window_stride", 0, "samples between window starts: 0 = N (batches), 1 = sliding window", _window_stride),
    ParamSpec("noise_db", -20.0, "range noise level L dB: kappa = 10^(L/10) m^2 (-20 dB = 0.1 m std)",
              in_range(-120.0, 40.0), read_only=False),
    ParamSpec("kappa_m2", 0.0, "range variance at d_ref (m^2); > 0 overrides noise_db, 0 = use noise_db",
              in_range(0.0), read_only=False),
    ParamSpec("mu", 0.0, "exponent of the range variance in distance, var = kappa (d/d_ref)^mu", in_range(0.0, 10.0),
              read_only=False),
    ParamSpec("d_ref_m", 1.0, "reference distance of the noise model (m)", in_range(0.0, lo_open=True),
              read_only=False),
    ParamSpec("eta", 0.3, "bearing std / range std (rad per m)", in_range(0.0), read_only=False),
    ParamSpec("p1_initial_m", [0.0, 0.0, 0.0], "UAV 1 position at its first twist (global frame, m)", vec3()),
    ParamSpec("p2_initial_m", [0.0, 0.0, 0.0], "UAV 2 position at its first twist (its local frame, m)", vec3()),
    ParamSpec("sync_tolerance_s", 0.02, "max stamp difference between a range and its twists / bearing (s)",
              in_range(0.0, 10.0)),
    ParamSpec("match_timeout_s", 0.0, "if > 0: give up on a range's twists / bearing once a range this much newer "
              "(stamp time) arrived; 0 = off (safe for fast bag replay)", in_range(0.0, 3600.0)),
    ParamSpec("max_waiting_ranges", 10_000, "ranges that may wait for their twists / bearing (a memory bound for a "
              "silent stream); beyond, the oldest is decided with what has arrived", int_at_least(1)),
    ParamSpec("max_speed_mps", 100.0, "a twist faster than this (m/s) is rejected as implausible; odometry: the "
              "speed bound of a pose jump (odom_jump_tolerance_m)",
              in_range(0.0, lo_open=True)),
    ParamSpec("max_accel_mps2", 100.0, "a twist whose velocity changes faster than this (m/s^2) from the previous "
              "one is rejected as implausible", in_range(0.0, lo_open=True)),
    ParamSpec("max_twist_gap_s", 1.0, "a twist gap beyond this (s) breaks the dead-reckoned track (no window spans "
              "it); a stamp this far behind its stream's last one is a clock reset",
              in_range(0.0, 3600.0, lo_open=True)),
    ParamSpec("max_stamp_lead_s", 300.0, "a stamp this far (s) ahead of every other stream is rejected unless the "
              "next one of its stream confirms it", in_range(0.0, 1e9, lo_open=True)),
    ParamSpec("bearing_unit_tolerance", 1e-3, "max | |u| - 1 | of an accepted bearing",
              in_range(0.0, 0.5, lo_open=True)),
    ParamSpec("bearing_frame", "", "required bearing header.frame_id (UAV 2's frame); empty = any",
              lambda v: None if isinstance(v, str) and " " not in v else f"{v!r} is not a frame id"),
    ParamSpec("global_frame", "map", "frame_id of relative_pose (UAV 1's global frame)", _frame),
    ParamSpec("constraints", "tight", "SDP constraint set: tight (redundant, default) or paper",
              one_of(("tight", "paper")), read_only=False),
    ParamSpec("refine", True, "maximum-likelihood refinement of the SDR answer", is_bool, read_only=False),
    ParamSpec("robust", True, "residual chi-square test of each answer; when it fails, solve again without the "
              "outliers (relloc_ros.estimation.robust; needs refine)", is_bool, read_only=False),
    ParamSpec("outlier_sigma", 4.0, "a range or bearing this many standard deviations off is an outlier",
              in_range(2.0, 100.0), read_only=False),
    ParamSpec("qos_reliability", "best_effort",
              "input QoS reliability: best_effort (default: receives from reliable and best-effort publishers), "
              "reliable (lossless replay of a bag at full speed, with keep_all or a deep history), best_available",
              one_of(QOS_RELIABILITY)),
    ParamSpec("qos_history", "keep_last", "input QoS history: keep_last (qos_depth) or keep_all", one_of(QOS_HISTORY)),
    ParamSpec("qos_depth", 200, "input QoS depth (messages kept per topic)", int_at_least(1)),
    ParamSpec("queue_size", 2, "windows waiting for the solver; when full the oldest is dropped and counted",
              int_at_least(1)),
    ParamSpec("diagnostics_period_s", 1.0, "period of the /diagnostics heartbeat (s)", in_range(0.01, 3600.0)),
    ParamSpec("warn_throttle_s", 5.0, "min time between two warnings of the same rejection reason (s)",
              in_range(0.0, 3600.0), read_only=False),
) + REALROBOT_PARAMS  # motion_source, dof, the 4-DoF model and the fused track (relloc_ros/ros/realrobot.py)


#: Timing and noise parameters shared by the simulators (single pair and swarm).
SIMULATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("rate_hz", 5.0, "sample rate of the measurements (stamps n / rate_hz)", in_range(0.0, 1000.0, True)),
    ParamSpec("speedup", 1.0, "publish this many times faster than rate_hz (stamps unchanged)",
              in_range(0.0, 1000.0, True)),
    ParamSpec("samples", 50, "samples per run (with loop: per chunk)", int_at_least(2)),
    ParamSpec("loop", False, "continue the trajectory forever (True) or stop after `samples` (False)", is_bool),
    ParamSpec("noise_db", -20.0, "range noise level L dB: kappa = 10^(L/10) m^2", in_range(-120.0, 40.0)),
    ParamSpec("kappa_m2", 0.0, "range variance at d_ref (m^2); > 0 overrides noise_db", in_range(0.0)),
    ParamSpec("mu", 0.0, "exponent of the range variance in distance", in_range(0.0, 10.0)),
    ParamSpec("d_ref_m", 1.0, "reference distance of the noise model (m)", in_range(0.0, lo_open=True)),
    ParamSpec("eta", 0.3, "bearing std / range std (rad per m)", in_range(0.0)),
    ParamSpec("noise_free", False, "publish exact measurements", is_bool),
)


def diagnostic_level(status: str, message: str, new_rej: int, new_drop: int, new_err: int) -> tuple[bytes, str]:
    """ERROR: solver failure or exception; WARN: pose withheld, or new rejections / drops; else OK."""
    if status in ("error", "failed") or new_err:
        return DiagnosticStatus.ERROR, f"{status}: {message}"
    if status in ("unobservable", "ambiguous", "inconsistent"):
        return DiagnosticStatus.WARN, f"{status}: {message} (pose not published)"
    notes = []
    if new_rej:
        notes.append(f"{new_rej} inputs rejected")
    if new_drop:
        notes.append(f"{new_drop} windows dropped (solver busy)")
    if notes:
        return DiagnosticStatus.WARN, "; ".join(notes)
    if status == "waiting":
        return DiagnosticStatus.OK, "waiting for a complete window"
    return DiagnosticStatus.OK, "ok"
