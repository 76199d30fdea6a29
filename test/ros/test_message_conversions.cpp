// The nodelet's message conversions (no master needed): every supported image encoding to the
// pipeline's BGR8, 8- and 16-bit instance ids, what is refused and why, and the flow message.
#include <gtest/gtest.h>

#include <cmath>
#include <string>

#include <cv_bridge/cv_bridge.h>
#include <sensor_msgs/image_encodings.h>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/ros/message_conversions.h"

namespace sf = semantic_flow;
namespace enc = sensor_msgs::image_encodings;

namespace {

// A small BGR image whose channels differ everywhere (a swapped channel order shows).
cv::Mat testImage() {
  cv::Mat bgr(7, 11, CV_8UC3);
  for (int y = 0; y < bgr.rows; ++y)
    for (int x = 0; x < bgr.cols; ++x)
      bgr.at<cv::Vec3b>(y, x) = cv::Vec3b(static_cast<uchar>(20 * x), static_cast<uchar>(30 * y),
                                          static_cast<uchar>(200 - 7 * x - 5 * y));
  return bgr;
}

sensor_msgs::ImagePtr message(const cv::Mat& m, const std::string& encoding) {
  std_msgs::Header h;
  h.frame_id = "camera";
  return cv_bridge::CvImage(h, encoding, m).toImageMsg();
}

double maxDiff(const cv::Mat& a, const cv::Mat& b) {
  return cv::norm(a, b, cv::NORM_INF);
}

}  // namespace

TEST(MessageConversions, EveryColourEncodingGivesTheSameBgr) {
  const cv::Mat bgr = testImage();
  cv::Mat rgb, bgra, rgba;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  cv::cvtColor(bgr, bgra, cv::COLOR_BGR2BGRA);
  cv::cvtColor(bgr, rgba, cv::COLOR_BGR2RGBA);
  const std::pair<cv::Mat, std::string> inputs[] = {{bgr, enc::BGR8},
                                                    {rgb, enc::RGB8},
                                                    {bgra, enc::BGRA8},
                                                    {rgba, enc::RGBA8},
                                                    {bgr, enc::TYPE_8UC3}};
  for (const auto& [image, encoding] : inputs) {
    cv::Mat out;
    std::string why;
    ASSERT_TRUE(sf::imageToBgr8(*message(image, encoding), out, &why)) << encoding << ": " << why;
    ASSERT_EQ(out.type(), CV_8UC3) << encoding;
    EXPECT_EQ(maxDiff(out, bgr), 0.0) << encoding;
  }
}

TEST(MessageConversions, GreyEncodingsBecomeGreyBgrAndSixteenBitsScaleTo255) {
  cv::Mat grey8(5, 9, CV_8UC1), grey16(5, 9, CV_16UC1);
  for (int y = 0; y < 5; ++y) {
    for (int x = 0; x < 9; ++x) {
      grey8.at<uchar>(y, x) = static_cast<uchar>(28 * x + y);
      grey16.at<uint16_t>(y, x) = static_cast<uint16_t>(257 * (28 * x + y));  // v * 257 -> v
    }
  }
  cv::Mat expected;
  cv::cvtColor(grey8, expected, cv::COLOR_GRAY2BGR);
  const std::pair<cv::Mat, std::string> inputs[] = {{grey8, enc::MONO8},
                                                    {grey8, enc::TYPE_8UC1},
                                                    {grey16, enc::MONO16},
                                                    {grey16, enc::TYPE_16UC1}};
  for (const auto& [image, encoding] : inputs) {
    cv::Mat out;
    ASSERT_TRUE(sf::imageToBgr8(*message(image, encoding), out, nullptr)) << encoding;
    EXPECT_EQ(maxDiff(out, expected), 0.0) << encoding;
  }
  // The full 16-bit range maps onto the full 8-bit one.
  const cv::Mat white16(2, 2, CV_16UC1, cv::Scalar(65535));
  cv::Mat out;
  ASSERT_TRUE(sf::imageToBgr8(*message(white16, enc::MONO16), out, nullptr));
  EXPECT_EQ(out.at<cv::Vec3b>(0, 0), cv::Vec3b(255, 255, 255));
}

TEST(MessageConversions, UnsupportedOrMalformedImagesAreRefusedWithAReason) {
  cv::Mat floats;
  testImage().convertTo(floats, CV_32FC3);
  cv::Mat out;
  std::string why;
  EXPECT_FALSE(sf::imageToBgr8(*message(floats, enc::TYPE_32FC3), out, &why));
  EXPECT_NE(why.find("unsupported encoding '32FC3'"), std::string::npos) << why;

  sensor_msgs::ImagePtr truncated = message(testImage(), enc::BGR8);
  truncated->data.resize(truncated->data.size() / 2);
  why.clear();
  EXPECT_FALSE(sf::imageToBgr8(*truncated, out, &why));
  EXPECT_NE(why.find("malformed"), std::string::npos) << why;

  sensor_msgs::ImagePtr big_endian = message(cv::Mat(3, 3, CV_16UC1, cv::Scalar(7)), enc::MONO16);
  big_endian->is_bigendian = 1;
  why.clear();
  EXPECT_FALSE(sf::imageToBgr8(*big_endian, out, &why));
  EXPECT_NE(why.find("big-endian"), std::string::npos) << why;
}

TEST(MessageConversions, InstanceIdsFromEightAndSixteenBitMasks) {
  cv::Mat ids16(4, 6, CV_16UC1, cv::Scalar(0)), ids8(4, 6, CV_8UC1, cv::Scalar(0));
  ids16(cv::Rect(1, 1, 3, 2)).setTo(700);  // an id above 255 needs 16 bits
  ids8(cv::Rect(2, 0, 2, 3)).setTo(9);
  cv::Mat out;
  std::string why;
  ASSERT_TRUE(sf::masksToIds(*message(ids16, enc::MONO16), out, &why)) << why;
  ASSERT_EQ(out.type(), CV_16UC1);
  EXPECT_EQ(maxDiff(out, ids16), 0.0);
  ASSERT_TRUE(sf::masksToIds(*message(ids8, enc::MONO8), out, &why)) << why;
  ASSERT_EQ(out.type(), CV_16UC1);
  cv::Mat ids8_as16;
  ids8.convertTo(ids8_as16, CV_16U);
  EXPECT_EQ(maxDiff(out, ids8_as16), 0.0);
  EXPECT_FALSE(
      sf::masksToIds(*message(cv::Mat(4, 6, CV_32FC1, cv::Scalar(1)), enc::TYPE_32FC1), out, &why));
  EXPECT_NE(why.find("unsupported mask encoding"), std::string::npos) << why;
}

TEST(MessageConversions, FlowMessageKeepsTheHeaderAndMarksInvalidPixelsNaN) {
  sf::FlowField flow(cv::Mat(3, 4, CV_32FC2, cv::Scalar(1.5f, -2.f)),
                     cv::Mat(3, 4, CV_8U, cv::Scalar(1)));
  flow.valid.at<uchar>(1, 2) = 0;
  std_msgs::Header h;
  h.stamp = ros::Time(12, 345);
  h.frame_id = "camera_previous";
  const sensor_msgs::ImagePtr msg = sf::flowToMessage(flow, h);
  EXPECT_EQ(msg->encoding, enc::TYPE_32FC2);
  EXPECT_EQ(msg->header.stamp, h.stamp);
  EXPECT_EQ(msg->header.frame_id, h.frame_id);
  const cv::Mat back = cv_bridge::toCvCopy(msg)->image;
  ASSERT_EQ(back.type(), CV_32FC2);
  EXPECT_TRUE(std::isnan(back.at<cv::Vec2f>(1, 2)[0]) && std::isnan(back.at<cv::Vec2f>(1, 2)[1]));
  EXPECT_EQ(back.at<cv::Vec2f>(0, 0), cv::Vec2f(1.5f, -2.f));
}

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
