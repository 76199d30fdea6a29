// Tests of the robust fundamental / essential matrix estimation on synthetic
// two-view data.
#include <gtest/gtest.h>

#include "geometry_test_camera.h"

#include <cmath>
#include <limits>
#include <random>
#include <vector>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/fundamental_estimation.h"

namespace semantic_flow {
namespace {

using test::kittiK;

struct TwoViews {
  std::vector<cv::Point2f> p1, p2;          // what the estimator sees
  std::vector<cv::Point2f> clean1, clean2;  // the exact projections
  std::vector<bool> outlier;
};

// Random 3D points in front of camera 1 seen by both cameras (1242 x 375), X2 =
// R X1 + t; a fraction of the matches replaced by random image-2 points;
// Gaussian pixel noise.
TwoViews makeViews(const Eigen::Matrix3d& K, const Eigen::Matrix3d& R, const Eigen::Vector3d& t,
                   int n, double outlier_ratio, double noise_px, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> X(-12, 12), Y(-3, 2), Z(6, 45), u(0, 1242), v(0, 375);
  std::uniform_real_distribution<double> unit(0, 1);
  std::normal_distribution<double> normal(0, 1);
  TwoViews tv;
  const auto project = [&K](const Eigen::Vector3d& P) {
    const Eigen::Vector3d x = K * P;
    return Eigen::Vector2d(x.x() / x.z(), x.y() / x.z());
  };
  const auto pt = [](double x, double y) {
    return cv::Point2f(static_cast<float>(x), static_cast<float>(y));
  };
  while (static_cast<int>(tv.p1.size()) < n) {
    const Eigen::Vector3d P(X(rng), Y(rng), Z(rng));
    const Eigen::Vector3d P2 = R * P + t;
    const Eigen::Vector2d a = project(P), b = project(P2);
    const double n1x = normal(rng), n1y = normal(rng), n2x = normal(rng), n2y = normal(rng);
    const double ou = u(rng), ov = v(rng);
    const bool out = unit(rng) < outlier_ratio;
    if (P2.z() < 1) continue;
    if (a.x() < 0 || a.x() >= 1242 || a.y() < 0 || a.y() >= 375) continue;
    if (b.x() < 0 || b.x() >= 1242 || b.y() < 0 || b.y() >= 375) continue;
    tv.clean1.push_back(pt(a.x(), a.y()));
    tv.clean2.push_back(pt(b.x(), b.y()));
    tv.p1.push_back(pt(a.x() + noise_px * n1x, a.y() + noise_px * n1y));
    tv.p2.push_back(out ? pt(ou, ov) : pt(b.x() + noise_px * n2x, b.y() + noise_px * n2y));
    tv.outlier.push_back(out);
  }
  return tv;
}

double signFreeDiff(const Eigen::Matrix3d& A, const Eigen::Matrix3d& B) {
  return std::min((A - B).norm(), (A + B).norm());
}

// Median distance of the noise-free matches from the estimated epipolar lines.
double medianTrueError(const Eigen::Matrix3d& F, const TwoViews& tv) {
  std::vector<double> d;
  for (size_t i = 0; i < tv.clean1.size(); ++i) {
    d.push_back(symmetricEpipolarDistance(F, Eigen::Vector2d(tv.clean1[i].x, tv.clean1[i].y),
                                          Eigen::Vector2d(tv.clean2[i].x, tv.clean2[i].y)));
  }
  std::nth_element(d.begin(), d.begin() + d.size() / 2, d.end());
  return d[d.size() / 2];
}

const Eigen::Matrix3d kR = (Eigen::AngleAxisd(0.03, Eigen::Vector3d::UnitY()) *
                            Eigen::AngleAxisd(0.01, Eigen::Vector3d::UnitX()))
                               .toRotationMatrix();
const Eigen::Vector3d kT(0.25, -0.04, 1.1);

TEST(FundamentalEstimation, RecoversFWithThirtyPercentOutliers) {
  const Eigen::Matrix3d K = kittiK();
  const TwoViews tv = makeViews(K, kR, kT, 300, 0.3, 0.0, 11);
  const Eigen::Matrix3d F_true = fundamentalFromMotion(K, kR, kT);
  const EpipolarFit fit = estimateFundamental(tv.p1, tv.p2);
  ASSERT_TRUE(fit.ok()) << fit.reason;
  EXPECT_LT(signFreeDiff(fit.F, F_true), 1e-6);
  EXPECT_NEAR(fit.F.determinant(), 0, 1e-12);
  int missed = 0, false_in = 0, outliers = 0;
  for (size_t i = 0; i < tv.p1.size(); ++i) {
    outliers += tv.outlier[i];
    missed += !tv.outlier[i] && !fit.inliers[i];
    false_in += tv.outlier[i] && fit.inliers[i];
  }
  EXPECT_GT(outliers, 60);
  EXPECT_EQ(missed, 0);
  EXPECT_LE(false_in,
            3);  // a random point lies within 1 px of its line by chance, rarely
  EXPECT_EQ(fit.num_inliers, static_cast<int>(tv.p1.size()) - outliers + false_in);
  EXPECT_LT(fit.median_sq_error, 1e-10);
  EXPECT_LT(fit.iterations, 2000);  // adaptive stopping
  EXPECT_GT(fit.homography_inliers, -1);

  // Deterministic for a seed.
  const EpipolarFit again = estimateFundamental(tv.p1, tv.p2);
  EXPECT_EQ(again.F, fit.F);
  EXPECT_EQ(again.iterations, fit.iterations);
}

TEST(FundamentalEstimation, NoisyMatchesGiveAccurateLines) {
  // 0.4 px noise per coordinate puts a true match ~0.57 px (1 sigma) from its
  // line: a 2 px threshold (3.5 sigma) keeps essentially all of them.
  const Eigen::Matrix3d K = kittiK();
  const TwoViews noisy = makeViews(K, kR, kT, 400, 0.3, 0.4, 5);
  FundamentalOptions options;
  options.inlier_threshold_px = 2.0;
  const EpipolarFit fit = estimateFundamental(noisy.p1, noisy.p2, options);
  ASSERT_TRUE(fit.ok()) << fit.reason;
  EXPECT_LT(medianTrueError(fit.F, noisy), 0.35);  // 0.2-0.3 over seeds
  int missed = 0, good = 0;
  for (size_t i = 0; i < noisy.p1.size(); ++i) {
    good += !noisy.outlier[i];
    missed += !noisy.outlier[i] && !fit.inliers[i];
  }
  EXPECT_LE(missed, good * 3 / 100);
  EXPECT_LT(fit.inlier_rms_px, 1.0);
}

TEST(FundamentalEstimation, EssentialPathAndConversions) {
  const Eigen::Matrix3d K = kittiK();
  const TwoViews tv = makeViews(K, kR, kT, 300, 0.3, 0.3, 23);
  const EssentialFit fit = estimateEssential(tv.p1, tv.p2, K);
  ASSERT_TRUE(fit.ok()) << fit.reason;
  EXPECT_LT(Eigen::AngleAxisd(fit.R * kR.transpose()).angle(),
            3e-3);  // 0.17 deg
  EXPECT_GT(fit.t.dot(kT.normalized()), 0.999);
  EXPECT_LT(medianTrueError(fit.F, tv), 0.3);
  EXPECT_GT(fit.cheirality_inliers, 150);

  // E <-> F round trip and agreement with the motion.
  const Eigen::Matrix3d E = essentialFromMotion(kR, kT);
  const Eigen::Matrix3d F = fundamentalFromEssential(E, K, K);
  EXPECT_LT(signFreeDiff(F, fundamentalFromMotion(K, kR, kT)), 1e-9);
  EXPECT_LT(signFreeDiff(essentialFromFundamental(F, K, K), E / E.norm()), 1e-9);
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(essentialFromFundamental(fit.F, K, K));
  EXPECT_NEAR(svd.singularValues()(0), svd.singularValues()(1), 1e-9);
  EXPECT_NEAR(svd.singularValues()(2), 0, 1e-9);
}

TEST(FundamentalEstimation, EssentialFromTensOfThousandsOfMatches) {
  // A near object at full resolution gives ~50k matches; OpenCV 4.6's USAC threw
  // std::bad_alloc on such inputs. The 5-point RANSAC now sees a fixed subset of them; the
  // result is still scored on all.
  const Eigen::Matrix3d K = kittiK();
  const TwoViews tv = makeViews(K, kR, kT, 60000, 0.3, 0.3, 31);
  EssentialFit fit;
  ASSERT_NO_THROW(fit = estimateEssential(tv.p1, tv.p2, K));
  ASSERT_TRUE(fit.ok()) << fit.reason;
  EXPECT_EQ(fit.inliers.size(), tv.p1.size());
  EXPECT_GT(fit.t.dot(kT.normalized()), 0.999);
  EXPECT_LT(medianTrueError(fit.F, tv), 0.3);
  // Deterministic for the options' seed.
  const EssentialFit again = estimateEssential(tv.p1, tv.p2, K);
  EXPECT_EQ(signFreeDiff(again.E, fit.E), 0.0);
}

TEST(FundamentalEstimation, EssentialRefinementFitsTheTruthBetter) {
  // OpenCV's 5-point RANSAC result refined on its matches (refineMotion) against the raw one.
  const Eigen::Matrix3d K = kittiK();
  const TwoViews tv = makeViews(K, kR, kT, 300, 0.3, 0.15, 29);
  FundamentalOptions raw_options;
  raw_options.essential_refine_scale_px = 0;
  const EssentialFit raw = estimateEssential(tv.p1, tv.p2, K, raw_options);
  const EssentialFit refined = estimateEssential(tv.p1, tv.p2, K);
  ASSERT_TRUE(raw.ok() && refined.ok()) << raw.reason << refined.reason;
  EXPECT_FALSE(raw.refinement.refined);
  EXPECT_TRUE(refined.refinement.refined);
  EXPECT_GT(refined.refinement.matches_used, 200);
  const double e_raw = medianTrueError(raw.F, tv), e_refined = medianTrueError(refined.F, tv);
  EXPECT_LT(e_refined, e_raw);
  EXPECT_LT(e_refined, 0.1) << "raw " << e_raw;
  EXPECT_NEAR(refined.t.norm(), 1.0, 1e-12);
}

TEST(FundamentalEstimation, DegenerateInputsReportAStatus) {
  const Eigen::Matrix3d K = kittiK();
  const TwoViews tv = makeViews(K, kR, kT, 100, 0.0, 0.0, 3);

  // Too few.
  const std::vector<cv::Point2f> few1(tv.p1.begin(), tv.p1.begin() + 12);
  const std::vector<cv::Point2f> few2(tv.p2.begin(), tv.p2.begin() + 12);
  EpipolarFit fit = estimateFundamental(few1, few2);
  EXPECT_EQ(fit.status, FitStatus::TooFewMatches);
  EXPECT_FALSE(fit.reason.empty());
  EXPECT_EQ(estimateFundamental({}, {}).status, FitStatus::TooFewMatches);
  EXPECT_EQ(estimateEssential(few1, few2, K).status, FitStatus::TooFewMatches);

  // Zero motion.
  fit = estimateFundamental(tv.p1, tv.p1);
  EXPECT_EQ(fit.status, FitStatus::Degenerate);
  EXPECT_NE(fit.reason.find("motion"), std::string::npos) << fit.reason;
  EXPECT_EQ(estimateEssential(tv.p1, tv.p1, K).status, FitStatus::Degenerate);

  // Collinear points (on a line in both images).
  std::vector<cv::Point2f> l1, l2;
  for (int i = 0; i < 50; ++i) {
    l1.emplace_back(100.f + 10.f * i, 50.f + 3.f * i);
    l2.emplace_back(110.f + 10.5f * i, 52.f + 3.15f * i);
  }
  fit = estimateFundamental(l1, l2);
  EXPECT_EQ(fit.status, FitStatus::Degenerate);
  EXPECT_NE(fit.reason.find("collinear"), std::string::npos) << fit.reason;

  // No translation: a pure rotation relates the views by the homography K R
  // K^-1.
  std::vector<cv::Point2f> r2;
  const Eigen::Matrix3d H = K * kR * K.inverse();
  for (const cv::Point2f& p : tv.p1) {
    const Eigen::Vector3d q = H * Eigen::Vector3d(p.x, p.y, 1);
    r2.emplace_back(static_cast<float>(q.x() / q.z()), static_cast<float>(q.y() / q.z()));
  }
  fit = estimateFundamental(tv.p1, r2);
  EXPECT_EQ(fit.status, FitStatus::Degenerate) << fit.reason;
  // ... also with noise, where the 8-point samples are no longer exactly
  // singular.
  std::mt19937 rng(9);
  std::normal_distribution<float> noise(0.f, 0.3f);
  for (cv::Point2f& p : r2) p += cv::Point2f(noise(rng), noise(rng));
  fit = estimateFundamental(tv.p1, r2);
  EXPECT_EQ(fit.status, FitStatus::Degenerate) << fit.reason;
  EXPECT_NE(fit.reason.find("homography"), std::string::npos) << fit.reason;

  // Pure noise: no model explains the matches.
  const TwoViews junk = makeViews(K, kR, kT, 200, 1.0, 0.0, 4);
  fit = estimateFundamental(junk.p1, junk.p2);
  EXPECT_EQ(fit.status, FitStatus::BadFit) << fit.reason;

  // Caller bugs throw.
  EXPECT_THROW(estimateFundamental(few1, tv.p2), Error);
  std::vector<cv::Point2f> nan1 = tv.p1;
  nan1[3].x = std::nanf("");
  EXPECT_THROW(estimateFundamental(nan1, tv.p2), Error);
  FundamentalOptions bad;
  bad.min_matches = 5;
  EXPECT_THROW(estimateFundamental(tv.p1, tv.p2, bad), Error);
}

TEST(FundamentalEstimation, EightPointOnExactAndDegenerateSets) {
  const Eigen::Matrix3d K = kittiK();
  const TwoViews tv = makeViews(K, kR, kT, 8, 0.0, 0.0, 17);
  std::vector<Eigen::Vector2d> a, b;
  for (size_t i = 0; i < tv.p1.size(); ++i) {
    a.emplace_back(tv.p1[i].x, tv.p1[i].y);
    b.emplace_back(tv.p2[i].x, tv.p2[i].y);
  }
  Eigen::Matrix3d F;
  ASSERT_TRUE(eightPoint(a, b, &F));
  // float coordinates: exact up to their rounding
  EXPECT_LT(signFreeDiff(F, fundamentalFromMotion(K, kR, kT)), 1e-3);
  for (double e : squaredEpipolarErrors(F, a, b)) EXPECT_LT(e, 1e-6);
  // The same point eight times determines nothing.
  const std::vector<Eigen::Vector2d> same1(8, a[0]), same2(8, b[0]);
  EXPECT_FALSE(eightPoint(same1, same2, &F));
  EXPECT_THROW(eightPoint(std::vector<Eigen::Vector2d>(7), std::vector<Eigen::Vector2d>(7), &F),
               Error);
}

TEST(FundamentalEstimation, MinimalSolverAgreesWithTheLeastSquaresPath) {
  // Eight matches leave a one-dimensional null space whatever the rows' weights, so the minimal
  // solver (QR of the design matrix) and the weighted least-squares path (SVD of the normal
  // equations) must find the same F, here on noisy matches where neither is exact.
  const Eigen::Matrix3d K = kittiK();
  const Eigen::Matrix3d prior = fundamentalFromMotion(K, kR, kT);
  for (uint32_t seed = 1; seed <= 20; ++seed) {
    const TwoViews tv = makeViews(K, kR, kT, 8, 0.0, 0.7, seed);
    std::vector<Eigen::Vector2d> a, b;
    for (size_t i = 0; i < tv.p1.size(); ++i) {
      a.emplace_back(tv.p1[i].x, tv.p1[i].y);
      b.emplace_back(tv.p2[i].x, tv.p2[i].y);
    }
    Eigen::Matrix3d F_min, F_ls;
    ASSERT_TRUE(eightPoint(a, b, &F_min)) << "seed " << seed;
    ASSERT_TRUE(weightedEightPoint(a, b, &prior, &F_ls)) << "seed " << seed;
    EXPECT_LT(signFreeDiff(F_min, F_ls), 1e-6) << "seed " << seed;
    EXPECT_NEAR(F_min.norm(), 1.0, 1e-12);
    EXPECT_NEAR(F_min.determinant(), 0.0, 1e-12);
  }
  // Collinear points leave F undetermined in both paths.
  std::vector<Eigen::Vector2d> line1, line2;
  for (int i = 0; i < 8; ++i) {
    line1.emplace_back(100.0 + 37.0 * i, 50.0 + 11.0 * i);
    line2.emplace_back(103.0 + 36.0 * i, 52.0 + 11.5 * i);
  }
  Eigen::Matrix3d F;
  EXPECT_FALSE(eightPoint(line1, line2, &F));
  EXPECT_FALSE(weightedEightPoint(line1, line2, &prior, &F));
}

TEST(FundamentalEstimation, APriorIsOneMoreHypothesisRankedLikeTheSamples) {
  const Eigen::Matrix3d K = kittiK();
  const TwoViews noisy = makeViews(K, kR, kT, 400, 0.3, 0.4, 5);
  FundamentalOptions options;
  options.inlier_threshold_px = 2.0;
  const EpipolarFit plain = estimateFundamental(noisy.p1, noisy.p2, options);
  ASSERT_TRUE(plain.ok()) << plain.reason;
  EXPECT_FALSE(plain.from_prior);
  // The true motion (any scale of t) ranks best, is refined like any winner, and is as good.
  const Eigen::Matrix3d truth = fundamentalFromMotion(K, kR, 3.0 * kT);
  const EpipolarFit with_truth = estimateFundamental(noisy.p1, noisy.p2, options, &truth);
  ASSERT_TRUE(with_truth.ok()) << with_truth.reason;
  EXPECT_TRUE(with_truth.from_prior);
  EXPECT_LT(medianTrueError(with_truth.F, noisy), 0.35);
  EXPECT_LE(with_truth.iterations, plain.iterations);  // a good best hypothesis stops early
  // A wrong prior (translation 30 deg off) loses to the samples: the same result as without.
  const Eigen::Vector3d wrong_t = Eigen::AngleAxisd(0.52, Eigen::Vector3d::UnitY()) * kT;
  const Eigen::Matrix3d wrong = fundamentalFromMotion(K, kR, wrong_t);
  const EpipolarFit with_wrong = estimateFundamental(noisy.p1, noisy.p2, options, &wrong);
  ASSERT_TRUE(with_wrong.ok()) << with_wrong.reason;
  EXPECT_FALSE(with_wrong.from_prior);
  EXPECT_LT(medianTrueError(with_wrong.F, noisy), 0.35);
  // A zero prior (no translation) is ignored.
  const Eigen::Matrix3d zero = Eigen::Matrix3d::Zero();
  const EpipolarFit with_zero = estimateFundamental(noisy.p1, noisy.p2, options, &zero);
  EXPECT_EQ(with_zero.F, plain.F);
  EXPECT_FALSE(with_zero.from_prior);
}

// The choice between two geometries on independent matches: the median decides while one
// median lies inside the band, the truncated score once more than half the matches are
// outliers to both (hand-made squared distances, px^2).
TEST(CompareOnMatches, TheMedianDecidesInsideTheBandTheTruncatedScoreBeyond) {
  // A: 40 % of the matches at 0.5 px, the rest spread over 5..20 px; B: all at 6 px. A's
  // median (9.4 px) is worse than B's, but under a 2 px truncation A scores 0.4 * 0.25 + 0.6 *
  // 4 = 2.5 px^2 against B's 4.
  std::vector<double> a, b;
  for (int i = 0; i < 100; ++i) {
    a.push_back(i < 40 ? 0.25 : 25.0 + 375.0 * (i - 40) / 59.0);
    b.push_back(36.0);
  }
  const EpipolarComparison median_only = compareOnMatches(a, b, 0.0);
  EXPECT_FALSE(median_only.truncated);
  EXPECT_TRUE(median_only.b_better);
  EXPECT_NEAR(median_only.median_b_px, 6.0, 1e-12);
  EXPECT_GT(median_only.median_a_px, 9.0);
  const EpipolarComparison truncated = compareOnMatches(a, b, 2.0);
  EXPECT_TRUE(truncated.truncated);
  EXPECT_FALSE(truncated.b_better);
  EXPECT_NEAR(truncated.score_a, 2.5, 1e-12);
  EXPECT_NEAR(truncated.score_b, 4.0, 1e-12);
  // A's median inside the band: the median decides even where the truncated score disagrees
  // (A: 60 % at 1 px, 40 % at 20 px, truncated 2.2 px^2; B: all at 1.1 px, 1.21 px^2).
  std::vector<double> c(100, 1.0), d(100, 1.21);
  for (int i = 60; i < 100; ++i) c[i] = 400.0;
  const EpipolarComparison inside = compareOnMatches(c, d, 2.0);
  EXPECT_FALSE(inside.truncated);
  EXPECT_FALSE(inside.b_better);
  // Ties keep A; a match at an epipole (+inf) counts as the truncation.
  EXPECT_FALSE(compareOnMatches(d, d, 2.0).b_better);
  std::vector<double> e = b;
  e[0] = std::numeric_limits<double>::infinity();
  EXPECT_NEAR(compareOnMatches(e, b, 2.0).score_a, 4.0, 1e-12);
  // Bad input.
  EXPECT_THROW(compareOnMatches({}, {}, 2.0), Error);
  EXPECT_THROW(compareOnMatches(a, c, std::nan("")), Error);
  EXPECT_THROW(compareOnMatches(a, std::vector<double>(99, 1.0), 2.0), Error);
}

}  // namespace
}  // namespace semantic_flow
