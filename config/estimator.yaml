# Parameters of the estimator node (node name relloc_estimator) with their defaults.
#   ros2 run relloc_ros estimator --ros-args --params-file config/estimator.yaml
#   ros2 run relloc_ros estimator --ros-args -r __ns:=/pair1 \
#     --params-file $(ros2 pkg prefix relloc_ros)/share/relloc_ros/config/estimator.yaml
# "/**/relloc_estimator" matches the node in any namespace. Types matter: a float parameter needs a decimal
# point (-20.0, not -20). A value the node refuses (docs/ros.md) stops it at start with the reason.
# Parameters marked "run time" can also be changed with `ros2 param set`; the others are read-only.
# Written by scripts/make_params_file.py from the node's parameter specs.
/**/relloc_estimator:
  ros__parameters:
    # estimator, one of relloc_ros.estimation.pipeline.PIPELINE_METHODS: sdr_toa, sdr_toa_raw, sdr_toa_aoa,
    #   joint_toa_aoa (these two need bearings: BEARING_METHODS)
    method: "sdr_toa"
    # samples per window N (>= 6)
    window_size: 25
    # samples between window starts: 0 = N (batches), 1 = sliding window
    window_stride: 0
    # range noise level L dB: kappa = 10^(L/10) m^2 (-20 dB = 0.1 m std) [run time]
    noise_db: -20.0
    # range variance at d_ref (m^2); > 0 overrides noise_db, 0 = use noise_db [run time]
    kappa_m2: 0.0
    # exponent of the range variance in distance, var = kappa (d/d_ref)^mu [run time]
    mu: 0.0
    # reference distance of the noise model (m) [run time]
    d_ref_m: 1.0
    # bearing std / range std (rad per m) [run time]
    eta: 0.3
    # UAV 1 position at its first twist (global frame, m)
    p1_initial_m: [0.0, 0.0, 0.0]
    # UAV 2 position at its first twist (its local frame, m)
    p2_initial_m: [0.0, 0.0, 0.0]
    # max stamp difference between a range and its twists / bearing (s)
    sync_tolerance_s: 0.02
    # if > 0: give up on a range's twists / bearing once a range this much newer (stamp time) arrived; 0 = off (safe
    #   for fast bag replay)
    match_timeout_s: 0.0
    # ranges that may wait for their twists / bearing (a memory bound for a silent stream); beyond, the oldest is
    #   decided with what has arrived
    max_waiting_ranges: 10000
    # a twist faster than this (m/s) is rejected as implausible; odometry: the speed bound of a pose jump
    #   (odom_jump_tolerance_m)
    max_speed_mps: 100.0
    # a twist whose velocity changes faster than this (m/s^2) from the previous one is rejected as implausible
    max_accel_mps2: 100.0
    # a twist gap beyond this (s) breaks the dead-reckoned track (no window spans it); a stamp this far behind its
    #   stream's last one is a clock reset
    max_twist_gap_s: 1.0
    # a stamp this far (s) ahead of every other stream is rejected unless the next one of its stream confirms it
    max_stamp_lead_s: 300.0
    # max | |u| - 1 | of an accepted bearing
    bearing_unit_tolerance: 0.001
    # required bearing header.frame_id (UAV 2's frame); empty = any
    bearing_frame: ""
    # frame_id of relative_pose (UAV 1's global frame)
    global_frame: "map"
    # SDP constraint set: tight (redundant, default) or paper [run time]
    constraints: "tight"
    # maximum-likelihood refinement of the SDR answer [run time]
    refine: true
    # residual chi-square test of each answer; when it fails, solve again without the outliers
    #   (relloc_ros.estimation.robust; needs refine) [run time]
    robust: true
    # a range or bearing this many standard deviations off is an outlier [run time]
    outlier_sigma: 4.0
    # input QoS reliability: best_effort (default: receives from reliable and best-effort publishers), reliable
    #   (lossless replay of a bag at full speed, with keep_all or a deep history), best_available
    qos_reliability: "best_effort"
    # input QoS history: keep_last (qos_depth) or keep_all
    qos_history: "keep_last"
    # input QoS depth (messages kept per topic)
    qos_depth: 200
    # windows waiting for the solver; when full the oldest is dropped and counted
    queue_size: 2
    # period of the /diagnostics heartbeat (s)
    diagnostics_period_s: 1.0
    # min time between two warnings of the same rejection reason (s) [run time]
    warn_throttle_s: 5.0
    # UAV motion input: twist (uav1/twist, uav2/twist, dead reckoned) or odom (uav1/odom, uav2/odom
    #   nav_msgs/Odometry poses)
    motion_source: "twist"
    # 6 (full rotation) or 4 (gravity-aligned: yaw about the common z-axis and t)
    dof: 6
    # 4-DoF: estimate a constant range bias with the pose
    range_bias: false
    # 4-DoF: prior std of the range bias about 0 (m); 0 = no prior
    bias_prior_std_m: 0.2
    # 4-DoF: prior mean of the height offset tz between the odometry frames (m); nan = tz free (needs 3-D motion)
    tz_prior_m: 0.0
    # 4-DoF: prior std of tz (m)
    tz_prior_std_m: 0.05
    # UAV 1's antenna in its body axes (m); needs motion_source odom
    lever1_m: [0.0, 0.0, 0.0]
    # UAV 2's antenna in its body axes (m); needs motion_source odom
    lever2_m: [0.0, 0.0, 0.0]
    # odometry model: std of the distance scale error per window
    odom_scale_error: 0.1
    # odometry model: prior mean of the scale error (-0.09 = over-reads 10 %)
    odom_scale_mean: 0.0
    # odometry model: std of the heading drift rate (rad/s)
    odom_heading_drift_rad_per_s: 0.007
    # odometry model: independent per-sample position std (m)
    odom_floor_std_m: 0.02
    # odometry model: residual position random walk per UAV (m/sqrt(s)); widens the covariance
    odom_walk_std_m_per_sqrt_s: 0.02
    # odometry model: platform top speed (m/s); faster odometry steps are glitches that widen the covariance (0 = no
    #   limit)
    odom_max_speed_mps: 0.0
    # 4-DoF: estimate and marginalise the odometry scale / drift errors (when the odometry messages carry no
    #   covariance)
    odom_model: true
    # 4-DoF with odom and the odometry model: learn each UAV's persistent odometry scale error across windows and
    #   solve the next window under it
    odom_calibrate: false
    # odometry calibration: std of a window's scale error about the persistent one (below odom_scale_error)
    odom_scale_window_std: 0.05
    # 4-DoF with odom: use bearings (subscribes bearing, geometry_msgs/Vector3Stamped)
    dof4_bearings: false
    # who measures the bearing: peer (UAV 2, unit vector UAV 1 -> UAV 2 in UAV 2's odometry axes) or observer (UAV
    #   1, in its body axes)
    bearing_frame_mode: "peer"
    # full AoA field of view about the measuring body's x axis (deg); bearings outside are dropped
    aoa_fov_deg: 360.0
    # max distance from a range's stamp to the nearer odometry pose (s)
    odom_sync_tolerance_s: 0.06
    # a gap beyond this (s) between two odometry poses of a UAV breaks its track (no window spans it); a stamp this
    #   far behind its stream's last one is a clock reset
    odom_max_gap_s: 1.0
    # an odometry pose farther than max_speed_mps * dt + this (m) from the previous one is a pose jump: rejected, or
    #   a track break when the next pose continues from it
    odom_jump_tolerance_m: 0.5
    # an odometry pose turned more than this (rad/s) * dt + 0.05 rad from the previous one is a pose jump (as
    #   odom_jump_tolerance_m)
    odom_max_rate_rad_s: 30.0
    # fused track: heading drift of each odometry (rad/sqrt(s))
    track_yaw_rate_std_rad: 0.015
    # fused track: position drift (m/sqrt(s))
    track_t_rate_std_m: 0.02
    # fused track: consecutive gated windows that restart it
    track_reset_after: 3
