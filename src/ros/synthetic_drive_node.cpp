// synthetic_drive: a camera that needs no data. It generates a drive through a synthetic scene
// from a seed (DriveSequence, the project's generator with exact ground truth), publishes it as a
// camera driver would -- image, instance masks, camera_info and the ground-truth camera poses on
// tf -- and scores every flow the semantic_flow nodelet sends back against the exact ground
// truth, printing one line per frame (KITTI Fl, EPE, latency) and a summary. It exits after the
// last frame (non-zero when no flow was scored), so demo.launch ends with it.
//
// Pacing: with ~wait_for_flow (default) frame i + 1 is published only once the flow into frame i
// has arrived (or ~flow_timeout passed), so a slow pipeline is never flooded and every pair is
// consecutive. Without it frames go out at ~rate like a real camera; the nodelet then drops what
// it cannot keep up with, and a flow that skips frames (i -> j, j > i + 1; the `objects` message
// says which) is counted but not scored: DriveSequence has ground truth for consecutive frames.
//
// Rendering happens on a thread ahead of publishing (~prerender frames, default all), so it
// never counts as latency; latency is the wall time from publishing frame i + 1 to receiving the
// flow from frame i into it.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <cv_bridge/cv_bridge.h>
#include <geometry_msgs/TransformStamped.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/image_encodings.h>
#include <tf2_ros/transform_broadcaster.h>
#include <xmlrpcpp/XmlRpcException.h>
#include <Eigen/Geometry>

#include "semantic_flow/ObjectMotionArray.h"
#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace semantic_flow {
namespace {

namespace enc = sensor_msgs::image_encodings;

struct DriveParams {
  int seed = 2016;
  int frames = 8;
  int width = 621;
  int height = 188;
  double rate = 10.0;  // Hz: the stamps' spacing; also the publishing rate without wait_for_flow
  bool wait_for_flow = true;
  double flow_timeout = 300.0;     // s to wait for a flow before going on
  double startup_timeout = 300.0;  // s to wait for the nodelet (it loads the model first)
  bool masks = true;               // publish instance masks
  bool photometric = true;         // exposure changes, noise, vignetting between frames
  int prerender = 0;               // frames rendered ahead; 0 = all
  // Subscribers of `image` to wait for before the first frame (the nodelet + e.g. rviz), for at
  // most ~subscriber_timeout after the nodelet is there, so a viewer sees the drive from frame 0.
  int min_image_subscribers = 1;
  double subscriber_timeout = 30.0;
  // s to wait after those extra subscribers came: rviz subscribes while still setting up its
  // displays, and frames arriving right then crashed it (heap corruption) in 3 of ~12 runs.
  double viewer_settle = 3.0;
  double linger = 0.0;  // s to stay after the summary (a viewer keeps showing the last frame)
  std::string world_frame = "world";
  std::string camera_frame = "camera";
};

// Reads and checks the private parameters; false with the reason when one is out of range.
bool readParams(const ros::NodeHandle& pnh, DriveParams* p, std::string* why) {
  pnh.param("seed", p->seed, p->seed);
  pnh.param("frames", p->frames, p->frames);
  pnh.param("width", p->width, p->width);
  pnh.param("height", p->height, p->height);
  pnh.param("rate", p->rate, p->rate);
  pnh.param("wait_for_flow", p->wait_for_flow, p->wait_for_flow);
  pnh.param("flow_timeout", p->flow_timeout, p->flow_timeout);
  pnh.param("startup_timeout", p->startup_timeout, p->startup_timeout);
  pnh.param("masks", p->masks, p->masks);
  pnh.param("photometric", p->photometric, p->photometric);
  pnh.param("prerender", p->prerender, p->prerender);
  pnh.param("min_image_subscribers", p->min_image_subscribers, p->min_image_subscribers);
  pnh.param("subscriber_timeout", p->subscriber_timeout, p->subscriber_timeout);
  pnh.param("viewer_settle", p->viewer_settle, p->viewer_settle);
  pnh.param("linger", p->linger, p->linger);
  pnh.param("world_frame", p->world_frame, p->world_frame);
  pnh.param("camera_frame", p->camera_frame, p->camera_frame);
  auto fail = [why](const std::string& s) {
    *why = s;
    return false;
  };
  if (p->seed < 0) return fail("~seed must be >= 0 (got " + std::to_string(p->seed) + ")");
  if (p->frames < 2 || p->frames > 100000)
    return fail("~frames must be in [2, 100000] (got " + std::to_string(p->frames) + ")");
  if (p->width < 64 || p->width > 4096 || p->height < 32 || p->height > 4096)
    return fail("~width x ~height must be within 64x32 .. 4096x4096 (got " +
                std::to_string(p->width) + "x" + std::to_string(p->height) + ")");
  if (!(p->rate > 0 && p->rate <= 1000))
    return fail("~rate must be in (0, 1000] Hz (got " + std::to_string(p->rate).substr(0, 12) +
                ")");
  if (!(p->flow_timeout > 0)) return fail("~flow_timeout must be > 0 s");
  if (!(p->startup_timeout > 0)) return fail("~startup_timeout must be > 0 s");
  if (p->prerender < 0) return fail("~prerender must be >= 0 (0 = all frames)");
  if (p->min_image_subscribers < 1) return fail("~min_image_subscribers must be >= 1");
  if (!(p->subscriber_timeout >= 0)) return fail("~subscriber_timeout must be >= 0 s");
  if (!(p->viewer_settle >= 0)) return fail("~viewer_settle must be >= 0 s");
  if (!(p->linger >= 0)) return fail("~linger must be >= 0 s");
  if (p->world_frame.empty() || p->camera_frame.empty() || p->world_frame == p->camera_frame)
    return fail("~world_frame and ~camera_frame must be two different non-empty names");
  return true;
}

struct DriveFrame {
  cv::Mat image;     // CV_8UC3 BGR
  cv::Mat instance;  // CV_16U ids
  RigidMotion camera_to_world;
};

// The part of a pair's ground truth the scoring needs.
struct PairTruth {
  FlowField occ, noc;
  cv::Mat obj_map;
};

// Renders the drive on its own thread, in order, at most `ahead` frames ahead of the publisher.
// Each pair(i) renders one new frame (DriveSequence caches the last), and gives frame i + 1 and
// the ground truth of i -> i + 1.
class Prerenderer {
 public:
  Prerenderer(const DriveParams& p, int ahead)
      : frames_(p.frames), ahead_(ahead), frame_(p.frames), truth_(p.frames - 1) {
    GeneratorOptions o;
    o.photometric_changes = p.photometric;
    drive_ = std::make_unique<DriveSequence>(static_cast<uint64_t>(p.seed), p.frames,
                                             cv::Size(p.width, p.height), o);
    thread_ = std::thread(&Prerenderer::loop, this);
  }
  ~Prerenderer() {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stop_ = true;
    }
    cv_.notify_all();
    thread_.join();
  }
  Prerenderer(const Prerenderer&) = delete;
  Prerenderer& operator=(const Prerenderer&) = delete;

  const Eigen::Matrix3d& K() const { return drive_->K(); }

  // Blocks until frames [0, n) are rendered (or rendering failed: throws its error).
  void waitRendered(int n) {
    std::unique_lock<std::mutex> lock(mutex_);
    cv_.wait(lock, [&] { return rendered_ >= n || !error_.empty(); });
    if (!error_.empty()) throw Error("rendering the drive failed: " + error_);
  }
  // Frame i for publishing; its pixels are released (the renderer may then go on).
  DriveFrame takeFrame(int i) {
    waitRendered(i + 1);
    std::lock_guard<std::mutex> lock(mutex_);
    DriveFrame f = std::move(*frame_[i]);
    frame_[i].reset();
    taken_ = i + 1;
    cv_.notify_all();
    return f;
  }
  // Ground truth of i -> i + 1 (rendered with frame i + 1), or nothing when released already.
  std::shared_ptr<const PairTruth> truth(int i) {
    std::lock_guard<std::mutex> lock(mutex_);
    return i >= 0 && i < static_cast<int>(truth_.size()) ? truth_[i] : nullptr;
  }
  // Ground truth of pairs < i is no longer needed (flows arrive in order).
  void releaseTruthBefore(int i) {
    std::lock_guard<std::mutex> lock(mutex_);
    for (int k = 0; k < std::min(i, static_cast<int>(truth_.size())); ++k) truth_[k].reset();
  }

 private:
  void loop() {
    try {
      for (int i = 0; i + 1 < frames_; ++i) {
        {
          std::unique_lock<std::mutex> lock(mutex_);
          cv_.wait(lock, [&] { return stop_ || ahead_ == 0 || rendered_ - taken_ < ahead_; });
          if (stop_) return;
        }
        SyntheticPair p = drive_->pair(i);
        auto t = std::make_shared<PairTruth>();
        t->occ = std::move(p.flow_occ);
        t->noc = std::move(p.flow_noc);
        t->obj_map = std::move(p.obj_map);
        std::lock_guard<std::mutex> lock(mutex_);
        if (i == 0) frame_[0] = DriveFrame{std::move(p.image1), std::move(p.instance), p.camera1};
        frame_[i + 1] = DriveFrame{std::move(p.image2), std::move(p.instance2), p.camera2};
        truth_[i] = std::move(t);
        rendered_ = i + 2;
        cv_.notify_all();
      }
    } catch (const std::exception& e) {
      std::lock_guard<std::mutex> lock(mutex_);
      error_ = e.what();
      cv_.notify_all();
    }
  }

  const int frames_, ahead_;
  std::unique_ptr<DriveSequence> drive_;
  std::mutex mutex_;
  std::condition_variable cv_;
  std::vector<std::optional<DriveFrame>> frame_;
  std::vector<std::shared_ptr<const PairTruth>> truth_;
  int rendered_ = 0, taken_ = 0;
  bool stop_ = false;
  std::string error_;
  std::thread thread_;
};

// The nodelet's flow message (32FC2, NaN = undefined) as a FlowField, or false with the reason.
bool toFlowField(const sensor_msgs::Image& msg, cv::Size expected, FlowField* out,
                 std::string* why) {
  if (msg.encoding != enc::TYPE_32FC2) {
    *why = "flow encoding '" + msg.encoding + "', expected 32FC2";
    return false;
  }
  if (static_cast<int>(msg.width) != expected.width ||
      static_cast<int>(msg.height) != expected.height) {
    *why = "flow " + std::to_string(msg.width) + "x" + std::to_string(msg.height) + ", images " +
           std::to_string(expected.width) + "x" + std::to_string(expected.height);
    return false;
  }
  cv::Mat f;
  try {
    f = cv_bridge::toCvCopy(msg, enc::TYPE_32FC2)->image;
  } catch (const cv_bridge::Exception& e) {
    *why = std::string("malformed flow message: ") + e.what();
    return false;
  }
  cv::Mat valid(f.size(), CV_8U);
  for (int y = 0; y < f.rows; ++y) {
    const cv::Vec2f* row = f.ptr<cv::Vec2f>(y);
    uint8_t* v = valid.ptr<uint8_t>(y);
    for (int x = 0; x < f.cols; ++x)
      v[x] = std::isfinite(row[x][0]) && std::isfinite(row[x][1]) ? 255 : 0;
  }
  f.setTo(cv::Scalar(0, 0), valid == 0);
  *out = FlowField(f, valid);
  return true;
}

// A percentage for the table (width 7) or, with width 0, for the text; "-" when undefined
// (no foreground pixel).
std::string percent(double v, int width = 7) {
  char buf[32];
  if (std::isnan(v)) {
    std::snprintf(buf, sizeof(buf), "%*s", width, "-");
  } else {
    std::snprintf(buf, sizeof(buf), "%*.2f", width, v);
  }
  return buf;
}

class SyntheticDrive {
 public:
  SyntheticDrive(ros::NodeHandle nh, DriveParams p)
      : nh_(nh),
        p_(std::move(p)),
        render_(p_, p_.prerender == 0 ? 0 : std::max(1, p_.prerender)),
        stamp_(p_.frames),
        published_(p_.frames),
        scored_(p_.frames - 1, false) {
    auto image_cb = [this](const ros::SingleSubscriberPublisher& s) {
      std::lock_guard<std::mutex> lock(mutex_);
      image_subscribers_.insert(s.getSubscriberName());
    };
    auto masks_cb = [this](const ros::SingleSubscriberPublisher& s) {
      std::lock_guard<std::mutex> lock(mutex_);
      masks_subscribers_.insert(s.getSubscriberName());
    };
    const ros::SubscriberStatusCallback none;
    // Outgoing queues of 2: frames are at least a period apart, and a subscriber's connection
    // still sending the previous frame must not lose the next.
    image_pub_ = nh_.advertise<sensor_msgs::Image>("image", 2, image_cb, none);
    if (p_.masks) masks_pub_ = nh_.advertise<sensor_msgs::Image>("instances", 2, masks_cb, none);
    info_pub_ = nh_.advertise<sensor_msgs::CameraInfo>("camera_info", 2, true);
    flow_sub_ = nh_.subscribe("flow", 2, &SyntheticDrive::flowCb, this);
    objects_sub_ = nh_.subscribe("objects", 10, &SyntheticDrive::objectsCb, this);
  }

  // Runs the drive; returns the process exit status.
  int run() {
    ROS_INFO("synthetic_drive: rendering %d frames %dx%d from seed %d (%s ahead)", p_.frames,
             p_.width, p_.height, p_.seed,
             p_.prerender == 0 ? "all" : (std::to_string(p_.prerender) + " frames").c_str());
    const ros::WallTime render_start = ros::WallTime::now();
    render_.waitRendered(p_.prerender == 0 ? p_.frames : std::min(p_.frames, p_.prerender));
    ROS_INFO("synthetic_drive: rendered in %.1f s", (ros::WallTime::now() - render_start).toSec());
    info_pub_.publish(cameraInfo(ros::Time::now()));  // latched, for late subscribers
    if (!waitForPipeline()) return 1;
    waitForViewers();
    char pacing[96];
    if (p_.wait_for_flow) {
      std::snprintf(pacing, sizeof(pacing), "next frame once the flow has arrived");
    } else {
      std::snprintf(pacing, sizeof(pacing), "fixed rate %.3g Hz", p_.rate);
    }
    std::printf(
        "synthetic_drive: seed %d, %d frames %dx%d, masks %s, %s\n"
        "  per pair i -> i+1: KITTI Fl (%% of ground-truth pixels, occ), EPE (px), latency "
        "(s from publishing frame i+1 to its flow)\n"
        " frame   Fl-bg   Fl-fg  Fl-all     EPE  latency\n",
        p_.seed, p_.frames, p_.width, p_.height, p_.masks ? "on" : "off", pacing);
    std::fflush(stdout);

    const ros::WallTime start = ros::WallTime::now();
    for (int i = 0; i < p_.frames && ros::ok() && !pipeline_gone_; ++i) {
      if (p_.wait_for_flow) {
        // No flow comes for frame 0: frame 1 follows one camera period later (not at once: the
        // nodelet's input queues hold one message, a second one arriving before the first was
        // taken would replace it). Then frame i waits for the flow into frame i - 1.
        if (i == 1) sleepUntil(published_[0] + ros::WallDuration(1.0 / p_.rate));
        if (i >= 2) waitForFlowInto(i - 1, published_[i - 1] + ros::WallDuration(p_.flow_timeout));
      } else {
        sleepUntil(start + ros::WallDuration(i / p_.rate));
      }
      publishFrame(i);
      scoreArrived();
    }
    // The last flow, into the last frame (or the timeout after it).
    if (!pipeline_gone_) {
      waitForFlowInto(p_.frames - 1,
                      published_[p_.frames - 1] + ros::WallDuration(p_.flow_timeout));
    }
    // Flows still waiting for their `objects` message, and flows whose `objects` message came
    // first (the small message on its own connection can overtake the large image), get a
    // moment to complete.
    const ros::WallTime settle = ros::WallTime::now() + ros::WallDuration(2.0);
    while (ros::ok() && ros::WallTime::now() < settle && (pendingFlows() > 0 || flowsInFlight())) {
      scoreArrived();
      ros::WallDuration(0.05).sleep();
    }
    scoreArrived(/*final=*/true);
    const int status = summary();
    if (p_.linger > 0 && ros::ok()) {
      ROS_INFO("synthetic_drive: done; staying %.0f s (~linger)", p_.linger);
      const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(p_.linger);
      while (ros::ok() && ros::WallTime::now() < end) ros::WallDuration(0.1).sleep();
    }
    return status;
  }

 private:
  struct ReceivedFlow {
    sensor_msgs::ImageConstPtr msg;
    ros::WallTime received;
  };

  void flowCb(const sensor_msgs::ImageConstPtr& msg) {
    const ros::WallTime now = ros::WallTime::now();  // before anything else: latency
    std::lock_guard<std::mutex> lock(mutex_);
    flows_.push_back({msg, now});
    ++flows_received_;
    cv_.notify_all();
  }

  void objectsCb(const ObjectMotionArrayConstPtr& msg) {
    std::lock_guard<std::mutex> lock(mutex_);
    ++objects_received_;
    into_[msg->header.stamp] = msg->current_stamp;
    const auto j = index_.find(msg->current_stamp);
    if (j != index_.end()) latest_into_ = std::max(latest_into_, j->second);
    cv_.notify_all();
  }

  size_t pendingFlows() {
    std::lock_guard<std::mutex> lock(mutex_);
    return flows_.size();
  }

  // More `objects` messages than flows have arrived: a flow is still on its way.
  bool flowsInFlight() {
    std::lock_guard<std::mutex> lock(mutex_);
    return objects_received_ > flows_received_;
  }

  // The node that publishes `flow` has subscribed to `image` (and `instances`), our flow and
  // objects subscriptions are connected. rviz may subscribe to `image` too, so the subscriber
  // must be the very node that publishes the flow (asked from the master).
  bool waitForPipeline() {
    ROS_INFO("synthetic_drive: waiting for the flow nodelet (publisher of %s, subscriber of %s)",
             flow_sub_.getTopic().c_str(), image_pub_.getTopic().c_str());
    const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(p_.startup_timeout);
    std::optional<ros::WallTime> image_since;
    while (ros::ok() && ros::WallTime::now() < end) {
      const std::set<std::string> producers = flowPublishers();
      bool image_ok = false, masks_ok = !p_.masks;
      {
        std::lock_guard<std::mutex> lock(mutex_);
        for (const auto& n : producers) {
          image_ok = image_ok || image_subscribers_.count(n) > 0;
          masks_ok = masks_ok || masks_subscribers_.count(n) > 0;
        }
      }
      const bool outputs_ok =
          flow_sub_.getNumPublishers() > 0 && objects_sub_.getNumPublishers() > 0;
      if (image_ok && outputs_ok) {
        if (masks_ok) return true;
        // A nodelet with ~use_masks false never subscribes to the masks: go on without.
        if (!image_since) image_since = ros::WallTime::now();
        if ((ros::WallTime::now() - *image_since).toSec() > 3.0) {
          ROS_WARN(
              "synthetic_drive: the nodelet does not subscribe to %s (~use_masks false?): "
              "its flow will not use the instance masks",
              masks_pub_.getTopic().c_str());
          return true;
        }
      }
      ros::WallDuration(0.1).sleep();
    }
    if (ros::ok()) {
      ROS_FATAL(
          "synthetic_drive: no node publishing %s subscribed to %s within %.1f s "
          "(~startup_timeout); is semantic_flow running, with matching topic names?",
          flow_sub_.getTopic().c_str(), image_pub_.getTopic().c_str(), p_.startup_timeout);
    }
    return false;
  }

  // Extra subscribers of `image` (rviz), best effort: a viewer that never comes only delays.
  void waitForViewers() {
    const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(p_.subscriber_timeout);
    while (ros::ok() &&
           static_cast<int>(image_pub_.getNumSubscribers()) < p_.min_image_subscribers) {
      if (ros::WallTime::now() >= end) {
        ROS_WARN(
            "synthetic_drive: %u of %d subscribers of %s after %.0f s "
            "(~subscriber_timeout): starting anyway",
            image_pub_.getNumSubscribers(), p_.min_image_subscribers, image_pub_.getTopic().c_str(),
            p_.subscriber_timeout);
        return;
      }
      ros::WallDuration(0.1).sleep();
    }
    if (p_.min_image_subscribers > 1 && ros::ok()) ros::WallDuration(p_.viewer_settle).sleep();
  }

  // Nodes the master lists as publishers of our resolved `flow` topic.
  std::set<std::string> flowPublishers() const {
    XmlRpc::XmlRpcValue args, result, payload;
    args[0] = ros::this_node::getName();
    std::set<std::string> nodes;
    if (!ros::master::execute("getSystemState", args, result, payload, false)) return nodes;
    try {
      XmlRpc::XmlRpcValue& publishers = payload[0];  // [[topic, [node, ...]], ...]
      for (int i = 0; i < publishers.size(); ++i) {
        XmlRpc::XmlRpcValue& entry = publishers[i];
        if (static_cast<std::string>(entry[0]) != flow_sub_.getTopic()) continue;
        for (int k = 0; k < entry[1].size(); ++k)
          nodes.insert(static_cast<std::string>(entry[1][k]));
      }
    } catch (const XmlRpc::XmlRpcException& e) {
      ROS_WARN_THROTTLE(10, "synthetic_drive: unexpected getSystemState reply: %s",
                        e.getMessage().c_str());
    }
    return nodes;
  }

  static void setRotation(const Eigen::Matrix3d& R, geometry_msgs::TransformStamped* t) {
    const Eigen::Quaterniond q = Eigen::Quaterniond(R).normalized();
    t->transform.rotation.w = q.w();
    t->transform.rotation.x = q.x();
    t->transform.rotation.y = q.y();
    t->transform.rotation.z = q.z();
  }

  sensor_msgs::CameraInfo cameraInfo(const ros::Time& stamp) const {
    sensor_msgs::CameraInfo info;
    info.header.stamp = stamp;
    info.header.frame_id = p_.camera_frame;
    info.width = p_.width;
    info.height = p_.height;
    info.distortion_model = "plumb_bob";
    info.D.assign(5, 0.0);  // the generator's pinhole has no distortion
    const Eigen::Matrix3d& K = render_.K();
    for (int i = 0; i < 9; ++i) info.K[i] = K(i / 3, i % 3);
    info.R = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) info.P[r * 4 + c] = K(r, c);
    return info;
  }

  void publishFrame(int i) {
    const DriveFrame f = render_.takeFrame(i);
    // Stamps: now, but strictly increasing even when two frames go out back to back.
    ros::Time stamp = ros::Time::now();
    if (i > 0 && stamp <= stamp_[i - 1]) stamp = stamp_[i - 1] + ros::Duration(0, 1000);
    std_msgs::Header h;
    h.stamp = stamp;
    h.frame_id = p_.camera_frame;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stamp_[i] = stamp;
      index_[stamp] = i;
    }
    // The pose first, so tf knows it before anyone processes the frame.
    geometry_msgs::TransformStamped t;
    t.header.stamp = stamp;
    t.header.frame_id = p_.world_frame;
    t.child_frame_id = p_.camera_frame;
    // tf's world -> camera transform maps camera coordinates into the world: camera_to_world.
    t.transform.translation.x = f.camera_to_world.t.x();
    t.transform.translation.y = f.camera_to_world.t.y();
    t.transform.translation.z = f.camera_to_world.t.z();
    setRotation(f.camera_to_world.R, &t);
    tf_.sendTransform(t);
    info_pub_.publish(cameraInfo(stamp));
    sensor_msgs::ImagePtr image = cv_bridge::CvImage(h, enc::BGR8, f.image).toImageMsg();
    sensor_msgs::ImagePtr masks;
    if (p_.masks) masks = cv_bridge::CvImage(h, enc::MONO16, f.instance).toImageMsg();
    // Masks first: the nodelet pairs them by exact stamp, and an image waits for its mask.
    if (masks) masks_pub_.publish(masks);
    image_pub_.publish(image);
    std::lock_guard<std::mutex> lock(mutex_);
    published_[i] = ros::WallTime::now();
  }

  // Waits until the nodelet has processed frame j (a flow into it, or a later one, arrived) or
  // the deadline passed, scoring flows as they come. Sets pipeline_gone_ when nobody has
  // published `flow` for 5 s (the nodelet died): waiting on would only burn the timeout.
  void waitForFlowInto(int j, const ros::WallTime& deadline) {
    std::optional<ros::WallTime> gone_since;
    while (ros::ok() && ros::WallTime::now() < deadline) {
      scoreArrived();
      if (flow_sub_.getNumPublishers() > 0) {
        gone_since.reset();
      } else if (!gone_since) {
        gone_since = ros::WallTime::now();
      } else if ((ros::WallTime::now() - *gone_since).toSec() > 5.0) {
        ROS_ERROR("synthetic_drive: nothing publishes %s any more (the nodelet died?): stopping",
                  flow_sub_.getTopic().c_str());
        pipeline_gone_ = true;
        return;
      }
      std::unique_lock<std::mutex> lock(mutex_);
      if (latest_into_ >= j) return;
      cv_.wait_for(lock, std::chrono::milliseconds(100));
    }
    if (ros::ok()) {
      std::lock_guard<std::mutex> lock(mutex_);
      if (latest_into_ < j) {
        ROS_WARN("synthetic_drive: no flow into frame %d within %.1f s (~flow_timeout): going on",
                 j, p_.flow_timeout);
      }
    }
  }

  static void sleepUntil(const ros::WallTime& t) {
    const ros::WallDuration d = t - ros::WallTime::now();
    if (d > ros::WallDuration(0)) d.sleep();
  }

  // Scores every received flow whose target frame is known (from its `objects` message). With
  // `final`, flows still without one are reported and dropped.
  void scoreArrived(bool final = false) {
    for (;;) {
      ReceivedFlow rf;
      int i = -1, j = -1;
      {
        std::lock_guard<std::mutex> lock(mutex_);
        if (flows_.empty()) return;
        rf = flows_.front();
        const auto from = index_.find(rf.msg->header.stamp);
        const auto into = into_.find(rf.msg->header.stamp);
        if (from == index_.end()) {
          flows_.pop_front();
          ++flows_foreign_;
          ROS_WARN_THROTTLE(5, "synthetic_drive: a flow with stamp %.6f that is none of our frames",
                            rf.msg->header.stamp.toSec());
          continue;
        }
        i = from->second;
        if (into != into_.end()) {
          const auto to = index_.find(into->second);
          j = to == index_.end() ? -1 : to->second;
        } else if (!final && (ros::WallTime::now() - rf.received).toSec() < 2.0) {
          return;  // its objects message is on the way
        }
        flows_.pop_front();
      }
      score(rf, i, j);
    }
  }

  void score(const ReceivedFlow& rf, int i, int j) {
    if (j < 0) {
      ++flows_unknown_;
      ROS_WARN(
          "synthetic_drive: flow from frame %d came without its objects message: cannot tell "
          "which frame it points into; not scored",
          i);
      return;
    }
    render_.releaseTruthBefore(i);
    if (j != i + 1) {
      ++flows_skipping_;
      std::printf(
          "%6d  frames %d -> %d: the nodelet skipped frames; not scored (ground truth "
          "is for consecutive frames)\n",
          i, i, j);
      std::fflush(stdout);
      return;
    }
    const auto truth = render_.truth(i);
    FlowField est;
    std::string why;
    if (!truth || !toFlowField(*rf.msg, truth->occ.size(), &est, &why)) {
      ++flows_bad_;
      ROS_WARN("synthetic_drive: flow %d -> %d not scored: %s", i, j,
               truth ? why.c_str() : "scored already");
      return;
    }
    const FlowErrorSummary occ = evaluateFlow(truth->occ, est, truth->obj_map);
    const FlowErrorSummary noc = evaluateFlow(truth->noc, est, truth->obj_map);
    double latency = 0;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      latency = (rf.received - published_[j]).toSec();
    }
    pooled_occ_.add(occ);
    pooled_noc_.add(noc);
    per_frame_fl_.push_back(occ.all.fl());
    latency_.push_back({i, latency});
    scored_[i] = true;
    render_.releaseTruthBefore(i + 1);
    std::printf("%6d %s %s %s %7.2f %8.2f\n", i, percent(occ.bg.fl()).c_str(),
                percent(occ.fg.fl()).c_str(), percent(occ.all.fl()).c_str(), occ.all.epe(),
                latency);
    std::fflush(stdout);
  }

  int summary() {
    const int pairs = p_.frames - 1;
    const int scored = static_cast<int>(latency_.size());
    int missing = 0;
    for (bool s : scored_) missing += s ? 0 : 1;
    std::printf("summary: %d pairs, %d scored, %d without a scored flow", pairs, scored, missing);
    if (flows_skipping_ + flows_unknown_ + flows_bad_ + flows_foreign_ > 0) {
      std::printf(
          " (flows received %ld: %ld skipped frames, %ld without objects, %ld unusable, "
          "%ld foreign)",
          flows_received_, flows_skipping_, flows_unknown_, flows_bad_, flows_foreign_);
    }
    std::printf("\n");
    if (scored > 0) {
      double mean_fl = 0;
      for (double f : per_frame_fl_) mean_fl += f;
      mean_fl /= scored;
      std::printf(
          "  Fl pooled over the scored pairs, occ: bg %s  fg %s  all %s %%, EPE %.2f px; "
          "noc: all %s %%; mean of the per-pair Fl-all %.2f %%\n",
          percent(pooled_occ_.bg.fl(), 0).c_str(), percent(pooled_occ_.fg.fl(), 0).c_str(),
          percent(pooled_occ_.all.fl(), 0).c_str(), pooled_occ_.all.epe(),
          percent(pooled_noc_.all.fl(), 0).c_str(), mean_fl);
      // The first pair also waits for the rest of frame 0's features (frame 1 follows one
      // period later) and for the model's warm-up: it is reported apart when there are others.
      const bool split = scored > 1 && latency_.front().first == 0;
      double sum = 0, mx = 0;
      for (size_t k = split ? 1 : 0; k < latency_.size(); ++k) {
        sum += latency_[k].second;
        mx = std::max(mx, latency_[k].second);
      }
      const size_t n = latency_.size() - (split ? 1 : 0);
      std::printf("  latency: mean %.2f s, max %.2f s over %zu pair%s", sum / n, mx, n,
                  n == 1 ? "" : "s");
      if (split) {
        std::printf(" (pair 0 apart: %.2f s, it includes frame 0's features and warm-up)",
                    latency_.front().second);
      }
      std::printf("\n");
    }
    std::fflush(stdout);
    if (scored == 0) {
      ROS_ERROR("synthetic_drive: no flow was scored (%ld received)", flows_received_);
      return 1;
    }
    return 0;
  }

  ros::NodeHandle nh_;
  const DriveParams p_;
  Prerenderer render_;
  ros::Publisher image_pub_, masks_pub_, info_pub_;
  ros::Subscriber flow_sub_, objects_sub_;
  tf2_ros::TransformBroadcaster tf_;

  std::mutex mutex_;  // guards everything below that the callbacks touch
  std::condition_variable cv_;
  std::set<std::string> image_subscribers_, masks_subscribers_;
  std::vector<ros::Time> stamp_;
  std::vector<ros::WallTime> published_;
  std::map<ros::Time, int> index_;       // our stamps -> frame index
  std::map<ros::Time, ros::Time> into_;  // flow stamp -> the frame it points into
  std::deque<ReceivedFlow> flows_;       // received, not yet scored
  int latest_into_ = -1;                 // newest frame a flow pointed into
  long flows_received_ = 0;
  long objects_received_ = 0;

  // Main thread only.
  std::vector<bool> scored_;
  bool pipeline_gone_ = false;
  FlowErrorSummary pooled_occ_, pooled_noc_;
  std::vector<double> per_frame_fl_;
  std::vector<std::pair<int, double>> latency_;  // (pair, seconds)
  long flows_skipping_ = 0, flows_unknown_ = 0, flows_bad_ = 0, flows_foreign_ = 0;
};

}  // namespace
}  // namespace semantic_flow

int main(int argc, char** argv) {
  ros::init(argc, argv, "synthetic_drive");
  ros::NodeHandle nh, pnh("~");
  semantic_flow::DriveParams params;
  std::string why;
  if (!semantic_flow::readParams(pnh, &params, &why)) {
    ROS_FATAL("synthetic_drive: %s", why.c_str());
    return 2;
  }
  try {
    ros::AsyncSpinner spinner(1);  // callbacks (flow, objects) while the main thread paces
    spinner.start();
    semantic_flow::SyntheticDrive drive(nh, params);
    const int status = drive.run();
    spinner.stop();
    return status;
  } catch (const std::exception& e) {
    ROS_FATAL("synthetic_drive: %s", e.what());
    return 2;
  }
}
