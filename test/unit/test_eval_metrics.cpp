// KITTI Fl metric, devkit hole filling and the flow pictures, on hand-made fields.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/eval/flow_visualization.h"

namespace sf = semantic_flow;

namespace {

sf::FlowField constantField(int w, int h, float u, float v, bool valid = true) {
  return sf::FlowField(cv::Mat(h, w, CV_32FC2, cv::Scalar(u, v)),
                       cv::Mat(h, w, CV_8U, cv::Scalar(valid ? 255 : 0)));
}

void set(sf::FlowField& f, int x, int y, float u, float v, bool valid = true) {
  f.flow.at<cv::Vec2f>(y, x) = cv::Vec2f(u, v);
  f.valid.at<uint8_t>(y, x) = valid ? 255 : 0;
}

cv::Vec2f at(const sf::FlowField& f, int x, int y) {
  return f.flow.at<cv::Vec2f>(y, x);
}

}  // namespace

// ---------------------------------------------------------------- outlier rule

TEST(EvalOutlier, AbsoluteThreePixelBoundary) {
  // |gt| = 10: 5 % is 0.5 px, so only the 3 px rule decides.
  EXPECT_FALSE(sf::isFlOutlier(3.f, 0.f, 10.f, 0.f));  // exactly 3 px is not > 3
  EXPECT_TRUE(sf::isFlOutlier(3.01f, 0.f, 10.f, 0.f));
  EXPECT_FALSE(sf::isFlOutlier(0.f, -2.99f, 10.f, 0.f));
  EXPECT_FALSE(sf::isFlOutlier(1.8f, 2.4f, 10.f, 0.f));  // EPE = 3 in two components
}

TEST(EvalOutlier, RelativeFivePercentBoundary) {
  // |gt| = 100: 3 px is 3 %, so only the 5 % rule decides.
  EXPECT_FALSE(sf::isFlOutlier(4.99f, 0.f, 100.f, 0.f));
  EXPECT_TRUE(sf::isFlOutlier(5.01f, 0.f, 100.f, 0.f));
  EXPECT_FALSE(sf::isFlOutlier(4.f, 0.f, 60.f, 80.f));
  // The devkit divides in float and compares with the double 0.05: 5/100 = 0.05f > 0.05, so
  // an exact tie is an outlier there, and here.
  EXPECT_TRUE(sf::isFlOutlier(5.f, 0.f, 100.f, 0.f));
  // Zero ground truth: any error above 3 px is relatively infinite.
  EXPECT_TRUE(sf::isFlOutlier(3.5f, 0.f, 0.f, 0.f));
  EXPECT_FALSE(sf::isFlOutlier(2.5f, 0.f, 0.f, 0.f));
}

// ---------------------------------------------------------------- counts

TEST(EvalCounts, SingleImageCountsAndEpe) {
  sf::FlowField gt = constantField(4, 2, 10.f, 0.f);
  set(gt, 3, 1, 0.f, 0.f, false);  // no ground truth here: ignored even though the error is huge
  sf::FlowField est = constantField(4, 2, 10.f, 0.f);
  set(est, 0, 0, 14.f, 0.f);   // EPE 4 at |gt| 10: outlier
  set(est, 1, 0, 10.f, 2.f);   // EPE 2: fine
  set(est, 3, 1, 500.f, 0.f);  // no gt
  const sf::FlowErrorSummary s = sf::evaluateFlow(gt, est);
  EXPECT_EQ(s.all.gt_pixels, 7);
  EXPECT_EQ(s.all.outliers, 1);
  EXPECT_EQ(s.all.est_pixels, 7);
  EXPECT_DOUBLE_EQ(s.all.epe_sum, 6.0);
  EXPECT_DOUBLE_EQ(s.all.fl(), 100.0 / 7);
  EXPECT_DOUBLE_EQ(s.all.epe(), 6.0 / 7);
  EXPECT_DOUBLE_EQ(s.all.density(), 100.0);
  // Without obj_map everything is background, fg stays empty.
  EXPECT_EQ(s.bg.gt_pixels, 7);
  EXPECT_EQ(s.bg.outliers, 1);
  EXPECT_EQ(s.fg.gt_pixels, 0);
  EXPECT_TRUE(std::isnan(s.fg.fl()));
  EXPECT_TRUE(std::isnan(s.fg.epe()));
}

TEST(EvalCounts, PoolingDiffersFromPerImageAverage) {
  // Image A: 1 gt pixel, an outlier (100 %). Image B: 3 gt pixels, none (0 %).
  sf::FlowField gt_a = constantField(1, 1, 0.f, 0.f);
  sf::FlowField est_a = constantField(1, 1, 10.f, 0.f);
  sf::FlowField gt_b = constantField(3, 1, 0.f, 0.f);
  sf::FlowField est_b = constantField(3, 1, 0.f, 0.f);
  const sf::FlowErrorSummary a = sf::evaluateFlow(gt_a, est_a);
  const sf::FlowErrorSummary b = sf::evaluateFlow(gt_b, est_b);
  sf::FlowErrorSummary pooled;
  pooled.add(a);
  pooled.add(b);
  EXPECT_DOUBLE_EQ(a.all.fl(), 100.0);
  EXPECT_DOUBLE_EQ(b.all.fl(), 0.0);
  EXPECT_DOUBLE_EQ(pooled.all.fl(), 25.0);  // 1 of 4 pixels, not (100 + 0) / 2
  EXPECT_DOUBLE_EQ(pooled.all.epe(), 2.5);  // 10 px over 4 pixels
  EXPECT_EQ(pooled.all.gt_pixels, 4);
}

TEST(EvalCounts, ForegroundBackgroundSplit) {
  sf::FlowField gt = constantField(4, 1, 20.f, 0.f);
  sf::FlowField est = constantField(4, 1, 20.f, 0.f);
  set(est, 0, 0, 30.f, 0.f);  // outlier, background
  set(est, 2, 0, 0.f, 0.f);   // outlier, foreground
  set(est, 3, 0, 21.f, 0.f);  // fine, foreground
  cv::Mat obj(1, 4, CV_8U, cv::Scalar(0));
  obj.at<uint8_t>(0, 2) = 1;
  obj.at<uint8_t>(0, 3) = 7;
  const sf::FlowErrorSummary s = sf::evaluateFlow(gt, est, obj);
  EXPECT_EQ(s.bg.gt_pixels, 2);
  EXPECT_EQ(s.bg.outliers, 1);
  EXPECT_EQ(s.fg.gt_pixels, 2);
  EXPECT_EQ(s.fg.outliers, 1);
  EXPECT_DOUBLE_EQ(s.fg.epe_sum, 21.0);
  EXPECT_EQ(s.all.gt_pixels, 4);
  EXPECT_EQ(s.all.outliers, 2);
  // 16-bit instance ids split the same way.
  cv::Mat obj16;
  obj.convertTo(obj16, CV_16U, 300);
  const sf::FlowErrorSummary s16 = sf::evaluateFlow(gt, est, obj16);
  EXPECT_EQ(s16.fg.outliers, 1);
  EXPECT_EQ(s16.fg.gt_pixels, 2);
}

TEST(EvalCounts, SplitByLabelPoolsEachLabelAndFillsAsTheWhole) {
  sf::FlowField gt = constantField(5, 1, 20.f, 0.f);
  set(gt, 4, 0, 0.f, 0.f, false);  // no ground truth: counted nowhere
  sf::FlowField est = constantField(5, 1, 20.f, 0.f);
  set(est, 0, 0, 30.f, 0.f);        // outlier, label 1
  set(est, 1, 0, 0.f, 0.f, false);  // hole, label 3: filled from its neighbours (20, 0)
  set(est, 2, 0, 21.f, 0.f);        // fine, label 1
  cv::Mat labels = (cv::Mat_<uint8_t>(1, 5) << 1, 3, 1, 0, 9);
  const auto by = sf::evaluateFlowByLabel(gt, est, labels);
  ASSERT_EQ(by.size(), 4u);  // grows to the largest label with ground truth
  EXPECT_EQ(by[1].gt_pixels, 2);
  EXPECT_EQ(by[1].outliers, 1);
  EXPECT_DOUBLE_EQ(by[1].epe_sum, 11.0);
  EXPECT_EQ(by[3].gt_pixels, 1);
  EXPECT_EQ(by[3].outliers, 0);  // the devkit's filling, as evaluateFlow scores it
  EXPECT_EQ(by[3].est_pixels, 0);
  EXPECT_EQ(by[0].gt_pixels, 1);
  EXPECT_EQ(by[2].gt_pixels, 0);
  const sf::FlowErrorSummary whole = sf::evaluateFlow(gt, est);
  sf::FlowErrorCounts sum;
  for (const auto& c : by) sum.add(c);
  EXPECT_EQ(sum.gt_pixels, whole.all.gt_pixels);
  EXPECT_EQ(sum.outliers, whole.all.outliers);
  EXPECT_EQ(sum.est_pixels, whole.all.est_pixels);
  EXPECT_THROW(sf::evaluateFlowByLabel(gt, est, cv::Mat(1, 4, CV_8U, cv::Scalar(0))), sf::Error);
  EXPECT_THROW(sf::evaluateFlowByLabel(gt, est, cv::Mat(1, 5, CV_16U, cv::Scalar(0))), sf::Error);
}

TEST(EvalCounts, SizeAndTypeMismatchThrow) {
  const sf::FlowField gt = constantField(4, 3, 0.f, 0.f);
  EXPECT_THROW(sf::evaluateFlow(gt, constantField(3, 4, 0.f, 0.f)), sf::Error);
  EXPECT_THROW(sf::evaluateFlow(gt, gt, cv::Mat(2, 2, CV_8U, cv::Scalar(0))), sf::Error);
  EXPECT_THROW(sf::evaluateFlow(gt, sf::FlowField()), sf::Error);
  EXPECT_THROW(sf::evaluateFlow(gt, gt, cv::Mat(4, 3, CV_32F, cv::Scalar(0))), sf::Error);
}

// ---------------------------------------------------------------- filling and density

TEST(EvalFilling, DevkitInterpolateBackground) {
  sf::FlowField est = constantField(5, 5, 0.f, 0.f, false);
  est.flow.setTo(cv::Scalar(std::nanf(""), std::nanf("")));  // stored garbage must not leak
  // Row 1: interior run between (1, 0) and (3, -2): component-wise minimum (1, -2).
  set(est, 0, 1, 1.f, 0.f);
  set(est, 3, 1, 3.f, -2.f);
  set(est, 4, 1, 9.f, 9.f);
  // Row 3: starts and ends invalid: left copies the first valid, right the last valid.
  set(est, 1, 3, 5.f, 6.f);
  set(est, 2, 3, 7.f, 8.f);
  // Rows 0 (above the first valid row), 2 (between valid rows) and 4 (below) have nothing.
  const sf::FlowField f = sf::interpolateBackground(est);
  EXPECT_EQ(at(f, 1, 1), cv::Vec2f(1.f, -2.f));
  EXPECT_EQ(at(f, 2, 1), cv::Vec2f(1.f, -2.f));
  EXPECT_EQ(at(f, 4, 1), cv::Vec2f(9.f, 9.f));
  EXPECT_EQ(at(f, 0, 3), cv::Vec2f(5.f, 6.f));
  EXPECT_EQ(at(f, 3, 3), cv::Vec2f(7.f, 8.f));
  EXPECT_EQ(at(f, 4, 3), cv::Vec2f(7.f, 8.f));
  for (int x = 0; x < 5; ++x) {
    EXPECT_EQ(at(f, x, 0), at(f, x, 1)) << "top rows copy the first valid row";
    EXPECT_EQ(at(f, x, 4), at(f, x, 3)) << "bottom rows copy the last valid row";
    EXPECT_EQ(at(f, x, 2), cv::Vec2f(0.f, 0.f)) << "the devkit leaves inner empty rows at 0";
    EXPECT_EQ(f.valid.at<uint8_t>(2, x), 0);
    EXPECT_EQ(f.valid.at<uint8_t>(0, x), 255);
  }
}

TEST(EvalFilling, RunStartingAtColumnZeroIsExtrapolatedNotMinimised) {
  sf::FlowField est = constantField(4, 1, 0.f, 0.f, false);
  set(est, 2, 0, -4.f, 3.f);
  set(est, 3, 0, 2.f, 2.f);
  const sf::FlowField f = sf::interpolateBackground(est);
  EXPECT_EQ(at(f, 0, 0), cv::Vec2f(-4.f, 3.f));
  EXPECT_EQ(at(f, 1, 0), cv::Vec2f(-4.f, 3.f));
}

TEST(EvalFilling, DensityCountsEstimateBeforeFilling) {
  // GT everywhere (u = 10); the estimate has a hole in the middle of the row, filled from the
  // neighbours with min(10, 40) = 10 (correct), and a wrong value at the far right.
  sf::FlowField gt = constantField(5, 1, 10.f, 0.f);
  set(gt, 4, 0, 0.f, 0.f, false);  // no GT at the last pixel
  sf::FlowField est = constantField(5, 1, 10.f, 0.f);
  set(est, 1, 0, 0.f, 0.f, false);
  set(est, 2, 0, 0.f, 0.f, false);
  set(est, 3, 0, 40.f, 0.f);
  const sf::FlowErrorSummary s = sf::evaluateFlow(gt, est);
  EXPECT_EQ(s.all.gt_pixels, 4);
  EXPECT_EQ(s.all.est_pixels, 2);
  EXPECT_DOUBLE_EQ(s.all.density(), 50.0);
  EXPECT_EQ(s.all.outliers, 1);  // only x = 3; the filled pixels score as correct
  EXPECT_DOUBLE_EQ(s.all.epe_sum, 30.0);
}

TEST(EvalFilling, EmptyEstimateScoresAsZeroFlow) {
  const sf::FlowField gt = constantField(3, 2, 10.f, 0.f);
  const sf::FlowField est = constantField(3, 2, 99.f, 99.f, false);
  const sf::FlowErrorSummary s = sf::evaluateFlow(gt, est);
  EXPECT_EQ(s.all.outliers, 6);
  EXPECT_DOUBLE_EQ(s.all.epe(), 10.0);
  EXPECT_DOUBLE_EQ(s.all.density(), 0.0);
}

// ---------------------------------------------------------------- pictures

TEST(EvalVisualization, WheelDirections) {
  // +x is the wheel's first colour, pure red (BGR 0, 0, 255) at full magnitude.
  EXPECT_EQ(sf::flowVectorColor(1.f, 0.f), cv::Vec3b(0, 0, 255));
  EXPECT_EQ(sf::flowVectorColor(1.f, -0.f), cv::Vec3b(0, 0, 255));
  // -x is half way round the wheel, in the cyan-blue segment: no red, full blue.
  const cv::Vec3b minus_x = sf::flowVectorColor(-1.f, 0.f);
  EXPECT_EQ(minus_x[2], 0);
  EXPECT_EQ(minus_x[0], 255);
  // Zero flow is white; beyond the range the colour is dimmed to 75 %.
  EXPECT_EQ(sf::flowVectorColor(0.f, 0.f), cv::Vec3b(255, 255, 255));
  EXPECT_EQ(sf::flowVectorColor(2.f, 0.f), cv::Vec3b(0, 0, 191));
  // Half magnitude is half way to white.
  EXPECT_EQ(sf::flowVectorColor(0.5f, 0.f), cv::Vec3b(127, 127, 255));
}

TEST(EvalVisualization, FlowToColorNormalisesAndBlacksOutInvalid) {
  sf::FlowField f = constantField(3, 1, 4.f, 0.f);
  set(f, 1, 0, 2.f, 0.f);
  set(f, 2, 0, 8.f, 0.f, false);  // invalid: black, and not counted in the maximum
  const cv::Mat c = sf::flowToColor(f);
  ASSERT_EQ(c.type(), CV_8UC3);
  EXPECT_EQ(c.at<cv::Vec3b>(0, 0), cv::Vec3b(0, 0, 255));  // the largest valid magnitude
  EXPECT_EQ(c.at<cv::Vec3b>(0, 1), cv::Vec3b(127, 127, 255));
  EXPECT_EQ(c.at<cv::Vec3b>(0, 2), cv::Vec3b(0, 0, 0));
  const cv::Mat c8 = sf::flowToColor(f, 8.f);
  EXPECT_EQ(c8.at<cv::Vec3b>(0, 0), cv::Vec3b(127, 127, 255));
}

TEST(EvalVisualization, ErrorImageColoursAndDilation) {
  sf::FlowField gt = constantField(7, 7, 10.f, 0.f, false);
  set(gt, 1, 1, 10.f, 0.f);
  set(gt, 5, 5, 10.f, 0.f);
  sf::FlowField est = constantField(7, 7, 10.f, 0.f);
  set(est, 5, 5, 40.f, 0.f);  // EPE 30: min(10, 60) = 10 -> bin [8, 16)
  const cv::Mat img = sf::flowErrorImage(gt, est, 0);
  EXPECT_EQ(img.at<cv::Vec3b>(1, 1), cv::Vec3b(149, 54, 49));  // perfect: the first (blue) bin
  EXPECT_EQ(img.at<cv::Vec3b>(5, 5), cv::Vec3b(39, 48, 215));
  EXPECT_EQ(img.at<cv::Vec3b>(3, 3), cv::Vec3b(0, 0, 0));  // no ground truth
  EXPECT_EQ(cv::countNonZero(img.reshape(1) != 0), 6);     // two pixels, three channels each
  const cv::Mat dil = sf::flowErrorImage(gt, est, 1);
  EXPECT_EQ(dil.at<cv::Vec3b>(0, 0), cv::Vec3b(149, 54, 49));
  EXPECT_EQ(dil.at<cv::Vec3b>(6, 4), cv::Vec3b(39, 48, 215));
  EXPECT_EQ(dil.at<cv::Vec3b>(3, 3), cv::Vec3b(0, 0, 0));
  // Occluded pixels (not in noc) are drawn at half brightness.
  sf::FlowField noc(gt.flow.clone(), gt.valid.clone());
  set(noc, 5, 5, 0.f, 0.f, false);
  const cv::Mat occ = sf::flowErrorImage(gt, noc, est, 0);
  EXPECT_EQ(occ.at<cv::Vec3b>(1, 1), cv::Vec3b(149, 54, 49));
  const cv::Vec3b half = occ.at<cv::Vec3b>(5, 5);
  EXPECT_NEAR(half[2], 107, 1);
  EXPECT_NEAR(half[1], 24, 1);
  EXPECT_THROW(sf::flowErrorImage(gt, constantField(6, 7, 0.f, 0.f)), sf::Error);
}
