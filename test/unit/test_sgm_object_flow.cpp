#include <gtest/gtest.h>

#include <cmath>
#include <optional>
#include <random>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/rigid_motion.h"
#include "semantic_flow/sgm/object_flow.h"

namespace sf = semantic_flow;

namespace {

// A curved, textured object (the cylinder-like surface Z = d + a X^2 in object coordinates,
// which are camera 1's; not planar, which would make F undetermined) seen in two frames with
// known rigid motion. Features are a smooth random function of the surface point, so
// corresponding pixels have equal features and the true flow is known exactly.
struct PlaneScene {
  cv::Size size{192, 112};
  Eigen::Matrix3d K;
  sf::RigidMotion motion;
  // ~1 m of depth relief across the object, so F is well determined (every object ray hits:
  // 4 a d (x/f)^2 < 1 for |x/f| <= 0.31).
  double d = 6.0, a = 0.35;
  cv::Rect object{50, 30, 80, 50};
  int dim = 48;  // enough random channels that the texture has no repeats within the search range
  std::vector<Eigen::Vector3d> freq;  // per feature channel: (fx, fy, phase)

  explicit PlaneScene(const sf::RigidMotion& m) : motion(m) {
    K << 150, 0, 95.5, 0, 150, 55.5, 0, 0, 1;
    std::mt19937 rng(11);
    std::uniform_real_distribution<double> f(-20.0, 20.0), ph(0, 6.28);  // rad per metre
    for (int c = 0; c < dim; ++c) freq.emplace_back(f(rng), f(rng), ph(rng));
  }
  // First intersection of the line o + s v (object coordinates) with Z = d + a X^2.
  Eigen::Vector3d intersect(const Eigen::Vector3d& o, const Eigen::Vector3d& v) const {
    const double A = a * v.x() * v.x(), B = 2 * a * o.x() * v.x() - v.z(),
                 C = a * o.x() * o.x() + d - o.z();
    double s;
    if (std::abs(A) < 1e-12) {
      s = -C / B;
    } else {
      const double disc = std::sqrt(B * B - 4 * A * C);
      const double s1 = (-B - disc) / (2 * A), s2 = (-B + disc) / (2 * A);
      s = (s1 > 0 && (s1 < s2 || s2 <= 0)) ? s1 : s2;
    }
    return o + s * v;
  }
  // Surface point seen at pixel p of camera 1 (object coordinates = camera-1 coordinates).
  Eigen::Vector3d hit1(double x, double y) const {
    return intersect(Eigen::Vector3d::Zero(), K.inverse() * Eigen::Vector3d(x, y, 1));
  }
  // Object point seen at pixel p of camera 2: the camera-2 ray in object coordinates.
  Eigen::Vector3d hit2(double x, double y) const {
    const sf::RigidMotion back = motion.inverse();
    return intersect(back.t, back.R * (K.inverse() * Eigen::Vector3d(x, y, 1)));
  }
  void feature(const Eigen::Vector3d& X, float* out) const {
    for (int c = 0; c < dim; ++c)
      out[c] =
          static_cast<float>(std::sin(freq[c].x() * X.x() + freq[c].y() * X.y() + freq[c].z()));
  }
  sf::FeatureMap features(bool second) const {
    sf::FeatureMap f(size.width, size.height, dim);
    for (int y = 0; y < size.height; ++y)
      for (int x = 0; x < size.width; ++x) feature(second ? hit2(x, y) : hit1(x, y), f.at(x, y));
    return f;
  }
  cv::Vec2f trueFlow(int x, int y) const {
    const Eigen::Vector3d X2 = motion.apply(hit1(x, y));
    const Eigen::Vector3d p = K * X2;
    return cv::Vec2f(static_cast<float>(p.x() / p.z() - x), static_cast<float>(p.y() / p.z() - y));
  }
  cv::Mat mask() const {
    cv::Mat m = cv::Mat::zeros(size, CV_8U);
    m(object).setTo(255);
    return m;
  }
  // Confident matches: the true flow on every `step`-th pixel of the object, with a share of
  // gross outliers.
  sf::FlowField matches(int step, double outlier_share) const {
    sf::FlowField c(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
    std::mt19937 rng(5);
    std::uniform_real_distribution<double> u(0, 1), off(-20, 20);
    for (int y = object.y; y < object.br().y; y += step) {
      for (int x = object.x; x < object.br().x; x += step) {
        cv::Vec2f f = trueFlow(x, y);
        if (u(rng) < outlier_share)
          f += cv::Vec2f(static_cast<float>(off(rng)), static_cast<float>(off(rng)));
        c.flow.at<cv::Vec2f>(y, x) = f;
        c.valid.at<uchar>(y, x) = 255;
      }
    }
    return c;
  }
};

// Share (%) of the object's valid output pixels off by more than 3 px (KITTI's outlier
// distance), their mean end-point error, and the density.
void score(const PlaneScene& s, const sf::FlowField& out, double* fl, double* epe,
           double* density) {
  int valid = 0, bad = 0, total = 0;
  double sum = 0;
  for (int y = s.object.y; y < s.object.br().y; ++y) {
    for (int x = s.object.x; x < s.object.br().x; ++x) {
      ++total;
      if (!out.valid.at<uchar>(y, x)) continue;
      ++valid;
      const cv::Vec2f e = out.flow.at<cv::Vec2f>(y, x) - s.trueFlow(x, y);
      bad += cv::norm(e) > 3.0;
      sum += cv::norm(e);
    }
  }
  *fl = valid ? 100.0 * bad / valid : 100.0;
  *epe = valid ? sum / valid : 1e9;
  *density = 100.0 * valid / total;
}

void expectAccurate(const sf::RigidMotion& motion) {
  const PlaneScene s(motion);
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(s.features(false), s.features(true),
                                                        s.mask(), s.matches(3, 0.2), s.K, 7);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_EQ(r.instance_id, 7);
  double fl = 0, epe = 0, density = 0;
  score(s, r.flow, &fl, &epe, &density);
  EXPECT_LT(fl, 1.0) << r.status_text;  // > 3 px errors on surviving pixels
  EXPECT_LT(epe, 0.5) << r.status_text;
  EXPECT_GT(density, 60.0) << r.status_text;
  // The estimated F explains the true correspondences.
  double worst = 0, sum = 0;
  int n = 0;
  for (int y = s.object.y; y < s.object.br().y; y += 7) {
    for (int x = s.object.x; x < s.object.br().x; x += 7) {
      const cv::Vec2f f = s.trueFlow(x, y);
      const double e =
          sf::epipolarDistance(r.fit.F, Eigen::Vector2d(x, y), Eigen::Vector2d(x + f[0], y + f[1]));
      worst = std::max(worst, e);
      sum += e;
      ++n;
    }
  }
  EXPECT_LT(sum / n, 0.25);  // the goal: mean F error < 1 px
  EXPECT_LT(worst, 1.0);
}

}  // namespace

TEST(ObjectFlow, OncomingCarExpansion) {
  expectAccurate(sf::RigidMotion(sf::rotationY(0.02), Eigen::Vector3d(0.1, 0.0, -1.5)));
}

TEST(ObjectFlow, CarCrossingInFrontOfAStaticCamera) {
  // Motion parallel to the image plane: epipole at infinity, no vz-ratio exists.
  expectAccurate(sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(1.2, 0.0, 0.0)));
}

TEST(ObjectFlow, CarDrivingAwayWhileChangingLanesContracts) {
  expectAccurate(sf::RigidMotion(sf::rotationY(-0.03), Eigen::Vector3d(-1.6, 0.0, 1.5)));
}

TEST(ObjectFlow, TooFewConfidentMatchesFallsBackToTheNetworkMatches) {
  const PlaneScene s(sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.5, 0, 0)));
  const sf::FlowField few = s.matches(25, 0.0);  // a handful of matches
  const sf::ObjectFlowResult r =
      sf::estimateObjectFlow(s.features(false), s.features(true), s.mask(), few, s.K, 3);
  EXPECT_EQ(r.status, sf::ObjectFlowStatus::kFallback);
  EXPECT_EQ(r.fit.status, sf::FitStatus::TooFewMatches);
  EXPECT_EQ(cv::countNonZero(r.flow.valid), cv::countNonZero(few.valid));
}

// estimateObjectFlows: one result per scale rule, each with the one F fit. Without shrunk copies
// the rules cannot differ, so each result is estimateObjectFlow's; a fallback is every rule's,
// in buffers of its own.
TEST(ObjectFlow, SeveralScaleRulesShareOneFit) {
  const PlaneScene s(sf::RigidMotion(sf::rotationY(0.02), Eigen::Vector3d(0.1, 0.0, -1.5)));
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  const sf::FlowField m = s.matches(3, 0.2);
  const sf::ObjectFlowResult alone = sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 7);
  ASSERT_EQ(alone.status, sf::ObjectFlowStatus::kOk) << alone.status_text;
  const std::vector<sf::ObjectFlowResult> rules =
      sf::estimateObjectFlows(f1, f2, s.mask(), m, s.K, 7, {}, {}, {0.f, 2.f});
  ASSERT_EQ(rules.size(), 2u);
  for (const sf::ObjectFlowResult& r : rules) {
    EXPECT_EQ(r.status, alone.status);
    EXPECT_EQ(r.status_text, alone.status_text);
    EXPECT_EQ((r.fit.F - alone.fit.F).norm(), 0.0);
    EXPECT_EQ(cv::norm(r.flow.flow, alone.flow.flow, cv::NORM_INF), 0.0);
    EXPECT_EQ(cv::norm(r.flow.valid, alone.flow.valid, cv::NORM_INF), 0.0);
    EXPECT_EQ(cv::norm(r.kept_labels, alone.kept_labels, cv::NORM_INF), 0.0);
  }
  EXPECT_NE(rules[0].flow.flow.data, rules[1].flow.flow.data);

  const sf::FlowField few = s.matches(25, 0.0);
  const std::vector<sf::ObjectFlowResult> fallback =
      sf::estimateObjectFlows(f1, f2, s.mask(), few, s.K, 3, {}, {}, {0.f, 0.5f, 2.f});
  ASSERT_EQ(fallback.size(), 3u);
  for (const sf::ObjectFlowResult& r : fallback) {
    EXPECT_EQ(r.status, sf::ObjectFlowStatus::kFallback);
    EXPECT_EQ(cv::norm(r.flow.valid, fallback[0].flow.valid, cv::NORM_INF), 0.0);
  }
  EXPECT_NE(fallback[0].flow.valid.data, fallback[2].flow.valid.data);
  EXPECT_THROW(sf::estimateObjectFlows(f1, f2, s.mask(), m, s.K, 7, {}, {}, {}), sf::Error);
}

TEST(ObjectFlow, EmptyMaskAndBadSizes) {
  const PlaneScene s(sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.5, 0, 0)));
  const sf::FeatureMap f = s.features(false);
  const sf::FlowField m = s.matches(3, 0);
  EXPECT_EQ(sf::estimateObjectFlow(f, f, cv::Mat::zeros(s.size, CV_8U), m, s.K, 1).status,
            sf::ObjectFlowStatus::kEmpty);
  EXPECT_THROW(sf::estimateObjectFlow(f, f, cv::Mat::zeros(10, 10, CV_8U), m, s.K, 1), sf::Error);
}

TEST(ObjectFlow, APlanarObjectIsRescuedByTheEssentialMatrixWhenCalibrated) {
  // One flat side of a car: every match obeys a homography, so the 8-point F is undetermined
  // (Degenerate) and the object would fall back; Nister's 5-point E is not degenerate on a
  // plane, and with calibrated intrinsics its lines carry the true matches.
  PlaneScene s(sf::RigidMotion(sf::rotationY(0.02), Eigen::Vector3d(0.6, 0.0, -1.2)));
  s.a = 0.0;  // the plane Z = d
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  const sf::FlowField m = s.matches(3, 0.2);
  // Uncalibrated and without the assumed-intrinsics E: the degenerate F falls back.
  sf::ObjectFlowOptions calibrated_only;
  calibrated_only.essential_with_assumed_intrinsics = false;
  const sf::ObjectFlowResult guessed =
      sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 2, calibrated_only);
  EXPECT_EQ(guessed.status, sf::ObjectFlowStatus::kFallback) << guessed.status_text;
  EXPECT_EQ(guessed.fit.status, sf::FitStatus::Degenerate) << guessed.status_text;
  // Uncalibrated with it (the default): E with the K handed in (here the right one) rescues it.
  const sf::ObjectFlowResult assumed = sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 2);
  EXPECT_EQ(assumed.status, sf::ObjectFlowStatus::kOk) << assumed.status_text;
  EXPECT_TRUE(assumed.essential_F) << assumed.status_text;
  sf::ObjectFlowInputs in;
  in.intrinsics_known = true;
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 2, {}, in);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_TRUE(r.essential_F) << r.status_text;
  double fl = 0, epe = 0, density = 0;
  score(s, r.flow, &fl, &epe, &density);
  EXPECT_LT(fl, 1.0) << r.status_text;
  EXPECT_LT(epe, 0.5) << r.status_text;
  EXPECT_GT(density, 60.0) << r.status_text;
  sf::ObjectFlowOptions off;
  off.essential_hypothesis = false;
  EXPECT_EQ(sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 2, off, in).status,
            sf::ObjectFlowStatus::kFallback);
}

TEST(ObjectFlow, TooFewMatchesForAFitStillConfirmTheBackgroundF) {
  // A parked car moves with the background: the background's F is its F, and a dozen matches
  // (too few to fit F themselves) suffice to check it.
  const sf::RigidMotion motion(sf::rotationY(0.01), Eigen::Vector3d(0.05, 0.0, -1.0));
  const PlaneScene s(motion);
  const sf::FlowField few = s.matches(20, 0.0);
  ASSERT_LT(cv::countNonZero(few.valid), sf::FundamentalOptions().min_matches);
  sf::ObjectFlowInputs in;
  in.background_F = sf::fundamentalFromMotion(s.K, motion);
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(f1, f2, s.mask(), few, s.K, 4, {}, in);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_TRUE(r.background_F);
  double fl = 0, epe = 0, density = 0;
  score(s, r.flow, &fl, &epe, &density);
  EXPECT_LT(fl, 1.0) << r.status_text;
  EXPECT_GT(density, 60.0) << r.status_text;
  // Without the background's F the same object falls back.
  EXPECT_EQ(sf::estimateObjectFlow(f1, f2, s.mask(), few, s.K, 4).status,
            sf::ObjectFlowStatus::kFallback);
  // With the hypothesis switched off too.
  sf::ObjectFlowOptions off;
  off.background_hypothesis = false;
  EXPECT_EQ(sf::estimateObjectFlow(f1, f2, s.mask(), few, s.K, 4, off, in).status,
            sf::ObjectFlowStatus::kFallback);
}

TEST(ObjectFlow, AMovingObjectKeepsItsOwnF) {
  // The background's F (forward ego motion) does not explain a car crossing the road.
  const sf::RigidMotion motion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(1.2, 0.0, 0.0));
  const PlaneScene s(motion);
  sf::ObjectFlowInputs in;
  in.background_F = sf::fundamentalFromMotion(
      s.K, sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.0, 0.0, -1.0)));
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(
      s.features(false), s.features(true), s.mask(), s.matches(3, 0.2), s.K, 5, {}, in);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_FALSE(r.background_F) << r.status_text;
}

TEST(ObjectFlow, BackgroundFNeedsFewerInliersThanAFreeFit) {
  // 65 % of the matches are gross outliers: too many for a free F (it needs half of them as
  // inliers), not for the background's F, whose inliers are significant at 25 %.
  const sf::RigidMotion motion(sf::rotationY(0.01), Eigen::Vector3d(0.05, 0.0, -1.0));
  const PlaneScene s(motion);
  const sf::FlowField noisy = s.matches(3, 0.65);
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  const sf::ObjectFlowResult own = sf::estimateObjectFlow(f1, f2, s.mask(), noisy, s.K, 6);
  EXPECT_EQ(own.status, sf::ObjectFlowStatus::kFallback) << own.status_text;
  sf::ObjectFlowInputs in;
  in.background_F = sf::fundamentalFromMotion(s.K, motion);
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(f1, f2, s.mask(), noisy, s.K, 6, {}, in);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_TRUE(r.background_F);
  double fl = 0, epe = 0, density = 0;
  score(s, r.flow, &fl, &epe, &density);
  EXPECT_LT(fl, 1.0) << r.status_text;
}

TEST(ObjectFlow, ABackgroundFShortOfItsInlierShareStillBeatsTheNetworkMatches) {
  // 85 % gross outliers: neither a free F nor the background's F at its 25 % inlier share passes,
  // yet the background's lines carry this parked car (background_last_resort); the paper's
  // fallback (the option off) keeps the matches, most of them wrong.
  const sf::RigidMotion motion(sf::rotationY(0.01), Eigen::Vector3d(0.05, 0.0, -1.0));
  const PlaneScene s(motion);
  const sf::FlowField noisy = s.matches(3, 0.85);
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  sf::ObjectFlowInputs in;
  in.background_F = sf::fundamentalFromMotion(s.K, motion);
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(f1, f2, s.mask(), noisy, s.K, 6, {}, in);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_TRUE(r.background_F);
  EXPECT_TRUE(r.last_resort_background);
  EXPECT_EQ(r.fit.status, sf::FitStatus::BadFit) << r.status_text;
  EXPECT_LT(r.fit.num_inliers, 0.25 * r.fit.num_matches) << r.status_text;
  EXPECT_NE(r.status_text.find("last resort"), std::string::npos) << r.status_text;
  double fl = 0, epe = 0, density = 0;
  score(s, r.flow, &fl, &epe, &density);
  EXPECT_LT(fl, 1.0) << r.status_text;
  EXPECT_GT(density, 60.0) << r.status_text;
  sf::ObjectFlowOptions paper;
  paper.background_last_resort = false;
  const sf::ObjectFlowResult fb =
      sf::estimateObjectFlow(f1, f2, s.mask(), noisy, s.K, 6, paper, in);
  EXPECT_EQ(fb.status, sf::ObjectFlowStatus::kFallback) << fb.status_text;
  score(s, fb.flow, &fl, &epe, &density);
  EXPECT_GT(fl, 50.0) << fb.status_text;
  // Without enough inliers under the background's F either (a handful of matches): the
  // fallback stays.
  const sf::ObjectFlowResult few =
      sf::estimateObjectFlow(f1, f2, s.mask(), s.matches(25, 0.85), s.K, 6, {}, in);
  EXPECT_EQ(few.status, sf::ObjectFlowStatus::kFallback) << few.status_text;
}

namespace {

// n random points 8-30 m ahead seen before and after `motion` (KITTI-like K, 1242 x 375), 0.4 px
// of noise, a share of the matches replaced by random image-2 points.
void rigidMatches(const sf::RigidMotion& motion, int n, double outliers, unsigned seed,
                  std::vector<cv::Point2f>* p1, std::vector<cv::Point2f>* p2) {
  Eigen::Matrix3d K;
  K << 721.5, 0, 609.6, 0, 721.5, 172.9, 0, 0, 1;
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> X(-8, 8), Y(-2, 1.5), Z(8, 30), u(0, 1242), v(0, 375),
      unit(0, 1);
  std::normal_distribution<double> noise(0, 0.4);
  while (static_cast<int>(p1->size()) < n) {
    const Eigen::Vector3d P(X(rng), Y(rng), Z(rng));
    const Eigen::Vector3d a = K * P, b = K * motion.apply(P);
    const bool out = unit(rng) < outliers;
    const double ou = u(rng), ov = v(rng);
    p1->emplace_back(static_cast<float>(a.x() / a.z() + noise(rng)),
                     static_cast<float>(a.y() / a.z() + noise(rng)));
    p2->emplace_back(static_cast<float>(out ? ou : b.x() / b.z() + noise(rng)),
                     static_cast<float>(out ? ov : b.y() / b.z() + noise(rng)));
  }
}

}  // namespace

// Cross-validated choice between the object's own F and the background's: the true model wins
// on held-out matches although a free fit always matches its own data at least as well.
TEST(ObjectFlow, HeldOutMatchesPreferTheTrueHypothesis) {
  Eigen::Matrix3d K;
  K << 721.5, 0, 609.6, 0, 721.5, 172.9, 0, 0, 1;
  const sf::RigidMotion ego(sf::rotationY(0.01), Eigen::Vector3d(0.02, 0.0, 1.0));
  const Eigen::Matrix3d background_F = sf::fundamentalFromMotion(K, ego);
  const sf::FundamentalOptions fo;
  // A parked car: its matches follow the ego motion (30 % gross outliers).
  std::vector<cv::Point2f> a, b;
  rigidMatches(ego, 1200, 0.3, 1, &a, &b);
  EXPECT_TRUE(sf::heldOutPrefersBackground(background_F, a, b, fo));
  // A car crossing the road: its own F explains the held-out matches, the background's cannot.
  std::vector<cv::Point2f> c, d;
  rigidMatches(sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.8, 0.0, 0.3)), 1200,
               0.3, 2, &c, &d);
  EXPECT_FALSE(sf::heldOutPrefersBackground(background_F, c, d, fo));
  // Too few matches for a fit on half of them: the own F is marginal, the background's F wins.
  std::vector<cv::Point2f> e, f;
  rigidMatches(sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.8, 0.0, 0.3)),
               fo.min_matches + 4, 0.0, 3, &e, &f);
  EXPECT_TRUE(sf::heldOutPrefersBackground(background_F, e, f, fo));
  // The pipeline's margin lets the background's F lose a quarter of the held-out matches; under
  // it the crossing car loses nearly all its inliers (70 % of the matches), so that choice
  // stands, with 30 % gross outliers costing both hypotheses alike. A margin of one match each
  // would take any F.
  const sf::ObjectFlowOptions defaults;
  EXPECT_FALSE(sf::heldOutPrefersBackground(background_F, c, d, fo, defaults.held_out_margin));
  EXPECT_TRUE(sf::heldOutPrefersBackground(background_F, a, b, fo, defaults.held_out_margin));
  EXPECT_TRUE(sf::heldOutPrefersBackground(background_F, c, d, fo, 1.0));
}

// The background's F is an estimate: a little off on a parked car (here its epipole by ~6 px,
// 0.32 px on the car), the car's own F fits the held-out matches a little better. With
// no margin the own F is taken; the pipeline's margin keeps the background's, which is right.
TEST(ObjectFlow, HeldOutMarginKeepsASlightlyOffBackgroundFForAParkedCar) {
  Eigen::Matrix3d K;
  K << 721.5, 0, 609.6, 0, 721.5, 172.9, 0, 0, 1;
  const sf::RigidMotion ego(sf::rotationY(0.01), Eigen::Vector3d(0.02, 0.0, 1.0));
  const sf::RigidMotion estimate(sf::rotationY(0.01), Eigen::Vector3d(0.02, 0.008, 1.0));
  const Eigen::Matrix3d background_F = sf::fundamentalFromMotion(K, estimate);
  const sf::FundamentalOptions fo;
  std::vector<cv::Point2f> a, b;
  rigidMatches(ego, 1200, 0.2, 4, &a, &b);
  // How far the estimate's lines are off: noise-free points spread over the scene's depths.
  double off = 0;
  for (int i = 0; i < 100; ++i) {
    const Eigen::Vector3d P(-6 + 0.12 * i, 1.0 - 0.02 * i, 10 + 0.15 * i);
    const Eigen::Vector3d x1 = K * P, x2 = K * ego.apply(P);
    const Eigen::Vector3d line = background_F * (x1 / x1.z());
    off += std::abs(line.dot(x2 / x2.z())) / line.head<2>().norm() / 100;
  }
  EXPECT_GT(off, 0.2);
  EXPECT_LT(off, 0.8);
  EXPECT_FALSE(sf::heldOutPrefersBackground(background_F, a, b, fo, 0.0));
  EXPECT_TRUE(sf::heldOutPrefersBackground(background_F, a, b, fo,
                                           sf::ObjectFlowOptions().held_out_margin));
}

namespace {

// A face of a van parked ahead on the left, seen before and after the camera moved 1 m forward
// (the background's motion). Its side: the plane X = -1.5 m from 4 to 14 m ahead; its back: the
// plane Z = 8 m from X = -3.5 to -1 m; both from 0.6 m above to 1.4 m below the camera.
// Features as in PlaneScene, of the surface point; in a panel in the middle of the face (Z from
// 7 to 11 m on the side, X from -2.8 to -1.7 m on the back) their contrast is `weak` (a panel
// without texture).
struct VanSide {
  cv::Size size{192, 112};
  Eigen::Matrix3d K;
  sf::RigidMotion motion{Eigen::Matrix3d::Identity(), Eigen::Vector3d(0, 0, -1)};
  bool back = false;                                                       // the side, or the back
  double x0 = -1.5, y_top = -0.6, y_bottom = 1.4, z_near = 4, z_far = 14;  // the side
  double z0 = 8, x_left = -3.5, x_right = -1.0;                            // the back
  double weak = 0.05;
  int dim = 48;
  std::vector<Eigen::Vector3d> freq;

  explicit VanSide(bool back_face = false) : back(back_face) {
    K << 150, 0, 95.5, 0, 150, 55.5, 0, 0, 1;
    std::mt19937 rng(12);
    std::uniform_real_distribution<double> f(-20.0, 20.0), ph(0, 6.28);
    for (int c = 0; c < dim; ++c) freq.emplace_back(f(rng), f(rng), ph(rng));
  }
  // The side's point (camera-1 coordinates) on the ray from `o` along `v`, if it hits the side.
  std::optional<Eigen::Vector3d> hit(const Eigen::Vector3d& o, const Eigen::Vector3d& v) const {
    if (back) {
      const Eigen::Vector3d P = o + (z0 - o.z()) / v.z() * v;
      if (P.y() < y_top || P.y() > y_bottom || P.x() < x_left || P.x() > x_right) return {};
      return P;
    }
    if (!(v.x() < 0)) return std::nullopt;
    const Eigen::Vector3d P = o + (x0 - o.x()) / v.x() * v;
    if (P.y() < y_top || P.y() > y_bottom || P.z() < z_near || P.z() > z_far) return std::nullopt;
    return P;
  }
  // The coordinate across the face and whether a point is on its weak panel.
  double along(const Eigen::Vector3d& P) const { return back ? P.x() : P.z(); }
  bool weakPanel(const Eigen::Vector3d& P) const {
    return back ? P.x() > -2.8 && P.x() < -1.7 : P.z() > 7 && P.z() < 11;
  }
  std::optional<Eigen::Vector3d> hit1(int x, int y) const {
    return hit(Eigen::Vector3d::Zero(), K.inverse() * Eigen::Vector3d(x, y, 1));
  }
  sf::FeatureMap features(bool second) const {
    sf::FeatureMap f(size.width, size.height, dim);
    const sf::RigidMotion back = motion.inverse();
    for (int y = 0; y < size.height; ++y) {
      for (int x = 0; x < size.width; ++x) {
        const Eigen::Vector3d r = K.inverse() * Eigen::Vector3d(x, y, 1);
        const auto P = second ? hit(back.t, back.R * r) : hit(Eigen::Vector3d::Zero(), r);
        // Off the side: a texture of the pixel (the street behind, which moves otherwise).
        const double a = P ? P->y() : 0.37 * x, b = P ? along(*P) : 0.23 * y + (second ? 5 : 0);
        const double contrast = P && weakPanel(*P) ? weak : 1.0;
        for (int c = 0; c < dim; ++c)
          f.at(x, y)[c] = static_cast<float>(
              contrast * std::sin(freq[c].x() * a + freq[c].y() * b + freq[c].z()));
      }
    }
    return f;
  }
  cv::Vec2f trueFlow(const Eigen::Vector3d& P, int x, int y) const {
    const Eigen::Vector3d p = K * motion.apply(P);
    return cv::Vec2f(static_cast<float>(p.x() / p.z() - x), static_cast<float>(p.y() / p.z() - y));
  }
  cv::Mat mask() const {
    cv::Mat m = cv::Mat::zeros(size, CV_8U);
    for (int y = 0; y < size.height; ++y)
      for (int x = 0; x < size.width; ++x)
        if (hit1(x, y)) m.at<uchar>(y, x) = 255;
    return m;
  }
  // Confident matches on the textured parts: the true flow on every third pixel, 10 % gross
  // outliers.
  sf::FlowField matches() const {
    sf::FlowField c(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
    std::mt19937 rng(6);
    std::uniform_real_distribution<double> u(0, 1), off(-15, 15);
    for (int y = 0; y < size.height; y += 3) {
      for (int x = 0; x < size.width; x += 3) {
        const auto P = hit1(x, y);
        if (!P || weakPanel(*P)) continue;
        cv::Vec2f f = trueFlow(*P, x, y);
        if (u(rng) < 0.1)
          f += cv::Vec2f(static_cast<float>(off(rng)), static_cast<float>(off(rng)));
        c.flow.at<cv::Vec2f>(y, x) = f;
        c.valid.at<uchar>(y, x) = 255;
      }
    }
    return c;
  }
  // Over the weak panel's pixels: the share (%) with a flow within 1 px of the truth, and the
  // share (%) of the ones with a flow that are off by more than 3 px.
  void scorePanel(const sf::FlowField& out, double* right, double* wrong) const {
    int n = 0, good = 0, valid = 0, bad = 0;
    for (int y = 0; y < size.height; ++y) {
      for (int x = 0; x < size.width; ++x) {
        const auto P = hit1(x, y);
        if (!P || !weakPanel(*P)) continue;
        ++n;
        if (!out.valid.at<uchar>(y, x)) continue;
        ++valid;
        const double e = cv::norm(out.flow.at<cv::Vec2f>(y, x) - trueFlow(*P, x, y));
        good += e <= 1.0;
        bad += e > 3.0;
      }
    }
    *right = n ? 100.0 * good / n : 0;
    *wrong = valid ? 100.0 * bad / valid : 0;
  }
};

}  // namespace

// The side of a parked van is a plane that contains the translation: its disparity grows from
// 1 px at its far end to 19 px at its near end, and so does g = omega / (1 - omega), but the
// wall-normalised label is one value all along it. Across a panel without texture SGM's
// smoothness then carries the right label in from both ends, where delta-scaled labels carry
// two different ones; with both label families SGM takes the walls' one.
TEST(ObjectFlow, WallNormalisedLabelsCarryTheSideOfAParkedVanAcrossATexturelessPanel) {
  const VanSide s;
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  const sf::FlowField m = s.matches();
  sf::ObjectFlowInputs in;
  in.background_F = sf::fundamentalFromMotion(s.K, s.motion);
  in.intrinsics_known = true;
  sf::ObjectFlowOptions wall_options, delta_options;
  wall_options.label_frame = sf::ObjectLabelFrame::kWalls;
  delta_options.label_frame = sf::ObjectLabelFrame::kDelta;
  const sf::ObjectFlowResult walls =
      sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 3, wall_options, in);
  const sf::ObjectFlowResult scaled =
      sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 3, delta_options, in);
  ASSERT_EQ(walls.status, sf::ObjectFlowStatus::kOk) << walls.status_text;
  ASSERT_EQ(scaled.status, sf::ObjectFlowStatus::kOk) << scaled.status_text;
  EXPECT_TRUE(walls.background_F) << walls.status_text;
  EXPECT_NE(walls.status_text.find("wall-normalised"), std::string::npos) << walls.status_text;
  double right_w = 0, wrong_w = 0, right_s = 0, wrong_s = 0;
  s.scorePanel(walls.flow, &right_w, &wrong_w);
  s.scorePanel(scaled.flow, &right_s, &wrong_s);
  // Measured: 100 % right and none wrong, against 53.7 % right (the rest left to the
  // interpolation by the left-right check).
  EXPECT_GT(right_w, 90.0) << walls.status_text;
  EXPECT_LT(wrong_w, 1.0) << walls.status_text;
  EXPECT_LT(right_s, 75.0) << scaled.status_text;
  EXPECT_GT(right_w, right_s + 20.0);
  // Both label families (the default): SGM picks the walls' family along the side.
  ASSERT_EQ(sf::ObjectFlowOptions().label_frame, sf::ObjectLabelFrame::kBoth);
  const sf::ObjectFlowResult both = sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 3, {}, in);
  ASSERT_EQ(both.status, sf::ObjectFlowStatus::kOk) << both.status_text;
  EXPECT_NE(both.status_text.find("delta-scaled + wall-normalised"), std::string::npos)
      << both.status_text;
  double right_b = 0, wrong_b = 0;
  s.scorePanel(both.flow, &right_b, &wrong_b);
  EXPECT_GT(right_b, 90.0) << both.status_text;  // measured: 100 %, none wrong
  EXPECT_LT(wrong_b, 1.0) << both.status_text;
}

// A car ahead on both sides of the vertical through its epipole shows its back: with
// wall labels it keeps the delta-scaled labels (and the accuracy of OncomingCarExpansion).
TEST(ObjectFlow, AnObjectAcrossItsEpipoleKeepsDeltaScaledLabels) {
  const PlaneScene s(sf::RigidMotion(sf::rotationY(0.02), Eigen::Vector3d(0.1, 0.0, -1.5)));
  sf::ObjectFlowOptions wall_options;
  wall_options.label_frame = sf::ObjectLabelFrame::kWalls;
  const sf::ObjectFlowResult r = sf::estimateObjectFlow(
      s.features(false), s.features(true), s.mask(), s.matches(3, 0.2), s.K, 7, wall_options);
  ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
  EXPECT_NE(r.status_text.find("delta-scaled"), std::string::npos) << r.status_text;
  EXPECT_TRUE(r.delta.empty());
}

// The van's back instead: a surface at constant depth, one delta-scaled label across the panel,
// where the wall labels change along it. Both families: SGM takes the delta-scaled one.
TEST(ObjectFlow, BothLabelFamiliesCarryTheBackOfAParkedVanAcrossATexturelessPanel) {
  const VanSide s(true);
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  const sf::FlowField m = s.matches();
  sf::ObjectFlowInputs in;
  in.background_F = sf::fundamentalFromMotion(s.K, s.motion);
  in.intrinsics_known = true;
  double right[3] = {0, 0, 0}, wrong[3] = {0, 0, 0};
  const sf::ObjectLabelFrame frames[3] = {
      sf::ObjectLabelFrame::kDelta, sf::ObjectLabelFrame::kWalls, sf::ObjectLabelFrame::kBoth};
  for (int i = 0; i < 3; ++i) {
    sf::ObjectFlowOptions o;
    o.label_frame = frames[i];
    const sf::ObjectFlowResult r = sf::estimateObjectFlow(f1, f2, s.mask(), m, s.K, 3, o, in);
    ASSERT_EQ(r.status, sf::ObjectFlowStatus::kOk) << r.status_text;
    s.scorePanel(r.flow, &right[i], &wrong[i]);
    EXPECT_LT(wrong[i], 1.0) << r.status_text;
  }
  // Measured: 100 % (delta-scaled), 65.8 % (walls), 100 % (both) of the panel within 1 px.
  EXPECT_GT(right[0], 90.0);
  EXPECT_LT(right[1], 80.0);
  EXPECT_GT(right[2], 90.0);
}
