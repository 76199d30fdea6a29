<launch>
  <!-- The demo: a synthetic drive generated on the spot from a seed (synthetic_drive), the
       semantic_flow nodelet on it (semantic_flow.launch), and optionally rviz. synthetic_drive
       prints each pair's KITTI Fl, EPE and latency against the exact ground truth and a summary,
       then exits, which ends the launch (required). Every argument can be overridden, e.g.
         roslaunch semantic_flow demo.launch frames:=4 width:=414 height:=125 descriptor:=census
         roslaunch semantic_flow demo.launch rviz:=true -->
  <arg name="namespace" default="semantic_flow"/>
  <!-- the drive -->
  <arg name="seed" default="2016"/>
  <arg name="frames" default="8"/>
  <arg name="width" default="621"/>
  <arg name="height" default="188"/>
  <arg name="rate" default="10.0"/>
  <!-- true: the next frame goes out once the previous flow arrived (or flow_timeout passed);
       false: frames at `rate` like a camera (the nodelet drops what it cannot keep up with). -->
  <arg name="wait_for_flow" default="true"/>
  <arg name="flow_timeout" default="300.0"/>
  <arg name="startup_timeout" default="300.0"/>
  <!-- instance masks published by the drive and used by the nodelet -->
  <arg name="masks" default="true"/>
  <arg name="photometric" default="true"/>
  <arg name="prerender" default="0"/>
  <!-- seconds the drive stays after its summary before the launch ends (rviz keeps the last
       frame on screen meanwhile) -->
  <arg name="linger" default="0.0"/>
  <arg name="world_frame" default="world"/>
  <arg name="camera_frame" default="camera"/>
  <!-- the pipeline -->
  <arg name="model" default="$(find semantic_flow)/models/matcher_synthetic.sfnet"/>
  <arg name="descriptor" default="network"/>
  <arg name="precision" default="int8"/>
  <arg name="processing_scale" default="1.0"/>
  <arg name="mask_timeout" default="1.0"/>
  <!-- tf: empty (default) scores the camera-only method; fixed_frame:=world gives the nodelet the
       drive's ground-truth poses as its ego-motion prior (then no longer camera-only). -->
  <arg name="fixed_frame" default=""/>
  <arg name="tf_timeout" default="0.1"/>
  <arg name="max_cloud_depth" default="80.0"/>
  <arg name="cloud_stride" default="2"/>
  <arg name="marker_size" default="2.0"/>
  <!-- the manager's allocator (semantic_flow.launch) -->
  <arg name="preload" default="libtcmalloc_minimal.so.4"/>
  <!-- rviz: its layout names the topics of the default namespace (/semantic_flow/...); with
       another namespace, pass a config that names yours. -->
  <arg name="rviz" default="false"/>
  <arg name="rviz_config" default="$(find semantic_flow)/rviz/semantic_flow.rviz"/>

  <group ns="$(arg namespace)">
    <node pkg="semantic_flow" type="synthetic_drive" name="synthetic_drive" output="screen"
          required="true">
      <param name="seed" value="$(arg seed)"/>
      <param name="frames" value="$(arg frames)"/>
      <param name="width" value="$(arg width)"/>
      <param name="height" value="$(arg height)"/>
      <param name="rate" value="$(arg rate)"/>
      <param name="wait_for_flow" value="$(arg wait_for_flow)"/>
      <param name="flow_timeout" value="$(arg flow_timeout)"/>
      <param name="startup_timeout" value="$(arg startup_timeout)"/>
      <param name="masks" value="$(arg masks)"/>
      <param name="photometric" value="$(arg photometric)"/>
      <param name="prerender" value="$(arg prerender)"/>
      <param name="world_frame" value="$(arg world_frame)"/>
      <param name="camera_frame" value="$(arg camera_frame)"/>
      <param name="linger" value="$(arg linger)"/>
      <!-- with rviz, the first frame waits (up to 30 s) until rviz subscribed to the image too -->
      <param if="$(arg rviz)" name="min_image_subscribers" value="2"/>
    </node>
  </group>

  <!-- The drive publishes image, instances and camera_info in the namespace, where the nodelet
       looks for them by default. -->
  <include file="$(find semantic_flow)/launch/semantic_flow.launch">
    <arg name="namespace" value="$(arg namespace)"/>
    <arg name="image" value="image"/>
    <arg name="instances" value="instances"/>
    <arg name="camera_info" value="camera_info"/>
    <arg name="model" value="$(arg model)"/>
    <arg name="descriptor" value="$(arg descriptor)"/>
    <arg name="precision" value="$(arg precision)"/>
    <arg name="use_masks" value="$(arg masks)"/>
    <arg name="mask_timeout" value="$(arg mask_timeout)"/>
    <arg name="processing_scale" value="$(arg processing_scale)"/>
    <arg name="fixed_frame" value="$(arg fixed_frame)"/>
    <arg name="tf_timeout" value="$(arg tf_timeout)"/>
    <arg name="max_cloud_depth" value="$(arg max_cloud_depth)"/>
    <arg name="cloud_stride" value="$(arg cloud_stride)"/>
    <arg name="marker_size" value="$(arg marker_size)"/>
    <arg name="preload" value="$(arg preload)"/>
  </include>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(arg rviz_config)"/>
</launch>
