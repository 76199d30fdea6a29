<?xml version="1.0"?>
<package format="2">
  <name>semantic_flow</name>
  <version>0.1.0</version>
  <description>
    Dense monocular optical flow for driving scenes: the static background (moved only by the
    ego-car) and each rigidly moving traffic participant (given by instance masks) are solved as
    1D searches along their own epipolar lines, with a learned siamese matcher, semi-global
    matching and slanted-plane smoothing (Bai, Luo, Kundu, Urtasun, ECCV 2016). A ROS-free core
    library, command-line tools for KITTI-layout datasets, and a nodelet.
  </description>
  <maintainer email="semantic-flow@example.org">semantic_flow developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>

  <depend>roscpp</depend>
  <depend>nodelet</depend>
  <depend>pluginlib</depend>
  <depend>image_transport</depend>
  <depend>cv_bridge</depend>
  <depend>message_filters</depend>
  <depend>sensor_msgs</depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>visualization_msgs</depend>
  <depend>diagnostic_updater</depend>
  <depend>tf2</depend>
  <depend>tf2_ros</depend>
  <depend>tf2_msgs</depend>
  <depend>tf2_geometry_msgs</depend>
  <depend>pcl_conversions</depend>
  <depend>pcl_ros</depend>
  <depend>dynamic_reconfigure</depend>
  <depend>rosbag</depend>
  <depend>eigen</depend>
  <depend>libopencv-dev</depend>
  <depend>libtorch-dev</depend>
  <depend>nlohmann-json3-dev</depend>

  <build_depend>message_generation</build_depend>
  <exec_depend>message_runtime</exec_depend>
  <exec_depend>rviz</exec_depend>
  <exec_depend>libtcmalloc-minimal4</exec_depend>

  <test_depend>rostest</test_depend>
  <test_depend>gtest</test_depend>
  <test_depend>roslaunch</test_depend>

  <export>
    <nodelet plugin="${prefix}/nodelet_plugins.xml"/>
  </export>
</package>
