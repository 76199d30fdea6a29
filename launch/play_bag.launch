<launch>
  <!-- Plays a bag (e.g. one written by sf_bag) into semantic_flow, optionally with rviz:
         roslaunch semantic_flow play_bag.launch bag:=/tmp/seq1.bag rviz:=true
       rosbag play publishes /clock (use_sim_time), so stamps, tf and rviz follow the bag's time.
       Every argument can be overridden on the command line. -->
  <arg name="bag" doc="the bag to play (absolute path)"/>
  <arg name="rviz" default="true"/>
  <arg name="rviz_config" default="$(find semantic_flow)/rviz/semantic_flow.rviz"/>

  <!-- rosbag play. The pipeline takes seconds per frame and a frame arriving while it is busy
       replaces the waiting one, so at rate 1 the flow spans several bag frames: slow the bag
       down (rate:=0.02 plays a 10 Hz frame every 5 s) to get the flow of consecutive frames.
       (rosbag's rate-control topic cannot pace it: the flow is stamped with the previous frame,
       one frame behind the bag, so playback would wait for a flow that needs the next frame.) -->
  <arg name="rate" default="1.0"/>
  <arg name="loop" default="false"/>
  <arg name="start" default="0" doc="seconds into the bag"/>
  <arg name="duration" default="0" doc="seconds played (0: to the end)"/>
  <arg name="delay" default="5" doc="seconds after advertising, so the nodelet can subscribe"/>
  <arg name="pause" default="false" doc="start paused (space in the player's terminal resumes)"/>
  <arg name="use_sim_time" default="true"/>

  <!-- The bag's topics (sf_bag's defaults). -->
  <arg name="image" default="/camera/image_raw"/>
  <arg name="camera_info" default="/camera/camera_info"/>
  <arg name="instances" default="/camera/instances"/>
  <!-- Masks: off by default, as in a real recorded drive (KITTI odometry); sf_bag writes them for
       synthetic drives and for KITTI-layout pairs with instance/: pass use_masks:=true there. -->
  <arg name="use_masks" default="false"/>

  <!-- semantic_flow.launch's arguments, passed through. Half resolution by default: full
       resolution takes several times longer per frame. -->
  <arg name="namespace" default="semantic_flow"/>
  <arg name="manager" default="semantic_flow_manager"/>
  <arg name="start_manager" default="true"/>
  <arg name="model" default="$(find semantic_flow)/models/matcher_synthetic.sfnet"/>
  <arg name="descriptor" default="network"/>
  <arg name="precision" default="int8"/>
  <arg name="processing_scale" default="0.5"/>
  <arg name="approximate_sync" default="false"/>
  <arg name="queue_size" default="5"/>
  <arg name="mask_timeout" default="1.0"/>
  <arg name="always_subscribe" default="false"/>
  <!-- tf: sf_bag writes the ground-truth camera poses as world -> camera, so the nodelet uses
       them as the ego-motion prior and reports its own estimate against them. fixed_frame:=""
       turns that off (a bag without poses, e.g. one of independent pairs, has no such tf). -->
  <arg name="fixed_frame" default="world"/>
  <arg name="tf_timeout" default="0.1"/>
  <arg name="max_cloud_depth" default="80.0"/>
  <arg name="cloud_stride" default="2"/>
  <arg name="marker_size" default="2.0"/>
  <!-- the manager's allocator (semantic_flow.launch) -->
  <arg name="preload" default="libtcmalloc_minimal.so.4"/>

  <param name="use_sim_time" value="$(arg use_sim_time)"/>

  <!-- One $(eval) builds the whole command line: roslaunch allows no other substitution beside
       it, and the optional flags appear only when asked for. -->
  <node pkg="rosbag" type="play" name="player" output="screen"
        args="$(eval '--clock -r %s -s %s -d %s' % (rate, start, delay)
              + (' -u %s' % duration if float(duration) > 0 else '')
              + (' -l' if loop else '') + (' --pause' if pause else '')
              + ' ' + str(bag))"/>

  <include file="$(find semantic_flow)/launch/semantic_flow.launch">
    <arg name="image" value="$(arg image)"/>
    <arg name="camera_info" value="$(arg camera_info)"/>
    <arg name="instances" value="$(arg instances)"/>
    <arg name="use_masks" value="$(arg use_masks)"/>
    <arg name="namespace" value="$(arg namespace)"/>
    <arg name="manager" value="$(arg manager)"/>
    <arg name="start_manager" value="$(arg start_manager)"/>
    <arg name="model" value="$(arg model)"/>
    <arg name="descriptor" value="$(arg descriptor)"/>
    <arg name="precision" value="$(arg precision)"/>
    <arg name="processing_scale" value="$(arg processing_scale)"/>
    <arg name="approximate_sync" value="$(arg approximate_sync)"/>
    <arg name="queue_size" value="$(arg queue_size)"/>
    <arg name="mask_timeout" value="$(arg mask_timeout)"/>
    <arg name="always_subscribe" value="$(arg always_subscribe)"/>
    <arg name="fixed_frame" value="$(arg fixed_frame)"/>
    <arg name="tf_timeout" value="$(arg tf_timeout)"/>
    <arg name="max_cloud_depth" value="$(arg max_cloud_depth)"/>
    <arg name="cloud_stride" value="$(arg cloud_stride)"/>
    <arg name="marker_size" value="$(arg marker_size)"/>
    <arg name="preload" value="$(arg preload)"/>
  </include>

  <!-- The rviz config shows the nodelet's input as <namespace>/image: point it at the bag's. -->
  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(arg rviz_config)">
    <remap from="/$(arg namespace)/image" to="$(arg image)"/>
  </node>
</launch>
