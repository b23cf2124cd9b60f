rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    relloc.config: '{"p1_initial_m": [43.0, 50.0, 20.0], "p2_initial_m": [0.0, 0.0,
      0.0], "method": "sdr_toa_aoa", "window_size": 25, "noise_db": -20.0, "mu": 0.0,
      "d_ref_m": 1.0, "eta": 0.3, "trajectory": "s3", "seed": 13, "samples": 50, "rate_hz":
      5.0, "truth_phi_rad": [0.1, 0.2, 0.3], "truth_t_m": [60.12733923553786, 56.09183842071557,
      31.262206477211844], "start_stamp_ns": 1750000000000000000, "generator": "scripts/make_bags.py
      (simulator -> record)"}'
  duration:
    nanoseconds: 9800000000
  files:
  - duration:
      nanoseconds: 9800000000
    message_count: 250
    path: s3.mcap
    starting_time:
      nanoseconds_since_epoch: 1750000000000000000
  message_count: 250
  relative_file_paths:
  - s3.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1750000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 50
    topic_metadata:
      name: /range
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Range
      type_description_hash: 
        RIHS01_b42b62562e93cbfe9d42b82fe5994dfa3d63d7d5c90a317981703f7388adff3a
  - message_count: 50
    topic_metadata:
      name: /bearing
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/Vector3Stamped
      type_description_hash: 
        RIHS01_d4829622288cbb443886e7ea94ea5671a3b1be6bab4ad04224432a65f7d7887a
  - message_count: 50
    topic_metadata:
      name: /uav1/twist
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/TwistStamped
      type_description_hash: 
        RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64
  - message_count: 50
    topic_metadata:
      name: /uav2/twist
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/TwistStamped
      type_description_hash: 
        RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64
  - message_count: 50
    topic_metadata:
      name: /ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  version: 9
