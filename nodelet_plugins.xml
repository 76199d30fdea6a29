<library path="lib/libsemantic_flow_nodelet">
  <class name="semantic_flow/FlowNodelet" type="semantic_flow::FlowNodelet"
         base_class_type="nodelet::Nodelet">
    <description>
      Dense monocular optical flow: per-object epipolar SGM and background vz-ratio flow
      (Bai et al., ECCV 2016). Subscribes image, instances, camera_info; publishes flow,
      flow_color, confidence, objects and /diagnostics.
    </description>
  </class>
</library>
