#include "semantic_flow/ros/bag_writer.h"

#include <chrono>
#include <cmath>
#include <filesystem>
#include <set>

#include <cv_bridge/cv_bridge.h>
#include <geometry_msgs/TransformStamped.h>
#include <ros/names.h>
#include <rosbag/bag.h>
#include <rosbag/exceptions.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/image_encodings.h>
#include <tf2_msgs/TFMessage.h>
#include <Eigen/Geometry>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace fs = std::filesystem;
namespace enc = sensor_msgs::image_encodings;

namespace {

ros::Duration offset(int frames, double rate) {
  ros::Duration d;
  d.fromNSec(static_cast<int64_t>(std::llround(frames * 1e9 / rate)));
  return d;
}

void checkTopic(const std::string& what, const std::string& topic) {
  std::string why;
  if (topic.empty() || !ros::names::validate(topic, why)) {
    throw Error(what + " '" + topic + "' is not a valid ROS topic name" +
                (why.empty() ? "" : ": " + why));
  }
}

void checkFrame(const std::string& what, const std::string& frame) {
  // tf2 refuses frame ids with a leading slash (tf1 style) and empty ones.
  if (frame.empty() || frame[0] == '/' || frame.find_first_of(" \t\n") != std::string::npos) {
    throw Error(what + " '" + frame + "' is not a valid tf frame id (no leading '/', no spaces)");
  }
}

void checkOptions(const BagOptions& o, const SourceInfo& info) {
  if (!std::isfinite(o.rate) || o.rate <= 0 || o.rate > 1000) {
    throw Error("rate must be within (0, 1000] frames per second");
  }
  if (o.start_time.isZero()) throw Error("the start time must be after 0 (rosbag refuses 0)");
  checkTopic("image topic", o.image_topic);
  checkTopic("camera_info topic", o.camera_info_topic);
  checkTopic("instances topic", o.instances_topic);
  checkTopic("tf topic", o.tf_topic);
  const std::set<std::string> topics = {o.image_topic, o.camera_info_topic, o.instances_topic,
                                        o.tf_topic};
  if (topics.size() != 4)
    throw Error("the image, camera_info, instances and tf topics must differ");
  checkFrame("camera frame", o.frame_id);
  checkFrame("fixed frame", o.fixed_frame);
  if (o.frame_id == o.fixed_frame) throw Error("the camera frame and the fixed frame must differ");
  const std::string unit = info.kind == SourceKind::kPairs ? "pairs" : "frames";
  if (o.start < 0 || o.start >= info.items) {
    throw Error("start " + std::to_string(o.start) + " is outside the source's " +
                std::to_string(info.items) + " " + unit);
  }
  if (o.count == 0 || o.count < -1) throw Error("count must be at least 1 (or -1 for all)");
  if (o.count > 0 && o.start + o.count > info.items) {
    throw Error("start " + std::to_string(o.start) + " + count " + std::to_string(o.count) +
                " goes past the source's " + std::to_string(info.items) + " " + unit);
  }
}

sensor_msgs::CameraInfo cameraInfo(const Eigen::Matrix3d& K, cv::Size size,
                                   const std_msgs::Header& header) {
  sensor_msgs::CameraInfo info;
  info.header = header;
  info.width = size.width;
  info.height = size.height;
  // Rectified images (KITTI): no distortion, identity rectification, P = [K | 0] for one camera.
  info.distortion_model = "plumb_bob";
  info.D.assign(5, 0.0);
  for (int i = 0; i < 9; ++i) info.K[i] = K(i / 3, i % 3);
  info.R = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) info.P[4 * r + c] = K(r, c);
  return info;
}

tf2_msgs::TFMessage poseMessage(const RigidMotion& camera_to_world, const std_msgs::Header& header,
                                const BagOptions& o) {
  // A tf transform parent -> child maps child coordinates into the parent's: exactly the
  // camera-to-world pose (X_world = R X_camera + t).
  geometry_msgs::TransformStamped t;
  t.header.stamp = header.stamp;
  t.header.frame_id = o.fixed_frame;
  t.child_frame_id = o.frame_id;
  t.transform.translation.x = camera_to_world.t.x();
  t.transform.translation.y = camera_to_world.t.y();
  t.transform.translation.z = camera_to_world.t.z();
  Eigen::Quaterniond q(camera_to_world.R);
  q.normalize();
  t.transform.rotation.x = q.x();
  t.transform.rotation.y = q.y();
  t.transform.rotation.z = q.z();
  t.transform.rotation.w = q.w();
  tf2_msgs::TFMessage msg;
  msg.transforms.push_back(t);
  return msg;
}

// The bag under "<path>.active" until commit(); a failure closes and removes it.
class ActiveBag {
 public:
  ActiveBag(const std::string& path, BagCompression compression)
      : path_(path), active_(path + ".active") {
    try {
      bag_.open(active_, rosbag::bagmode::Write);
      bag_.setCompression(compression == BagCompression::kLz4 ? rosbag::compression::LZ4
                          : compression == BagCompression::kBz2
                              ? rosbag::compression::BZ2
                              : rosbag::compression::Uncompressed);
    } catch (const rosbag::BagException& e) {
      throw Error("cannot create bag " + active_ + ": " + e.what());
    }
  }
  ~ActiveBag() {
    if (committed_) return;
    try {
      bag_.close();
    } catch (const std::exception&) {
      // Already failing: the half-written file is removed below either way.
    }
    std::error_code ec;
    fs::remove(active_, ec);
  }
  ActiveBag(const ActiveBag&) = delete;
  ActiveBag& operator=(const ActiveBag&) = delete;

  template <class M>
  void write(const std::string& topic, const ros::Time& time, const M& msg) {
    try {
      bag_.write(topic, time, msg);
    } catch (const rosbag::BagException& e) {
      throw Error("cannot write to bag " + active_ + ": " + e.what());
    }
  }

  void commit() {
    try {
      bag_.close();
    } catch (const rosbag::BagException& e) {
      throw Error("cannot close bag " + active_ + ": " + e.what());
    }
    std::error_code ec;
    fs::rename(active_, path_, ec);
    if (ec) throw Error("cannot rename " + active_ + " to " + path_ + ": " + ec.message());
    committed_ = true;
  }

 private:
  rosbag::Bag bag_;
  std::string path_, active_;
  bool committed_ = false;
};

}  // namespace

BagCompression parseBagCompression(const std::string& text) {
  if (text == "none") return BagCompression::kNone;
  if (text == "lz4") return BagCompression::kLz4;
  if (text == "bz2") return BagCompression::kBz2;
  throw Error("compression must be none, lz4 or bz2, got '" + text + "'");
}

FrameTimes frameTimes(SourceKind kind, int frame_number, int index_in_item,
                      const BagOptions& options) {
  FrameTimes t;
  t.bag = options.start_time + offset(frame_number, options.rate);
  t.header =
      kind == SourceKind::kPairs ? options.start_time + offset(index_in_item, options.rate) : t.bag;
  return t;
}

BagSummary writeBag(const FrameSource& source, const std::string& path, const BagOptions& options,
                    const std::function<void(int, int)>& progress) {
  const SourceInfo& info = source.info();
  checkOptions(options, info);
  std::error_code ec;
  const fs::path out(path);
  if (out.empty() || fs::is_directory(out, ec)) throw Error("output '" + path + "' is a folder");
  if (fs::exists(out, ec) && !options.overwrite) {
    throw Error("output " + path + " exists (pass --force to replace it)");
  }
  const fs::path parent = out.has_parent_path() ? out.parent_path() : fs::path(".");
  if (!fs::is_directory(parent, ec)) throw Error("output folder " + parent.string() + " not found");

  const auto t0 = std::chrono::steady_clock::now();
  const int count = options.count < 0 ? info.items - options.start : options.count;
  BagSummary summary;
  ActiveBag bag(path, options.compression);
  for (int k = 0; k < count; ++k) {
    const std::vector<SourceFrame> frames = source.load(options.start + k);
    for (size_t j = 0; j < frames.size(); ++j) {
      const SourceFrame& f = frames[j];
      const FrameTimes times = frameTimes(info.kind, summary.frames, static_cast<int>(j), options);
      std_msgs::Header header;
      header.stamp = times.header;
      header.frame_id = options.frame_id;
      const std::string encoding = f.image.channels() == 1 ? enc::MONO8 : enc::BGR8;
      if (f.image.depth() != CV_8U || (f.image.channels() != 1 && f.image.channels() != 3)) {
        throw Error(f.name + ": the source gave neither an 8-bit grey nor a BGR image");
      }
      bag.write(options.image_topic, times.bag,
                *cv_bridge::CvImage(header, encoding, f.image).toImageMsg());
      ++summary.messages[options.image_topic];
      if (options.camera_info && f.has_calibration) {
        bag.write(options.camera_info_topic, times.bag, cameraInfo(f.K, f.image.size(), header));
        ++summary.messages[options.camera_info_topic];
      }
      if (options.masks && !f.instances.empty()) {
        if (f.instances.type() != CV_16U || f.instances.size() != f.image.size()) {
          throw Error(f.name + ": its instance mask is not 16-bit ids of the image's size");
        }
        bag.write(options.instances_topic, times.bag,
                  *cv_bridge::CvImage(header, enc::MONO16, f.instances).toImageMsg());
        ++summary.messages[options.instances_topic];
      }
      if (options.tf && f.camera_to_world) {
        bag.write(options.tf_topic, times.bag, poseMessage(*f.camera_to_world, header, options));
        ++summary.messages[options.tf_topic];
      }
      if (summary.frames == 0) summary.first_stamp = times.bag;
      summary.last_stamp = times.bag;
      ++summary.frames;
    }
    ++summary.items;
    if (progress) progress(k + 1, count);
  }
  bag.commit();
  summary.write_seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  summary.bytes = fs::file_size(out, ec);
  return summary;
}

}  // namespace semantic_flow
