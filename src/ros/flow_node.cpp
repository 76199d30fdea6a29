// semantic_flow_node: a standalone node that loads semantic_flow/FlowNodelet, for users who do
// not run a nodelet manager. Parameters and topics are the nodelet's (README, "ROS interface").
#include <nodelet/loader.h>
#include <ros/ros.h>

int main(int argc, char** argv) {
  ros::init(argc, argv, "semantic_flow");
  nodelet::Loader loader;
  nodelet::M_string remappings(ros::names::getRemappings());
  nodelet::V_string my_argv(argv + 1, argv + argc);
  if (!loader.load(ros::this_node::getName(), "semantic_flow/FlowNodelet", remappings, my_argv)) {
    ROS_FATAL("could not load semantic_flow/FlowNodelet");
    return 1;
  }
  ros::spin();
  return 0;
}
