<launch>
  <!-- semantic_flow in a nodelet manager. Every argument can be overridden on the command line,
       e.g. roslaunch semantic_flow semantic_flow.launch image:=/kitti/camera_gray_left/image_raw -->
  <arg name="manager" default="semantic_flow_manager"/>
  <arg name="start_manager" default="true"/>
  <arg name="image" default="image"/>
  <arg name="instances" default="instances"/>
  <arg name="camera_info" default="camera_info"/>
  <arg name="namespace" default="semantic_flow"/>
  <arg name="model" default="$(find semantic_flow)/models/matcher_synthetic.sfnet"/>
  <arg name="descriptor" default="network"/>
  <arg name="precision" default="int8"/>
  <arg name="use_masks" default="true"/>
  <arg name="approximate_sync" default="false"/>
  <arg name="queue_size" default="5"/>
  <arg name="mask_timeout" default="1.0"/>
  <arg name="always_subscribe" default="false"/>
  <arg name="processing_scale" default="1.0"/>
  <!-- tf: a fixed frame (odom, map, world) enables the ego-motion prior; empty = off -->
  <arg name="fixed_frame" default=""/>
  <arg name="tf_timeout" default="0.1"/>
  <arg name="max_cloud_depth" default="80.0"/>
  <arg name="cloud_stride" default="2"/>
  <arg name="marker_size" default="2.0"/>
  <!-- Allocator of the manager started here. The network's and the stages' large buffers
       page-fault on every frame with glibc's malloc (it maps blocks over 32 MB afresh each
       time); tcmalloc keeps them. A nodelet cannot swap the allocator of a running manager, so
       a manager of your own needs the same LD_PRELOAD; libc.so.6 = glibc's malloc. -->
  <arg name="preload" default="libtcmalloc_minimal.so.4"/>

  <group ns="$(arg namespace)">
    <node if="$(arg start_manager)" pkg="nodelet" type="nodelet" name="$(arg manager)"
          args="manager" output="screen">
      <env name="LD_PRELOAD" value="$(arg preload)"/>
    </node>
    <node pkg="nodelet" type="nodelet" name="flow"
          args="load semantic_flow/FlowNodelet $(arg manager)" output="screen">
      <remap from="image" to="$(arg image)"/>
      <remap from="instances" to="$(arg instances)"/>
      <remap from="camera_info" to="$(arg camera_info)"/>
      <param name="model" value="$(arg model)"/>
      <param name="descriptor" value="$(arg descriptor)"/>
      <param name="precision" value="$(arg precision)"/>
      <param name="use_masks" value="$(arg use_masks)"/>
      <param name="approximate_sync" value="$(arg approximate_sync)"/>
      <param name="queue_size" value="$(arg queue_size)"/>
      <param name="mask_timeout" value="$(arg mask_timeout)"/>
      <param name="always_subscribe" value="$(arg always_subscribe)"/>
      <param name="processing_scale" value="$(arg processing_scale)"/>
      <param name="fixed_frame" value="$(arg fixed_frame)"/>
      <param name="tf_timeout" value="$(arg tf_timeout)"/>
      <param name="max_cloud_depth" value="$(arg max_cloud_depth)"/>
      <param name="cloud_stride" value="$(arg cloud_stride)"/>
      <param name="marker_size" value="$(arg marker_size)"/>
    </node>
  </group>
</launch>
