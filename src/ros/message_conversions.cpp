#include "semantic_flow/ros/message_conversions.h"

#include <limits>

#include <cv_bridge/cv_bridge.h>
#include <sensor_msgs/image_encodings.h>
#include <opencv2/imgproc.hpp>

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
    cv::Mat grey;
    v.convertTo(grey, CV_8U, 1.0 / 256.0);
    cv::cvtColor(grey, bgr, cv::COLOR_GRAY2BGR);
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

}  // namespace semantic_flow
