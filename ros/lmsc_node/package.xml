<?xml version="1.0"?>
<!-- Lets rospack/roslaunch find lmsc_node (ROS_PACKAGE_PATH=<repo>/ros) in its plain-CMake build/ dir. -->
<package format="2">
  <name>lmsc_node</name>
  <version>0.1.0</version>
  <description>LMSCNet semantic scene completion of PointCloud2 scans, on the LMSC C API</description>
  <maintainer email="lmsc@example.invalid">LMSC</maintainer>
  <license>MIT OR Apache-2.0</license>
  <depend>nav_msgs</depend>
  <depend>roscpp</depend>
  <depend>sensor_msgs</depend>
  <depend>std_msgs</depend>
  <depend>tf2_ros</depend>
  <depend>visualization_msgs</depend>
</package>
