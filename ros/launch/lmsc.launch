<!-- lmsc_node next to a LiDAR driver (or `rosbag play`): completes each scan on `points`.
     ROS_PACKAGE_PATH=$PWD/ros roslaunch ros/launch/lmsc.launch models_dir:=$PWD/models
     Deadline mode: deadline_ms:=100 (the finest scale that fits); else the fixed `scale`. -->
<launch>
  <arg name="models_dir"/>
  <arg name="points" default="/velodyne_points"/>
  <arg name="scale" default="4"/>
  <arg name="deadline_ms" default="0"/>
  <arg name="threads" default="2"/>
  <arg name="observed" default="true" doc="false: the graph's own arg-max instead of the observed-voxel rule (no voxel the scan hit labelled empty)"/>
  <arg name="ort_library" default=""/>
  <arg name="grid_frame" default="" doc="set: the sensor pose comes from tf2 (the transform from the scan frame into grid_frame)"/>
  <arg name="rviz" default="false"/>

  <node name="lmsc_node" pkg="lmsc_node" type="lmsc_node" output="screen" required="true">
    <remap from="input" to="$(arg points)"/>
    <param name="models_dir" value="$(arg models_dir)"/>
    <param name="scale" value="$(arg scale)"/>
    <param name="deadline_ms" value="$(arg deadline_ms)" type="double"/>
    <param name="threads" value="$(arg threads)"/>
    <param name="observed" value="$(arg observed)" type="bool"/>
    <param name="ort_library" value="$(arg ort_library)"/>
    <param name="grid_frame" value="$(arg grid_frame)"/>
    <!-- sensor_to_grid: 16 numbers, row-major 4x4 sensor -> grid; absent: mounted like KITTI's HDL-64E
    <rosparam param="sensor_to_grid">[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]</rosparam> -->
    <!-- ~occupancy (nav_msgs/OccupancyGrid) follows the library's defaults unless these are set:
    <param name="band_min" value="0.0"/> <param name="band_max" value="2.0"/> (metres above the ground)
    <param name="nominal_ground_z" value="-1.73"/> (grid z of the ground where a column shows none)
    <rosparam param="obstacle_classes">[1, 2, 3, 4, 5, 6, 7, 8, 13, 14, 15, 16, 18, 19]</rosparam>
    <rosparam param="ground_classes">[9, 10, 11, 12, 17]</rosparam>
    <param name="occupancy" value="false"/> (no grid) -->
  </node>

  <node if="$(arg rviz)" name="rviz" pkg="rviz" type="rviz" args="-d $(dirname)/../rviz/lmsc.rviz"/>
</launch>
