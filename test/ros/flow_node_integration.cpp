// rostest: drives semantic_flow_node with a synthetic sequence from the project's generator and
// checks what it publishes -- flow accuracy against the exact ground truth, each object's F, the
// overlay, markers, point cloud (depths against the ground truth) and ego motion -- and that bad
// input (wrong mask size, unsupported encoding, missing masks, time going back, a black frame,
// two identical frames) gives warnings, not a crash, and correct flow afterwards. Last, with the
// generator's camera poses on tf, the ego-motion prior is used, the cloud becomes metric and
// the diagnostics report a small disagreement between the estimate and tf.
#include <gtest/gtest.h>

#include <algorithm>
#include <condition_variable>
#include <functional>
#include <map>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include <cv_bridge/cv_bridge.h>
#include <diagnostic_msgs/DiagnosticArray.h>
#include <geometry_msgs/TransformStamped.h>
#include <ros/ros.h>
#include <rosgraph_msgs/Log.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/PointCloud2.h>
#include <sensor_msgs/image_encodings.h>
#include <sensor_msgs/point_cloud2_iterator.h>
#include <tf2_ros/transform_broadcaster.h>
#include <visualization_msgs/MarkerArray.h>
#include <Eigen/Geometry>

#include "semantic_flow/ObjectMotionArray.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/pipeline/flow_pipeline.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace sf = semantic_flow;
namespace enc = sensor_msgs::image_encodings;

namespace {

class NodeHarness {
 public:
  NodeHarness() {
    image_pub_ = nh_.advertise<sensor_msgs::Image>("image", 10);
    masks_pub_ = nh_.advertise<sensor_msgs::Image>("instances", 10);
    info_pub_ = nh_.advertise<sensor_msgs::CameraInfo>("camera_info", 10, true);
    flow_sub_ = nh_.subscribe("flow", 10, &NodeHarness::flowCb, this);
    objects_sub_ = nh_.subscribe("objects", 10, &NodeHarness::objectsCb, this);
    overlay_sub_ = nh_.subscribe("overlay", 10, &NodeHarness::overlayCb, this);
    markers_sub_ = nh_.subscribe("markers", 10, &NodeHarness::markersCb, this);
    points_sub_ = nh_.subscribe("points", 10, &NodeHarness::pointsCb, this);
    ego_sub_ = nh_.subscribe("ego_motion", 10, &NodeHarness::egoCb, this);
    diagnostics_sub_ = nh_.subscribe("/diagnostics", 10, &NodeHarness::diagnosticsCb, this);
    rosout_sub_ = nh_.subscribe("/rosout", 100, &NodeHarness::rosoutCb, this);
  }

  // The camera's pose (camera-to-world) at `stamp` on tf: world -> camera.
  void publishPose(const sf::RigidMotion& camera_to_world, const ros::Time& stamp) {
    geometry_msgs::TransformStamped t;
    t.header.stamp = stamp;
    t.header.frame_id = "world";
    t.child_frame_id = "camera";
    const Eigen::Quaterniond q(camera_to_world.R);
    t.transform.rotation.w = q.w();
    t.transform.rotation.x = q.x();
    t.transform.rotation.y = q.y();
    t.transform.rotation.z = q.z();
    t.transform.translation.x = camera_to_world.t.x();
    t.transform.translation.y = camera_to_world.t.y();
    t.transform.translation.z = camera_to_world.t.z();
    tf_.sendTransform(t);
  }

  // Waits until the node has subscribed to our inputs (lazy subscription).
  bool waitForNode(double seconds) {
    const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(seconds);
    while (ros::WallTime::now() < end) {
      if (image_pub_.getNumSubscribers() > 0 && masks_pub_.getNumSubscribers() > 0) return true;
      ros::WallDuration(0.05).sleep();
    }
    return false;
  }

  void publishInfo(const Eigen::Matrix3d& K, cv::Size size) {
    sensor_msgs::CameraInfo info;
    info.header.frame_id = "camera";
    info.width = size.width;
    info.height = size.height;
    for (int i = 0; i < 9; ++i) info.K[i] = K(i / 3, i % 3);
    info_pub_.publish(info);
  }

  void publish(const cv::Mat& image, const std::string& encoding, const cv::Mat* masks,
               const ros::Time& stamp) {
    std_msgs::Header h;
    h.stamp = stamp;
    h.frame_id = "camera";
    image_pub_.publish(cv_bridge::CvImage(h, encoding, image).toImageMsg());
    if (masks) masks_pub_.publish(cv_bridge::CvImage(h, enc::MONO16, *masks).toImageMsg());
  }

  // The flow whose header stamp is `stamp` (the previous frame of a pair), or nothing.
  std::optional<sensor_msgs::Image> waitFlow(const ros::Time& stamp, double seconds) {
    std::unique_lock<std::mutex> lock(mutex_);
    const bool ok = cv_.wait_for(lock, std::chrono::duration<double>(seconds),
                                 [&] { return last_flow_ && last_flow_->header.stamp == stamp; });
    if (!ok) return std::nullopt;
    return *last_flow_;
  }
  std::optional<sf::ObjectMotionArray> objectsAt(const ros::Time& stamp, double seconds) {
    std::unique_lock<std::mutex> lock(mutex_);
    const bool ok = cv_.wait_for(lock, std::chrono::duration<double>(seconds), [&] {
      return last_objects_ && last_objects_->header.stamp == stamp;
    });
    if (!ok) return std::nullopt;
    return *last_objects_;
  }
  // The node's latest diagnostics values once `done` holds for them, or nothing. With
  // `arrived_after`, only a message that arrived after that moment counts: an older one may
  // have been sent while the frames that `done` is about were still on their way (that made
  // the burst check below pass on a half-counted burst on a loaded machine).
  std::optional<std::map<std::string, std::string>> waitDiagnostics(
      const std::function<bool(const std::map<std::string, std::string>&)>& done, double seconds,
      const ros::WallTime& arrived_after = ros::WallTime()) {
    std::unique_lock<std::mutex> lock(mutex_);
    const bool ok = cv_.wait_for(lock, std::chrono::duration<double>(seconds), [&] {
      return !diagnostics_.empty() && diagnostics_arrival_ > arrived_after && done(diagnostics_);
    });
    if (!ok) return std::nullopt;
    return diagnostics_;
  }
  // Whether a warning (or worse) of the node under test whose text contains `needle` arrived
  // on /rosout, waiting up to `seconds` for it. The warning found is consumed, so a second
  // check for the same text needs a new warning.
  bool waitWarning(const std::string& needle, double seconds) {
    std::unique_lock<std::mutex> lock(mutex_);
    auto found = warnings_.end();
    const bool ok = cv_.wait_for(lock, std::chrono::duration<double>(seconds), [&] {
      found = std::find_if(warnings_.begin(), warnings_.end(), [&](const std::string& w) {
        return w.find(needle) != std::string::npos;
      });
      return found != warnings_.end();
    });
    if (ok) warnings_.erase(found);
    return ok;
  }
  int flowsReceived() {
    std::lock_guard<std::mutex> lock(mutex_);
    return flows_;
  }
  // The newest message of a display topic with header stamp `stamp`, or nothing.
  template <class M>
  std::optional<M> waitFor(const std::map<double, M>& store, const ros::Time& stamp,
                           double seconds) {
    std::unique_lock<std::mutex> lock(mutex_);
    const bool ok = cv_.wait_for(lock, std::chrono::duration<double>(seconds),
                                 [&] { return store.count(stamp.toSec()) > 0; });
    if (!ok) return std::nullopt;
    return store.at(stamp.toSec());
  }
  std::optional<sensor_msgs::Image> overlayAt(const ros::Time& t, double s) {
    return waitFor(overlays_, t, s);
  }
  std::optional<visualization_msgs::MarkerArray> markersAt(const ros::Time& t, double s) {
    return waitFor(markers_, t, s);
  }
  std::optional<sensor_msgs::PointCloud2> pointsAt(const ros::Time& t, double s) {
    return waitFor(points_, t, s);
  }
  std::optional<geometry_msgs::TransformStamped> egoAt(const ros::Time& t, double s) {
    return waitFor(egos_, t, s);
  }
  // The node's diagnostics values once they describe the pair starting at `stamp` (the key
  // "ego vs tf stamp"), or nothing.
  std::optional<std::map<std::string, std::string>> egoDiagnosticsFor(const ros::Time& stamp,
                                                                      double seconds) {
    char want[32];
    std::snprintf(want, sizeof want, "%.6f", stamp.toSec());
    std::unique_lock<std::mutex> lock(mutex_);
    const bool ok = cv_.wait_for(lock, std::chrono::duration<double>(seconds), [&] {
      const auto it = diagnostics_.find("ego vs tf stamp");
      return it != diagnostics_.end() && it->second == want;
    });
    if (!ok) return std::nullopt;
    return diagnostics_;
  }

 private:
  void flowCb(const sensor_msgs::ImageConstPtr& m) {
    std::lock_guard<std::mutex> lock(mutex_);
    last_flow_ = *m;
    ++flows_;
    cv_.notify_all();
  }
  void objectsCb(const sf::ObjectMotionArrayConstPtr& m) {
    std::lock_guard<std::mutex> lock(mutex_);
    last_objects_ = *m;
    cv_.notify_all();
  }
  template <class M>
  void store(std::map<double, M>& into, const M& m, const ros::Time& stamp) {
    std::lock_guard<std::mutex> lock(mutex_);
    into[stamp.toSec()] = m;
    cv_.notify_all();
  }
  void overlayCb(const sensor_msgs::ImageConstPtr& m) { store(overlays_, *m, m->header.stamp); }
  void pointsCb(const sensor_msgs::PointCloud2ConstPtr& m) { store(points_, *m, m->header.stamp); }
  void egoCb(const geometry_msgs::TransformStampedConstPtr& m) {
    store(egos_, *m, m->header.stamp);
  }
  void markersCb(const visualization_msgs::MarkerArrayConstPtr& m) {
    if (m->markers.empty()) return;
    store(markers_, *m, m->markers.front().header.stamp);
  }
  void rosoutCb(const rosgraph_msgs::LogConstPtr& m) {
    if (m->level < rosgraph_msgs::Log::WARN || m->name == ros::this_node::getName()) return;
    std::lock_guard<std::mutex> lock(mutex_);
    warnings_.push_back(m->msg);
    cv_.notify_all();
  }
  void diagnosticsCb(const diagnostic_msgs::DiagnosticArrayConstPtr& m) {
    std::lock_guard<std::mutex> lock(mutex_);
    for (const auto& status : m->status) {
      if (status.name.find("processing") == std::string::npos) continue;
      diagnostics_.clear();
      for (const auto& kv : status.values) diagnostics_[kv.key] = kv.value;
      diagnostics_["summary"] = status.message;
      diagnostics_arrival_ = ros::WallTime::now();
    }
    cv_.notify_all();
  }

  ros::NodeHandle nh_;
  ros::Publisher image_pub_, masks_pub_, info_pub_;
  ros::Subscriber flow_sub_, objects_sub_;
  ros::Subscriber overlay_sub_, markers_sub_, points_sub_, ego_sub_, diagnostics_sub_, rosout_sub_;
  std::vector<std::string> warnings_;  // texts of the other nodes' warnings on /rosout
  tf2_ros::TransformBroadcaster tf_;
  std::map<double, sensor_msgs::Image> overlays_;
  std::map<double, visualization_msgs::MarkerArray> markers_;
  std::map<double, sensor_msgs::PointCloud2> points_;
  std::map<double, geometry_msgs::TransformStamped> egos_;
  std::map<std::string, std::string> diagnostics_;
  ros::WallTime diagnostics_arrival_;  // when diagnostics_ came
  std::mutex mutex_;
  std::condition_variable cv_;
  std::optional<sensor_msgs::Image> last_flow_;
  std::optional<sf::ObjectMotionArray> last_objects_;
  int flows_ = 0;
};

sf::FlowField toFlow(const sensor_msgs::Image& msg) {
  const cv::Mat f = cv_bridge::toCvCopy(msg, enc::TYPE_32FC2)->image;
  cv::Mat valid = cv::Mat(f.size(), CV_8U, cv::Scalar(255));
  for (int y = 0; y < f.rows; ++y)
    for (int x = 0; x < f.cols; ++x)
      if (!std::isfinite(f.at<cv::Vec2f>(y, x)[0])) valid.at<uchar>(y, x) = 0;
  return sf::FlowField(f, valid);
}

double flAll(const sf::SyntheticPair& gt, const sf::FlowField& flow) {
  return sf::evaluateFlow(gt.flow_occ, flow, gt.obj_map).all.fl();
}
double flAll(const sf::SyntheticPair& gt, const sensor_msgs::Image& msg) {
  return flAll(gt, toFlow(msg));
}

// What the node must reproduce: the same pipeline (census, the node's defaults), in process.
double expectedFl(const sf::SyntheticPair& gt) {
  sf::PipelineOptions o;
  o.descriptor = sf::Descriptor::kCensus;
  sf::FlowPipeline pipeline(o);
  sf::FramePair in;
  in.image1 = gt.image1;
  in.image2 = gt.image2;
  in.instances1 = gt.instance;
  in.K = gt.K;
  in.intrinsics_known = true;
  return flAll(gt, pipeline.process(in).flow);
}

double zeroFl(const sf::SyntheticPair& gt) {
  return flAll(gt, sf::FlowField::dense(cv::Mat(gt.image1.size(), CV_32FC2, cv::Scalar(0, 0))));
}

double angleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return std::acos(std::clamp(a.normalized().dot(b.normalized()), -1.0, 1.0)) * 180.0 / M_PI;
}

struct CloudScore {
  int points = 0;
  int in_image = 0;
  double median_relative_error = 1e9;  // |z - expected| / expected at the points' pixels
};
// The cloud's depths against the ground truth divided by `scale` (|t| of the ego motion when
// the cloud is up to scale, 1 when metric): each point is projected back into frame 1.
CloudScore scoreCloud(const sensor_msgs::PointCloud2& msg, const sf::SyntheticPair& gt,
                      double scale) {
  CloudScore s;
  std::vector<double> err;
  sensor_msgs::PointCloud2ConstIterator<float> x(msg, "x"), y(msg, "y"), z(msg, "z");
  for (; x != x.end(); ++x, ++y, ++z) {
    ++s.points;
    if (!(*z > 0)) continue;
    const Eigen::Vector3d p = gt.K * Eigen::Vector3d(*x, *y, *z);
    const int u = static_cast<int>(std::lround(p.x() / p.z()));
    const int v = static_cast<int>(std::lround(p.y() / p.z()));
    if (u < 0 || v < 0 || u >= gt.depth1.cols || v >= gt.depth1.rows) continue;
    const double d = gt.depth1.at<float>(v, u) / scale;
    if (!(d > 0)) continue;  // the sky
    ++s.in_image;
    err.push_back(std::abs(*z - d) / d);
  }
  if (!err.empty()) {
    std::nth_element(err.begin(), err.begin() + err.size() / 2, err.end());
    s.median_relative_error = err[err.size() / 2];
  }
  return s;
}

// The overlay has the image's size and tints the instances.
void checkOverlay(const sensor_msgs::Image& msg, const sf::SyntheticPair& gt) {
  EXPECT_EQ(msg.encoding, enc::BGR8);
  ASSERT_EQ(static_cast<int>(msg.width), gt.image1.cols);
  ASSERT_EQ(static_cast<int>(msg.height), gt.image1.rows);
  EXPECT_EQ(msg.header.frame_id, "camera");
  const cv::Mat overlay = cv_bridge::toCvCopy(msg, enc::BGR8)->image;
  const cv::Mat objects = gt.instance != 0;
  if (cv::countNonZero(objects) > 100) {
    cv::Mat diff;
    cv::absdiff(overlay, gt.image1, diff);
    EXPECT_GT(cv::mean(diff, objects)[0] + cv::mean(diff, objects)[1] + cv::mean(diff, objects)[2],
              10.0)
        << "the instances are not tinted";
  }
}

// A DELETEALL first, then a text per object of `objects` (id 2 * instance + 1) and an arrow
// for the background when it has an estimate.
void checkMarkers(const visualization_msgs::MarkerArray& msg,
                  const sf::ObjectMotionArray& objects) {
  ASSERT_FALSE(msg.markers.empty());
  EXPECT_EQ(msg.markers.front().action, visualization_msgs::Marker::DELETEALL);
  std::map<int, const visualization_msgs::Marker*> by_id;
  for (size_t i = 1; i < msg.markers.size(); ++i) {
    by_id[msg.markers[i].id] = &msg.markers[i];
    EXPECT_EQ(msg.markers[i].header.frame_id, "camera");
  }
  for (const auto& o : objects.objects) {
    const auto it = by_id.find(2 * o.instance_id + 1);
    ASSERT_NE(it, by_id.end()) << "no text marker for object " << o.instance_id;
    EXPECT_EQ(it->second->type, visualization_msgs::Marker::TEXT_VIEW_FACING);
  }
  if (objects.objects.front().status == sf::ObjectMotion::STATUS_OK) {
    ASSERT_TRUE(by_id.count(0)) << "no arrow for the ego motion";
    EXPECT_EQ(by_id[0]->type, visualization_msgs::Marker::ARROW);
  }
}

struct Fixture : public ::testing::Test {
  static void SetUpTestSuite() {
    ros::NodeHandle pnh("~");
    int w = 414, h = 125;
    pnh.param("width", w, w);
    pnh.param("height", h, h);
    drive = std::make_unique<sf::DriveSequence>(77, 8, cv::Size(w, h));
    harness = std::make_unique<NodeHarness>();
    spinner = std::make_unique<ros::AsyncSpinner>(2);
    spinner->start();
  }
  static void TearDownTestSuite() {
    spinner->stop();
    harness.reset();
    drive.reset();
  }
  static std::unique_ptr<sf::DriveSequence> drive;
  static std::unique_ptr<NodeHarness> harness;
  static std::unique_ptr<ros::AsyncSpinner> spinner;
  static ros::Time stamp(int i) { return ros::Time(1000.0 + 0.1 * i); }
};
std::unique_ptr<sf::DriveSequence> Fixture::drive;
std::unique_ptr<NodeHarness> Fixture::harness;
std::unique_ptr<ros::AsyncSpinner> Fixture::spinner;

constexpr double kWait = 120.0;  // seconds per frame, generous for a loaded CI machine

}  // namespace

TEST_F(Fixture, FlowAndObjectsOnASyntheticDrive) {
  ASSERT_TRUE(harness->waitForNode(60.0)) << "the node never subscribed to image/instances";
  harness->publishInfo(drive->K(), drive->frame(0).image.size());
  ros::WallDuration(0.3).sleep();
  int objects_checked = 0;  // objects whose F met the ground truth's correspondences
  for (int i = 0; i < 3; ++i) {
    const sf::SyntheticFrame f = drive->frame(i);
    harness->publish(f.image, enc::BGR8, &f.instance, stamp(i));
    if (i == 0) {
      ros::WallDuration(1.0).sleep();
      continue;
    }
    const auto flow = harness->waitFlow(stamp(i - 1), kWait);
    ASSERT_TRUE(flow) << "no flow for pair " << i - 1;
    const sf::SyntheticPair gt = drive->pair(i - 1);
    const double fl = flAll(gt, *flow), expected = expectedFl(gt), zero = zeroFl(gt);
    ROS_INFO("pair %d: Fl-all node %.2f %%, sf pipeline in process %.2f %%, zero flow %.2f %%",
             i - 1, fl, expected, zero);
    // The node is a thin layer: it must give the pipeline's result, and that result must be far
    // better than no motion at all.
    EXPECT_NEAR(fl, expected, 0.5);
    EXPECT_LT(fl, 0.5 * zero);
    const auto objects = harness->objectsAt(stamp(i - 1), 10.0);
    ASSERT_TRUE(objects);
    ASSERT_FALSE(objects->objects.empty());
    EXPECT_EQ(objects->objects[0].instance_id, 0);  // the background comes first
    EXPECT_EQ(objects->current_stamp, stamp(i));
    // Each object with a fitted F must explain its ground-truth correspondences.
    for (const auto& o : objects->objects) {
      if (o.status != sf::ObjectMotion::STATUS_OK || o.pixel_count < 2000) continue;
      Eigen::Matrix3d F;
      for (int k = 0; k < 9; ++k) F(k / 3, k % 3) = o.F[k];
      double sum = 0;
      int n = 0;
      for (int y = 0; y < gt.instance.rows; y += 3) {
        for (int x = 0; x < gt.instance.cols; x += 3) {
          if (gt.instance.at<uint16_t>(y, x) != o.instance_id || !gt.flow_noc.valid.at<uchar>(y, x))
            continue;
          const cv::Vec2f g = gt.flow_noc.flow.at<cv::Vec2f>(y, x);
          sum +=
              sf::epipolarDistance(F, Eigen::Vector2d(x, y), Eigen::Vector2d(x + g[0], y + g[1]));
          ++n;
        }
      }
      if (n > 50) {
        EXPECT_LT(sum / n, 2.0) << "object " << o.instance_id;
        ++objects_checked;
      }
    }
    // The displays, all on the previous frame's header.
    const auto overlay = harness->overlayAt(stamp(i - 1), 10.0);
    ASSERT_TRUE(overlay) << "no overlay";
    checkOverlay(*overlay, gt);
    const auto markers = harness->markersAt(stamp(i - 1), 10.0);
    ASSERT_TRUE(markers) << "no markers";
    checkMarkers(*markers, *objects);
    // No tf yet: the cloud is up to scale, |t| = 1 per frame.
    const auto points = harness->pointsAt(stamp(i - 1), 10.0);
    ASSERT_TRUE(points) << "no point cloud";
    EXPECT_EQ(points->header.frame_id, "camera");
    const CloudScore cloud = scoreCloud(*points, gt, gt.ego.t.norm());
    ROS_INFO(
        "pair %d: cloud %d points (%d on ground truth), median depth error %.1f %% (up to "
        "scale, |t| = 1)",
        i - 1, cloud.points, cloud.in_image, 100 * cloud.median_relative_error);
    EXPECT_GT(cloud.points, gt.image1.size().area() / 40);  // stride 2: a quarter at most
    EXPECT_GT(cloud.in_image, cloud.points * 3 / 4);
    // Measured 20-40 %: this small frame's flow (Fl 30-40 %) and F (translation direction 5-16
    // deg off, which skews every depth) limit it; a wrong axis or frame gives >= 100 %.
    EXPECT_LT(cloud.median_relative_error, 0.5);
    const auto ego = harness->egoAt(stamp(i - 1), 10.0);
    ASSERT_TRUE(ego) << "no ego motion";
    const Eigen::Vector3d t(ego->transform.translation.x, ego->transform.translation.y,
                            ego->transform.translation.z);
    EXPECT_NEAR(t.norm(), 1.0, 1e-6);  // direction only without tf
    ROS_INFO("pair %d: ego translation direction %.2f deg from the ground truth", i - 1,
             angleDeg(t, gt.ego.t));
    // The F of a 414x125 frame (f = 240 px) fixes the epipole to tens of pixels (measured 5-16
    // deg); a sign or convention error would be 90-180 deg.
    EXPECT_LT(angleDeg(t, gt.ego.t), 25.0);
  }
  EXPECT_GT(objects_checked, 0) << "no object was large and fitted enough to check its F";
}

TEST_F(Fixture, BadInputGivesWarningsAndTheNodeRecovers) {
  const sf::SyntheticFrame f3 = drive->frame(3), f4 = drive->frame(4), f5 = drive->frame(5);
  // A mask of another size: ignored (whole image background), flow still published.
  cv::Mat small_mask = cv::Mat::zeros(f3.image.rows / 2, f3.image.cols / 2, CV_16U);
  harness->publish(f3.image, enc::BGR8, &small_mask, stamp(3));
  // The node's subscriber queues hold one message (the newest wins): on a loaded machine a
  // frame published right behind another can replace it before the callback ran.
  ros::WallDuration(0.3).sleep();
  harness->publish(f4.image, enc::BGR8, &f4.instance, stamp(4));
  ASSERT_TRUE(harness->waitFlow(stamp(3), kWait)) << "no flow after a wrong-size mask";
  EXPECT_TRUE(harness->waitWarning("ignoring the instance mask", 5.0));
  // An unsupported encoding: dropped with a warning, nothing published for it.
  cv::Mat floats;
  f5.image.convertTo(floats, CV_32FC3);
  const int before = harness->flowsReceived();
  harness->publish(floats, enc::TYPE_32FC3, &f5.instance, stamp(5));
  ros::WallDuration(1.5).sleep();
  EXPECT_EQ(harness->flowsReceived(), before);
  EXPECT_TRUE(harness->waitWarning("dropping image", 5.0));
  // Masks missing: after the timeout the node processes without them.
  harness->publish(f5.image, enc::BGR8, nullptr, stamp(6));
  EXPECT_TRUE(harness->waitFlow(stamp(4), kWait)) << "no flow without masks";
  EXPECT_TRUE(harness->waitWarning("processing without masks", 5.0));
  // A black frame and two identical frames: no crash, flow keeps coming.
  const cv::Mat black = cv::Mat::zeros(f5.image.size(), CV_8UC3);
  harness->publish(black, enc::BGR8, &f5.instance, stamp(7));
  EXPECT_TRUE(harness->waitFlow(stamp(6), kWait)) << "no flow into a black frame";
  EXPECT_TRUE(harness->waitWarning("is uniform", 5.0));
  harness->publish(f5.image, enc::BGR8, &f5.instance, stamp(8));
  EXPECT_TRUE(harness->waitFlow(stamp(7), kWait));
  harness->publish(f5.image, enc::BGR8, &f5.instance, stamp(9));
  const auto same = harness->waitFlow(stamp(8), kWait);
  ASSERT_TRUE(same) << "no flow between identical frames";
  EXPECT_TRUE(harness->waitWarning("is identical to the previous one", 5.0));
  const sf::FlowField zero = toFlow(*same);
  EXPECT_LT(cv::norm(cv::mean(zero.flow)), 0.5) << "identical frames must give ~zero flow";
  // Time going back (a looping bag): the node resets and then gives correct flow again.
  const sf::SyntheticFrame f0 = drive->frame(0), f1 = drive->frame(1);
  harness->publish(f0.image, enc::BGR8, &f0.instance, stamp(0));
  ros::WallDuration(1.0).sleep();
  harness->publish(f1.image, enc::BGR8, &f1.instance, stamp(1));
  const auto again = harness->waitFlow(stamp(0), kWait);
  ASSERT_TRUE(again) << "no flow after time went back";
  EXPECT_TRUE(harness->waitWarning("time went back", 5.0));
  const sf::SyntheticPair gt = drive->pair(0);
  EXPECT_NEAR(flAll(gt, *again), expectedFl(gt), 0.5);
}

TEST_F(Fixture, SizeChangeResetsAndFramesArrivingWhileBusyAreDroppedAndCounted) {
  // A new image size: the node resets (with a warning) and pairs the new-size frames.
  const cv::Size half(drive->frame(0).image.cols / 2, drive->frame(0).image.rows / 2);
  const auto shrink = [&](const sf::SyntheticFrame& f, cv::Mat* image, cv::Mat* ids) {
    cv::resize(f.image, *image, half, 0, 0, cv::INTER_AREA);
    cv::resize(f.instance, *ids, half, 0, 0, cv::INTER_NEAREST);
  };
  cv::Mat small2, ids2, small3, ids3;
  shrink(drive->frame(2), &small2, &ids2);
  shrink(drive->frame(3), &small3, &ids3);
  harness->publish(small2, enc::BGR8, &ids2, stamp(30));
  EXPECT_TRUE(harness->waitWarning("image size changed", kWait));
  ros::WallDuration(0.5).sleep();
  harness->publish(small3, enc::BGR8, &ids3, stamp(31));
  const auto small_flow = harness->waitFlow(stamp(30), kWait);
  ASSERT_TRUE(small_flow) << "no flow after the size change";
  EXPECT_EQ(static_cast<int>(small_flow->width), half.width);
  EXPECT_EQ(static_cast<int>(small_flow->height), half.height);

  // Six frames 20 ms apart while a pair takes far longer: the one-slot mailbox keeps the newest
  // and counts the ones it replaced; nothing queues up.

  // A diagnostics counter, -1 while it is missing.
  const auto counter = [](const std::map<std::string, std::string>& d, const char* key) {
    const auto it = d.find(key);
    return it == d.end() ? -1L : std::stol(it->second);
  };
  const auto received = [&](const auto& d) { return counter(d, "frames received"); };
  const auto dropped = [&](const auto& d) { return counter(d, "frames dropped (busy)"); };
  const auto processed = [&](const auto& d) { return counter(d, "frames processed"); };
  // The small pair's count is in /diagnostics (1 Hz) once a message sent after its flow came
  // (the node counts a pair just after publishing it, hence the 0.2 s).
  const ros::WallTime small_done = ros::WallTime::now() + ros::WallDuration(0.2);
  const auto before = harness->waitDiagnostics([](const auto&) { return true; }, kWait, small_done);
  ASSERT_TRUE(before) << "no diagnostics";
  for (int i = 0; i < 6; ++i) {
    const sf::SyntheticFrame f = drive->frame(i % 2 == 0 ? 4 : 5);
    harness->publish(f.image, enc::BGR8, &f.instance, stamp(40 + i));
    ros::WallDuration(0.02).sleep();
  }
  ros::WallDuration(0.5).sleep();  // every frame of the burst has reached the node
  const ros::WallTime burst_end = ros::WallTime::now();
  // Idle again: every frame the node took has been processed. The burst's first frame has no
  // pair (the size changed back), so the pairs are the frames taken minus one. Only diagnostics
  // sent after the burst count: one from its middle can show the first frame taken and nothing
  // dropped yet, which passes the idle test while the node is busy with the second.
  const auto idle = harness->waitDiagnostics(
      [&](const auto& d) {
        const long taken = (received(d) - received(*before)) - (dropped(d) - dropped(*before));
        return taken >= 1 && processed(d) - processed(*before) >= taken - 1;
      },
      kWait, burst_end);
  ASSERT_TRUE(idle) << "the node did not finish the burst";
  EXPECT_GE(dropped(*idle) - dropped(*before), 1)
      << "frames that arrived while the node was busy were not counted as dropped";
  EXPECT_GE(processed(*idle) - processed(*before), 1) << "no pair of the burst was processed";

  // Back to the start of the drive (time goes back: a reset), as the next test expects: the
  // node's last frame is frame 1 at stamp(1).
  const sf::SyntheticFrame f0 = drive->frame(0), f1 = drive->frame(1);
  harness->publish(f0.image, enc::BGR8, &f0.instance, stamp(0));
  ros::WallDuration(1.0).sleep();
  harness->publish(f1.image, enc::BGR8, &f1.instance, stamp(1));
  ASSERT_TRUE(harness->waitFlow(stamp(0), kWait)) << "no flow after returning to frame 0";
}

// Runs last: from here on tf knows the camera (the earlier tests check the node without it).
// tf's world is in units of half a metre (positions doubled), so a cloud made metric by tf is
// twice the ground truth's depth: that tells tf's scale apart from the drive's |t| ~ 1 m.
constexpr double kWorldScale = 2.0;

TEST_F(Fixture, TfPriorMakesTheCloudMetricAndTheDiagnosticsCompare) {
  const auto scaled = [](sf::RigidMotion pose) {
    pose.t *= kWorldScale;
    return pose;
  };
  // The node's last frame is frame 1 at stamp(1) (the end of the previous test).
  const sf::SyntheticFrame f1 = drive->frame(1), f2 = drive->frame(2);
  harness->publishPose(scaled(f1.camera_to_world), stamp(1));
  harness->publishPose(scaled(f2.camera_to_world), stamp(2));
  ros::WallDuration(0.5).sleep();
  harness->publish(f2.image, enc::BGR8, &f2.instance, stamp(2));
  ASSERT_TRUE(harness->waitFlow(stamp(1), kWait)) << "no flow with tf";
  const sf::SyntheticPair gt = drive->pair(1);
  const auto diag = harness->egoDiagnosticsFor(stamp(1), 15.0);
  ASSERT_TRUE(diag) << "the diagnostics never compared the ego motion with tf";
  const double translation_deg = std::stod(diag->at("ego translation vs tf (deg)"));
  const double rotation_deg = std::stod(diag->at("ego rotation vs tf (deg)"));
  ROS_INFO(
      "with tf: estimate vs tf %.3f deg (translation direction), %.3f deg (rotation); prior "
      "%s; |t| = %.3f m",
      translation_deg, rotation_deg, diag->at("ego prior use").c_str(), gt.ego.t.norm());
  // The prior ranks best and is refined on this small frame's SIFT inliers, which moves the
  // epipole by ~10-15 px at f = 240 px (measured 3.2 deg, rotation 0.26 deg); a frame or
  // convention error (inverse transform, wrong axes) gives tens of degrees or more.
  EXPECT_LT(translation_deg, 6.0);
  EXPECT_LT(rotation_deg, 1.0);
  EXPECT_NE(diag->at("ego prior use"), "none") << "the prior did not reach the background stage";
  EXPECT_EQ(diag->at("tf ego motions found"), "1");
  // Metric now: the cloud against the ground truth itself, the ego motion with tf's length.
  const auto points = harness->pointsAt(stamp(1), 10.0);
  ASSERT_TRUE(points);
  const CloudScore cloud = scoreCloud(*points, gt, 1.0 / kWorldScale);
  ROS_INFO("with tf: cloud %d points, median depth error %.1f %% (metric, tf's units)",
           cloud.points, 100 * cloud.median_relative_error);
  EXPECT_LT(cloud.median_relative_error, 0.3);  // measured 11.8 %
  const auto ego = harness->egoAt(stamp(1), 10.0);
  ASSERT_TRUE(ego);
  const Eigen::Vector3d t(ego->transform.translation.x, ego->transform.translation.y,
                          ego->transform.translation.z);
  EXPECT_NEAR(t.norm(), kWorldScale * gt.ego.t.norm(), 1e-6);  // tf's length
  EXPECT_LT(angleDeg(t, gt.ego.t), 6.0);
}

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  ros::init(argc, argv, "flow_node_integration");
  return RUN_ALL_TESTS();
}
