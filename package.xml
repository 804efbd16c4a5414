<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>shape_estimator</name>
  <version>0.1.0</version>
  <description>Certifiably optimal and outlier-robust 3D pose and shape estimation from 2D keypoints (Shape*, Shape#, bilinear branch and bound).</description>
  <maintainer email="maintainers@shape-estimator.invalid">shape_estimator maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- The typed output (~/estimates): the interface package of this repository. -->
  <exec_depend>shape_estimator_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/shape_estimator.launch.py (no wheel of these on PyPI: ros2 launch needs a ROS install) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Not in rosdep's database (ros/rosdistro rosdep/python.yaml): pip packages whose keys this
       package defines in rosdep/shape_estimator.yaml (register that file, see its header).
       SCS: Shape*'s SDP; HiGHS and Clarabel: the branch and bound; rosbags: bag tools. -->
  <exec_depend>python3-scs-pip</exec_depend>
  <exec_depend>python3-highspy-pip</exec_depend>
  <exec_depend>python3-clarabel-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
