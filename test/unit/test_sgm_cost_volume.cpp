// Tests of the epipolar cost volume's scale-adaptive scores: image B is image A magnified (or
// shrunk) by 1.3 about the epipole, and only the shrunk copy's features resemble A's, so the
// right labels win exactly when the cost volume reads the level that undoes the scale change.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <random>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/sgm/bidirectional_sgm.h"
#include "semantic_flow/sgm/epipolar_cost_volume.h"
#include "semantic_flow/sgm/sgm_kernel.h"

namespace semantic_flow {
namespace {

constexpr double kScale = 1.3;

// A smooth random texture of `dim` channels: (sin, cos) pairs of plane waves of random
// direction and phase, so that the dot product of two features is the sum of the cosines of
// their phase differences -- largest, for every pixel alike, where the points coincide.
struct Texture {
  std::vector<Eigen::Vector3d> waves;  // (fx, fy, phase) per channel pair, rad per pixel
  Texture(int dim, unsigned seed) {
    std::mt19937 rng(seed);
    std::uniform_real_distribution<double> f(-0.5, 0.5), ph(0, 6.28);
    for (int c = 0; c < dim / 2; ++c) waves.emplace_back(f(rng), f(rng), ph(rng));
  }
  void at(const Eigen::Vector2d& p, float* out) const {
    for (size_t c = 0; c < waves.size(); ++c) {
      const double phase = waves[c].x() * p.x() + waves[c].y() * p.y() + waves[c].z();
      out[2 * c] = static_cast<float>(std::sin(phase) / 6.0);
      out[2 * c + 1] = static_cast<float>(std::cos(phase) / 6.0);
    }
  }
};

struct Scene {
  cv::Size size{160, 100};
  Eigen::Matrix3d K;
  Eigen::Vector2d o;  // the epipole (principal point: translation along the optical axis)
  int dim = 48;
  Scene() {
    K << 150, 0, 79.5, 0, 150, 49.5, 0, 0, 1;
    o = Eigen::Vector2d(K(0, 2), K(1, 2));
  }
  // Features of the whole map from `tex` at the points `map(p)` (p in full-size pixels).
  template <class Map>
  FeatureMap features(const Texture& tex, Map map) const {
    FeatureMap f(size.width, size.height, dim);
    for (int y = 0; y < size.height; ++y)
      for (int x = 0; x < size.width; ++x) tex.at(map(Eigen::Vector2d(x, y)), f.at(x, y));
    return f;
  }
  // A copy shrunk by `scale`: level pixel (xl, yl) shows full-size point ((xl + 0.5) w / wl - 0.5,
  // ...), and its feature is `tex` at `map` of that point.
  template <class Map>
  FeatureMap shrunk(const Texture& tex, Map map, double scale = kScale) const {
    const int wl = static_cast<int>(std::lround(size.width / scale));
    const int hl = static_cast<int>(std::lround(size.height / scale));
    FeatureMap f(wl, hl, dim);
    for (int y = 0; y < hl; ++y)
      for (int x = 0; x < wl; ++x) {
        const Eigen::Vector2d full((x + 0.5) * size.width / wl - 0.5,
                                   (y + 0.5) * size.height / hl - 0.5);
        tex.at(map(full), f.at(x, y));
      }
    return f;
  }
  // Two unrelated textures, unwarped, and shrunk copies of them: for the tests that compare
  // several scale rules' volumes with the volume each builds alone (no true match needed).
  struct Unrelated {
    Texture a, b;
    FeatureMap fa, fb;
  };
  Unrelated unrelated(unsigned seed_a, unsigned seed_b) const {
    Unrelated u{Texture(dim, seed_a), Texture(dim, seed_b), {}, {}};
    u.fa = features(u.a, identity);
    u.fb = features(u.b, identity);
    return u;
  }
  FeatureMap shrunk(const Texture& tex, double scale) const { return shrunk(tex, identity, scale); }
  static Eigen::Vector2d identity(const Eigen::Vector2d& p) { return p; }
  cv::Mat mask() const {
    cv::Mat m = cv::Mat::zeros(size, CV_8U);
    m(cv::Rect(45, 28, 70, 44)).setTo(255);
    // Away from the epipole the expansion of a label changes quickly enough to be resolved.
    cv::circle(m, cv::Point(80, 50), 8, cv::Scalar(0), cv::FILLED);
    return m;
  }
};

// Share (%) of the search's pixels whose winner-take-all disparity is within 1.5 px of `truth`
// (integer labels, and bilinear sampling of the shrunk copy shortens features between its grid
// points, which pulls winners towards them).
double shareRight(const CostVolume& costs, const EpipolarSearch& s, double truth_factor,
                  const Eigen::Vector2d& o) {
  SgmParams wta;
  wta.subpixel = false;
  const SgmResult r = selectWinners(rawCostsAsVolume(costs), s.mask, wta);
  int n = 0, right = 0;
  for (int y = 0; y < s.roi.height; ++y)
    for (int x = 0; x < s.roi.width; ++x) {
      if (!s.mask.at<uchar>(y, x)) continue;
      ++n;
      const double truth = truth_factor * (Eigen::Vector2d(x + s.roi.x, y + s.roi.y) - o).norm();
      const float l = r.subpixel.at<float>(y, x);
      right += l >= 0 && std::abs(s.disparity(x, y, l) - truth) <= 1.5;
    }
  return 100.0 * right / std::max(n, 1);
}

EpipolarSearch search(const Scene& sc, double tz, float lo, float hi) {
  const Eigen::Matrix3d F =
      fundamentalFromMotion(sc.K, Eigen::Matrix3d::Identity(), Eigen::Vector3d(0, 0, tz));
  const cv::Mat m = sc.mask();
  const EpipolarLineField field(F, sc.size, sc.K, m);
  const cv::Rect roi = cv::boundingRect(m);
  std::vector<float> steps;
  for (float d = lo; d <= hi; d += 1.f) steps.push_back(d);
  EpipolarSearch s = makeEpipolarSearch(field, roi, m(roi), steps, false);
  EXPECT_TRUE(s.has_epipole);
  return s;
}

// How far two cost volumes of one search are apart, over the search's pixels and all labels.
struct CostDifference {
  int worst = 0;     // largest |a - b|
  int differ = 0;    // entries with a != b
  int compared = 0;  // entries compared
};
CostDifference compareCosts(const CostVolume& a, const CostVolume& b, const EpipolarSearch& s) {
  CostDifference r;
  for (int y = 0; y < s.roi.height; ++y)
    for (int x = 0; x < s.roi.width; ++x) {
      if (!s.mask.at<uchar>(y, x)) continue;
      for (int k = 0; k < s.labels(); ++k) {
        const int d = std::abs(a.at(y, x)[k] - b.at(y, x)[k]);
        r.worst = std::max(r.worst, d);
        r.differ += d > 0;
        ++r.compared;
      }
    }
  return r;
}

}  // namespace

TEST(EpipolarCostVolume, ExpansionReadsTheShrunkCopyOfImageB) {
  const Scene sc;
  const Texture a(sc.dim, 1), unrelated(sc.dim, 2);
  // Image B is image A magnified by kScale about o: B's point X shows A's o + (X - o) / kScale.
  const auto b_to_a = [&](const Eigen::Vector2d& X) -> Eigen::Vector2d {
    return sc.o + (X - sc.o) / kScale;
  };
  const FeatureMap fa = sc.features(a, [](const Eigen::Vector2d& p) { return p; });
  // B's full-size features come from another texture (the magnified patches no longer look
  // alike); only the shrunk copy shows A's texture.
  const FeatureMap fb = sc.features(unrelated, [](const Eigen::Vector2d& p) { return p; });
  const FeatureMap fb_small = sc.shrunk(a, b_to_a);
  const EpipolarSearch s = search(sc, -1.0, 0.f, 20.f);  // towards the scene: expansion
  // The label at pixel p of disparity d magnifies by (|p - o| + d) / |p - o|.
  const cv::Point p(s.roi.x + 5, s.roi.y + 5);
  const double r = (Eigen::Vector2d(p.x, p.y) - sc.o).norm();
  EXPECT_NEAR(s.expansion(5, 5, 10.f), (r + 10.0) / r, 0.02);
  EpipolarCostOptions o;
  o.aggregation_iterations = 0;
  // The texture's true match scores only ~0.7 above a wrong one; 32 cost units per score unit
  // (not the default 8) keep the winner-take-all choice from drowning in integer rounding.
  o.cost_per_score = 32.f;
  const double with = shareRight(buildEpipolarCostVolume(fa, fb, s, o, {}, {{kScale, &fb_small}}),
                                 s, kScale - 1.0, sc.o);
  const double without = shareRight(buildEpipolarCostVolume(fa, fb, s, o), s, kScale - 1.0, sc.o);
  EXPECT_GT(with, 95.0);
  EXPECT_LT(without, 30.0);
}

// alternative_level_exponent a: a label also reads the copy nearest to e^a. Image B is image A
// magnified by kScale, but here the copy at kScale shows an unrelated texture and only the one
// at kScale^2 shows A's: the right labels (e = kScale) win with a = 2 and not with a = 0.
TEST(EpipolarCostVolume, AlternativeExponentAlsoReadsTheCopyNearestToEToThePowerA) {
  const Scene sc;
  const Texture a(sc.dim, 1), unrelated(sc.dim, 2);
  const auto b_to_a = [&](const Eigen::Vector2d& X) -> Eigen::Vector2d {
    return sc.o + (X - sc.o) / kScale;
  };
  const auto same = [](const Eigen::Vector2d& p) { return p; };
  const FeatureMap fa = sc.features(a, same);
  const FeatureMap fb = sc.features(unrelated, same);
  const FeatureMap near_copy = sc.shrunk(unrelated, same);
  const FeatureMap far_copy = sc.shrunk(a, b_to_a, kScale * kScale);
  const std::vector<ScaledFeatures> lb = {{kScale, &near_copy}, {kScale * kScale, &far_copy}};
  const EpipolarSearch s = search(sc, -1.0, 0.f, 20.f);
  EpipolarCostOptions o;
  o.aggregation_iterations = 0;
  o.cost_per_score = 32.f;  // as above
  const double nearest_only =
      shareRight(buildEpipolarCostVolume(fa, fb, s, o, {}, lb), s, kScale - 1.0, sc.o);
  o.alternative_level_exponent = 2.f;
  const double with_alternative =
      shareRight(buildEpipolarCostVolume(fa, fb, s, o, {}, lb), s, kScale - 1.0, sc.o);
  EXPECT_LT(nearest_only, 30.0);
  EXPECT_GT(with_alternative, 95.0);
  // The fp32 path agrees.
  o.int8 = false;
  EXPECT_GT(shareRight(buildEpipolarCostVolume(fa, fb, s, o, {}, lb), s, kScale - 1.0, sc.o), 95.0);
  o.alternative_level_exponent = -1.f;
  EXPECT_THROW(buildEpipolarCostVolume(fa, fb, s, o, {}, lb), Error);
}

// Several rules at once: each volume is the one its rule builds alone, in both paths, with
// copies of both images (expansion and contraction labels) and without any (one volume for all).
TEST(EpipolarCostVolume, SeveralRulesGiveEachRulesOwnVolume) {
  const Scene sc;
  const Scene::Unrelated u = sc.unrelated(5, 6);
  const FeatureMap &fa = u.fa, &fb = u.fb;
  const FeatureMap a1 = sc.shrunk(u.a, 1.15), b1 = sc.shrunk(u.b, 1.15);
  const FeatureMap b2 = sc.shrunk(u.b, 1.32), b3 = sc.shrunk(u.b, 1.52);
  const std::vector<ScaledFeatures> la = {{1.15, &a1}};
  const std::vector<ScaledFeatures> lb = {{1.15, &b1}, {1.32, &b2}, {1.52, &b3}};
  const EpipolarSearch s = search(sc, -1.0, -12.f, 30.f);  // contraction and expansion labels
  const std::vector<float> rules = {0.f, 0.5f, 2.f, 2.f};
  for (const bool int8 : {true, false}) {
    EpipolarCostOptions o;
    o.int8 = int8;
    for (const bool with_levels : {true, false}) {
      const std::vector<ScaledFeatures> none;
      const auto& levels_a = with_levels ? la : none;
      const auto& levels_b = with_levels ? lb : none;
      const std::vector<CostVolume> all =
          buildEpipolarCostVolumes(fa, fb, s, o, rules, levels_a, levels_b);
      ASSERT_EQ(all.size(), rules.size());
      for (size_t r = 0; r < rules.size(); ++r) {
        o.alternative_level_exponent = rules[r];
        const CostVolume alone = buildEpipolarCostVolume(fa, fb, s, o, levels_a, levels_b);
        const CostDifference d = compareCosts(all[r], alone, s);
        EXPECT_EQ(d.differ, 0) << "rule " << rules[r] << " int8 " << int8 << " levels "
                               << with_levels;
        EXPECT_GT(d.compared, 0);
      }
      o.alternative_level_exponent = 0.f;
      // The rules differ where there are copies (else the test would not tell them apart).
      if (with_levels) {
        EXPECT_GT(compareCosts(all[0], all[2], s).differ, 0);
      }
    }
  }
  EXPECT_THROW(buildEpipolarCostVolumes(fa, fb, s, {}, {}, {}, lb), Error);
  EXPECT_THROW(buildEpipolarCostVolumes(fa, fb, s, {}, {0.f, -1.f}, {}, lb), Error);
}

// sgmWithLeftRightCheckRules: each rule's forward SGM is the one its rule runs alone, and the one
// backward search covers the union of the rules' forward footprints (with a single rule, its own:
// then the result is sgmWithLeftRightCheck's).
TEST(BidirectionalSgm, RulesShareOneBackwardSearchOverTheUnionOfTheirFootprints) {
  const Scene sc;
  const Texture a(sc.dim, 7);
  // Image B is image A magnified by kScale about o; its copies show A's texture at their scale.
  const auto b_to_a = [&](const Eigen::Vector2d& X) -> Eigen::Vector2d {
    return sc.o + (X - sc.o) / kScale;
  };
  const auto same = [](const Eigen::Vector2d& p) { return p; };
  const FeatureMap fa = sc.features(a, same), fb = sc.features(a, b_to_a);
  const FeatureMap b1 = sc.shrunk(a, b_to_a, 1.15), b2 = sc.shrunk(a, b_to_a, 1.69);
  const FeatureMap a1 = sc.shrunk(a, same, 1.15);
  const std::vector<ScaledFeatures> l1 = {{1.15, &a1}}, l2 = {{1.15, &b1}, {1.69, &b2}};
  const EpipolarSearch fwd = search(sc, -1.0, 0.f, 30.f);
  std::vector<cv::Mat> footprints;  // every backward search's, in call order
  const Eigen::Matrix3d F =
      fundamentalFromMotion(sc.K, Eigen::Matrix3d::Identity(), Eigen::Vector3d(0, 0, -1.0));
  const auto make_backward = [&](const cv::Mat& footprint) {
    footprints.push_back(footprint.clone());
    const EpipolarLineField back(F.transpose(), sc.size, sc.K, footprint);
    const cv::Rect roi = cv::boundingRect(footprint);
    std::vector<float> steps;
    for (float d = -30.f; d <= 30.f; d += 1.f) steps.push_back(d);
    return makeEpipolarSearch(back, roi, footprint(roi), steps, false);
  };
  EpipolarCostOptions cost;
  const SgmParams sgm;
  const std::vector<float> rules = {0.f, 2.f};
  const std::vector<BidirectionalSgmResult> both =
      sgmWithLeftRightCheckRules(fa, fb, fwd, make_backward, cost, rules, sgm, 1.f, 2, l1, l2);
  ASSERT_EQ(both.size(), rules.size());
  ASSERT_EQ(footprints.size(), 1u);
  const cv::Mat shared = footprints.front();
  cv::Mat united = cv::Mat::zeros(shared.size(), CV_8U);
  for (size_t r = 0; r < rules.size(); ++r) {
    cost.alternative_level_exponent = rules[r];
    const BidirectionalSgmResult alone =
        sgmWithLeftRightCheck(fa, fb, fwd, make_backward, cost, sgm, 1.f, 2, l1, l2);
    united |= footprints.back();
    EXPECT_EQ(cv::norm(both[r].forward.subpixel, alone.forward.subpixel, cv::NORM_INF), 0.0);
    EXPECT_EQ(both[r].sgm_valid, alone.sgm_valid);
    EXPECT_TRUE(both[r].backward_ran);
    EXPECT_GT(both[r].stats.kept(), 0);
    // One rule alone: its own footprint, and sgmWithLeftRightCheck's result.
    const std::vector<BidirectionalSgmResult> one = sgmWithLeftRightCheckRules(
        fa, fb, fwd, make_backward, cost, {rules[r]}, sgm, 1.f, 2, l1, l2);
    EXPECT_EQ(cv::norm(footprints.back(), footprints[footprints.size() - 2], cv::NORM_INF), 0.0);
    EXPECT_EQ(cv::norm(one.front().kept, alone.kept, cv::NORM_INF), 0.0);
  }
  EXPECT_EQ(cv::norm(shared, united, cv::NORM_INF), 0.0);
  // The rules' footprints differ here, so the union is more than either (else this proves little).
  EXPECT_GT(cv::countNonZero(shared), cv::countNonZero(footprints[1]));
  // Each rule's backward SGM covers its own footprint only (footprints[1 + 2 r]: its run alone).
  const cv::Rect roi = cv::boundingRect(shared);
  for (size_t r = 0; r < rules.size(); ++r) {
    const cv::Mat outside = ~footprints[1 + 2 * r](roi) & shared(roi);
    ASSERT_GT(cv::countNonZero(outside), 0);
    EXPECT_EQ(cv::countNonZero((both[r].backward.subpixel >= 0) & outside), 0);
    EXPECT_GT(cv::countNonZero(both[r].backward.subpixel >= 0), 0);
  }
}

// rule_masks: each rule's volume is the one of the same search restricted to its mask.
TEST(EpipolarCostVolume, RuleMasksRestrictEachRuleToItsPixels) {
  const Scene sc;
  const Scene::Unrelated u = sc.unrelated(8, 9);
  const FeatureMap &fa = u.fa, &fb = u.fb;
  const FeatureMap b1 = sc.shrunk(u.b, 1.15), b2 = sc.shrunk(u.b, 1.52);
  const std::vector<ScaledFeatures> lb = {{1.15, &b1}, {1.52, &b2}};
  const EpipolarSearch s = search(sc, -1.0, 0.f, 25.f);
  // Rule 0 on the left part of the search, rule 2 on a band across it.
  cv::Mat left = s.mask.clone(), band = s.mask.clone();
  left(cv::Rect(s.roi.width / 2, 0, s.roi.width - s.roi.width / 2, s.roi.height)).setTo(0);
  band(cv::Rect(0, 0, s.roi.width, s.roi.height / 3)).setTo(0);
  const std::vector<float> rules = {0.f, 2.f};
  EpipolarCostOptions o;
  const std::vector<CostVolume> all =
      buildEpipolarCostVolumes(fa, fb, s, o, rules, {}, lb, {left, band});
  const cv::Mat masks[2] = {left, band};
  for (size_t r = 0; r < rules.size(); ++r) {
    EpipolarSearch restricted = s;
    restricted.mask = masks[r];
    o.alternative_level_exponent = rules[r];
    const CostVolume alone = buildEpipolarCostVolume(fa, fb, restricted, o, {}, lb);
    EXPECT_EQ(compareCosts(all[r], alone, s).differ, 0) << "rule " << rules[r];
  }
  EXPECT_THROW(buildEpipolarCostVolumes(fa, fb, s, o, rules, {}, lb, {left}), Error);
  EXPECT_THROW(buildEpipolarCostVolumes(fa, fb, s, o, rules, {}, lb, {left, ~s.mask}), Error);
}

TEST(EpipolarCostVolume, ContractionReadsTheShrunkCopyOfImageA) {
  const Scene sc;
  const Texture b(sc.dim, 3), unrelated(sc.dim, 4);
  // Image B is image A shrunk by kScale about o: A's point P shows B's o + (P - o) / kScale.
  const auto a_to_b = [&](const Eigen::Vector2d& P) -> Eigen::Vector2d {
    return sc.o + (P - sc.o) / kScale;
  };
  const FeatureMap fb = sc.features(b, [](const Eigen::Vector2d& p) { return p; });
  const FeatureMap fa = sc.features(unrelated, [](const Eigen::Vector2d& p) { return p; });
  const FeatureMap fa_small = sc.shrunk(b, a_to_b);
  const EpipolarSearch s = search(sc, 1.0, -20.f, 0.f);  // away from the scene: contraction
  EpipolarCostOptions o;
  o.aggregation_iterations = 0;
  // The texture's true match scores only ~0.7 above a wrong one; 32 cost units per score unit
  // (not the default 8) keep the winner-take-all choice from drowning in integer rounding.
  o.cost_per_score = 32.f;
  const double truth = 1.0 / kScale - 1.0;
  const double with =
      shareRight(buildEpipolarCostVolume(fa, fb, s, o, {{kScale, &fa_small}}, {}), s, truth, sc.o);
  const double without = shareRight(buildEpipolarCostVolume(fa, fb, s, o), s, truth, sc.o);
  EXPECT_GT(with, 95.0);
  EXPECT_LT(without, 30.0);
}

TEST(EpipolarCostVolume, RejectsBadScaledFeatures) {
  const Scene sc;
  const Texture a(sc.dim, 1);
  const FeatureMap fa = sc.features(a, [](const Eigen::Vector2d& p) { return p; });
  const EpipolarSearch s = search(sc, -1.0, 0.f, 5.f);
  FeatureMap wrong_dim(10, 10, 3);
  EXPECT_THROW(buildEpipolarCostVolume(fa, fa, s, {}, {}, {{kScale, &wrong_dim}}), Error);
  EXPECT_THROW(buildEpipolarCostVolume(fa, fa, s, {}, {}, {{0.8, &fa}}), Error);
  EXPECT_THROW(buildEpipolarCostVolume(fa, fa, s, {}, {}, {{kScale, nullptr}}), Error);
}

// The int8 scores (the default) against the fp32 ones on the same search, labels leaving image
// B included: quantisation moves a cost by at most one unit, and out-of-view labels agree.
TEST(EpipolarCostVolume, Int8CostsMatchFloatCosts) {
  const Scene sc;
  const Texture tex(sc.dim, 7);
  const FeatureMap fa = sc.features(tex, [](const Eigen::Vector2d& p) { return p; });
  const FeatureMap fb = sc.features(
      tex, [&](const Eigen::Vector2d& p) { return Eigen::Vector2d(sc.o + (p - sc.o) / kScale); });
  // Up to 60 px along the lines: the outer labels of the roi's corners leave the 160x100 image.
  const EpipolarSearch s = search(sc, -0.2, -5.f, 60.f);
  EpipolarCostOptions exact;
  exact.int8 = false;
  const CostVolume c8 = buildEpipolarCostVolume(fa, fb, s);
  const CostVolume c32 = buildEpipolarCostVolume(fa, fb, s, exact);
  int out_of_view = 0;
  for (int y = 0; y < s.roi.height; ++y)
    for (int x = 0; x < s.roi.width; ++x) {
      if (!s.mask.at<uchar>(y, x)) continue;
      for (int k = 0; k < s.labels(); ++k) {
        const cv::Point2f p = s.position(x, y, static_cast<float>(k));
        out_of_view += p.x < 0 || p.y < 0 || p.x > sc.size.width - 1 || p.y > sc.size.height - 1;
      }
    }
  const CostDifference diff = compareCosts(c8, c32, s);
  EXPECT_GT(out_of_view, 1000);  // the test reaches the border of image B
  EXPECT_LE(diff.worst, 1);
  EXPECT_LT(diff.differ, diff.compared / 10);
}

// A search whose labels reach only a corner of image B quantises only that part of it, and
// still scores every label (the region must cover the bilinear neighbours at the map's edge).
TEST(EpipolarCostVolume, Int8CostsAtTheImageCorner) {
  const Scene sc;
  const Texture tex(sc.dim, 9);
  const FeatureMap fa = sc.features(tex, [](const Eigen::Vector2d& p) { return p; });
  const FeatureMap fb = sc.features(
      tex, [](const Eigen::Vector2d& p) { return Eigen::Vector2d(p.x() - 3.0, p.y()); });
  cv::Mat m = cv::Mat::zeros(sc.size, CV_8U);
  m(cv::Rect(sc.size.width - 12, sc.size.height - 10, 12, 10)).setTo(255);
  // Horizontal lines: F of a sideways translation; labels 0..6 px to the right.
  const Eigen::Matrix3d F =
      fundamentalFromMotion(sc.K, Eigen::Matrix3d::Identity(), Eigen::Vector3d(-1, 0, 0));
  const EpipolarLineField field(F, sc.size, sc.K, m);
  const cv::Rect roi = cv::boundingRect(m);
  EpipolarSearch s = makeEpipolarSearch(field, roi, m(roi), {0, 1, 2, 3, 4, 5, 6}, false);
  EpipolarCostOptions exact;
  exact.int8 = false;
  const CostVolume c8 = buildEpipolarCostVolume(fa, fb, s);
  const CostVolume c32 = buildEpipolarCostVolume(fa, fb, s, exact);
  EXPECT_LE(compareCosts(c8, c32, s).worst, 1);
}

// The int8 path with scale-adaptive levels of both images (expanding and contracting labels
// in one search) against the fp32 path.
TEST(EpipolarCostVolume, Int8CostsMatchFloatCostsWithLevels) {
  const Scene sc;
  const Texture tex(sc.dim, 11);
  const auto same = [](const Eigen::Vector2d& p) { return p; };
  const FeatureMap fa = sc.features(tex, same), fb = sc.features(tex, same);
  const FeatureMap fa_small = sc.shrunk(tex, same), fb_small = sc.shrunk(tex, same);
  const EpipolarSearch s = search(sc, -0.5, -15.f, 15.f);  // labels on both sides of 0
  EpipolarCostOptions exact;
  exact.int8 = false;
  const std::vector<ScaledFeatures> la = {{kScale, &fa_small}}, lb = {{kScale, &fb_small}};
  const CostVolume c8 = buildEpipolarCostVolume(fa, fb, s, EpipolarCostOptions(), la, lb);
  const CostVolume c32 = buildEpipolarCostVolume(fa, fb, s, exact, la, lb);
  const CostDifference diff = compareCosts(c8, c32, s);
  EXPECT_LE(diff.worst, 1);
  EXPECT_LT(diff.differ, diff.compared / 10);
}

// Non-finite features (rays that miss every surface in a synthetic test, a broken upstream
// stage) give no evidence in both paths: the same costs, nothing thrown.
TEST(EpipolarCostVolume, Int8HandlesNonFiniteFeaturesAsTheFloatPathDoes) {
  const Scene sc;
  const Texture tex(sc.dim, 13);
  FeatureMap fa = sc.features(tex, [](const Eigen::Vector2d& p) { return p; });
  FeatureMap fb = sc.features(
      tex, [&](const Eigen::Vector2d& p) { return Eigen::Vector2d(sc.o + (p - sc.o) / kScale); });
  for (int y = 0; y < 20; ++y)
    for (int x = 0; x < sc.size.width; ++x) fb.at(x, y)[3] = std::nanf("");
  fa.at(60, 40)[0] = std::numeric_limits<float>::infinity();
  const EpipolarSearch s = search(sc, -0.2, -5.f, 40.f);
  EpipolarCostOptions exact;
  exact.int8 = false;
  const CostVolume c8 = buildEpipolarCostVolume(fa, fb, s);
  const CostVolume c32 = buildEpipolarCostVolume(fa, fb, s, exact);
  EXPECT_LE(compareCosts(c8, c32, s).worst, 1);
}

namespace {

// The paper's aggregation written the obvious way: `iterations` times, each valid pixel takes
// the mean of the valid pixels of its window x window neighbourhood (anchor window / 2).
cv::Mat referenceAggregation(const cv::Mat& slice, const cv::Mat& mask, int iterations,
                             int window) {
  cv::Mat valid(slice.size(), CV_8U);
  for (int y = 0; y < slice.rows; ++y)
    for (int x = 0; x < slice.cols; ++x)
      valid.at<uchar>(y, x) = mask.at<uchar>(y, x) && std::isfinite(slice.at<float>(y, x));
  cv::Mat values = slice.clone();
  const int left = window / 2;
  for (int it = 0; it < iterations; ++it) {
    cv::Mat next = values.clone();
    for (int y = 0; y < slice.rows; ++y) {
      for (int x = 0; x < slice.cols; ++x) {
        if (!valid.at<uchar>(y, x)) continue;
        double sum = 0;
        int count = 0;
        for (int yy = y - left; yy < y - left + window; ++yy) {
          for (int xx = x - left; xx < x - left + window; ++xx) {
            if (yy < 0 || xx < 0 || yy >= slice.rows || xx >= slice.cols) continue;
            if (!valid.at<uchar>(yy, xx)) continue;
            sum += values.at<float>(yy, xx);
            ++count;
          }
        }
        next.at<float>(y, x) = static_cast<float>(sum / count);
      }
    }
    values = next;
  }
  return values;
}

}  // namespace

TEST(ScoreAggregation, EqualsTheWindowMeanOverValidPixels) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-3.f, 3.f);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  ScoreAggregationScratch scratch;  // reused across the cases, as the cost volume does
  for (const int window : {5, 3, 4}) {
    cv::Mat slice(23, 31, CV_32F), mask(23, 31, CV_8U, cv::Scalar(255));
    for (int y = 0; y < slice.rows; ++y)
      for (int x = 0; x < slice.cols; ++x) slice.at<float>(y, x) = u(rng);
    for (int i = 0; i < 60; ++i) slice.at<float>(rng() % slice.rows, rng() % slice.cols) = nan;
    cv::rectangle(mask, cv::Rect(20, 3, 8, 9), cv::Scalar(0), cv::FILLED);  // a hole
    const cv::Mat expected = referenceAggregation(slice, mask, 4, window);
    cv::Mat got = slice.clone();
    aggregateScores(got, mask, 4, window, scratch);
    int changed = 0;
    for (int y = 0; y < slice.rows; ++y) {
      for (int x = 0; x < slice.cols; ++x) {
        const float e = expected.at<float>(y, x), g = got.at<float>(y, x);
        changed += g != slice.at<float>(y, x);
        if (std::isnan(e)) {
          EXPECT_TRUE(std::isnan(g)) << "window " << window << " at " << x << "," << y;
        } else {  // outside the mask the score is kept as it was
          EXPECT_NEAR(g, e, 1e-5f) << "window " << window << " at " << x << "," << y;
        }
      }
    }
    EXPECT_GT(changed, 500) << "window " << window;
  }
}

TEST(ScoreAggregation, HandCase) {
  // One row 0 0 9 0 0, a 3-wide window, one iteration: the middle three average three pixels,
  // the ends two (the border is not a pixel).
  cv::Mat slice = (cv::Mat_<float>(1, 5) << 0, 0, 9, 0, 0);
  ScoreAggregationScratch scratch;
  aggregateScores(slice, cv::Mat(1, 5, CV_8U, cv::Scalar(255)), 1, 3, scratch);
  const float expected[5] = {0.f, 3.f, 3.f, 3.f, 0.f};
  for (int x = 0; x < 5; ++x) EXPECT_FLOAT_EQ(slice.at<float>(0, x), expected[x]) << x;
  // A NaN neighbour is no evidence: the mean is over the others, and it stays NaN.
  slice = (cv::Mat_<float>(1, 3) << 2, std::nanf(""), 4);
  aggregateScores(slice, cv::Mat(1, 3, CV_8U, cv::Scalar(255)), 1, 3, scratch);
  EXPECT_FLOAT_EQ(slice.at<float>(0, 0), 2.f);
  EXPECT_TRUE(std::isnan(slice.at<float>(0, 1)));
  EXPECT_FLOAT_EQ(slice.at<float>(0, 2), 4.f);
  cv::Mat wrong(1, 3, CV_64F, cv::Scalar(0));
  EXPECT_THROW(aggregateScores(wrong, cv::Mat(1, 3, CV_8U, cv::Scalar(255)), 1, 3, scratch), Error);
}

}  // namespace semantic_flow

namespace semantic_flow {

// Two label families (EpipolarSearch::second_scale): image B is image A shifted by 12 px along
// the (horizontal) lines; the first family (scale 1, 0..5 px) cannot reach it, the second (scale
// 4, steps 2, 3, 4) has it at its middle label. The costs are read at each family's own scale,
// and a sub-pixel label never mixes the families.
TEST(EpipolarCostVolume, TwoLabelFamiliesEachUseTheirOwnScale) {
  const Scene sc;
  const Eigen::Matrix3d F =
      fundamentalFromMotion(sc.K, Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.5, 0, 0));
  const cv::Mat m = sc.mask();
  const EpipolarLineField field(F, sc.size, sc.K, m);
  const cv::Rect roi = cv::boundingRect(m);
  EpipolarSearch s = makeEpipolarSearch(field, roi, m(roi), {0, 1, 2, 3, 4, 5}, false);
  s.second_from = s.labels();
  s.steps.insert(s.steps.end(), {2.f, 3.f, 4.f});
  s.second_scale = cv::Mat(roi.size(), CV_32F, cv::Scalar(4));
  ASSERT_TRUE(s.twoFamilies());
  const float dir = s.direction.at<cv::Vec2f>(0, 0)[0];
  ASSERT_NEAR(std::abs(dir), 1.0, 1e-3);
  const Texture tex(sc.dim, 9);
  const FeatureMap fa = sc.features(tex, [](const Eigen::Vector2d& p) { return p; });
  const FeatureMap fb = sc.features(
      tex, [&](const Eigen::Vector2d& p) { return Eigen::Vector2d(p.x() - 12 * dir, p.y()); });
  EpipolarCostOptions exact;
  exact.int8 = false;
  exact.aggregation_iterations = 0;
  const CostVolume c = buildEpipolarCostVolume(fa, fb, s, exact);
  const int right = s.second_from + 1;
  int n = 0, won = 0;
  for (int y = 0; y < roi.height; ++y)
    for (int x = 0; x < roi.width; ++x) {
      const cv::Point2f q = s.origin.at<cv::Vec2f>(y, x);
      if (!m.at<uchar>(y + roi.y, x + roi.x) || q.x + 12 * dir < 0 || q.x + 12 * dir > 159)
        continue;
      const int16_t* costs = c.at(y, x);
      won += std::min_element(costs, costs + s.labels()) - costs == right;
      ++n;
    }
  EXPECT_GT(won, 0.95 * n) << won << " of " << n;
  // Sub-pixel labels stay in their family: just below the boundary the first family's last
  // step (5 px), just above it the second's first (4 * 2 = 8 px).
  EXPECT_FLOAT_EQ(s.disparity(3, 3, s.second_from - 0.6f), 5.f);
  EXPECT_FLOAT_EQ(s.disparity(3, 3, s.second_from - 0.4f), 8.f);
  EXPECT_FLOAT_EQ(s.disparity(3, 3, s.second_from + 0.5f), 10.f);
  EXPECT_FLOAT_EQ(s.disparity(3, 3, 2.5f), 2.5f);
  const cv::Point2f p = s.position(3, 3, static_cast<float>(right));
  EXPECT_NEAR(p.x, s.origin.at<cv::Vec2f>(3, 3)[0] + 12 * dir, 1e-3);
}

}  // namespace semantic_flow
