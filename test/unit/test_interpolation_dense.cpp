#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/interpolation/dense_interpolation.h"

namespace sf = semantic_flow;

namespace {

// Two textured regions split at column `edge`, with very different brightness so the
// geodesic distance across the edge is large.
cv::Mat twoRegionImage(cv::Size size, int edge, unsigned seed) {
  cv::Mat noise(size, CV_8UC1);
  cv::RNG rng(seed);
  rng.fill(noise, cv::RNG::UNIFORM, 0, 60);
  cv::GaussianBlur(noise, noise, cv::Size(3, 3), 0.8);
  cv::Mat img = noise.clone();
  if (edge < size.width) img.colRange(edge, size.width) += cv::Scalar(170);
  cv::Mat bgr;
  cv::cvtColor(img, bgr, cv::COLOR_GRAY2BGR);
  return bgr;
}

cv::Vec2f regionFlow(int x, int edge) {
  return x < edge ? cv::Vec2f(3.f, 0.f) : cv::Vec2f(-5.f, 2.f);
}

}  // namespace

TEST(DenseInterpolation, FillsHolesFromTheSameSideOfAnEdge) {
  const cv::Size size(160, 96);
  const int edge = 80;
  const cv::Mat img = twoRegionImage(size, edge, 7);
  sf::FlowField sparse(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  for (int y = 0; y < size.height; y += 4) {
    for (int x = 0; x < size.width; x += 4) {
      if (std::abs(x - edge) < 14) continue;  // a hole straddling the edge
      sparse.flow.at<cv::Vec2f>(y, x) = regionFlow(x, edge);
      sparse.valid.at<uchar>(y, x) = 255;
    }
  }
  sf::InterpolationOptions opt;
  opt.variational_refinement = false;  // score the interpolator alone
  const sf::FlowField dense = sf::densifyFlow(img, img, sparse, opt);
  ASSERT_EQ(dense.size(), size);
  int good = 0, total = 0;
  for (int y = 4; y < size.height - 4; ++y) {
    for (int x = edge - 13; x < edge + 13; ++x) {
      const cv::Vec2f d = dense.flow.at<cv::Vec2f>(y, x) - regionFlow(x, edge);
      good += cv::norm(d) < 1.0;
      ++total;
    }
  }
  // Nearest-match (Euclidean) filling would get only the pixels on the correct side of the
  // hole's midline right, which here coincides with the edge; the test therefore checks the
  // interpolator respects the edge inside the hole rather than blending the two motions.
  EXPECT_GT(good, 0.9 * total) << good << " of " << total;
}

TEST(DenseInterpolation, VariationalStepKeepsAnExactTranslation) {
  const cv::Size size(128, 96);
  cv::Mat base(size + cv::Size(8, 8), CV_8UC1);
  cv::RNG rng(3);
  rng.fill(base, cv::RNG::UNIFORM, 0, 255);
  cv::GaussianBlur(base, base, cv::Size(5, 5), 1.2);
  // image2(x + 2, y + 1) = image1(x, y): the flow is (2, 1) everywhere.
  const cv::Mat img1 = base(cv::Rect(4, 4, size.width, size.height)).clone();
  const cv::Mat img2 = base(cv::Rect(2, 3, size.width, size.height)).clone();
  sf::FlowField sparse(cv::Mat(size, CV_32FC2, cv::Scalar(2, 1)), cv::Mat::zeros(size, CV_8U));
  for (int y = 0; y < size.height; y += 6)
    for (int x = 0; x < size.width; x += 6) sparse.valid.at<uchar>(y, x) = 255;
  const sf::FlowField dense = sf::densifyFlow(img1, img2, sparse);
  const cv::Rect inner(8, 8, size.width - 16, size.height - 16);
  cv::Mat err;
  cv::absdiff(dense.flow(inner), cv::Scalar(2, 1), err);
  const cv::Scalar mean_err = cv::mean(err);
  EXPECT_LT(mean_err[0], 0.25);
  EXPECT_LT(mean_err[1], 0.25);
}

TEST(DenseInterpolation, FewerMatchesThanKDoesNotCrash) {
  const cv::Size size(64, 48);
  const cv::Mat img = twoRegionImage(size, 32, 1);
  sf::FlowField sparse(cv::Mat(size, CV_32FC2, cv::Scalar(1, 1)), cv::Mat::zeros(size, CV_8U));
  for (int i = 0; i < 10; ++i) sparse.valid.at<uchar>(4 + 4 * i, 5 + 5 * i) = 255;
  sf::InterpolationOptions opt;
  opt.epic.k = 128;
  opt.ric_k = 128;
  EXPECT_EQ(sf::densifyFlow(img, img, sparse, opt).size(), size);
  opt.method = sf::InterpolationOptions::Method::kRic;
  EXPECT_EQ(sf::densifyFlow(img, img, sparse, opt).size(), size);
}

TEST(EpicInterpolation, RecoversAnAffineFieldFromSparseMatches) {
  const cv::Size size(120, 80);
  const cv::Mat img = twoRegionImage(size, size.width, 5);  // one region: no edge inside
  auto affine = [](int x, int y) {
    return cv::Vec2f(0.02f * x - 0.01f * y + 1.f, 0.03f * y - 2.f);
  };
  sf::FlowField sparse(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  for (int y = 1; y < size.height; y += 5) {
    for (int x = 2; x < size.width; x += 5) {
      sparse.flow.at<cv::Vec2f>(y, x) = affine(x, y);
      sparse.valid.at<uchar>(y, x) = 255;
    }
  }
  const sf::FlowField dense = sf::epicInterpolate(img, sparse);
  double max_err = 0;
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x)
      max_err = std::max(max_err, cv::norm(dense.flow.at<cv::Vec2f>(y, x) - affine(x, y)));
  EXPECT_LT(max_err, 1e-3);  // an affine field is reproduced exactly by local affine fits
  sf::EpicOptions nw;
  nw.affine = false;  // Nadaraya-Watson: piecewise constant, so not exact
  const sf::FlowField blocky = sf::epicInterpolate(img, sparse, nw);
  EXPECT_GT(cv::norm(blocky.flow.at<cv::Vec2f>(40, 60) - affine(60, 40)), 1e-3);
}

TEST(DenseInterpolation, ManyMatchesAreThinnedBelowOpenCvsLimit) {
  const cv::Size size(300, 200);  // 60000 matches > 32767
  const cv::Mat img = twoRegionImage(size, 150, 2);
  const sf::FlowField sparse = sf::FlowField::dense(cv::Mat(size, CV_32FC2, cv::Scalar(1, -1)));
  sf::InterpolationOptions opt;
  opt.variational_refinement = false;
  const sf::FlowField dense = sf::densifyFlow(img, img, sparse, opt);
  cv::Mat err;
  cv::absdiff(dense.flow, cv::Scalar(1, -1), err);
  EXPECT_LT(cv::mean(err)[0], 0.05);
}

TEST(DenseInterpolation, RejectsBadInput) {
  const cv::Size size(32, 32);
  const cv::Mat img = twoRegionImage(size, 16, 1);
  sf::FlowField none(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  EXPECT_THROW(sf::densifyFlow(img, img, none), sf::Error);
  const sf::FlowField ok = sf::FlowField::dense(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)));
  EXPECT_THROW(sf::densifyFlow(img(cv::Rect(0, 0, 16, 16)), img, ok), sf::Error);
}
