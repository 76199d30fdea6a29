#include <gtest/gtest.h>

#include <random>

#include <opencv2/features2d.hpp>

#include "semantic_flow/background/sift_matching.h"
#include "semantic_flow/error.h"

namespace sf = semantic_flow;

namespace {

// cv::BFMatcher's ratio test, the reference.
std::vector<cv::DMatch> reference(const cv::Mat& d1, const cv::Mat& d2, float ratio) {
  std::vector<std::vector<cv::DMatch>> knn;
  cv::BFMatcher(cv::NORM_L2).knnMatch(d1, d2, knn, 2);
  std::vector<cv::DMatch> out;
  for (const auto& m : knn) {
    if (m.size() == 2 && !(m[0].distance > ratio * m[1].distance)) out.push_back(m[0]);
  }
  return out;
}

void expectSame(const std::vector<cv::DMatch>& a, const std::vector<cv::DMatch>& b) {
  ASSERT_EQ(a.size(), b.size());
  for (size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(a[i].queryIdx, b[i].queryIdx);
    EXPECT_EQ(a[i].trainIdx, b[i].trainIdx);
    EXPECT_EQ(a[i].distance, b[i].distance);  // bit for bit
  }
}

// Byte-valued 128-d descriptors like cv::SIFT's: image 2 holds noisy copies of most of image 1's
// (so many pass the ratio test), exact duplicates (ties, which BFMatcher breaks by the lower
// index) and extreme values (0 and 255, the largest distances).
cv::Mat byteDescriptors(int rows, std::mt19937& rng) {
  cv::Mat d(rows, 128, CV_32F);
  std::uniform_int_distribution<int> v(0, 255);
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < 128; ++c) d.at<float>(r, c) = static_cast<float>(v(rng));
  return d;
}

}  // namespace

TEST(SiftMatching, RatioTestMatchesBFMatcherBitForBit) {
  std::mt19937 rng(11);
  const cv::Mat d1 = byteDescriptors(700, rng);
  cv::Mat d2 = byteDescriptors(900, rng);
  std::uniform_int_distribution<int> noise(-6, 6);
  for (int r = 0; r < 500; ++r) {
    for (int c = 0; c < 128; ++c) {
      d2.at<float>(r, c) =
          static_cast<float>(std::clamp(static_cast<int>(d1.at<float>(r, c)) + noise(rng), 0, 255));
    }
  }
  d1.row(3).copyTo(d2.row(600));  // row 3 of d1 twice in d2 (rows 600 and 601): a tie
  d1.row(3).copyTo(d2.row(601));
  d2.row(700).setTo(0.f);
  d2.row(701).setTo(255.f);
  const std::vector<cv::DMatch> ours = sf::ratioTestMatches(d1, d2, 0.8f);
  EXPECT_GT(ours.size(), 400u);
  expectSame(ours, reference(d1, d2, 0.8f));
  expectSame(sf::ratioTestMatches(d1, d2, 1.0f), reference(d1, d2, 1.0f));
}

TEST(SiftMatching, OtherDescriptorsFallBackToBFMatcherAndBadInputThrows) {
  std::mt19937 rng(5);
  cv::Mat d1(50, 32, CV_32F), d2(60, 32, CV_32F);
  cv::randn(d1, 0, 1);  // not byte-valued
  cv::randn(d2, 0, 1);
  expectSame(sf::ratioTestMatches(d1, d2, 0.9f), reference(d1, d2, 0.9f));
  EXPECT_TRUE(sf::ratioTestMatches(d1, d2.rowRange(0, 1), 0.8f).empty());  // no second nearest
  EXPECT_TRUE(sf::ratioTestMatches(cv::Mat(0, 32, CV_32F), d2, 0.8f).empty());
  EXPECT_THROW(sf::ratioTestMatches(d1, cv::Mat(60, 16, CV_32F, cv::Scalar(1)), 0.8f), sf::Error);
  EXPECT_THROW(sf::ratioTestMatches(cv::Mat(5, 32, CV_8U), d2, 0.8f), sf::Error);
  // Byte-valued but longer than 128 (sums that could round in float): brute force as well.
  const cv::Mat long1 = byteDescriptors(20, rng).reshape(1, 10);  // 10 x 256
  const cv::Mat long2 = byteDescriptors(30, rng).reshape(1, 15);
  expectSame(sf::ratioTestMatches(long1, long2, 1.0f), reference(long1, long2, 1.0f));
}
