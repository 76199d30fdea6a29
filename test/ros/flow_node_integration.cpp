// rostest: drives semantic_flow_node with a synthetic sequence from the project's generator and
// checks what it publishes -- flow accuracy against the exact ground truth, each object's F --
// and that bad input (wrong mask size, unsupported encoding, missing masks, time going back, a
// black frame, two identical frames) gives warnings, not a crash, and correct flow afterwards.
#include <gtest/gtest.h>

#include <condition_variable>
#include <mutex>
#include <optional>

#include <cv_bridge/cv_bridge.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/image_encodings.h>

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
  int flowsReceived() {
    std::lock_guard<std::mutex> lock(mutex_);
    return flows_;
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

  ros::NodeHandle nh_;
  ros::Publisher image_pub_, masks_pub_, info_pub_;
  ros::Subscriber flow_sub_, objects_sub_;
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
      }
    }
  }
}

TEST_F(Fixture, BadInputGivesWarningsAndTheNodeRecovers) {
  const sf::SyntheticFrame f3 = drive->frame(3), f4 = drive->frame(4), f5 = drive->frame(5);
  // A mask of another size: ignored (whole image background), flow still published.
  cv::Mat small_mask = cv::Mat::zeros(f3.image.rows / 2, f3.image.cols / 2, CV_16U);
  harness->publish(f3.image, enc::BGR8, &small_mask, stamp(3));
  harness->publish(f4.image, enc::BGR8, &f4.instance, stamp(4));
  ASSERT_TRUE(harness->waitFlow(stamp(3), kWait)) << "no flow after a wrong-size mask";
  // An unsupported encoding: dropped with a warning, nothing published for it.
  cv::Mat floats;
  f5.image.convertTo(floats, CV_32FC3);
  const int before = harness->flowsReceived();
  harness->publish(floats, enc::TYPE_32FC3, &f5.instance, stamp(5));
  ros::WallDuration(1.5).sleep();
  EXPECT_EQ(harness->flowsReceived(), before);
  // Masks missing: after the timeout the node processes without them.
  harness->publish(f5.image, enc::BGR8, nullptr, stamp(6));
  EXPECT_TRUE(harness->waitFlow(stamp(4), kWait)) << "no flow without masks";
  // A black frame and two identical frames: no crash, flow keeps coming.
  const cv::Mat black = cv::Mat::zeros(f5.image.size(), CV_8UC3);
  harness->publish(black, enc::BGR8, &f5.instance, stamp(7));
  EXPECT_TRUE(harness->waitFlow(stamp(6), kWait)) << "no flow into a black frame";
  harness->publish(f5.image, enc::BGR8, &f5.instance, stamp(8));
  EXPECT_TRUE(harness->waitFlow(stamp(7), kWait));
  harness->publish(f5.image, enc::BGR8, &f5.instance, stamp(9));
  const auto same = harness->waitFlow(stamp(8), kWait);
  ASSERT_TRUE(same) << "no flow between identical frames";
  const sf::FlowField zero = toFlow(*same);
  EXPECT_LT(cv::norm(cv::mean(zero.flow)), 0.5) << "identical frames must give ~zero flow";
  // Time going back (a looping bag): the node resets and then gives correct flow again.
  const sf::SyntheticFrame f0 = drive->frame(0), f1 = drive->frame(1);
  harness->publish(f0.image, enc::BGR8, &f0.instance, stamp(0));
  ros::WallDuration(1.0).sleep();
  harness->publish(f1.image, enc::BGR8, &f1.instance, stamp(1));
  const auto again = harness->waitFlow(stamp(0), kWait);
  ASSERT_TRUE(again) << "no flow after time went back";
  const sf::SyntheticPair gt = drive->pair(0);
  EXPECT_NEAR(flAll(gt, *again), expectedFl(gt), 0.5);
}

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  ros::init(argc, argv, "flow_node_integration");
  return RUN_ALL_TESTS();
}
