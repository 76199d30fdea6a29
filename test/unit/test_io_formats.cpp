// Round trips and failure modes of the file formats in include/semantic_flow/io/.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <limits>
#include <string>

#include <unistd.h>

#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/image_conversion.h"
#include "semantic_flow/io/calib_io.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;

namespace {

// A fresh temporary folder per test, removed afterwards.
class TempDir : public ::testing::Test {
 protected:
  void SetUp() override {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::temp_directory_path() / ("sf_io_" + std::string(info->test_suite_name()) + "_" +
                                        info->name() + "_" + std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  void writeText(const std::string& name, const std::string& text) const {
    std::ofstream(path(name)) << text;
  }
  fs::path dir_;
};

sf::FlowField makeField(int w, int h) {
  sf::FlowField f(cv::Mat(h, w, CV_32FC2), cv::Mat(h, w, CV_8U, cv::Scalar(255)));
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x)
      f.flow.at<cv::Vec2f>(y, x) = cv::Vec2f(0.25f * x - 1.5f, -0.5f * y + 0.125f * x);
  return f;
}

using IoFlow = TempDir;
using IoMask = TempDir;
using IoCalib = TempDir;
using IoLayout = TempDir;

}  // namespace

// ---------------------------------------------------------------- KITTI flow PNG

TEST_F(IoFlow, KittiRoundTripExactOnTheGrid) {
  sf::FlowField f = makeField(7, 5);  // multiples of 1/64 survive exactly
  f.valid.at<uint8_t>(2, 3) = 0;
  sf::writeKittiFlow(path("f.png"), f);
  const sf::FlowField g = sf::readKittiFlow(path("f.png"));
  ASSERT_EQ(g.size(), f.size());
  ASSERT_EQ(g.flow.type(), CV_32FC2);
  ASSERT_EQ(g.valid.type(), CV_8U);
  for (int y = 0; y < 5; ++y)
    for (int x = 0; x < 7; ++x) {
      if (y == 2 && x == 3) {
        EXPECT_EQ(g.valid.at<uint8_t>(y, x), 0);
        EXPECT_EQ(g.flow.at<cv::Vec2f>(y, x), cv::Vec2f(0, 0));  // devkit: invalid reads 0
        continue;
      }
      EXPECT_EQ(g.valid.at<uint8_t>(y, x), 255);
      EXPECT_EQ(g.flow.at<cv::Vec2f>(y, x), f.flow.at<cv::Vec2f>(y, x));
    }
}

TEST_F(IoFlow, KittiChannelLayoutIsBgrValidVU) {
  sf::FlowField f = makeField(1, 1);
  f.flow.at<cv::Vec2f>(0, 0) = cv::Vec2f(1.0f, -2.0f);
  sf::writeKittiFlow(path("f.png"), f);
  const cv::Mat raw = cv::imread(path("f.png"), cv::IMREAD_UNCHANGED);
  ASSERT_EQ(raw.type(), CV_16UC3);
  const cv::Vec3w px = raw.at<cv::Vec3w>(0, 0);
  EXPECT_EQ(px[0], 1);               // B = valid
  EXPECT_EQ(px[1], 32768 - 2 * 64);  // G = v
  EXPECT_EQ(px[2], 32768 + 1 * 64);  // R = u
}

TEST_F(IoFlow, KittiEdgeValuesRoundingClampingAndNonFinite) {
  sf::FlowField f = makeField(6, 1);
  auto& px = f.flow;
  px.at<cv::Vec2f>(0, 0) = cv::Vec2f(511.98f, -511.98f);  // inside: nearest 1/64 step
  px.at<cv::Vec2f>(0, 1) = cv::Vec2f(900.f, -900.f);      // beyond: clamped
  px.at<cv::Vec2f>(0, 2) = cv::Vec2f(std::nanf(""), 0.f);
  px.at<cv::Vec2f>(0, 3) = cv::Vec2f(0.f, std::numeric_limits<float>::infinity());
  px.at<cv::Vec2f>(0, 4) =
      cv::Vec2f(0.01f, -0.004f);  // 0.64 -> 1 step (not truncated to 0); -0.256 -> 0
  px.at<cv::Vec2f>(0, 5) = cv::Vec2f(-512.f, 511.984375f);  // the exact extremes
  sf::writeKittiFlow(path("f.png"), f);
  const sf::FlowField g = sf::readKittiFlow(path("f.png"));
  const auto at = [&](int x) { return g.flow.at<cv::Vec2f>(0, x); };
  EXPECT_FLOAT_EQ(at(0)[0], 511.984375f);
  EXPECT_FLOAT_EQ(at(0)[1], -511.984375f);
  EXPECT_NEAR(at(0)[0], 511.98f, 1.0 / 128);
  EXPECT_FLOAT_EQ(at(1)[0], 511.984375f);
  EXPECT_FLOAT_EQ(at(1)[1], -512.f);
  EXPECT_EQ(g.valid.at<uint8_t>(0, 2), 0);
  EXPECT_EQ(g.valid.at<uint8_t>(0, 3), 0);
  EXPECT_FLOAT_EQ(at(4)[0], 1.f / 64);
  EXPECT_FLOAT_EQ(at(4)[1], 0.f);
  EXPECT_FLOAT_EQ(at(5)[0], -512.f);
  EXPECT_FLOAT_EQ(at(5)[1], 511.984375f);
  for (int x : {0, 1, 4, 5}) EXPECT_EQ(g.valid.at<uint8_t>(0, x), 255);
}

TEST_F(IoFlow, KittiMissingMalformedAndTruncatedThrow) {
  EXPECT_THROW(sf::readKittiFlow(path("nope.png")), sf::Error);
  cv::imwrite(path("grey8.png"), cv::Mat(4, 4, CV_8U, cv::Scalar(3)));
  EXPECT_THROW(sf::readKittiFlow(path("grey8.png")), sf::Error);
  cv::imwrite(path("rgb8.png"), cv::Mat(4, 4, CV_8UC3, cv::Scalar(3, 4, 5)));
  EXPECT_THROW(sf::readKittiFlow(path("rgb8.png")), sf::Error);
  writeText("text.png", "this is not a png");
  EXPECT_THROW(sf::readKittiFlow(path("text.png")), sf::Error);

  // A real flow PNG cut in half.
  cv::Mat noise(64, 64, CV_16UC3);
  cv::randu(noise, 0, 65535);
  cv::imwrite(path("full.png"), noise);
  const auto size = fs::file_size(path("full.png"));
  fs::copy_file(path("full.png"), path("cut.png"));
  fs::resize_file(path("cut.png"), size / 2);
  EXPECT_THROW(sf::readKittiFlow(path("cut.png")), sf::Error);

  sf::FlowField bad = makeField(3, 3);
  bad.valid = cv::Mat(2, 2, CV_8U, cv::Scalar(255));
  EXPECT_THROW(sf::writeKittiFlow(path("bad.png"), bad), sf::Error);
  EXPECT_THROW(sf::writeKittiFlow(path("empty.png"), sf::FlowField()), sf::Error);
  EXPECT_THROW(sf::writeKittiFlow(path("no_dir/f.png"), makeField(2, 2)), sf::Error);
}

// ---------------------------------------------------------------- Middlebury .flo

TEST_F(IoFlow, FloRoundTripKeepsFloatsAndUnknown) {
  sf::FlowField f = makeField(5, 4);
  f.flow.at<cv::Vec2f>(1, 1) = cv::Vec2f(1234.5678f, -0.0001f);  // beyond PNG range is fine
  f.valid.at<uint8_t>(3, 4) = 0;
  f.flow.at<cv::Vec2f>(0, 2) = cv::Vec2f(std::nanf(""), 1.f);  // NaN is written as unknown
  sf::writeFlo(path("f.flo"), f);
  EXPECT_EQ(fs::file_size(path("f.flo")), 12u + 5 * 4 * 8);
  const sf::FlowField g = sf::readFlo(path("f.flo"));
  ASSERT_EQ(g.size(), f.size());
  for (int y = 0; y < 4; ++y)
    for (int x = 0; x < 5; ++x) {
      const bool invalid = (y == 3 && x == 4) || (y == 0 && x == 2);
      EXPECT_EQ(g.valid.at<uint8_t>(y, x), invalid ? 0 : 255) << x << "," << y;
      if (!invalid) {
        EXPECT_EQ(g.flow.at<cv::Vec2f>(y, x), f.flow.at<cv::Vec2f>(y, x));
      }
    }
  // readFlow dispatches by extension.
  EXPECT_EQ(sf::readFlow(path("f.flo")).size(), f.size());
  EXPECT_THROW(sf::readFlow(path("f.txt")), sf::Error);
}

TEST_F(IoFlow, FloReadsUnknownThreshold) {
  const float header[3] = {202021.25f, 0, 0};
  const int32_t wh[2] = {3, 1};
  const float data[6] = {1e9f, 0.f, 0.f, -2e9f, 999999.f, 3.f};
  {
    std::ofstream out(path("u.flo"), std::ios::binary);
    out.write(reinterpret_cast<const char*>(header), 4);
    out.write(reinterpret_cast<const char*>(wh), 8);
    out.write(reinterpret_cast<const char*>(data), sizeof data);
  }
  const sf::FlowField g = sf::readFlo(path("u.flo"));
  EXPECT_EQ(g.valid.at<uint8_t>(0, 0), 0);  // |u| = 1e9: unknown
  EXPECT_EQ(g.valid.at<uint8_t>(0, 1), 0);  // |v| = 2e9: unknown
  EXPECT_EQ(g.valid.at<uint8_t>(0, 2), 255);
  EXPECT_EQ(g.flow.at<cv::Vec2f>(0, 2), cv::Vec2f(999999.f, 3.f));
}

TEST_F(IoFlow, FloMalformedThrows) {
  EXPECT_THROW(sf::readFlo(path("missing.flo")), sf::Error);
  sf::writeFlo(path("ok.flo"), makeField(8, 8));
  const auto size = fs::file_size(path("ok.flo"));
  fs::copy_file(path("ok.flo"), path("cut.flo"));
  fs::resize_file(path("cut.flo"), size - 4);
  EXPECT_THROW(sf::readFlo(path("cut.flo")), sf::Error);
  fs::copy_file(path("ok.flo"), path("head.flo"));
  fs::resize_file(path("head.flo"), 6);
  EXPECT_THROW(sf::readFlo(path("head.flo")), sf::Error);
  fs::copy_file(path("ok.flo"), path("long.flo"));
  std::ofstream(path("long.flo"), std::ios::binary | std::ios::app) << "xxxx";
  EXPECT_THROW(sf::readFlo(path("long.flo")), sf::Error);
  {
    std::ofstream out(path("magic.flo"), std::ios::binary);
    const float bad[3] = {1.0f, 0, 0};
    out.write(reinterpret_cast<const char*>(bad), sizeof bad);
  }
  EXPECT_THROW(sf::readFlo(path("magic.flo")), sf::Error);
  {
    std::ofstream out(path("neg.flo"), std::ios::binary);
    const float magic = 202021.25f;
    const int32_t wh[2] = {-3, 2};
    out.write(reinterpret_cast<const char*>(&magic), 4);
    out.write(reinterpret_cast<const char*>(wh), 8);
  }
  EXPECT_THROW(sf::readFlo(path("neg.flo")), sf::Error);
}

// ---------------------------------------------------------------- masks

TEST_F(IoMask, Instance16BitRoundTrip) {
  cv::Mat ids(3, 4, CV_16U, cv::Scalar(0));
  ids.at<uint16_t>(1, 2) = 300;
  ids.at<uint16_t>(2, 3) = 65535;
  sf::writeInstanceMask(path("m.png"), ids);
  const cv::Mat raw = cv::imread(path("m.png"), cv::IMREAD_UNCHANGED);
  EXPECT_EQ(raw.type(), CV_16U);
  const cv::Mat back = sf::readInstanceMask(path("m.png"));
  ASSERT_EQ(back.type(), CV_16U);
  EXPECT_EQ(cv::countNonZero(back != ids), 0);
}

TEST_F(IoMask, ObjMap8BitReadsAsSameIds) {
  cv::Mat ids(2, 3, CV_8U, cv::Scalar(0));
  ids.at<uint8_t>(0, 1) = 7;
  ids.at<uint8_t>(1, 2) = 255;
  sf::writeObjMap(path("o.png"), ids);
  EXPECT_EQ(cv::imread(path("o.png"), cv::IMREAD_UNCHANGED).type(), CV_8U);
  const cv::Mat back = sf::readInstanceMask(path("o.png"));
  ASSERT_EQ(back.type(), CV_16U);
  EXPECT_EQ(back.at<uint16_t>(0, 1), 7);
  EXPECT_EQ(back.at<uint16_t>(1, 2), 255);
  EXPECT_EQ(back.at<uint16_t>(0, 0), 0);
}

TEST_F(IoMask, Rejections) {
  cv::Mat big(2, 2, CV_16U, cv::Scalar(256));
  EXPECT_THROW(sf::writeObjMap(path("o.png"), big), sf::Error);
  EXPECT_FALSE(fs::exists(path("o.png")));
  EXPECT_THROW(sf::readInstanceMask(path("missing.png")), sf::Error);
  cv::imwrite(path("rgb.png"), cv::Mat(2, 2, CV_8UC3, cv::Scalar(1, 2, 3)));
  EXPECT_THROW(sf::readInstanceMask(path("rgb.png")), sf::Error);
  EXPECT_THROW(sf::writeInstanceMask(path("x.png"), cv::Mat()), sf::Error);
  EXPECT_THROW(sf::writeInstanceMask(path("x.png"), cv::Mat(2, 2, CV_16UC3)), sf::Error);
  EXPECT_THROW(sf::writeInstanceMask(path("x.png"), cv::Mat(2, 2, CV_32S, cv::Scalar(-1))),
               sf::Error);
}

// ---------------------------------------------------------------- calibration

TEST_F(IoCalib, KittiCamToCam) {
  writeText("cam.txt",
            "calib_time: 09-Jan-2012 13:57:47\n"
            "K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 "
            "2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00\n"
            "P_rect_00: 7.0 0 6.0 0 0 7.0 1.8 0 0 0 1 0\n"
            "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 "
            "7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 "
            "2.745884e-03\n");
  const Eigen::Matrix3d K = sf::readKittiCamToCam(path("cam.txt"));
  EXPECT_DOUBLE_EQ(K(0, 0), 721.5377);
  EXPECT_DOUBLE_EQ(K(0, 2), 609.5593);
  EXPECT_DOUBLE_EQ(K(1, 2), 172.854);
  EXPECT_DOUBLE_EQ(K(2, 2), 1.0);
  EXPECT_DOUBLE_EQ(sf::readKittiCamToCam(path("cam.txt"), 0)(0, 0), 7.0);
  EXPECT_THROW(sf::readKittiCamToCam(path("cam.txt"), 3), sf::Error);  // no P_rect_03
  // readIntrinsics recognises the format (and does not mistake K_02 for our "K:").
  EXPECT_TRUE(sf::readIntrinsics(path("cam.txt")).isApprox(K));
}

TEST_F(IoCalib, OdometryLabelledAndUnlabelled) {
  const std::string p0 = "718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0";
  const std::string p1 = "718.856 0 607.1928 -386.1448 0 718.856 185.2157 0 0 0 1 0";
  writeText("plain.txt", p0 + "\n" + p1 + "\n");
  writeText("label.txt", "P0: " + p0 + "\nP1: " + p1 + "\n");
  for (const char* name : {"plain.txt", "label.txt"}) {
    const auto P = sf::readOdometryP0(path(name));
    EXPECT_DOUBLE_EQ(P(0, 0), 718.856);
    EXPECT_DOUBLE_EQ(P(1, 2), 185.2157);
    EXPECT_DOUBLE_EQ(P(0, 3), 0.0);  // P0, not P1
    const Eigen::Matrix3d K = sf::readIntrinsics(path(name));
    EXPECT_TRUE(K.isApprox(P.leftCols<3>()));
  }
  writeText("p1first.txt", "P1: " + p1 + "\n");
  EXPECT_THROW(sf::readOdometryP0(path("p1first.txt")), sf::Error);
  writeText("short.txt", "718.856 0 607.1928 0 0 718.856\n");
  EXPECT_THROW(sf::readOdometryP0(path("short.txt")), sf::Error);
  writeText("junk.txt", "718.856 0 607.1928 0 0 abc 185.2157 0 0 0 1 0\n");
  EXPECT_THROW(sf::readOdometryP0(path("junk.txt")), sf::Error);
}

TEST_F(IoCalib, OwnFormatRoundTripAndValidation) {
  Eigen::Matrix3d K;
  K << 721.5377123456789, 0, 609.5593, 0, 721.5377, 172.854, 0, 0, 1;
  sf::writeIntrinsics(path("k.txt"), K);
  std::ifstream in(path("k.txt"));
  std::string first;
  in >> first;
  EXPECT_EQ(first, "K:");
  EXPECT_EQ(sf::readIntrinsics(path("k.txt")), K);  // bit-exact
  writeText("eight.txt", "K: 1 0 2 0 1 2 0 0\n");
  EXPECT_THROW(sf::readIntrinsics(path("eight.txt")), sf::Error);
  writeText("notk.txt", "K: 1 0 2 0 1 2 0 1 1\n");  // last row not (0 0 1)
  EXPECT_THROW(sf::readIntrinsics(path("notk.txt")), sf::Error);
  writeText("other.txt", "hello world\n");
  EXPECT_THROW(sf::readIntrinsics(path("other.txt")), sf::Error);
  EXPECT_THROW(sf::readIntrinsics(path("missing.txt")), sf::Error);
  Eigen::Matrix3d bad = K;
  bad(0, 0) = -1;
  EXPECT_THROW(sf::writeIntrinsics(path("bad.txt"), bad), sf::Error);
}

TEST_F(IoCalib, Poses) {
  writeText("poses.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n"
            "1 0 0 0.5 0 1 0 -0.25 0 0 1 2.75\n\n");
  const auto poses = sf::readOdometryPoses(path("poses.txt"));
  ASSERT_EQ(poses.size(), 2u);
  EXPECT_DOUBLE_EQ(poses[1](0, 3), 0.5);
  EXPECT_DOUBLE_EQ(poses[1](1, 3), -0.25);
  EXPECT_DOUBLE_EQ(poses[1](2, 3), 2.75);
  writeText("bad.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n");
  EXPECT_THROW(sf::readOdometryPoses(path("bad.txt")), sf::Error);
  writeText("empty.txt", "");
  EXPECT_THROW(sf::readOdometryPoses(path("empty.txt")), sf::Error);
  EXPECT_THROW(sf::readOdometryPoses(path("missing.txt")), sf::Error);
}

// ---------------------------------------------------------------- dataset layout

TEST_F(IoLayout, ListsPairsAndOptionalFiles) {
  for (const char* d : {"image_2", "flow_occ", "obj_map", "calib", "motion"})
    fs::create_directories(dir_ / d);
  const cv::Mat img(2, 2, CV_8U, cv::Scalar(0));
  for (const char* f : {"image_2/000002_10.png", "image_2/000002_11.png", "image_2/000001_10.png",
                        "image_2/000001_11.png",
                        "image_2/000003_10.png",  // no second frame: skipped
                        "flow_occ/000001_10.png", "obj_map/000002_10.png"})
    cv::imwrite(path(f), img);
  writeText("calib/000001.txt", "K: 1 0 1 0 1 1 0 0 1\n");
  writeText("motion/000002.json", "{}");
  const auto pairs = sf::listKittiPairs(dir_.string());
  ASSERT_EQ(pairs.size(), 2u);
  EXPECT_EQ(pairs[0].id, "000001");
  EXPECT_EQ(pairs[1].id, "000002");
  EXPECT_EQ(pairs[0].image1, path("image_2/000001_10.png"));
  EXPECT_EQ(pairs[0].image2, path("image_2/000001_11.png"));
  EXPECT_EQ(pairs[0].flow_occ, path("flow_occ/000001_10.png"));
  EXPECT_TRUE(pairs[0].flow_noc.empty());
  EXPECT_TRUE(pairs[0].obj_map.empty());
  EXPECT_EQ(pairs[0].calib, path("calib/000001.txt"));
  EXPECT_TRUE(pairs[1].flow_occ.empty());
  EXPECT_EQ(pairs[1].obj_map, path("obj_map/000002_10.png"));
  EXPECT_EQ(pairs[1].motion, path("motion/000002.json"));
  EXPECT_TRUE(pairs[1].instance.empty());
}

TEST_F(IoLayout, Errors) {
  EXPECT_THROW(sf::listKittiPairs(path("missing")), sf::Error);
  EXPECT_THROW(sf::listKittiPairs(dir_.string()), sf::Error);  // no image_2
  fs::create_directories(dir_ / "image_2");
  EXPECT_THROW(sf::listKittiPairs(dir_.string()), sf::Error);  // no pair
}

// The shared conversions: 16-bit rescaled so that 65535 is 255, grey / BGRA to BGR, and a clear
// error for what no stage takes.
TEST(ImageConversion, EightBitBgrAndGreyFromWhatTheStagesAccept) {
  cv::Mat mono16(2, 3, CV_16UC1, cv::Scalar(65535));
  mono16.at<uint16_t>(1, 2) = 257;
  const cv::Mat bgr = semantic_flow::toBgr8(mono16);
  ASSERT_EQ(bgr.type(), CV_8UC3);
  EXPECT_EQ(bgr.at<cv::Vec3b>(0, 0), cv::Vec3b(255, 255, 255));
  EXPECT_EQ(bgr.at<cv::Vec3b>(1, 2), cv::Vec3b(1, 1, 1));
  const cv::Mat bgra(2, 2, CV_8UC4, cv::Scalar(10, 20, 30, 40));
  EXPECT_EQ(semantic_flow::toBgr8(bgra).at<cv::Vec3b>(1, 1), cv::Vec3b(10, 20, 30));
  const cv::Mat colour(2, 2, CV_8UC3, cv::Scalar(0, 0, 255));
  EXPECT_EQ(semantic_flow::toBgr8(colour).data, colour.data);  // no copy
  const cv::Mat grey = semantic_flow::toGrey8(colour);
  ASSERT_EQ(grey.type(), CV_8UC1);
  EXPECT_EQ(grey.at<uint8_t>(0, 0), 76);  // 0.299 * 255
  EXPECT_EQ(semantic_flow::toGrey8(grey).data, grey.data);
  EXPECT_THROW(semantic_flow::toBgr8(cv::Mat(2, 2, CV_32FC1)), semantic_flow::Error);
  EXPECT_THROW(semantic_flow::toBgr8(cv::Mat(2, 2, CV_8UC2)), semantic_flow::Error);
  EXPECT_THROW(semantic_flow::toGrey8(cv::Mat()), semantic_flow::Error);
}
