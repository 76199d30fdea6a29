// semantic_flow/FlowNodelet: the ROS face of the pipeline. It only converts messages, keeps the
// state between frames and calls FlowPipeline (the core library); see README "ROS interface".
//
// Threading: the subscriber callbacks only convert and hand the frame to a worker thread with a
// one-slot mailbox. A frame arriving while the worker is busy is dropped and counted (never
// queued without bound), so the nodelet manager's callback threads are never blocked by the
// pipeline. The tf lookups (below) also run on the worker thread.
//
// Published, all with the previous frame's header (the flow lives on its pixels), each only
// computed while it has a subscriber: flow, flow_color, confidence, objects (see README), and
//   overlay     sensor_msgs/Image bgr8: the previous image, instances tinted by id with their
//               status, each part's image-1 epipole and a few epipolar lines (drawOverlay).
//   markers     visualization_msgs/MarkerArray (DELETEALL first): per part an arrow -- the
//               camera's direction of travel for the background, the apparent translation of
//               its points for an object -- and a text (id, status, inliers).
//   points      sensor_msgs/PointCloud2 (PCL XYZRGB) in the camera frame: the scene
//               triangulated from the flow and each part's F (geometry/flow_triangulation.h);
//               background in image colour, objects in their id colour; up to scale (|t| = 1
//               per frame) unless tf gives the ego translation, then metric. Without
//               camera_info the assumed intrinsics are used (throttled warning): the cloud's
//               shape is then only as right as that guess.
//   ego_motion  geometry_msgs/TransformStamped: the estimated camera motion previous -> current
//               frame as the pipeline defines it, X_cur = R X_prev + t (what tf2's
//               lookupTransform(cur_frame, cur_stamp, prev_frame, prev_stamp, fixed_frame)
//               returns); child_frame_id = the current frame's frame_id; t is a unit vector
//               (direction only) unless tf gave the translation's length. Not published when the
//               background has no motion estimate.
//
// Private parameters added for the displays and tf (also in launch/semantic_flow.launch):
//   ~fixed_frame     ""   tf frame that is fixed in the world (odom, map, world). Empty: no tf.
//                         When set, the camera's motion between the two stamps is looked up as
//                         lookupTransform(cur.frame_id, cur.stamp, prev.frame_id, prev.stamp,
//                         fixed_frame) -- the frame_id must be the camera's optical frame (z
//                         forward, x right, y down) -- and (a) joins the background's RANSAC as
//                         a prior (FramePair::ego_prior; needs camera_info), (b) makes the cloud
//                         metric, (c) is compared with the estimate in the diagnostics. No tf for
//                         those stamps: a throttled warning and the frame runs without it.
//   ~tf_timeout      0.1  seconds the worker waits for tf to cover both stamps.
//   ~max_cloud_depth 80   points farther than this are dropped (metres when metric, otherwise
//                         units of the frame's translation, |t| = 1).
//   ~cloud_stride    2    the cloud samples every n-th pixel in x and y.
//   ~marker_size     2.0  arrow length of the markers (same units as the cloud).
#include <dlfcn.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <cstring>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include <cv_bridge/cv_bridge.h>
#include <diagnostic_updater/diagnostic_updater.h>
#include <dynamic_reconfigure/server.h>
#include <geometry_msgs/TransformStamped.h>
#include <image_transport/image_transport.h>
#include <image_transport/subscriber_filter.h>
#include <message_filters/subscriber.h>
#include <message_filters/sync_policies/approximate_time.h>
#include <message_filters/sync_policies/exact_time.h>
#include <message_filters/synchronizer.h>
#include <nodelet/nodelet.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/PointCloud2.h>
#include <sensor_msgs/image_encodings.h>
#include <tf2/exceptions.h>
#include <tf2_ros/buffer.h>
#include <tf2_ros/transform_listener.h>
#include <visualization_msgs/MarkerArray.h>
#include <Eigen/Geometry>
#include <opencv2/imgproc.hpp>
#include <pluginlib/class_list_macros.hpp>

#include "semantic_flow/ObjectMotionArray.h"
#include "semantic_flow/SemanticFlowConfig.h"
#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_visualization.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/geometry/flow_triangulation.h"
#include "semantic_flow/pipeline/flow_pipeline.h"
#include "semantic_flow/pipeline/pipeline_config.h"
#include "semantic_flow/ros/message_conversions.h"

namespace semantic_flow {

class FlowNodelet : public nodelet::Nodelet {
 public:
  ~FlowNodelet() override;

 private:
  using ExactPolicy =
      message_filters::sync_policies::ExactTime<sensor_msgs::Image, sensor_msgs::Image>;
  using ApproxPolicy =
      message_filters::sync_policies::ApproximateTime<sensor_msgs::Image, sensor_msgs::Image>;

  struct Job {
    std_msgs::Header header;
    cv::Mat image;      // BGR8
    cv::Mat instances;  // CV_16U or empty
    Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
    bool intrinsics_known = false;
    bool reset = false;
  };

  void onInit() override;
  void connectCb();
  void subscribe();
  void unsubscribe();
  void imageCb(const sensor_msgs::ImageConstPtr& image);
  void syncedCb(const sensor_msgs::ImageConstPtr& image, const sensor_msgs::ImageConstPtr& masks);
  void cameraInfoCb(const sensor_msgs::CameraInfoConstPtr& info);
  void maskTimeoutCb();
  void configCb(SemanticFlowConfig& config, uint32_t level);
  void enqueue(const sensor_msgs::ImageConstPtr& image, const sensor_msgs::ImageConstPtr& masks);
  void workerLoop();
  // The camera's motion previous -> current from tf (X_cur = R X_prev + t), or nothing.
  std::optional<RigidMotion> lookupEgoMotion(const Job& previous, const Job& current);
  void publish(const Job& current, const Job& previous, const PipelineResult& r,
               const std::optional<RigidMotion>& tf_motion);
  void publishDisplays(const Job& previous, const PipelineResult& r,
                       const std::optional<RigidMotion>& estimate,
                       const std::optional<RigidMotion>& tf_motion, const Eigen::Matrix3d& K);
  void diagnose(diagnostic_updater::DiagnosticStatusWrapper& stat);

  // Parameters.
  bool use_masks_ = true;
  bool approximate_sync_ = false;
  bool always_subscribe_ = false;
  int queue_size_ = 5;
  double mask_timeout_ = 1.0;
  std::string fixed_frame_;
  double tf_timeout_ = 0.1;
  double max_cloud_depth_ = 80.0;
  int cloud_stride_ = 2;
  double marker_size_ = 2.0;

  // ROS plumbing.
  std::unique_ptr<image_transport::ImageTransport> it_;
  image_transport::SubscriberFilter image_sub_;
  message_filters::Subscriber<sensor_msgs::Image> masks_sub_;
  ros::Subscriber info_sub_;
  std::unique_ptr<message_filters::Synchronizer<ExactPolicy>> exact_sync_;
  std::unique_ptr<message_filters::Synchronizer<ApproxPolicy>> approx_sync_;
  ros::Publisher flow_pub_, color_pub_, confidence_pub_, objects_pub_;
  ros::Publisher overlay_pub_, markers_pub_, points_pub_, ego_pub_;
  std::unique_ptr<tf2_ros::Buffer> tf_buffer_;
  std::unique_ptr<tf2_ros::TransformListener> tf_listener_;
  std::unique_ptr<dynamic_reconfigure::Server<SemanticFlowConfig>> reconfigure_;
  std::unique_ptr<diagnostic_updater::Updater> diagnostics_;
  ros::Timer diagnostics_timer_;
  std::mutex connect_mutex_;
  bool subscribed_ = false;
  bool glibc_malloc_ = false;  // the process allocates with glibc's malloc (mallocIsGlibcs)

  // Input state (callback threads).
  std::mutex input_mutex_;
  Eigen::Matrix3d K_ = Eigen::Matrix3d::Identity();
  bool have_K_ = false;
  ros::Time last_stamp_;
  cv::Size last_size_;
  // Masks expected: an image waits up to mask_timeout for its mask, then runs without one.
  sensor_msgs::ImageConstPtr waiting_;
  ros::WallTime waiting_since_;
  ros::Time last_synced_stamp_;
  bool masks_missing_ = false;  // an image already timed out waiting: run the next ones at once
  ros::WallTimer mask_timer_;

  // Worker.
  std::mutex job_mutex_;
  std::condition_variable job_cv_;
  std::optional<Job> pending_;
  bool busy_ = false;
  bool stop_ = false;
  std::thread worker_;
  std::unique_ptr<FlowPipeline> pipeline_;
  PipelineOptions options_;
  bool options_changed_ = false;

  // Statistics (diagnostics).
  std::mutex stats_mutex_;
  long frames_in_ = 0, frames_processed_ = 0, frames_dropped_ = 0, frames_rejected_ = 0;
  long errors_ = 0;
  StageTimings last_timings_;
  std::string last_error_;
  long tf_found_ = 0, tf_missing_ = 0;
  // The last frame's ego-motion estimate and its comparison with tf.
  struct EgoStats {
    bool estimated = false;
    Eigen::Vector3d direction = Eigen::Vector3d::Zero();  // unit t of X_cur = R X_prev + t
    std::string prior_use = "none";
    bool compared = false;
    ros::Time stamp;  // the previous frame's stamp of the compared pair
    double translation_deg = 0, rotation_deg = 0;
  } ego_;
};

namespace {

// The summary turns to WARN when the estimate and tf disagree by more than this.
constexpr double kEgoDisagreementWarnDeg = 10.0;
// Where an object's arrow starts when it could not be placed in 3D: on the ray through its
// mask's centroid at this depth (cloud units).
constexpr double kUnplacedMarkerDepth = 10.0;

// A two-valued string parameter: true for `yes`; anything but `yes` or `no` is reset to `yes`
// with a warning (dynamic_reconfigure's enums do not stop a typo from the command line).
bool twoWayParam(std::string& value, const char* name, const char* yes, const char* no) {
  if (value != yes && value != no) {
    ROS_WARN("semantic_flow: %s must be %s or %s (got '%s'); using %s", name, yes, no,
             value.c_str(), yes);
    value = yes;
  }
  return value == yes;
}

// A string parameter read with `parse` (which throws semantic_flow::Error on a bad value): a bad
// value is reset to `fallback` with a warning, as twoWayParam does for two-valued ones. The
// fallback is the parameter's default in cfg/SemanticFlow.cfg (configCb passes it), so the
// defaults are written in one place.
template <typename Parse>
auto parsedParam(std::string& value, Parse parse, const std::string& fallback) {
  try {
    return parse(value);
  } catch (const Error& e) {
    ROS_WARN("semantic_flow: %s; using %s", e.what(), fallback.c_str());
    value = fallback;
    return parse(value);
  }
}

double angleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return std::acos(std::clamp(a.normalized().dot(b.normalized()), -1.0, 1.0)) * 180.0 / M_PI;
}

// A frame without texture (a black, covered or saturated camera): every channel's standard
// deviation below one grey level. Its flow is whatever the priors give: worth a warning.
bool isUniform(const cv::Mat& bgr) {
  cv::Scalar mean, stddev;
  cv::meanStdDev(bgr, mean, stddev);
  return stddev[0] < 1.0 && stddev[1] < 1.0 && stddev[2] < 1.0;
}

// Byte for byte the same image (a stalled driver re-sending its buffer, a duplicated message).
bool identicalImages(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return false;
  const size_t row = a.cols * a.elemSize();
  for (int y = 0; y < a.rows; ++y) {
    if (std::memcmp(a.ptr(y), b.ptr(y), row) != 0) return false;
  }
  return true;
}

// Whether the process allocates with glibc's malloc. This library links tcmalloc, but a
// manager that did not preload it resolved malloc to glibc's before the nodelet was loaded:
// tcmalloc is then mapped but unused, and the pipeline's large buffers (60 MB feature maps at
// half scale, the network's activations) page-fault afresh on every frame. Measured on the demo
// drive at 1242x375: 2.0-2.1 s per frame with glibc against 1.6 s with tcmalloc, the same flow.
// Any other allocator (tcmalloc, full or minimal, jemalloc) is taken as fine.
bool mallocIsGlibcs() {
  void* libc = dlopen("libc.so.6", RTLD_LAZY | RTLD_NOLOAD);
  if (!libc) return false;
  const bool glibc = dlsym(libc, "malloc") == dlsym(RTLD_DEFAULT, "malloc");
  dlclose(libc);
  return glibc;
}

}  // namespace

FlowNodelet::~FlowNodelet() {
  {
    std::lock_guard<std::mutex> lock(job_mutex_);
    stop_ = true;
  }
  job_cv_.notify_all();
  if (worker_.joinable()) worker_.join();
  // Synchronizers hold callbacks into this object: destroy them first.
  exact_sync_.reset();
  approx_sync_.reset();
}

void FlowNodelet::onInit() {
  ros::NodeHandle& nh = getNodeHandle();
  ros::NodeHandle& pnh = getPrivateNodeHandle();
  pnh.param("use_masks", use_masks_, true);
  pnh.param("approximate_sync", approximate_sync_, false);
  pnh.param("always_subscribe", always_subscribe_, false);
  pnh.param("queue_size", queue_size_, 5);
  pnh.param("mask_timeout", mask_timeout_, 1.0);
  pnh.param<std::string>("fixed_frame", fixed_frame_, "");
  pnh.param("tf_timeout", tf_timeout_, 0.1);
  pnh.param("max_cloud_depth", max_cloud_depth_, 80.0);
  pnh.param("cloud_stride", cloud_stride_, 2);
  pnh.param("marker_size", marker_size_, 2.0);
  glibc_malloc_ = mallocIsGlibcs();
  if (glibc_malloc_) {
    NODELET_WARN(
        "this process allocates with glibc's malloc: the pipeline runs ~25 %% slower per frame. "
        "Start the nodelet manager with LD_PRELOAD=libtcmalloc_minimal.so.4 (semantic_flow.launch "
        "does; see its 'preload' argument)");
  }
  if (tf_timeout_ < 0) {
    NODELET_WARN("~tf_timeout %g < 0: using 0", tf_timeout_);
    tf_timeout_ = 0;
  }
  if (!(max_cloud_depth_ > 0)) {
    NODELET_WARN("~max_cloud_depth %g must be > 0: using 80", max_cloud_depth_);
    max_cloud_depth_ = 80.0;
  }
  if (cloud_stride_ < 1) {
    NODELET_WARN("~cloud_stride %d must be >= 1: using 1", cloud_stride_);
    cloud_stride_ = 1;
  }
  if (!(marker_size_ > 0)) {
    NODELET_WARN("~marker_size %g must be > 0: using 2", marker_size_);
    marker_size_ = 2.0;
  }
  std::string model, descriptor, precision;
  pnh.param<std::string>("model", model, defaultModelPath());
  pnh.param<std::string>("descriptor", descriptor, "network");
  pnh.param<std::string>("precision", precision, "int8");
  if (descriptor == "census") {
    options_.descriptor = Descriptor::kCensus;
  } else {
    if (descriptor != "network") {
      NODELET_WARN("unknown ~descriptor '%s', using the network", descriptor.c_str());
    }
    options_.descriptor = Descriptor::kNetwork;
    options_.model_path = model;
  }
  try {
    options_.precision = parseFeaturePrecision(precision);
    pipeline_ = std::make_unique<FlowPipeline>(options_);
  } catch (const std::exception& e) {
    NODELET_FATAL("semantic_flow cannot start: %s", e.what());
    throw;
  }

  it_ = std::make_unique<image_transport::ImageTransport>(nh);
  const ros::SubscriberStatusCallback connect = [this](const ros::SingleSubscriberPublisher&) {
    connectCb();
  };
  {
    std::lock_guard<std::mutex> lock(connect_mutex_);
    flow_pub_ = nh.advertise<sensor_msgs::Image>("flow", 1, connect, connect);
    color_pub_ = nh.advertise<sensor_msgs::Image>("flow_color", 1, connect, connect);
    confidence_pub_ = nh.advertise<sensor_msgs::Image>("confidence", 1, connect, connect);
    objects_pub_ = nh.advertise<ObjectMotionArray>("objects", 1, connect, connect);
    overlay_pub_ = nh.advertise<sensor_msgs::Image>("overlay", 1, connect, connect);
    markers_pub_ = nh.advertise<visualization_msgs::MarkerArray>("markers", 1, connect, connect);
    points_pub_ = nh.advertise<sensor_msgs::PointCloud2>("points", 1, connect, connect);
    ego_pub_ = nh.advertise<geometry_msgs::TransformStamped>("ego_motion", 1, connect, connect);
  }
  if (!fixed_frame_.empty()) {
    tf_buffer_ = std::make_unique<tf2_ros::Buffer>();
    tf_listener_ = std::make_unique<tf2_ros::TransformListener>(*tf_buffer_, nh);
    NODELET_INFO("tf: the camera's motion relative to '%s' is the ego-motion prior",
                 fixed_frame_.c_str());
  }
  if (approximate_sync_) {
    approx_sync_ = std::make_unique<message_filters::Synchronizer<ApproxPolicy>>(
        ApproxPolicy(queue_size_), image_sub_, masks_sub_);
    approx_sync_->registerCallback(&FlowNodelet::syncedCb, this);
  } else {
    exact_sync_ = std::make_unique<message_filters::Synchronizer<ExactPolicy>>(
        ExactPolicy(queue_size_), image_sub_, masks_sub_);
    exact_sync_->registerCallback(&FlowNodelet::syncedCb, this);
  }
  image_sub_.registerCallback(&FlowNodelet::imageCb, this);

  diagnostics_ = std::make_unique<diagnostic_updater::Updater>(nh, pnh, getName());
  diagnostics_->setHardwareID("semantic_flow");
  diagnostics_->add("processing", this, &FlowNodelet::diagnose);
  diagnostics_timer_ = nh.createTimer(ros::Duration(1.0),
                                      [this](const ros::TimerEvent&) { diagnostics_->update(); });

  mask_timer_ = nh.createWallTimer(ros::WallDuration(std::max(0.02, mask_timeout_ / 5)),
                                   [this](const ros::WallTimerEvent&) { maskTimeoutCb(); });
  worker_ = std::thread(&FlowNodelet::workerLoop, this);
  reconfigure_ = std::make_unique<dynamic_reconfigure::Server<SemanticFlowConfig>>(pnh);
  reconfigure_->setCallback([this](SemanticFlowConfig& c, uint32_t level) { configCb(c, level); });
  connectCb();
}

void FlowNodelet::connectCb() {
  std::lock_guard<std::mutex> lock(connect_mutex_);
  const bool wanted =
      always_subscribe_ || flow_pub_.getNumSubscribers() > 0 ||
      color_pub_.getNumSubscribers() > 0 || confidence_pub_.getNumSubscribers() > 0 ||
      objects_pub_.getNumSubscribers() > 0 || overlay_pub_.getNumSubscribers() > 0 ||
      markers_pub_.getNumSubscribers() > 0 || points_pub_.getNumSubscribers() > 0 ||
      ego_pub_.getNumSubscribers() > 0;
  if (wanted && !subscribed_) subscribe();
  if (!wanted && subscribed_) unsubscribe();
}

void FlowNodelet::subscribe() {
  ros::NodeHandle& nh = getNodeHandle();
  const image_transport::TransportHints hints("raw", ros::TransportHints(), getPrivateNodeHandle());
  image_sub_.subscribe(*it_, "image", 1, hints);
  if (use_masks_) masks_sub_.subscribe(nh, "instances", 1);
  info_sub_ = nh.subscribe("camera_info", 1, &FlowNodelet::cameraInfoCb, this);
  subscribed_ = true;
  NODELET_DEBUG("subscribed to the inputs");
}

void FlowNodelet::unsubscribe() {
  image_sub_.unsubscribe();
  masks_sub_.unsubscribe();
  info_sub_.shutdown();
  subscribed_ = false;
  NODELET_DEBUG("no subscriber left: unsubscribed from the inputs");
}

void FlowNodelet::cameraInfoCb(const sensor_msgs::CameraInfoConstPtr& info) {
  std::lock_guard<std::mutex> lock(input_mutex_);
  if (info->K[0] <= 0 || info->K[4] <= 0) {
    NODELET_WARN_THROTTLE(10, "camera_info without intrinsics (K[0] = %g): assuming K", info->K[0]);
    have_K_ = false;
    return;
  }
  for (int i = 0; i < 9; ++i) K_(i / 3, i % 3) = info->K[i];
  have_K_ = true;
}

void FlowNodelet::imageCb(const sensor_msgs::ImageConstPtr& image) {
  if (!use_masks_) {
    enqueue(image, nullptr);
    return;
  }
  {
    std::lock_guard<std::mutex> lock(input_mutex_);
    if (!last_synced_stamp_.isZero() && image->header.stamp == last_synced_stamp_) return;  // done
    // Time going back starts a new sequence (a looping bag, or sf_bag's pairs, whose second
    // frames carry no mask): wait for masks again instead of running on without them.
    if (!last_stamp_.isZero() && image->header.stamp < last_stamp_) masks_missing_ = false;
    if (!masks_missing_) {
      // Wait for the mask; a newer image replaces an older waiting one but not its deadline.
      if (!waiting_) waiting_since_ = ros::WallTime::now();
      waiting_ = image;
      return;
    }
  }
  NODELET_WARN_THROTTLE(5,
                        "use_masks is set but instance masks stopped arriving (topic '%s'): "
                        "processing without masks",
                        masks_sub_.getTopic().c_str());
  enqueue(image, nullptr);
}

void FlowNodelet::syncedCb(const sensor_msgs::ImageConstPtr& image,
                           const sensor_msgs::ImageConstPtr& masks) {
  {
    std::lock_guard<std::mutex> lock(input_mutex_);
    last_synced_stamp_ = image->header.stamp;
    masks_missing_ = false;
    if (waiting_ && waiting_->header.stamp == image->header.stamp) waiting_.reset();
  }
  enqueue(image, masks);
}

void FlowNodelet::maskTimeoutCb() {
  sensor_msgs::ImageConstPtr image;
  {
    std::lock_guard<std::mutex> lock(input_mutex_);
    if (!waiting_ || (ros::WallTime::now() - waiting_since_).toSec() < mask_timeout_) return;
    image = waiting_;
    waiting_.reset();
    masks_missing_ = true;
  }
  // Masks expected but not arriving: run without them (whole image = background) and say so.
  NODELET_WARN_THROTTLE(5,
                        "use_masks is set but no instance mask matched the image for %.1f s "
                        "(topic '%s'): processing without masks",
                        mask_timeout_, masks_sub_.getTopic().c_str());
  enqueue(image, nullptr);
}

void FlowNodelet::enqueue(const sensor_msgs::ImageConstPtr& image,
                          const sensor_msgs::ImageConstPtr& masks) {
  {
    std::lock_guard<std::mutex> lock(stats_mutex_);
    ++frames_in_;
  }
  Job job;
  job.header = image->header;
  std::string why;
  if (!imageToBgr8(*image, job.image, &why)) {
    NODELET_WARN_THROTTLE(5, "dropping image: %s", why.c_str());
    std::lock_guard<std::mutex> lock(stats_mutex_);
    ++frames_rejected_;
    return;
  }
  if (isUniform(job.image)) {
    NODELET_WARN_THROTTLE(5,
                          "frame %.3f is uniform (a black, covered or saturated camera?): its "
                          "flow carries no information",
                          image->header.stamp.toSec());
  }
  if (masks) {
    if (!masksToIds(*masks, job.instances, &why) || job.instances.size() != job.image.size()) {
      if (why.empty()) {
        why = "mask " + std::to_string(masks->width) + "x" + std::to_string(masks->height) +
              " vs image " + std::to_string(image->width) + "x" + std::to_string(image->height);
      }
      NODELET_WARN_THROTTLE(5, "ignoring the instance mask (%s): whole image treated as background",
                            why.c_str());
      job.instances.release();
    }
  }
  {
    std::lock_guard<std::mutex> lock(input_mutex_);
    if (image->header.stamp == last_stamp_ && !last_stamp_.isZero()) return;  // seen already
    if (!last_stamp_.isZero() && image->header.stamp < last_stamp_) {
      NODELET_WARN("time went back (%.3f -> %.3f, a looping bag?): resetting the previous frame",
                   last_stamp_.toSec(), image->header.stamp.toSec());
      job.reset = true;
    }
    if (last_size_ != cv::Size() && last_size_ != job.image.size()) {
      NODELET_WARN("image size changed %dx%d -> %dx%d: resetting the previous frame",
                   last_size_.width, last_size_.height, job.image.cols, job.image.rows);
      job.reset = true;
    }
    last_stamp_ = image->header.stamp;
    last_size_ = job.image.size();
    job.K = K_;
    job.intrinsics_known = have_K_;
  }
  std::lock_guard<std::mutex> lock(job_mutex_);
  if (busy_ || pending_) {
    // The pipeline is still on an earlier frame. Keep the newest frame as the next one to
    // process (its predecessor becomes the last processed frame) and count the one replaced.
    const bool reset = job.reset || (pending_ && pending_->reset);
    if (pending_) {
      std::lock_guard<std::mutex> s(stats_mutex_);
      ++frames_dropped_;
    }
    pending_ = std::move(job);
    pending_->reset = reset;
  } else {
    pending_ = std::move(job);
  }
  job_cv_.notify_one();
}

void FlowNodelet::configCb(SemanticFlowConfig& c, uint32_t) {
  std::lock_guard<std::mutex> lock(job_mutex_);
  const SemanticFlowConfig& defaults = SemanticFlowConfig::__getDefault__();
  PipelineOptions& o = options_;
  o.topk.k = c.top_k;
  o.topk.coarse_k = std::max(o.topk.coarse_k, c.top_k);
  if (c.aggregation_window % 2 == 0) c.aggregation_window += 1;  // the window must be odd
  o.aggregation.iterations = c.aggregation_iterations;
  o.aggregation.window = c.aggregation_window;
  for (EpipolarCostOptions* cost : {&o.object.cost, &o.background.cost}) {
    cost->aggregation_iterations = c.aggregation_iterations;
    cost->aggregation_window = c.aggregation_window;
  }
  o.confident_fraction = c.confident_fraction;
  if (c.sgm_p2 < c.sgm_p1) c.sgm_p2 = c.sgm_p1;
  for (SgmParams* sgm : {&o.object.sgm, &o.background.sgm}) {
    sgm->p1 = c.sgm_p1;
    sgm->p2 = c.sgm_p2;
  }
  o.object.cost.cost_per_score = static_cast<float>(c.cost_units_per_score);
  o.background.cost.cost_per_score = static_cast<float>(c.cost_units_per_score);
  o.object_planes = twoWayParam(c.object_fill, "object_fill", "planes", "epic");
  o.object_row_envelope = parsedParam(c.object_rows, parseObjectRowEnvelope, defaults.object_rows);
  o.upsample_within_labels = twoWayParam(c.upsampling, "upsampling", "labels", "bilinear");
  o.object.label_frame =
      parsedParam(c.object_labels, parseObjectLabelFrame, defaults.object_labels);
  o.object.background_last_resort =
      twoWayParam(c.object_fallback, "object_fallback", "background", "matches");
  o.object.lr_tolerance_px = static_cast<float>(c.object_lr_tolerance_px);
  o.object_scale_rules =
      parsedParam(c.object_scale_rules, parseObjectScaleRules, defaults.object_scale_rules);
  o.object.held_out_margin = c.held_out_margin;
  o.object.fundamental.inlier_threshold_px = c.ransac_threshold_px;
  o.background.fundamental.inlier_threshold_px = c.ransac_threshold_px;
  o.mask_erosion_px = c.mask_erosion_px;
  o.background.planes.superpixel_size = c.superpixel_size;
  o.background.planes.joint_planes = twoWayParam(c.plane_solve, "plane_solve", "joint", "sweeps");
  o.background.sgm_foreground_margin_px = c.sgm_foreground_margin_px;
  o.background.sgm_border_margin_px = c.sgm_border_margin_px;
  o.background.sgm_depth_edge_margin_px = c.sgm_depth_edge_margin_px;
  o.background.ground_bound_factor = c.ground_bound_factor;
  o.background.ground_plane_fit = c.ground_plane_fit;
  o.background.extrapolation_samples = c.extrapolation_samples;
  o.background.extrapolation_model =
      parsedParam(c.extrapolation_model, parseExtrapolationModel, defaults.extrapolation_model);
  o.background.extrapolation_both_sides =
      twoWayParam(c.extrapolation_sides, "extrapolation_sides", "both", "towards");
  o.background.extrapolation_stop_at_foreground =
      twoWayParam(c.extrapolation_foreground, "extrapolation_foreground", "stop", "skip");
  o.sift_at_input_resolution = c.sift_at_input_resolution;
  o.background.label_frame =
      parsedParam(c.background_labels, parseLabelFrame, defaults.background_labels);
  o.background.geometry =
      parsedParam(c.background_geometry, parseBackgroundGeometry, defaults.background_geometry);
  o.processing_scale = c.processing_scale;
  options_changed_ = true;
}

void FlowNodelet::workerLoop() {
  // The last frame the pipeline took: the first frame of the next pair.
  std::optional<Job> previous;
  for (;;) {
    Job job;
    std::optional<PipelineOptions> new_options;
    {
      std::unique_lock<std::mutex> lock(job_mutex_);
      job_cv_.wait(lock, [this] { return stop_ || pending_.has_value(); });
      if (stop_) return;
      job = std::move(*pending_);
      pending_.reset();
      busy_ = true;
      if (options_changed_) {
        new_options = options_;
        options_changed_ = false;
      }
    }
    try {
      if (new_options) pipeline_->setOptions(*new_options);
      if (job.reset) {
        pipeline_->reset();
        previous.reset();
        // Time went back (a looping bag): tf's history is from the future now.
        if (tf_buffer_) tf_buffer_->clear();
      }
      if (previous && identicalImages(previous->image, job.image)) {
        NODELET_WARN_THROTTLE(5,
                              "frame %.3f is identical to the previous one (%.3f; a stalled camera "
                              "driver or a repeated message?): zero flow",
                              job.header.stamp.toSec(), previous->header.stamp.toSec());
      }
      std::optional<RigidMotion> tf_motion;
      if (previous && previous->image.size() == job.image.size()) {
        tf_motion = lookupEgoMotion(*previous, job);
      }
      const auto result =
          pipeline_->push(job.image, job.instances, job.K, job.intrinsics_known, tf_motion);
      if (result && previous) {
        publish(job, *previous, *result, tf_motion);
        std::lock_guard<std::mutex> s(stats_mutex_);
        ++frames_processed_;
        last_timings_ = result->seconds;
      }
      previous = std::move(job);
    } catch (const std::exception& e) {
      NODELET_WARN_THROTTLE(5, "frame %.3f not processed: %s", job.header.stamp.toSec(), e.what());
      std::lock_guard<std::mutex> s(stats_mutex_);
      ++errors_;
      last_error_ = e.what();
    }
    std::lock_guard<std::mutex> lock(job_mutex_);
    busy_ = false;
  }
}

std::optional<RigidMotion> FlowNodelet::lookupEgoMotion(const Job& previous, const Job& current) {
  if (!tf_buffer_) return std::nullopt;
  const std_msgs::Header &a = previous.header, &b = current.header;
  if (a.frame_id.empty() || b.frame_id.empty()) {
    NODELET_WARN_THROTTLE(10, "~fixed_frame is set but the images have no frame_id: no tf prior");
    std::lock_guard<std::mutex> s(stats_mutex_);
    ++tf_missing_;
    return std::nullopt;
  }
  try {
    // Maps points of the camera at the previous stamp into the camera at the current one:
    // X_cur = R X_prev + t, the pipeline's convention.
    const geometry_msgs::TransformStamped T = tf_buffer_->lookupTransform(
        b.frame_id, b.stamp, a.frame_id, a.stamp, fixed_frame_, ros::Duration(tf_timeout_));
    if (!current.intrinsics_known) {
      NODELET_WARN_THROTTLE(10,
                            "tf gives the ego motion but there is no camera_info: the prior is "
                            "not used for the background geometry (it needs the intrinsics); it "
                            "still scales the cloud and is compared in the diagnostics");
    }
    std::lock_guard<std::mutex> s(stats_mutex_);
    ++tf_found_;
    return transformToMotion(T.transform);
  } catch (const tf2::TransformException& e) {
    NODELET_WARN_THROTTLE(5,
                          "no tf for the camera's motion %s@%.3f -> %s@%.3f via '%s' (%s): this "
                          "frame runs without the ego-motion prior",
                          a.frame_id.c_str(), a.stamp.toSec(), b.frame_id.c_str(), b.stamp.toSec(),
                          fixed_frame_.c_str(), e.what());
    std::lock_guard<std::mutex> s(stats_mutex_);
    ++tf_missing_;
    return std::nullopt;
  }
}

void FlowNodelet::publish(const Job& current, const Job& previous_job, const PipelineResult& r,
                          const std::optional<RigidMotion>& tf_motion) {
  // Flow lives on the previous frame's pixels (KITTI convention): its header is that frame's.
  const std_msgs::Header& previous = previous_job.header;
  if (flow_pub_.getNumSubscribers() > 0) flow_pub_.publish(flowToMessage(r.flow, previous));
  if (color_pub_.getNumSubscribers() > 0) {
    cv::Mat rgb;
    cv::cvtColor(flowToColor(r.flow), rgb, cv::COLOR_BGR2RGB);
    color_pub_.publish(
        cv_bridge::CvImage(previous, sensor_msgs::image_encodings::RGB8, rgb).toImageMsg());
  }
  if (confidence_pub_.getNumSubscribers() > 0) {
    confidence_pub_.publish(
        cv_bridge::CvImage(previous, sensor_msgs::image_encodings::TYPE_32FC1, r.confidence)
            .toImageMsg());
  }
  if (objects_pub_.getNumSubscribers() > 0) {
    objects_pub_.publish(objectsToMessage(r.objects, previous, current.header.stamp));
  }

  // The background's motion (its F decomposed, cheirality from the flow): the ego motion.
  const Eigen::Matrix3d K =
      previous_job.intrinsics_known ? previous_job.K : assumedIntrinsics(previous_job.image.size());
  std::optional<RigidMotion> estimate;
  const ObjectReport& bg = r.objects.front();
  if (bg.status == "ok") {
    const cv::Mat region =
        previous_job.instances.empty() ? cv::Mat() : cv::Mat(previous_job.instances == 0);
    const MotionFromFlow m = motionFromFundamental(bg.F, K, r.flow, region);
    if (m.ok) estimate = m.motion;
  }
  {
    std::lock_guard<std::mutex> s(stats_mutex_);
    ego_.estimated = estimate.has_value();
    ego_.direction = estimate ? estimate->t : Eigen::Vector3d::Zero();
    ego_.prior_use = toString(r.ego_prior);
    // A translation below a millimetre has no direction to compare.
    ego_.compared = estimate && tf_motion && tf_motion->t.norm() > 1e-3;
    if (ego_.compared) {
      ego_.stamp = previous.stamp;
      ego_.translation_deg = angleDeg(estimate->t, tf_motion->t);
      ego_.rotation_deg =
          Eigen::AngleAxisd(estimate->R.transpose() * tf_motion->R).angle() * 180.0 / M_PI;
    }
  }
  if (estimate && ego_pub_.getNumSubscribers() > 0) {
    geometry_msgs::TransformStamped msg;
    msg.header = previous;
    msg.child_frame_id = current.header.frame_id;
    RigidMotion scaled = *estimate;
    if (tf_motion && tf_motion->t.norm() > 1e-3) scaled.t *= tf_motion->t.norm();
    msg.transform = motionToTransform(scaled);
    ego_pub_.publish(msg);
  }
  publishDisplays(previous_job, r, estimate, tf_motion, K);
}

void FlowNodelet::publishDisplays(const Job& previous_job, const PipelineResult& r,
                                  const std::optional<RigidMotion>& estimate,
                                  const std::optional<RigidMotion>& tf_motion,
                                  const Eigen::Matrix3d& K) {
  const std_msgs::Header& header = previous_job.header;
  if (overlay_pub_.getNumSubscribers() > 0) {
    overlay_pub_.publish(
        cv_bridge::CvImage(header, sensor_msgs::image_encodings::BGR8,
                           drawOverlay(previous_job.image, previous_job.instances, r.objects))
            .toImageMsg());
  }
  const bool want_points = points_pub_.getNumSubscribers() > 0;
  const bool want_markers = markers_pub_.getNumSubscribers() > 0;
  if (!want_points && !want_markers) return;
  if (!previous_job.intrinsics_known) {
    NODELET_WARN_THROTTLE(10,
                          "no camera_info: the point cloud and markers use the assumed "
                          "intrinsics (f = 0.58 width, centred), so their shape is a guess");
  }
  // The parts with their own geometry: the background and the objects whose F is "ok".
  std::vector<RigidPartGeometry> parts;
  for (const ObjectReport& o : r.objects) {
    if (o.status != "ok") continue;
    RigidPartGeometry g;
    g.instance_id = o.instance_id;
    g.F = o.F;
    if (o.instance_id == 0 && tf_motion && tf_motion->t.norm() > 1e-3) {
      g.translation_norm = tf_motion->t.norm();
    }
    parts.push_back(g);
  }
  TriangulationOptions to;
  to.stride = cloud_stride_;
  to.max_depth = max_cloud_depth_;
  const SceneTriangulation scene = triangulateScene(r.flow, previous_job.instances, parts, K, to);
  if (want_points) points_pub_.publish(cloudToMessage(scene, previous_job.image, header));
  if (!want_markers) return;

  std::vector<PartMarker> markers;
  for (const ObjectReport& o : r.objects) {
    PartMarker m;
    m.instance_id = o.instance_id;
    m.status = o.status;
    m.inliers = o.inliers;
    const PartTriangulation* part = nullptr;
    for (const PartTriangulation& p : scene.parts)
      if (p.instance_id == o.instance_id) part = &p;
    if (o.instance_id == 0) {
      // The camera at the origin, heading where it goes: its centre at the current frame is
      // c = -R^T t in the previous camera's frame.
      if (estimate) {
        m.has_direction = true;
        m.direction = -(estimate->R.transpose() * estimate->t);
      }
      std::lock_guard<std::mutex> s(stats_mutex_);
      if (ego_.compared) {
        char note[64];
        std::snprintf(note, sizeof note, "(tf: %.1f deg)", ego_.translation_deg);
        m.note = note;
      }
    } else {
      if (part && part->has_motion) {
        m.has_direction = true;
        m.direction = part->motion.t;
      }
      // The arrow starts at the object's median point, or on the ray through its centroid.
      std::vector<float> xs, ys, zs;
      for (const ScenePoint& p : scene.points) {
        if (p.instance_id != o.instance_id) continue;
        xs.push_back(p.X.x());
        ys.push_back(p.X.y());
        zs.push_back(p.X.z());
      }
      if (!zs.empty()) {
        const auto med = [](std::vector<float>& v) {
          std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
          return static_cast<double>(v[v.size() / 2]);
        };
        m.anchor = Eigen::Vector3d(med(xs), med(ys), med(zs));
      } else if (!previous_job.instances.empty()) {
        const cv::Moments mo = cv::moments(previous_job.instances == o.instance_id, true);
        if (mo.m00 > 0) {
          const Eigen::Vector3d ray =
              K.inverse() * Eigen::Vector3d(mo.m10 / mo.m00, mo.m01 / mo.m00, 1.0);
          m.anchor = kUnplacedMarkerDepth * ray;
        }
        m.note = "(not placed)";
      }
    }
    markers.push_back(m);
  }
  markers_pub_.publish(markersToMessage(markers, header, marker_size_));
}

void FlowNodelet::diagnose(diagnostic_updater::DiagnosticStatusWrapper& stat) {
  std::lock_guard<std::mutex> lock(stats_mutex_);
  if (errors_ > 0 && !last_error_.empty()) {
    stat.summaryf(diagnostic_msgs::DiagnosticStatus::WARN, "%ld frames failed; last: %s", errors_,
                  last_error_.c_str());
  } else if (frames_processed_ == 0) {
    stat.summary(diagnostic_msgs::DiagnosticStatus::OK, "waiting for frames");
  } else {
    stat.summaryf(diagnostic_msgs::DiagnosticStatus::OK, "%.0f ms per frame",
                  1000.0 * last_timings_.total);
  }
  stat.add("frames received", frames_in_);
  stat.add("frames processed", frames_processed_);
  stat.add("frames dropped (busy)", frames_dropped_);
  stat.add("frames rejected (bad input)", frames_rejected_);
  stat.add("errors", errors_);
  stat.add("allocator",
           glibc_malloc_ ? "glibc malloc (~25 % slower: preload tcmalloc)" : "not glibc's (ok)");
  stat.add("seconds features", last_timings_.features);
  stat.add("seconds matching", last_timings_.matching);
  stat.add("seconds background", last_timings_.background);
  stat.add("seconds objects", last_timings_.objects);
  stat.add("seconds interpolation", last_timings_.interpolation);
  stat.add("seconds total", last_timings_.total);
  stat.add("tf fixed frame", fixed_frame_.empty() ? std::string("(off)") : fixed_frame_);
  if (!fixed_frame_.empty()) {
    stat.add("tf ego motions found", tf_found_);
    stat.add("tf ego motions missing", tf_missing_);
  }
  stat.add("ego prior use", ego_.prior_use);
  if (ego_.estimated) {
    stat.addf("ego translation direction", "%.4f %.4f %.4f", ego_.direction.x(), ego_.direction.y(),
              ego_.direction.z());
  } else {
    stat.add("ego translation direction", "(no estimate)");
  }
  if (ego_.compared) {
    stat.addf("ego vs tf stamp", "%.6f", ego_.stamp.toSec());
    stat.addf("ego translation vs tf (deg)", "%.3f", ego_.translation_deg);
    stat.addf("ego rotation vs tf (deg)", "%.3f", ego_.rotation_deg);
    if (errors_ == 0 && ego_.translation_deg > kEgoDisagreementWarnDeg) {
      stat.mergeSummaryf(diagnostic_msgs::DiagnosticStatus::WARN,
                         "ego-motion direction disagrees with tf by %.1f deg",
                         ego_.translation_deg);
    }
  }
}

}  // namespace semantic_flow

PLUGINLIB_EXPORT_CLASS(semantic_flow::FlowNodelet, nodelet::Nodelet)
