// gtest (no master needed): sf_bag's core writes bags from a synthetic drive, a KITTI-layout
// folder of pairs and a KITTI odometry folder, all made here from the project's generator; the
// bags are read back with rosbag::View and checked message by message. Bad input must throw
// semantic_flow::Error and leave no bag behind.
#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include <unistd.h>

#include <cv_bridge/cv_bridge.h>
#include <rosbag/bag.h>
#include <rosbag/view.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/image_encodings.h>
#include <tf2_msgs/TFMessage.h>
#include <Eigen/Geometry>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/ros/bag_sources.h"
#include "semantic_flow/ros/bag_writer.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;
namespace enc = sensor_msgs::image_encodings;

namespace {

const cv::Size kSize(128, 64);

class TempDir {
 public:
  TempDir() {
    static int counter = 0;
    path_ = fs::temp_directory_path() /
            ("sf_bag_test_" + std::to_string(::getpid()) + "_" + std::to_string(counter++));
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  const fs::path& path() const { return path_; }

 private:
  fs::path path_;
};

// Everything in a bag, per topic, in bag-time order.
struct BagContents {
  std::map<std::string, std::vector<rosbag::MessageInstance>> topics;
  std::vector<ros::Time> times(const std::string& topic) const {
    std::vector<ros::Time> t;
    if (topics.count(topic)) {
      for (const auto& m : topics.at(topic)) t.push_back(m.getTime());
    }
    return t;
  }
  size_t count(const std::string& topic) const {
    return topics.count(topic) ? topics.at(topic).size() : 0;
  }
  template <class M>
  std::vector<boost::shared_ptr<M>> all(const std::string& topic) const {
    std::vector<boost::shared_ptr<M>> out;
    if (topics.count(topic)) {
      for (const auto& m : topics.at(topic)) out.push_back(m.instantiate<M>());
    }
    return out;
  }
};

// rosbag::MessageInstance refers to its bag: keep the bag open as long as the contents.
struct OpenBag {
  explicit OpenBag(const fs::path& path) {
    bag.open(path.string(), rosbag::bagmode::Read);
    view = std::make_unique<rosbag::View>(bag);
    for (const rosbag::MessageInstance& m : *view) contents.topics[m.getTopic()].push_back(m);
  }
  rosbag::Bag bag;
  std::unique_ptr<rosbag::View> view;
  BagContents contents;
};

int64_t nsSince(const ros::Time& t, const ros::Time& t0) {
  return static_cast<int64_t>(t.toNSec()) - static_cast<int64_t>(t0.toNSec());
}

Eigen::Matrix3d rotationOf(const geometry_msgs::Transform& t) {
  const auto& q = t.rotation;
  return Eigen::Quaterniond(q.w, q.x, q.y, q.z).toRotationMatrix();
}

void expectPose(const geometry_msgs::Transform& got, const sf::RigidMotion& want) {
  EXPECT_NEAR(got.translation.x, want.t.x(), 1e-9);
  EXPECT_NEAR(got.translation.y, want.t.y(), 1e-9);
  EXPECT_NEAR(got.translation.z, want.t.z(), 1e-9);
  EXPECT_LT((rotationOf(got) - want.R).norm(), 1e-9);
}

bool sameBytes(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return false;
  cv::Mat diff;
  cv::absdiff(a.reshape(1), b.reshape(1), diff);
  return cv::countNonZero(diff) == 0;
}

template <class F>
std::string errorOf(F&& f) {
  try {
    f();
  } catch (const sf::Error& e) {
    return e.what();
  }
  return "(no semantic_flow::Error thrown)";
}

// Runs f, expecting a semantic_flow::Error whose message contains `text`.
template <class F>
::testing::AssertionResult failsWith(F&& f, const std::string& text) {
  const std::string what = errorOf(f);
  if (what.find(text) != std::string::npos) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure()
         << "expected an error containing '" << text << "', got: " << what;
}

std::string pLine(const Eigen::Matrix3d& K, const Eigen::Vector3d& last_col) {
  char buf[512];
  std::snprintf(buf, sizeof(buf),
                "%.12e %.12e %.12e %.12e %.12e %.12e %.12e %.12e %.12e %.12e %.12e %.12e", K(0, 0),
                K(0, 1), K(0, 2), last_col(0), K(1, 0), K(1, 1), K(1, 2), last_col(1), K(2, 0),
                K(2, 1), K(2, 2), last_col(2));
  return buf;
}

std::string poseLine(const sf::RigidMotion& m) {
  std::string s;
  char buf[64];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c) {
      std::snprintf(buf, sizeof(buf), "%s%.12e", s.empty() ? "" : " ", c < 3 ? m.R(r, c) : m.t(r));
      s += buf;
    }
  return s;
}

// A KITTI odometry folder from a synthetic drive: grey image_0 (or colour image_2), calib.txt,
// poses.txt (camera-to-world relative to the first frame).
struct OdometryFolder {
  std::vector<cv::Mat> images;
  std::vector<sf::RigidMotion> poses;
  Eigen::Matrix3d K;
};

OdometryFolder writeOdometryFolder(const fs::path& dir, int frames, bool grey) {
  const sf::DriveSequence drive(11, frames, kSize);
  OdometryFolder f;
  f.K = drive.K();
  const fs::path images = dir / (grey ? "image_0" : "image_2");
  fs::create_directories(images);
  std::ofstream poses(dir / "poses.txt");
  const sf::RigidMotion world_to_first = drive.scene().camera_poses.front().inverse();
  for (int i = 0; i < frames; ++i) {
    cv::Mat image = drive.frame(i).image;
    if (grey) cv::cvtColor(image, image, cv::COLOR_BGR2GRAY);
    char name[32];
    std::snprintf(name, sizeof(name), "%06d.png", i);
    EXPECT_TRUE(cv::imwrite((images / name).string(), image));
    f.images.push_back(image);
    f.poses.push_back(world_to_first * drive.scene().camera_poses[i]);
    poses << poseLine(f.poses.back()) << "\n";
  }
  return f;
}

}  // namespace

TEST(BagWriter, SyntheticDriveRoundTrip) {
  TempDir tmp;
  const fs::path bag = tmp.path() / "drive.bag";
  const auto source = sf::makeSyntheticDrive(7, 5, kSize);
  ASSERT_EQ(source->info().kind, sf::SourceKind::kDrive);
  sf::BagOptions options;  // defaults: 10 Hz, /camera/..., /tf, world -> camera
  const sf::BagSummary summary = sf::writeBag(*source, bag.string(), options);
  EXPECT_EQ(summary.frames, 5);
  EXPECT_GT(summary.bytes, 0u);
  ASSERT_TRUE(fs::exists(bag));
  EXPECT_FALSE(fs::exists(bag.string() + ".active"));

  OpenBag read(bag);
  const BagContents& c = read.contents;
  EXPECT_EQ(c.topics.size(), 4u);
  EXPECT_EQ(c.count("/camera/image_raw"), 5u);
  EXPECT_EQ(c.count("/camera/camera_info"), 5u);
  EXPECT_EQ(c.count("/camera/instances"), 5u);
  EXPECT_EQ(c.count("/tf"), 5u);

  const sf::DriveSequence drive(7, 5, kSize);  // the same drive, regenerated independently
  const auto images = c.all<sensor_msgs::Image>("/camera/image_raw");
  const auto masks = c.all<sensor_msgs::Image>("/camera/instances");
  const auto infos = c.all<sensor_msgs::CameraInfo>("/camera/camera_info");
  const auto tfs = c.all<tf2_msgs::TFMessage>("/tf");
  const auto image_times = c.times("/camera/image_raw");
  const ros::Time t0 = options.start_time;
  const sf::RigidMotion world_to_first = drive.scene().camera_poses.front().inverse();
  for (int i = 0; i < 5; ++i) {
    SCOPED_TRACE("frame " + std::to_string(i));
    ASSERT_TRUE(images[i] && masks[i] && infos[i] && tfs[i]);
    // 10 Hz, exactly; a drive's header stamps are its bag times.
    EXPECT_EQ(nsSince(images[i]->header.stamp, t0), i * 100000000LL);
    EXPECT_EQ(image_times[i], images[i]->header.stamp);
    EXPECT_EQ(masks[i]->header.stamp, images[i]->header.stamp);
    EXPECT_EQ(infos[i]->header.stamp, images[i]->header.stamp);
    EXPECT_EQ(images[i]->header.frame_id, "camera");
    EXPECT_EQ(images[i]->encoding, enc::BGR8);
    EXPECT_EQ(masks[i]->encoding, enc::MONO16);
    EXPECT_EQ(images[i]->width, 128u);
    EXPECT_EQ(images[i]->height, 64u);
    for (int k = 0; k < 9; ++k) EXPECT_DOUBLE_EQ(infos[i]->K[k], drive.K()(k / 3, k % 3));
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 4; ++k)
        EXPECT_DOUBLE_EQ(infos[i]->P[4 * r + k], k < 3 ? drive.K()(r, k) : 0.0);
    EXPECT_EQ(infos[i]->D, std::vector<double>(5, 0.0));
    EXPECT_EQ(infos[i]->width, 128u);
    ASSERT_EQ(tfs[i]->transforms.size(), 1u);
    const auto& t = tfs[i]->transforms[0];
    EXPECT_EQ(t.header.frame_id, "world");
    EXPECT_EQ(t.child_frame_id, "camera");
    EXPECT_EQ(t.header.stamp, images[i]->header.stamp);
    expectPose(t.transform, world_to_first * drive.scene().camera_poses[i]);
  }
  // The pixels and ids are the generator's.
  const sf::SyntheticFrame f2 = drive.frame(2);
  EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(images[2])->image, f2.image));
  EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(masks[2])->image, f2.instance));
  EXPECT_GT(cv::countNonZero(f2.instance), 0);  // the drive shows vehicles: masks are not blank
}

TEST(BagWriter, OptionsCutTheRangeAndNameTheTopics) {
  TempDir tmp;
  const fs::path bag = tmp.path() / "cut.bag";
  const auto source = sf::makeSyntheticDrive(7, 6, kSize);
  sf::BagOptions o;
  o.start = 2;
  o.count = 3;
  o.rate = 4.0;
  o.image_topic = "/cam/image";
  o.camera_info_topic = "/cam/info";
  o.tf_topic = "/tf_gt";
  o.frame_id = "cam_optical";
  o.fixed_frame = "map";
  o.masks = false;
  o.compression = sf::BagCompression::kLz4;
  sf::writeBag(*source, bag.string(), o);
  OpenBag read(bag);
  const BagContents& c = read.contents;
  EXPECT_EQ(c.count("/cam/image"), 3u);
  EXPECT_EQ(c.count("/cam/info"), 3u);
  EXPECT_EQ(c.count("/camera/instances"), 0u);
  const auto images = c.all<sensor_msgs::Image>("/cam/image");
  const auto tfs = c.all<tf2_msgs::TFMessage>("/tf_gt");
  ASSERT_EQ(images.size(), 3u);
  ASSERT_EQ(tfs.size(), 3u);
  const sf::DriveSequence drive(7, 6, kSize);
  const sf::RigidMotion world_to_first = drive.scene().camera_poses.front().inverse();
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(nsSince(images[i]->header.stamp, o.start_time), i * 250000000LL);  // 4 Hz
    EXPECT_EQ(images[i]->header.frame_id, "cam_optical");
    EXPECT_EQ(tfs[i]->transforms[0].header.frame_id, "map");
    EXPECT_EQ(tfs[i]->transforms[0].child_frame_id, "cam_optical");
    // Poses stay relative to the drive's first camera, not the first written frame.
    expectPose(tfs[i]->transforms[0].transform, world_to_first * drive.scene().camera_poses[2 + i]);
  }
  EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(images[0])->image, drive.frame(2).image));

  // The file exists now: without overwrite it is refused and left as it was.
  const auto size = fs::file_size(bag);
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*source, bag.string(), o); }, "exists"));
  EXPECT_EQ(fs::file_size(bag), size);
  o.overwrite = true;
  o.count = 1;
  EXPECT_EQ(sf::writeBag(*source, bag.string(), o).frames, 1);
}

TEST(BagWriter, PairsRestartTheirStampsSoANodeResets) {
  TempDir tmp;
  const fs::path dir = tmp.path() / "pairs";
  std::vector<sf::SyntheticPair> pairs;
  for (int id = 0; id < 3; ++id) {
    pairs.push_back(sf::generatePair(5, id, kSize));
    char name[16];
    std::snprintf(name, sizeof(name), "%06d", id);
    sf::writeSyntheticPair(dir.string(), name, pairs.back());
  }
  const auto source = sf::openFolder(dir.string());
  ASSERT_EQ(source->info().kind, sf::SourceKind::kPairs);
  EXPECT_EQ(source->info().items, 3);
  EXPECT_TRUE(source->info().masks);
  const fs::path bag = tmp.path() / "pairs.bag";
  sf::BagOptions o;
  o.start = 1;  // pairs 1 and 2
  const sf::BagSummary s = sf::writeBag(*source, bag.string(), o);
  EXPECT_EQ(s.items, 2);
  EXPECT_EQ(s.frames, 4);

  OpenBag read(bag);
  const BagContents& c = read.contents;
  EXPECT_EQ(c.count("/tf"), 0u);  // pairs carry no poses
  const auto images = c.all<sensor_msgs::Image>("/camera/image_raw");
  const auto masks = c.all<sensor_msgs::Image>("/camera/instances");
  const auto infos = c.all<sensor_msgs::CameraInfo>("/camera/camera_info");
  const auto times = c.times("/camera/image_raw");
  ASSERT_EQ(images.size(), 4u);
  ASSERT_EQ(infos.size(), 4u);
  ASSERT_EQ(masks.size(), 2u);  // the first frame of each pair only
  const int64_t header_ns[4] = {0, 100000000, 0, 100000000};
  for (int i = 0; i < 4; ++i) {
    EXPECT_EQ(nsSince(times[i], o.start_time), i * 100000000LL);  // played at 10 Hz
    EXPECT_EQ(nsSince(images[i]->header.stamp, o.start_time), header_ns[i]);
    const sf::SyntheticPair& p = pairs[1 + i / 2];
    for (int k = 0; k < 9; ++k) EXPECT_DOUBLE_EQ(infos[i]->K[k], p.K(k / 3, k % 3));
  }
  // Time goes back at the second pair: the nodelet resets there.
  EXPECT_LT(images[2]->header.stamp, images[1]->header.stamp);
  EXPECT_EQ(masks[0]->header.stamp, images[0]->header.stamp);
  EXPECT_EQ(masks[1]->header.stamp, images[2]->header.stamp);
  EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(images[2])->image, pairs[2].image1));
  EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(images[3])->image, pairs[2].image2));
  EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(masks[1])->image, pairs[2].instance));
}

TEST(BagWriter, OdometryFolderGreyWithPoses) {
  TempDir tmp;
  const OdometryFolder f = writeOdometryFolder(tmp.path(), 4, /*grey=*/true);
  {
    // As KITTI's seq1: two unlabelled lines, P0 then the stereo partner's P1.
    std::ofstream calib(tmp.path() / "calib.txt");
    calib << pLine(f.K, Eigen::Vector3d::Zero()) << "\n"
          << pLine(f.K, Eigen::Vector3d(-386.1448, 0, 0)) << "\n";
  }
  const auto source = sf::openFolder(tmp.path().string());
  ASSERT_EQ(source->info().kind, sf::SourceKind::kDrive);
  EXPECT_TRUE(source->info().poses);
  EXPECT_FALSE(source->info().masks);
  const fs::path bag = tmp.path() / "odo.bag";
  sf::writeBag(*source, bag.string(), sf::BagOptions());
  OpenBag read(bag);
  const BagContents& c = read.contents;
  EXPECT_EQ(c.count("/camera/instances"), 0u);
  const auto images = c.all<sensor_msgs::Image>("/camera/image_raw");
  const auto infos = c.all<sensor_msgs::CameraInfo>("/camera/camera_info");
  const auto tfs = c.all<tf2_msgs::TFMessage>("/tf");
  ASSERT_EQ(images.size(), 4u);
  ASSERT_EQ(tfs.size(), 4u);
  for (int i = 0; i < 4; ++i) {
    EXPECT_EQ(images[i]->encoding, enc::MONO8);
    EXPECT_TRUE(sameBytes(cv_bridge::toCvCopy(images[i])->image, f.images[i]));
    for (int k = 0; k < 9; ++k) EXPECT_NEAR(infos[i]->K[k], f.K(k / 3, k % 3), 1e-9);
    expectPose(tfs[i]->transforms[0].transform, f.poses[i]);
  }
}

TEST(BagWriter, OdometryColourCameraIsOffsetFromCameraZero) {
  TempDir tmp;
  const OdometryFolder f = writeOdometryFolder(tmp.path(), 2, /*grey=*/false);
  // KITTI's labelled calib.txt: P2 = K [I | t] with t the colour camera's offset from camera 0.
  const Eigen::Vector3d t(0.06, -0.001, 0.002);
  {
    std::ofstream calib(tmp.path() / "calib.txt");
    calib << "P0: " << pLine(f.K, Eigen::Vector3d::Zero()) << "\n"
          << "P1: " << pLine(f.K, Eigen::Vector3d(-386.1448, 0, 0)) << "\n"
          << "P2: " << pLine(f.K, f.K * t) << "\n"
          << "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n";
  }
  const auto source = sf::openDriveFolder(tmp.path().string());
  const auto frames = source->load(1);
  ASSERT_EQ(frames.size(), 1u);
  EXPECT_EQ(frames[0].image.channels(), 3);
  ASSERT_TRUE(frames[0].camera_to_world.has_value());
  // poses.txt is camera 0's; camera 2 sits at -t in camera 0's frame.
  const sf::RigidMotion want = f.poses[1] * sf::RigidMotion(Eigen::Matrix3d::Identity(), -t);
  EXPECT_LT((frames[0].camera_to_world->t - want.t).norm(), 1e-9);
  EXPECT_LT((frames[0].camera_to_world->R - want.R).norm(), 1e-9);
  EXPECT_LT((frames[0].K - f.K).norm(), 1e-9);
}

TEST(BagWriter, BadInputGivesClearErrorsAndNoBag) {
  TempDir tmp;
  const fs::path bag = tmp.path() / "bad.bag";
  auto no_bag_left = [&] { return !fs::exists(bag) && !fs::exists(bag.string() + ".active"); };

  // Missing folder.
  EXPECT_TRUE(failsWith([&] { sf::openFolder((tmp.path() / "nowhere").string()); }, "not found"));

  // Malformed calibration.
  const fs::path odo = tmp.path() / "odo";
  writeOdometryFolder(odo, 3, true);
  { std::ofstream(odo / "calib.txt") << "P0: 700 0 600 0 0 700 x 0 0 0 1 0\n"; }
  EXPECT_TRUE(failsWith([&] { sf::openDriveFolder(odo.string()); }, "'x' is not a number"));
  { std::ofstream(odo / "calib.txt") << "P0: 700 0 600 0 0 700 180 0 0 0 0 0\n"; }  // K(2,2) = 0
  EXPECT_TRUE(failsWith([&] { sf::openDriveFolder(odo.string()); }, "not a pinhole"));
  { std::ofstream(odo / "calib.txt") << "P0: 700 0 600 0 0 700 180 0 0 0 1 0\n"; }

  // Fewer poses than frames.
  { std::ofstream(odo / "poses.txt") << "1 0 0 0 0 1 0 0 0 0 1 0\n"; }
  EXPECT_TRUE(failsWith([&] { sf::openDriveFolder(odo.string()); }, "has 1 poses"));
  fs::remove(odo / "poses.txt");

  // Masks for some frames only.
  fs::create_directories(odo / "instance");
  sf::writeInstanceMask((odo / "instance" / "000000.png").string(), cv::Mat::zeros(kSize, CV_16U));
  EXPECT_TRUE(failsWith([&] { sf::openDriveFolder(odo.string()); }, "masks for 1 of 3 frames"));
  fs::remove_all(odo / "instance");

  // An image that does not decode: the bag fails at that frame and is removed.
  { std::ofstream(odo / "image_0" / "000002.png") << "not a png"; }
  const auto source = sf::openDriveFolder(odo.string());
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*source, bag.string(), sf::BagOptions()); },
                        "cannot read image"));
  EXPECT_TRUE(no_bag_left());

  // A mask of another size than its image.
  const fs::path pairs = tmp.path() / "pairs";
  sf::writeSyntheticPair(pairs.string(), "000000", sf::generatePair(3, 0, kSize));
  sf::writeInstanceMask((pairs / "instance" / "000000_10.png").string(),
                        cv::Mat::zeros(32, 64, CV_16U));
  const auto pair_source = sf::openPairFolder(pairs.string());
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*pair_source, bag.string(), sf::BagOptions()); },
                        "is 64x32 but image"));
  EXPECT_TRUE(no_bag_left());

  // Calibration for some pairs only.
  sf::writeSyntheticPair(pairs.string(), "000001", sf::generatePair(3, 1, kSize));
  fs::remove(pairs / "calib" / "000001.txt");
  EXPECT_TRUE(failsWith([&] { sf::openPairFolder(pairs.string()); }, "covers 1 of 2"));

  // Options out of range.
  const auto drive = sf::makeSyntheticDrive(1, 2, kSize);
  sf::BagOptions o;
  o.rate = 0;
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*drive, bag.string(), o); }, "rate"));
  o = sf::BagOptions();
  o.start = 2;
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*drive, bag.string(), o); }, "outside"));
  o = sf::BagOptions();
  o.image_topic = "/bad topic";
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*drive, bag.string(), o); }, "not a valid ROS topic"));
  o = sf::BagOptions();
  o.frame_id = "/camera";
  EXPECT_TRUE(failsWith([&] { sf::writeBag(*drive, bag.string(), o); }, "tf frame"));
  EXPECT_TRUE(failsWith(
      [&] { sf::writeBag(*drive, (tmp.path() / "no_dir" / "x.bag").string(), sf::BagOptions()); },
      "not found"));
  EXPECT_TRUE(no_bag_left());
}

int main(int argc, char** argv) {
  // catkin_add_gtest links gtest without gtest_main.
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
