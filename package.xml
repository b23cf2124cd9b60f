<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>relloc_ros</name>
  <version>0.1.0</version>
  <description>Relative pose (R, t) of two UAVs from inter-UAV ranges (TOA) and bearings (AOA): SDR-TOA, SDR-TOA-AOA, a joint TOA+AOA method with maximum-likelihood refinement, the CRLB, ROS 2 nodes and MCAP bags.</description>
  <maintainer email="relloc@example.com">relloc_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 (the nodes under relloc_ros/ros/ import these) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>

  <!-- Python packages with a rosdep key (apt) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <!-- pip-only runtime dependencies (no rosdep key; install with
       `python3 -m pip install clarabel rosbags numba`, versions in constraints.txt):
         clarabel  the reference SDP solver and fallback (relloc_ros/sdp.py)
         rosbags   rosbag2 MCAP / sqlite3 reading and writing (relloc_ros/bagio.py)
         numba     optional compiled kernels (relloc_ros/fastipm.py, fastlm.py, laplace.py);
                   with llvmlite; without numba the numpy path runs -->

  <test_depend>ament_index_python</test_depend>
  <test_depend>python3-pytest</test_depend>
  <!-- pip-only test dependencies: mcap, mcap-ros2-support (reference MCAP reader / writer in test/test_bags.py),
       colcon-core, colcon-ros, colcon-python-setup-py (test/test_colcon.py), ruff, and cvxpy for
       benchmarks/bench_core.py's baseline; `pip install -c constraints.txt -e .[test]` -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
