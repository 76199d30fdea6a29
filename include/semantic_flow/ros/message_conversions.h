#pragma once
// Conversions between ROS messages and the core library's plain types (ROS layer only).
#include <string>
#include <vector>

#include <sensor_msgs/Image.h>
#include <std_msgs/Header.h>
#include <opencv2/core.hpp>

#include "semantic_flow/ObjectMotionArray.h"
#include "semantic_flow/flow_field.h"
#include "semantic_flow/pipeline/flow_pipeline.h"

namespace semantic_flow {

// mono8, mono16, rgb8, bgr8, rgba8, bgra8 (and 8UC1/8UC3/16UC1) -> BGR8 (a copy). Returns false
// with the reason for any other encoding or a malformed message; never throws.
bool imageToBgr8(const sensor_msgs::Image& msg, cv::Mat& bgr, std::string* why);
// mono16/16UC1 or mono8/8UC1 instance ids -> CV_16U. False with the reason otherwise.
bool masksToIds(const sensor_msgs::Image& msg, cv::Mat& ids, std::string* why);
// CV_32FC2 flow -> a 32FC2 image; invalid pixels are NaN.
sensor_msgs::ImagePtr flowToMessage(const FlowField& flow, const std_msgs::Header& header);
// Per-object geometry; header = the previous frame's (the flow's), current_stamp = this frame's.
ObjectMotionArray objectsToMessage(const std::vector<ObjectReport>& objects,
                                   const std_msgs::Header& header, const ros::Time& current_stamp);

}  // namespace semantic_flow
