// Tests of the census choice between candidate flows (pipeline/flow_selection.h).
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/pipeline/flow_selection.h"

namespace semantic_flow {
namespace {

// A blurred random texture, and the same texture moved by (dx, dy).
cv::Mat texture(cv::Size size) {
  cv::Mat t(size, CV_8U);
  cv::RNG rng(7);
  rng.fill(t, cv::RNG::UNIFORM, 0, 256);
  cv::GaussianBlur(t, t, cv::Size(5, 5), 1.0);
  return t;
}
cv::Mat moved(const cv::Mat& image, float dx, float dy) {
  const cv::Mat m = (cv::Mat_<double>(2, 3) << 1, 0, dx, 0, 1, dy);
  cv::Mat out;
  cv::warpAffine(image, out, m, image.size(), cv::INTER_NEAREST, cv::BORDER_REPLICATE);
  return out;
}
FlowField constant(cv::Size size, float u, float v) {
  return FlowField::dense(cv::Mat(size, CV_32FC2, cv::Scalar(u, v)));
}

}  // namespace

TEST(CensusBits, HandCase) {
  // A 5x5 image: the centre is 100, the first row and the right column darker.
  cv::Mat g(5, 5, CV_8U, cv::Scalar(200));
  g.row(0).setTo(10);
  g.col(4).setTo(50);
  g.at<uchar>(2, 2) = 100;
  const cv::Mat c = censusBits(g);
  ASSERT_EQ(c.type(), CV_32S);
  // Row-major neighbours of (2, 2) without the centre: bits 0-4 are row 0, then the right
  // column's bits 9, 13 (its row-2 neighbour is bit 13: the centre is skipped), 18 and 23.
  uint32_t want = 0x1f | (1u << 9) | (1u << 13) | (1u << 18) | (1u << 23);
  EXPECT_EQ(static_cast<uint32_t>(c.at<int32_t>(2, 2)), want);
  EXPECT_THROW(censusBits(cv::Mat()), Error);
  EXPECT_THROW(censusBits(cv::Mat(4, 4, CV_8UC3)), Error);
}

TEST(FlowSelection, PicksTheFlowThatImage2Confirms) {
  const cv::Size size(80, 60);
  const cv::Mat a = texture(size), b = moved(a, 4, 2);
  const cv::Mat ca = censusBits(a), cb = censusBits(b);
  cv::Mat mask = cv::Mat::zeros(size, CV_8U);
  mask(cv::Rect(20, 15, 40, 30)).setTo(255);
  const FlowField wrong1 = constant(size, 7, 2), right = constant(size, 4, 2),
                  wrong2 = constant(size, 4, -1);
  std::vector<double> costs;
  EXPECT_EQ(selectByCensus(ca, cb, mask, {&wrong1, &right, &wrong2}, &costs), 1);
  ASSERT_EQ(costs.size(), 3u);
  EXPECT_EQ(costs[1], 0.0);  // an exact shift inside the image: every census equal
  EXPECT_GT(costs[0], 4.0);
  EXPECT_GT(costs[2], 4.0);
  // Only valid pixels count: the right flow invalid on the mask loses to a wrong one.
  FlowField hidden = right;
  hidden.valid = cv::Mat::zeros(size, CV_8U);
  EXPECT_EQ(selectByCensus(ca, cb, mask, {&hidden, &wrong1}, &costs), 1);
  EXPECT_TRUE(std::isnan(costs[0]));
}

TEST(FlowSelection, NothingToCompareAndBadInput) {
  const cv::Size size(40, 30);
  const cv::Mat c = censusBits(texture(size));
  const cv::Mat none = cv::Mat::zeros(size, CV_8U);
  const FlowField f = constant(size, 1, 0), empty;
  int n = -1;
  EXPECT_TRUE(std::isnan(meanCensusCost(c, c, none, f, &n)));
  EXPECT_EQ(n, 0);
  // Every pixel's flow leaves image 2.
  const cv::Mat all(size, CV_8U, cv::Scalar(255));
  EXPECT_TRUE(std::isnan(meanCensusCost(c, c, all, constant(size, 100, 0))));
  EXPECT_EQ(selectByCensus(c, c, all, {&empty}), -1);
  EXPECT_EQ(selectByCensus(c, c, all, {}), -1);
  EXPECT_THROW(selectByCensus(c, c, all, {nullptr}), Error);
  EXPECT_THROW(meanCensusCost(c, c, cv::Mat::zeros(10, 10, CV_8U), f), Error);
  cv::Mat grey;
  c.convertTo(grey, CV_8U);
  EXPECT_THROW(meanCensusCost(grey, c, all, f), Error);
}

}  // namespace semantic_flow
