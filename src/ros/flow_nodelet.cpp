// semantic_flow/FlowNodelet: the ROS face of the pipeline. It only converts messages, keeps the
// state between frames and calls FlowPipeline (the core library); see README "ROS interface".
//
// Threading: the subscriber callbacks only convert and hand the frame to a worker thread with a
// one-slot mailbox. A frame arriving while the worker is busy is dropped and counted (never
// queued without bound), so the nodelet manager's callback threads are never blocked by the
// pipeline.
#include <atomic>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include <cv_bridge/cv_bridge.h>
#include <diagnostic_updater/diagnostic_updater.h>
#include <dynamic_reconfigure/server.h>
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
#include <sensor_msgs/image_encodings.h>
#include <opencv2/imgproc.hpp>
#include <pluginlib/class_list_macros.hpp>

#include "semantic_flow/ObjectMotionArray.h"
#include "semantic_flow/SemanticFlowConfig.h"
#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_visualization.h"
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
  void publish(const Job& current, const std_msgs::Header& previous, const PipelineResult& r);
  void diagnose(diagnostic_updater::DiagnosticStatusWrapper& stat);

  // Parameters.
  bool use_masks_ = true;
  bool approximate_sync_ = false;
  bool always_subscribe_ = false;
  int queue_size_ = 5;
  double mask_timeout_ = 1.0;

  // ROS plumbing.
  std::unique_ptr<image_transport::ImageTransport> it_;
  image_transport::SubscriberFilter image_sub_;
  message_filters::Subscriber<sensor_msgs::Image> masks_sub_;
  ros::Subscriber info_sub_;
  std::unique_ptr<message_filters::Synchronizer<ExactPolicy>> exact_sync_;
  std::unique_ptr<message_filters::Synchronizer<ApproxPolicy>> approx_sync_;
  ros::Publisher flow_pub_, color_pub_, confidence_pub_, objects_pub_;
  std::unique_ptr<dynamic_reconfigure::Server<SemanticFlowConfig>> reconfigure_;
  std::unique_ptr<diagnostic_updater::Updater> diagnostics_;
  ros::Timer diagnostics_timer_;
  std::mutex connect_mutex_;
  bool subscribed_ = false;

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
};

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
  std::string model, descriptor, precision;
  pnh.param<std::string>("model", model, defaultModelPath());
  pnh.param<std::string>("descriptor", descriptor, "network");
  pnh.param<std::string>("precision", precision, "bf16");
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
  const bool wanted = always_subscribe_ || flow_pub_.getNumSubscribers() > 0 ||
                      color_pub_.getNumSubscribers() > 0 ||
                      confidence_pub_.getNumSubscribers() > 0 ||
                      objects_pub_.getNumSubscribers() > 0;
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
  o.object.fundamental.inlier_threshold_px = c.ransac_threshold_px;
  o.background.fundamental.inlier_threshold_px = c.ransac_threshold_px;
  o.mask_erosion_px = c.mask_erosion_px;
  o.background.planes.superpixel_size = c.superpixel_size;
  o.background.extrapolation_samples = c.extrapolation_samples;
  o.processing_scale = c.processing_scale;
  options_changed_ = true;
}

void FlowNodelet::workerLoop() {
  std_msgs::Header previous;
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
      if (job.reset) pipeline_->reset();
      const auto result = pipeline_->push(job.image, job.instances, job.K, job.intrinsics_known);
      if (result) {
        publish(job, previous, *result);
        std::lock_guard<std::mutex> s(stats_mutex_);
        ++frames_processed_;
        last_timings_ = result->seconds;
      }
      previous = job.header;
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

void FlowNodelet::publish(const Job& current, const std_msgs::Header& previous,
                          const PipelineResult& r) {
  // Flow lives on the previous frame's pixels (KITTI convention): its header is that frame's.
  if (flow_pub_.getNumSubscribers() > 0) flow_pub_.publish(flowToMessage(r.flow, previous));
  if (color_pub_.getNumSubscribers() > 0) {
    color_pub_.publish(
        cv_bridge::CvImage(previous, sensor_msgs::image_encodings::BGR8, flowToColor(r.flow))
            .toImageMsg());
  }
  if (confidence_pub_.getNumSubscribers() > 0) {
    confidence_pub_.publish(
        cv_bridge::CvImage(previous, sensor_msgs::image_encodings::TYPE_32FC1, r.confidence)
            .toImageMsg());
  }
  if (objects_pub_.getNumSubscribers() > 0) {
    objects_pub_.publish(objectsToMessage(r.objects, previous, current.header.stamp));
  }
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
  stat.add("seconds features", last_timings_.features);
  stat.add("seconds matching", last_timings_.matching);
  stat.add("seconds background", last_timings_.background);
  stat.add("seconds objects", last_timings_.objects);
  stat.add("seconds interpolation", last_timings_.interpolation);
  stat.add("seconds total", last_timings_.total);
}

}  // namespace semantic_flow

PLUGINLIB_EXPORT_CLASS(semantic_flow::FlowNodelet, nodelet::Nodelet)
