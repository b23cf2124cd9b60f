# Parameters of the estimator node (node name relloc_estimator) with their defaults.
#   ros2 run relloc_ros estimator --ros-args --params-file config/estimator.yaml
#   ros2 run relloc_ros estimator --ros-args -r __ns:=/pair1 --params-file $(ros2 pkg prefix relloc_ros)/share/relloc_ros/config/estimator.yaml
# "/**/relloc_estimator" matches the node in any namespace. Types matter: a float parameter needs a decimal point
# (-20.0, not -20). A value the node refuses (docs/ros.md, "Estimator parameters") stops it at start with the reason.
# Parameters marked "run time" can also be changed with `ros2 param set`; the others are read-only.
/**/relloc_estimator:
  ros__parameters:
    # estimator, one of relloc_ros.estimation.pipeline.PIPELINE_METHODS: sdr_toa, sdr_toa_raw, sdr_toa_aoa, joint_toa_aoa
    #   (these two need bearings: BEARING_METHODS)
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
    # if > 0: give up on a range's twists / bearing once a range this much newer (stamp time) arrived; 0 = off
    #   (safe for fast bag replay)
    match_timeout_s: 0.0
    # ranges that may wait for their twists / bearing; beyond, the oldest is decided with what has arrived
    max_waiting_ranges: 200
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
