#include "semantic_flow/ros/message_conversions.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include <cv_bridge/cv_bridge.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl_conversions/pcl_conversions.h>
#include <sensor_msgs/image_encodings.h>
#include <Eigen/Geometry>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/image_conversion.h"

namespace semantic_flow {

namespace enc = sensor_msgs::image_encodings;

namespace {

// A view of the message's pixels (no copy) after checking its size fields, or false.
bool view(const sensor_msgs::Image& msg, int type, cv::Mat& out, std::string* why) {
  const size_t elem = CV_ELEM_SIZE(type);
  if (msg.width == 0 || msg.height == 0 || msg.step < msg.width * elem ||
      msg.data.size() < static_cast<size_t>(msg.step) * msg.height) {
    if (why) *why = "malformed image message (size/step/data disagree)";
    return false;
  }
  if (msg.is_bigendian && CV_ELEM_SIZE1(type) > 1) {
    if (why) *why = "big-endian 16-bit images are not supported";
    return false;
  }
  out = cv::Mat(static_cast<int>(msg.height), static_cast<int>(msg.width), type,
                const_cast<uint8_t*>(msg.data.data()), msg.step);
  return true;
}

}  // namespace

bool imageToBgr8(const sensor_msgs::Image& msg, cv::Mat& bgr, std::string* why) {
  const std::string& e = msg.encoding;
  cv::Mat v;
  if (e == enc::MONO8 || e == enc::TYPE_8UC1) {
    if (!view(msg, CV_8UC1, v, why)) return false;
    cv::cvtColor(v, bgr, cv::COLOR_GRAY2BGR);
  } else if (e == enc::MONO16 || e == enc::TYPE_16UC1) {
    if (!view(msg, CV_16UC1, v, why)) return false;
    bgr = toBgr8(v);  // 65535 -> 255, as the pipeline scales 16-bit inputs
  } else if (e == enc::BGR8 || e == enc::TYPE_8UC3) {
    if (!view(msg, CV_8UC3, v, why)) return false;
    bgr = v.clone();
  } else if (e == enc::RGB8) {
    if (!view(msg, CV_8UC3, v, why)) return false;
    cv::cvtColor(v, bgr, cv::COLOR_RGB2BGR);
  } else if (e == enc::BGRA8) {
    if (!view(msg, CV_8UC4, v, why)) return false;
    cv::cvtColor(v, bgr, cv::COLOR_BGRA2BGR);
  } else if (e == enc::RGBA8) {
    if (!view(msg, CV_8UC4, v, why)) return false;
    cv::cvtColor(v, bgr, cv::COLOR_RGBA2BGR);
  } else {
    if (why) {
      *why = "unsupported encoding '" + e + "' (want mono8, mono16, rgb8, bgr8, rgba8 or bgra8)";
    }
    return false;
  }
  return true;
}

bool masksToIds(const sensor_msgs::Image& msg, cv::Mat& ids, std::string* why) {
  const std::string& e = msg.encoding;
  cv::Mat v;
  if (e == enc::MONO16 || e == enc::TYPE_16UC1) {
    if (!view(msg, CV_16UC1, v, why)) return false;
    ids = v.clone();
  } else if (e == enc::MONO8 || e == enc::TYPE_8UC1) {
    if (!view(msg, CV_8UC1, v, why)) return false;
    v.convertTo(ids, CV_16U);
  } else {
    if (why) *why = "unsupported mask encoding '" + e + "' (want mono16/16UC1 or mono8/8UC1 ids)";
    return false;
  }
  return true;
}

sensor_msgs::ImagePtr flowToMessage(const FlowField& flow, const std_msgs::Header& header) {
  cv::Mat out = flow.flow.clone();
  if (!flow.valid.empty()) {
    const float nan = std::numeric_limits<float>::quiet_NaN();
    out.setTo(cv::Scalar(nan, nan), flow.valid == 0);
  }
  return cv_bridge::CvImage(header, enc::TYPE_32FC2, out).toImageMsg();
}

ObjectMotionArray objectsToMessage(const std::vector<ObjectReport>& objects,
                                   const std_msgs::Header& header, const ros::Time& current_stamp) {
  ObjectMotionArray msg;
  msg.header = header;
  msg.previous_stamp = header.stamp;
  msg.current_stamp = current_stamp;
  for (const auto& o : objects) {
    ObjectMotion m;
    m.instance_id = static_cast<uint16_t>(o.instance_id);
    for (int i = 0; i < 9; ++i) m.F[i] = o.F(i / 3, i % 3);
    m.inlier_count = static_cast<uint32_t>(std::max(0, o.inliers));
    m.match_count = static_cast<uint32_t>(std::max(0, o.matches));
    m.residual_px = static_cast<float>(o.residual_px);
    if (o.status == "ok") {
      m.status = ObjectMotion::STATUS_OK;
    } else if (o.status == "fallback") {
      m.status = ObjectMotion::STATUS_FALLBACK;
    } else if (o.status == "degenerate") {
      m.status = ObjectMotion::STATUS_DEGENERATE;
    } else {
      m.status = ObjectMotion::STATUS_FAILED;
    }
    m.status_text = o.status_text;
    m.epipole_x = o.epipole.x();
    m.epipole_y = o.epipole.y();
    m.epipole_at_infinity = o.epipole_at_infinity;
    m.pixel_count = static_cast<uint32_t>(std::max(0, o.pixels));
    msg.objects.push_back(m);
  }
  return msg;
}

namespace {

bool isZero(const Eigen::Matrix3d& F) {
  return !(F.cwiseAbs().maxCoeff() > 0.0);
}

// The image-1 epipole of F (homogeneous, last coordinate >= 0).
Eigen::Vector3d imageOneEpipole(const Eigen::Matrix3d& F) {
  return epipoles(F).e1;
}

// The epipolar line of image 1 through pixel p (all of them pass through e1), clipped to
// `box`; false when it misses the box or p is the epipole.
bool epipolarSegment(const Eigen::Vector3d& e1, const Eigen::Vector2d& p, const cv::Rect& box,
                     cv::Point* a, cv::Point* b) {
  Eigen::Vector2d d;
  if (e1.z() * 1e6 > e1.head<2>().norm()) {
    d = e1.head<2>() / e1.z() - p;
  } else {
    d = e1.head<2>();  // at infinity: the lines are parallel to its direction
  }
  if (!(d.norm() > 1e-6)) return false;
  d.normalize();
  const double reach = 4.0 * (box.width + box.height);
  *a = cv::Point(static_cast<int>(std::lround(p.x() - reach * d.x())),
                 static_cast<int>(std::lround(p.y() - reach * d.y())));
  *b = cv::Point(static_cast<int>(std::lround(p.x() + reach * d.x())),
                 static_cast<int>(std::lround(p.y() + reach * d.y())));
  return cv::clipLine(box, *a, *b);
}

void outlinedText(cv::Mat& img, const std::string& text, cv::Point at, double scale,
                  const cv::Scalar& colour) {
  cv::putText(img, text, at, cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(0, 0, 0), 3, cv::LINE_AA);
  cv::putText(img, text, at, cv::FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv::LINE_AA);
}

std_msgs::ColorRGBA rgba(const cv::Vec3b& bgr) {
  std_msgs::ColorRGBA c;
  c.r = bgr[2] / 255.f;
  c.g = bgr[1] / 255.f;
  c.b = bgr[0] / 255.f;
  c.a = 1.f;
  return c;
}

geometry_msgs::Point point(const Eigen::Vector3d& X) {
  geometry_msgs::Point p;
  p.x = X.x();
  p.y = X.y();
  p.z = X.z();
  return p;
}

}  // namespace

cv::Vec3b instanceColour(int id) {
  if (id == 0) return cv::Vec3b(160, 160, 160);
  // Golden-angle hues at full saturation (OpenCV's 8-bit hue runs over 0..180).
  const double hue = std::fmod(id * 137.50776, 360.0) / 2.0;
  cv::Mat hsv(1, 1, CV_8UC3, cv::Scalar(hue, 230, 255)), bgr;
  cv::cvtColor(hsv, bgr, cv::COLOR_HSV2BGR);
  return bgr.at<cv::Vec3b>(0, 0);
}

cv::Mat drawOverlay(const cv::Mat& image, const cv::Mat& instances,
                    const std::vector<ObjectReport>& objects) {
  cv::Mat out = image.clone();
  const cv::Rect frame(0, 0, out.cols, out.rows);
  const double text_scale = std::max(0.35, out.cols / 1800.0);
  const int line_height = static_cast<int>(std::lround(28 * text_scale)) + 2;
  int background_rows = 0;
  for (const ObjectReport& o : objects) {
    const cv::Vec3b c = instanceColour(o.instance_id);
    const cv::Scalar colour(c[0], c[1], c[2]);
    cv::Rect box = frame;
    if (o.instance_id != 0) {
      if (instances.empty()) continue;
      const cv::Mat mask = instances == o.instance_id;
      box = cv::boundingRect(mask);
      if (box.area() == 0) continue;
      cv::Mat tinted;
      cv::addWeighted(out, 0.55, cv::Mat(out.size(), out.type(), colour), 0.45, 0.0, tinted);
      tinted.copyTo(out, mask);
      std::vector<std::vector<cv::Point>> contours;
      cv::findContours(mask, contours, cv::RETR_EXTERNAL, cv::CHAIN_APPROX_SIMPLE);
      cv::drawContours(out, contours, -1, colour, 1, cv::LINE_AA);
    }
    // Epipolar lines and the epipole of image 1.
    if (!isZero(o.F) && o.F.allFinite()) {
      const Eigen::Vector3d e1 = imageOneEpipole(o.F);
      std::vector<Eigen::Vector2d> through;
      if (o.instance_id == 0) {
        for (int k = 0; k < 8; ++k)
          through.emplace_back((k + 0.5) * out.cols / 8.0, 0.9 * out.rows);
      } else {
        const double cy = box.y + 0.5 * box.height;
        for (double fx : {0.2, 0.5, 0.8}) through.emplace_back(box.x + fx * box.width, cy);
      }
      const cv::Scalar line_colour = o.instance_id == 0 ? cv::Scalar(255, 255, 255) : colour;
      for (const Eigen::Vector2d& p : through) {
        cv::Point a, b;
        if (epipolarSegment(e1, p, box, &a, &b)) cv::line(out, a, b, line_colour, 1, cv::LINE_AA);
      }
      if (e1.z() * 1e6 > e1.head<2>().norm()) {
        const Eigen::Vector2d e = e1.head<2>() / e1.z();
        if (frame.contains(cv::Point(static_cast<int>(e.x()), static_cast<int>(e.y())))) {
          const cv::Point at(static_cast<int>(std::lround(e.x())),
                             static_cast<int>(std::lround(e.y())));
          cv::drawMarker(out, at, cv::Scalar(0, 0, 0), cv::MARKER_CROSS, 15, 4);
          cv::drawMarker(out, at, line_colour, cv::MARKER_CROSS, 15, 2);
        }
      }
    }
    // Id and status: the background's in the top-left corner, an object's above its box.
    const std::string label =
        (o.instance_id == 0 ? std::string("bg") : std::to_string(o.instance_id)) + " " + o.status +
        " " + std::to_string(o.inliers) + " inl";
    cv::Point at(box.x + 2, box.y > line_height ? box.y - 3 : box.y + line_height);
    if (o.instance_id == 0) at = cv::Point(4, line_height * ++background_rows);
    outlinedText(out, label, at, text_scale, colour);
  }
  return out;
}

visualization_msgs::MarkerArray markersToMessage(const std::vector<PartMarker>& parts,
                                                 const std_msgs::Header& header,
                                                 double arrow_length) {
  visualization_msgs::MarkerArray msg;
  visualization_msgs::Marker clear;
  clear.header = header;
  clear.ns = "semantic_flow";
  clear.action = visualization_msgs::Marker::DELETEALL;
  msg.markers.push_back(clear);
  for (const PartMarker& p : parts) {
    const std_msgs::ColorRGBA colour = rgba(instanceColour(p.instance_id));
    visualization_msgs::Marker m;
    m.header = header;
    m.ns = "semantic_flow";
    m.action = visualization_msgs::Marker::ADD;
    m.pose.orientation.w = 1.0;
    m.color = colour;
    if (p.has_direction) {
      m.id = 2 * p.instance_id;
      m.type = visualization_msgs::Marker::ARROW;
      m.points.push_back(point(p.anchor));
      m.points.push_back(point(p.anchor + arrow_length * p.direction.normalized()));
      m.scale.x = 0.08 * arrow_length;  // shaft diameter
      m.scale.y = 0.18 * arrow_length;  // head diameter
      m.scale.z = 0.3 * arrow_length;   // head length
      msg.markers.push_back(m);
      m.points.clear();
    }
    m.id = 2 * p.instance_id + 1;
    m.type = visualization_msgs::Marker::TEXT_VIEW_FACING;
    // Above the anchor: y points down in the camera's optical frame.
    m.pose.position = point(p.anchor - Eigen::Vector3d(0, 0.4 * arrow_length, 0));
    m.scale.x = m.scale.y = 0;
    m.scale.z = 0.25 * arrow_length;  // text height
    m.text = (p.instance_id == 0 ? std::string("ego") : "id " + std::to_string(p.instance_id)) +
             " " + p.status + " " + std::to_string(p.inliers) + " inl" +
             (p.note.empty() ? "" : " " + p.note);
    msg.markers.push_back(m);
  }
  return msg;
}

sensor_msgs::PointCloud2 cloudToMessage(const SceneTriangulation& scene, const cv::Mat& image,
                                        const std_msgs::Header& header) {
  pcl::PointCloud<pcl::PointXYZRGB> cloud;
  cloud.reserve(scene.points.size());
  for (const ScenePoint& s : scene.points) {
    cv::Vec3b c = instanceColour(s.instance_id);
    if (s.instance_id == 0 && image.type() == CV_8UC3 && s.v >= 0 && s.u >= 0 && s.v < image.rows &&
        s.u < image.cols) {
      c = image.at<cv::Vec3b>(s.v, s.u);
    }
    pcl::PointXYZRGB p(c[2], c[1], c[0]);
    p.x = s.X.x();
    p.y = s.X.y();
    p.z = s.X.z();
    cloud.push_back(p);
  }
  cloud.width = static_cast<uint32_t>(cloud.size());
  cloud.height = 1;
  cloud.is_dense = true;
  sensor_msgs::PointCloud2 msg;
  pcl::toROSMsg(cloud, msg);
  msg.header = header;
  return msg;
}

RigidMotion transformToMotion(const geometry_msgs::Transform& t) {
  const Eigen::Quaterniond q(t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z);
  return RigidMotion(q.normalized().toRotationMatrix(),
                     Eigen::Vector3d(t.translation.x, t.translation.y, t.translation.z));
}

geometry_msgs::Transform motionToTransform(const RigidMotion& m) {
  geometry_msgs::Transform t;
  const Eigen::Quaterniond q(m.R);
  t.rotation.w = q.w();
  t.rotation.x = q.x();
  t.rotation.y = q.y();
  t.rotation.z = q.z();
  t.translation.x = m.t.x();
  t.translation.y = m.t.y();
  t.translation.z = m.t.z();
  return t;
}

}  // namespace semantic_flow
