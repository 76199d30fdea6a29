#include <gtest/gtest.h>

#include <cmath>

#include "semantic_flow/error.h"
#include "semantic_flow/interpolation/row_envelope.h"

namespace sf = semantic_flow;

namespace {

cv::Mat row(std::initializer_list<float> values) {
  cv::Mat m(1, static_cast<int>(values.size()), CV_32F);
  int i = 0;
  for (float v : values) m.at<float>(0, i++) = v;
  return m;
}

}  // namespace

TEST(RowEnvelope, BridgesAValleyWithTheLineBetweenItsRims) {
  // A roof-shaped row (concave: rises to x = 4, falls after) with a valley at x = 6..8.
  cv::Mat w = row({0.10f, 0.12f, 0.14f, 0.16f, 0.18f, 0.17f, 0.02f, 0.03f, 0.02f, 0.13f, 0.12f});
  const cv::Mat mask(w.size(), CV_8U, cv::Scalar(255));
  sf::raiseRowsToEnvelope(w, mask, 1.0);
  // The rims (x = 5 and x = 9) are joined by a straight line; everything else is kept.
  for (int x = 6; x <= 8; ++x) {
    EXPECT_NEAR(w.at<float>(0, x), 0.17f - (x - 5) * 0.01f, 1e-6) << x;
  }
  const float kept[] = {0.10f, 0.12f, 0.14f, 0.16f, 0.18f, 0.17f};
  for (int x = 0; x <= 5; ++x) EXPECT_FLOAT_EQ(w.at<float>(0, x), kept[x]) << x;
  EXPECT_FLOAT_EQ(w.at<float>(0, 9), 0.13f);
  EXPECT_FLOAT_EQ(w.at<float>(0, 10), 0.12f);
}

TEST(RowEnvelope, LeavesConcaveRowsAloneAndMirrorsForTheOtherSign) {
  const cv::Mat roof = row({0.1f, 0.2f, 0.3f, 0.35f, 0.3f, 0.2f});
  const cv::Mat mask(roof.size(), CV_8U, cv::Scalar(255));
  cv::Mat w = roof.clone();
  sf::raiseRowsToEnvelope(w, mask, 1.0);
  EXPECT_LT(cv::norm(w, roof, cv::NORM_INF), 1e-6);
  // Receding objects (sign -1): nearer is more negative, so a bump towards zero is the valley.
  cv::Mat n = row({-0.30f, -0.32f, -0.05f, -0.36f, -0.38f});
  sf::raiseRowsToEnvelope(n, mask(cv::Rect(0, 0, 5, 1)), -1.0);
  EXPECT_NEAR(n.at<float>(0, 2), -0.34f, 1e-6);
  EXPECT_NEAR(n.at<float>(0, 1), -0.32f, 1e-6);
  EXPECT_NEAR(n.at<float>(0, 4), -0.38f, 1e-6);
}

TEST(RowEnvelope, MaskGapsAndUnknownPixelsSplitRuns) {
  // Two runs, split by a pixel outside the mask (an occluder in front of the object) and by a
  // NaN: neither run is bridged across the split.
  const float nan = std::nanf("");
  cv::Mat w = row({0.2f, 0.2f, 0.2f, 0.01f, 0.2f, 0.2f, nan, 0.02f, 0.3f, 0.3f, 0.3f});
  cv::Mat mask(w.size(), CV_8U, cv::Scalar(255));
  mask.at<uchar>(0, 3) = 0;
  const cv::Mat before = w.clone();
  sf::raiseRowsToEnvelope(w, mask, 1.0);
  for (int x = 0; x < w.cols; ++x) {
    if (x == 6) {
      EXPECT_TRUE(std::isnan(w.at<float>(0, x)));
    } else {
      EXPECT_FLOAT_EQ(w.at<float>(0, x), before.at<float>(0, x)) << x;
    }
  }
  // Rows are independent: a valley in row 1 is not filled from row 0.
  cv::Mat two(2, 5, CV_32F, cv::Scalar(0.2f));
  two.at<float>(1, 2) = 0.0f;
  two.at<float>(1, 4) = 0.0f;
  sf::raiseRowsToEnvelope(two, cv::Mat(two.size(), CV_8U, cv::Scalar(255)), 1.0);
  EXPECT_FLOAT_EQ(two.at<float>(1, 2), 0.2f);  // between rims at 0.2: bridged
  EXPECT_FLOAT_EQ(two.at<float>(1, 4), 0.0f);  // the run's end: no rim beyond it
  EXPECT_FLOAT_EQ(two.at<float>(0, 2), 0.2f);
}

TEST(RowEnvelope, RejectsMismatchedInputs) {
  cv::Mat w(4, 4, CV_32F, cv::Scalar(0));
  EXPECT_THROW(sf::raiseRowsToEnvelope(w, cv::Mat(3, 4, CV_8U), 1.0), sf::Error);
  cv::Mat d(4, 4, CV_64F, cv::Scalar(0));
  EXPECT_THROW(sf::raiseRowsToEnvelope(d, cv::Mat(4, 4, CV_8U), 1.0), sf::Error);
}
