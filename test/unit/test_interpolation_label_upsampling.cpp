#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/interpolation/label_upsampling.h"

namespace sf = semantic_flow;

namespace {

// A 40x30 low-resolution field: background flow (1, 0.5) and object 7, the rectangle
// [10, 26) x [8, 20), moving by (6, -2). The input-resolution mask (twice the size) is the same
// rectangle at odd input coordinates: its edge falls between two low-resolution samples.
struct TwoSegments {
  const cv::Vec2f background{1.f, 0.5f}, object{6.f, -2.f};
  cv::Mat flow_low = cv::Mat(30, 40, CV_32FC2, cv::Scalar(1, 0.5));
  cv::Mat labels_low = cv::Mat::zeros(30, 40, CV_16U);
  cv::Mat labels_high = cv::Mat::zeros(60, 80, CV_16U);
  TwoSegments() {
    flow_low(cv::Rect(10, 8, 16, 12)).setTo(cv::Scalar(6, -2));
    labels_low(cv::Rect(10, 8, 16, 12)).setTo(7);
    labels_high(cv::Rect(21, 17, 31, 23)).setTo(7);
  }
  const cv::Vec2f& truth(int x, int y) const {
    return labels_high.at<uint16_t>(y, x) == 7 ? object : background;
  }
};

int wrongPixels(const TwoSegments& s, const cv::Mat& flow) {
  int wrong = 0;
  for (int y = 0; y < flow.rows; ++y)
    for (int x = 0; x < flow.cols; ++x)
      wrong += cv::norm(flow.at<cv::Vec2f>(y, x) - s.truth(x, y)) > 1e-4;
  return wrong;
}

}  // namespace

TEST(LabelUpsampling, EachPixelTakesOnlyItsOwnSegmentsFlow) {
  const TwoSegments s;
  const sf::LabelUpsampled up = sf::upsampleWithinLabels(s.flow_low, s.labels_low, s.labels_high);
  ASSERT_EQ(up.flow.size(), s.labels_high.size());
  EXPECT_EQ(wrongPixels(s, up.flow), 0);
  EXPECT_EQ(up.unmatched, 0);
  EXPECT_EQ(up.by_label + up.by_search, s.labels_high.size().area());
  // Every pixel's attributes come from a low-resolution pixel of its own label.
  for (int y = 0; y < up.from.rows; ++y) {
    for (int x = 0; x < up.from.cols; ++x) {
      const cv::Vec2i f = up.from.at<cv::Vec2i>(y, x);
      EXPECT_EQ(s.labels_low.at<uint16_t>(f[1], f[0]), s.labels_high.at<uint16_t>(y, x));
    }
  }
  // A plain bilinear resize blends the two along the boundary and gets it one pixel off.
  cv::Mat plain;
  cv::resize(s.flow_low, plain, s.labels_high.size(), 0, 0, cv::INTER_LINEAR);
  EXPECT_GT(wrongPixels(s, plain), 100);
}

TEST(LabelUpsampling, AMaskBeyondItsProcessedPixelsTakesTheNearestOfItsLabel) {
  // The input mask reaches two input pixels (one processed pixel) past the processed object on
  // its right: those pixels find no object sample among their 2x2 neighbours and search.
  TwoSegments s;
  s.labels_high(cv::Rect(52, 17, 2, 23)).setTo(7);
  const sf::LabelUpsampled up = sf::upsampleWithinLabels(s.flow_low, s.labels_low, s.labels_high);
  EXPECT_GT(up.by_search, 0);
  EXPECT_EQ(wrongPixels(s, up.flow), 0);
  // With no search, they take the plain bilinear value instead.
  const sf::LabelUpsampled none =
      sf::upsampleWithinLabels(s.flow_low, s.labels_low, s.labels_high, 0);
  EXPECT_GT(none.unmatched, 0);
  EXPECT_GT(wrongPixels(s, none.flow), 0);
}

TEST(LabelUpsampling, ALabelTheProcessedFieldLacksFallsBackToBilinear) {
  TwoSegments s;
  s.labels_high(cv::Rect(0, 0, 4, 4)).setTo(9);  // an object too small to survive the scale
  const sf::LabelUpsampled up = sf::upsampleWithinLabels(s.flow_low, s.labels_low, s.labels_high);
  EXPECT_EQ(up.unmatched, 16);
  EXPECT_LT(cv::norm(up.flow.at<cv::Vec2f>(1, 1) - s.background), 1e-5);
}

TEST(LabelUpsampling, BadInputsThrow) {
  const TwoSegments s;
  EXPECT_THROW(sf::upsampleWithinLabels(cv::Mat(), s.labels_low, s.labels_high), sf::Error);
  EXPECT_THROW(sf::upsampleWithinLabels(s.flow_low, cv::Mat::zeros(10, 10, CV_16U), s.labels_high),
               sf::Error);
  cv::Mat labels8;
  s.labels_high.convertTo(labels8, CV_8U);
  EXPECT_THROW(sf::upsampleWithinLabels(s.flow_low, s.labels_low, labels8), sf::Error);
  EXPECT_THROW(sf::upsampleWithinLabels(s.flow_low, s.labels_low, s.labels_high, -1), sf::Error);
}

TEST(LabelUpsampling, HolesTakeTheirNearestValidFlowAndStayInvalid) {
  // Left half (2, 1), right half (-3, 4), a 6x6 hole straddling the seam at x = 20 and one
  // lone hole pixel: each hole pixel must take its own side's flow, so the bilinear resize
  // of a valid pixel next to the hole gives exactly its side's flow, never a blend with 0.
  cv::Mat flow(30, 40, CV_32FC2, cv::Scalar(2, 1));
  flow(cv::Rect(20, 0, 20, 30)).setTo(cv::Scalar(-3, 4));
  cv::Mat valid(30, 40, CV_8U, cv::Scalar(255));
  valid(cv::Rect(17, 10, 6, 6)).setTo(0);
  valid.at<uchar>(25, 5) = 0;
  flow.setTo(cv::Scalar(0, 0), valid == 0);
  sf::FlowField field(flow.clone(), valid.clone());
  EXPECT_EQ(sf::spreadIntoHoles(field), 37);
  EXPECT_EQ(cv::countNonZero(field.valid != valid), 0);
  for (int y = 10; y < 16; ++y) {
    for (int x = 17; x < 23; ++x) {
      const cv::Vec2f want = x < 20 ? cv::Vec2f(2, 1) : cv::Vec2f(-3, 4);
      EXPECT_LT(cv::norm(field.flow.at<cv::Vec2f>(y, x) - want), 1e-6) << x << "," << y;
    }
  }
  EXPECT_LT(cv::norm(field.flow.at<cv::Vec2f>(25, 5) - cv::Vec2f(2, 1)), 1e-6);
  cv::Mat up;
  cv::resize(field.flow, up, cv::Size(80, 60), 0, 0, cv::INTER_LINEAR);
  EXPECT_LT(cv::norm(up.at<cv::Vec2f>(19, 33) - cv::Vec2f(2, 1)), 1e-5);  // beside the hole
  EXPECT_LT(cv::norm(up.at<cv::Vec2f>(51, 11) - cv::Vec2f(2, 1)), 1e-5);  // beside the pixel
}

TEST(LabelUpsampling, SpreadingIntoHolesLeavesFullAndEmptyFieldsAndRejectsBadOnes) {
  cv::Mat flow(8, 8, CV_32FC2, cv::Scalar(1, 1));
  sf::FlowField full = sf::FlowField::dense(flow.clone());
  EXPECT_EQ(sf::spreadIntoHoles(full), 0);
  sf::FlowField none(flow.clone(), cv::Mat::zeros(8, 8, CV_8U));
  EXPECT_EQ(sf::spreadIntoHoles(none), 0);
  EXPECT_EQ(cv::countNonZero(none.flow.reshape(1) != 1), 0);
  sf::FlowField bad(flow.clone(), cv::Mat::zeros(4, 4, CV_8U));
  EXPECT_THROW(sf::spreadIntoHoles(bad), sf::Error);
  sf::FlowField empty;
  EXPECT_THROW(sf::spreadIntoHoles(empty), sf::Error);
}
