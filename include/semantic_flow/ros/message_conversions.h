#pragma once
// Conversions between ROS messages and the core library's plain types (ROS layer only).
#include <string>
#include <vector>

#include <geometry_msgs/Transform.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/PointCloud2.h>
#include <std_msgs/Header.h>
#include <visualization_msgs/MarkerArray.h>
#include <opencv2/core.hpp>

#include "semantic_flow/ObjectMotionArray.h"
#include "semantic_flow/flow_field.h"
#include "semantic_flow/geometry/flow_triangulation.h"
#include "semantic_flow/geometry/rigid_motion.h"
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

// ---- the displays (overlay, markers, point cloud); one colour per instance id in all three

// BGR colour of an instance id: grey for the background (0), otherwise a hue from the golden
// angle (neighbouring ids differ clearly), the same for an id in every frame.
cv::Vec3b instanceColour(int id);

// The previous image (BGR8) with each instance tinted in its colour and outlined, its id and
// status, and each part's epipolar geometry in image 1 (the overlay lives on the previous
// frame): the image-1 epipole (F e1 = 0, the focus of expansion for forward motion; a cross,
// when inside the image) and a few epipolar lines (through e1 and points of the part: the
// background's across the image, an object's within its bounding box). Parts with a zero F get
// no lines. instances: CV_16U ids or empty.
cv::Mat drawOverlay(const cv::Mat& image, const cv::Mat& instances,
                    const std::vector<ObjectReport>& objects);

// What the marker of one part shows.
struct PartMarker {
  int instance_id = 0;
  std::string status;  // ObjectReport::status
  int inliers = 0;
  bool has_direction = false;
  // Background: the camera's own direction of travel (-R^T t, camera-1 frame); objects: the
  // apparent translation t of their points (X2 = R X1 + t), i.e. +-K^-1 e2 signed by cheirality.
  Eigen::Vector3d direction = Eigen::Vector3d::UnitZ();
  Eigen::Vector3d anchor = Eigen::Vector3d::Zero();  // where the arrow starts (camera-1 frame)
  std::string note;                                  // appended to the text
};
// A DELETEALL marker first (stale parts disappear), then per part an arrow (id 2 * instance_id,
// when has_direction) of `arrow_length` and a text (id 2 * instance_id + 1: id, status,
// inliers, note) above its anchor; namespace "semantic_flow", frame = header's.
visualization_msgs::MarkerArray markersToMessage(const std::vector<PartMarker>& parts,
                                                 const std_msgs::Header& header,
                                                 double arrow_length);

// The triangulated points as a PCL XYZRGB cloud (pcl_conversions): background points in their
// pixel's image colour, object points in their instance colour. image: BGR8 of the flow's
// first frame. Unorganised (height 1), dense (no NaN).
sensor_msgs::PointCloud2 cloudToMessage(const SceneTriangulation& scene, const cv::Mat& image,
                                        const std_msgs::Header& header);

// tf <-> the core's motions (the rotation as a unit quaternion).
RigidMotion transformToMotion(const geometry_msgs::Transform& t);
geometry_msgs::Transform motionToTransform(const RigidMotion& m);

}  // namespace semantic_flow
