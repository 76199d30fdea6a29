#include <gtest/gtest.h>

#include <cmath>
#include <map>
#include <random>

#include "semantic_flow/background/slanted_planes.h"
#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/rigid_motion.h"

namespace sf = semantic_flow;

namespace {

// Three planar regions in omega: A (x < 80) and B (80 <= x < 140) meet along x = 80 with
// different slopes (a hinge: continuous omega), C (x >= 140) is far behind B (an occlusion: B
// is closer, larger omega, on the whole boundary: by 0.022 or more, i.e. >= 4.4 px). delta = 200
// px, so 0.005 of omega is ~1 px. Each region has its own grey level (plus noise) so superpixels
// can align with the regions.
struct PiecewisePlanar {
  cv::Size size{200, 120};
  int region(int x, int) const { return x < 80 ? 0 : (x < 140 ? 1 : 2); }
  double omega(int x, int y) const {
    switch (region(x, y)) {
      case 0:
        return 0.07 + 0.0006 * (x - 80) + 0.0002 * (y - 60);
      case 1:
        return 0.07 - 0.0006 * (x - 80) + 0.0002 * (y - 60);
      default:
        return 0.0 + 0.00005 * (x - 140);
    }
  }
};

// The map above as the stage's input: an image whose grey level follows the regions, omega with
// 0.5 px of matching noise, 3 % gross outliers and two texture-less holes, delta = 200 px.
struct PlanarInput {
  cv::Mat image, omega, delta, region;
};
PlanarInput planarInput(const PiecewisePlanar& s) {
  std::mt19937 rng(1);
  std::normal_distribution<double> noise(0, 1.0);
  cv::Mat image(s.size, CV_8U), omega(s.size, CV_32F), delta(s.size, CV_32F, cv::Scalar(200.f));
  const uchar grey[3] = {70, 130, 190};
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      image.at<uchar>(y, x) = cv::saturate_cast<uchar>(grey[s.region(x, y)] + 4 * noise(rng));
      // 0.5 px of matching noise, and 3 % gross outliers.
      double w = s.omega(x, y) + 0.0025 * noise(rng);
      if (rng() % 100 < 3) w += 0.05;
      omega.at<float>(y, x) = static_cast<float>(w);
    }
  }
  // A texture-less hole without any omega inside A and one inside B: the planes fill them.
  omega(cv::Rect(20, 30, 30, 30)).setTo(std::nanf(""));
  omega(cv::Rect(95, 70, 25, 30)).setTo(std::nanf(""));
  return {image, omega, delta, cv::Mat(s.size, CV_8U, cv::Scalar(255))};
}

}  // namespace

// Both ways of solving the plane block (SlantedPlaneOptions::joint_planes).
class SlantedPlaneSolve : public ::testing::TestWithParam<bool> {};

TEST_P(SlantedPlaneSolve, HingeAndOcclusionOnAPiecewisePlanarMap) {
  const PiecewisePlanar s;
  const PlanarInput in = planarInput(s);
  sf::SlantedPlaneOptions o;
  o.joint_planes = GetParam();
  const sf::SlantedPlaneResult r =
      sf::fitSlantedPlanes(in.image, in.omega, cv::Mat(), in.delta, in.region, +1.0, o);
  ASSERT_EQ(r.omega.size(), s.size);
  EXPECT_GT(r.stats.superpixels, 30);

  // Dense and accurate: disparity error (delta * omega error) below 1 px nearly everywhere.
  int bad = 0;
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      const float w = r.omega.at<float>(y, x);
      ASSERT_TRUE(std::isfinite(w));
      bad += 200.0 * std::abs(w - s.omega(x, y)) > 1.0;
    }
  }
  EXPECT_LT(bad, 0.02 * s.size.area()) << bad;

  // Boundary types between superpixels that lie (>= 90 %) inside one region each.
  std::vector<std::map<int, int>> hist(r.stats.superpixels);
  std::vector<int> count(r.stats.superpixels, 0);
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      const int l = r.labels.at<int>(y, x);
      ++hist[l][s.region(x, y)];
      ++count[l];
    }
  }
  auto pureRegion = [&](int l) {
    for (const auto& kv : hist[l])
      if (kv.second >= 0.9 * count[l]) return kv.first;
    return -1;
  };
  int same = 0, same_coplanar = 0, ab = 0, ab_hinge = 0, bc = 0, bc_occ = 0;
  for (const sf::SlantedPlaneBoundary& b : r.boundaries) {
    const int ri = pureRegion(b.i), rj = pureRegion(b.j);
    if (ri < 0 || rj < 0 || b.length < 6) continue;
    if (ri == rj) {
      ++same;
      same_coplanar += b.type == sf::BoundaryType::kCoplanar;
    } else if (std::min(ri, rj) == 0 && std::max(ri, rj) == 1) {
      ++ab;
      ab_hinge += b.type == sf::BoundaryType::kHinge;
    } else if (std::min(ri, rj) == 1 && std::max(ri, rj) == 2) {
      ++bc;
      const int occluder = b.occluder == b.i ? ri : rj;
      bc_occ += b.type == sf::BoundaryType::kOcclusion && occluder == 1;
    }
  }
  std::cout << "pairs: same " << same_coplanar << "/" << same << ", hinge " << ab_hinge << "/" << ab
            << ", occlusion " << bc_occ << "/" << bc << ", bad px " << bad << "\n";
  ASSERT_GT(ab, 2);
  ASSERT_GT(bc, 2);
  EXPECT_GE(same_coplanar, 0.9 * same) << same_coplanar << "/" << same;
  EXPECT_GE(ab_hinge, 0.75 * ab) << ab_hinge << "/" << ab;
  EXPECT_GE(bc_occ, 0.9 * bc) << bc_occ << "/" << bc;
}

INSTANTIATE_TEST_SUITE_P(JointAndSweeps, SlantedPlaneSolve, ::testing::Bool());

// The joint solve minimises the energy the per-superpixel sweeps do: with the superpixels and the
// boundary types held fixed (no rounds), many sweeps and a few joint steps reach the same planes.
TEST(SlantedPlanes, TheJointSolveReachesTheSweepsFixedPoint) {
  const PiecewisePlanar s;
  const PlanarInput in = planarInput(s);
  sf::SlantedPlaneOptions o;
  o.rounds = 0;
  o.joint_planes = true;
  o.plane_sweeps = 30;
  const sf::SlantedPlaneResult joint =
      sf::fitSlantedPlanes(in.image, in.omega, cv::Mat(), in.delta, in.region, +1.0, o);
  o.joint_planes = false;
  o.plane_sweeps = 3;
  const sf::SlantedPlaneResult few =
      sf::fitSlantedPlanes(in.image, in.omega, cv::Mat(), in.delta, in.region, +1.0, o);
  o.plane_sweeps = 600;
  const sf::SlantedPlaneResult many =
      sf::fitSlantedPlanes(in.image, in.omega, cv::Mat(), in.delta, in.region, +1.0, o);
  ASSERT_EQ(cv::countNonZero(joint.labels != many.labels), 0);
  // delta * |omega difference| in px: the sweeps' fixed point is the joint one, and three
  // sweeps are not there yet (else this would not tell the two apart).
  const double to_many = 200.0 * cv::norm(joint.omega, many.omega, cv::NORM_INF);
  const double to_few = 200.0 * cv::norm(joint.omega, few.omega, cv::NORM_INF);
  std::cout << "joint against 600 sweeps " << to_many << " px, against 3 sweeps " << to_few
            << " px\n";
  EXPECT_LT(to_many, 0.01) << to_many;
  EXPECT_GT(to_few, 10 * to_many) << to_few << " " << to_many;
}

TEST(SlantedPlanes, RejectsMismatchedInputs) {
  const cv::Mat im(20, 20, CV_8U, cv::Scalar(0)), w(20, 20, CV_32F, cv::Scalar(0));
  EXPECT_THROW(
      sf::fitSlantedPlanes(im, w, cv::Mat(), cv::Mat(10, 10, CV_32F), cv::Mat(20, 20, CV_8U), 1.0),
      sf::Error);
}

namespace {

// A rigid planar face seen under forward motion (epipole at the image centre): its vz-ratio is
// affine in the image, so the planes must reproduce the surviving labels and fill the holes.
struct PlanarFaceSearch {
  cv::Size size{160, 100};
  sf::EpipolarSearch search;
  double g0 = 0.05, gx = 0.0004, gy = 0.0002;  // omega(x, y) of the face, roi coordinates
  float step = 0.002f;
  explicit PlanarFaceSearch(cv::Rect roi) {
    Eigen::Matrix3d K;
    K << 120, 0, 79.5, 0, 120, 49.5, 0, 0, 1;
    const Eigen::Matrix3d F = sf::fundamentalFromMotion(
        K, sf::RigidMotion(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0, 0, -1)));
    const cv::Mat region = cv::Mat::zeros(size, CV_8U);
    const sf::EpipolarLineField field(F, size, K, region);
    std::vector<float> steps;
    for (int k = 0; k < 120; ++k) steps.push_back(step * k);
    search = sf::makeEpipolarSearch(field, roi, cv::Mat(roi.size(), CV_8U, cv::Scalar(255)), steps,
                                    true);
  }
  double omega(int x, int y) const { return g0 + gx * x + gy * y; }
  float label(int x, int y) const {
    const double w = omega(x, y);
    return static_cast<float>(w / (1 - w) / step);
  }
  cv::Vec2f flow(int x, int y) const {
    const cv::Point2f q = search.position(x, y, label(x, y));
    return cv::Vec2f(q.x - (x + search.roi.x), q.y - (y + search.roi.y));
  }
};

}  // namespace

TEST(SlantedPlanes, AnObjectsSearchGetsItsHolesFilledOnItsLines) {
  const PlanarFaceSearch s(cv::Rect(90, 40, 60, 50));
  const cv::Rect roi = s.search.roi;
  cv::Mat kept(roi.size(), CV_32F);
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(0, 1);
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      kept.at<float>(y, x) = s.label(x, y);
      if (u(rng) < 0.05f) kept.at<float>(y, x) = u(rng) * 119;  // gross outliers
    }
  }
  kept(cv::Rect(20, 15, 18, 16)).setTo(-1);  // a hole the left-right check left
  const cv::Mat image(s.size, CV_8UC3, cv::Scalar(90, 120, 150));
  const sf::FlowField out = sf::slantedPlaneFlow(image, s.search, kept, 1.0);
  ASSERT_EQ(out.flow.size(), s.size);
  int bad = 0, hole_bad = 0, n = 0;
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      ASSERT_TRUE(out.valid.at<uchar>(y + roi.y, x + roi.x)) << x << "," << y;
      const double e = cv::norm(out.flow.at<cv::Vec2f>(y + roi.y, x + roi.x) - s.flow(x, y));
      bad += e > 1.0;
      if (kept.at<float>(y, x) < 0) hole_bad += e > 1.0;
      ++n;
    }
  }
  EXPECT_LT(100.0 * bad / n, 2.0);  // the outliers are smoothed away
  EXPECT_EQ(hole_bad, 0);
  EXPECT_EQ(cv::countNonZero(out.valid), roi.area());  // nothing outside the search's mask
}

TEST(SlantedPlanes, ASearchSmallerThanASuperpixelStillGetsPlanes) {
  // OpenCV's SLIC crashes on an image not much larger than one region: a grid stands in.
  const PlanarFaceSearch s(cv::Rect(100, 50, 12, 9));
  cv::Mat kept(s.search.roi.size(), CV_32F);
  for (int y = 0; y < kept.rows; ++y)
    for (int x = 0; x < kept.cols; ++x) kept.at<float>(y, x) = s.label(x, y);
  const cv::Mat image(s.size, CV_8UC1, cv::Scalar(100));
  const sf::FlowField out = sf::slantedPlaneFlow(image, s.search, kept, 1.0);
  EXPECT_EQ(cv::countNonZero(out.valid), s.search.roi.area());
  EXPECT_LT(cv::norm(out.flow.at<cv::Vec2f>(54, 105) - s.flow(5, 4)), 0.5);
  EXPECT_THROW(sf::slantedPlaneFlow(image, s.search, cv::Mat(3, 3, CV_32F), 1.0), sf::Error);
}

TEST(SlantedPlanes, AWindowMirroringTheFarStreetTakesTheBodysPlaneWithTheRowEnvelope) {
  // A rigid face (a van's side) whose window, inside it, matched as a surface ~15 times farther
  // away: the reflection of the street. The left-right check keeps such consistent matches.
  const PlanarFaceSearch s(cv::Rect(90, 40, 65, 50));
  const cv::Rect roi = s.search.roi;
  const cv::Rect window(25, 12, 26, 20);  // roi coordinates: the body all around it
  const float far_label = static_cast<float>(0.004 / (1 - 0.004) / s.step);
  cv::Mat kept(roi.size(), CV_32F);
  for (int y = 0; y < roi.height; ++y)
    for (int x = 0; x < roi.width; ++x) kept.at<float>(y, x) = s.label(x, y);
  kept(window).setTo(far_label);
  cv::Mat image(s.size, CV_8UC3, cv::Scalar(200, 200, 200));
  image(window + roi.tl()).setTo(cv::Scalar(40, 50, 60));  // dark glass
  const auto windowErrors = [&](const sf::FlowField& out) {
    int bad = 0;
    for (int y = window.y; y < window.br().y; ++y) {
      for (int x = window.x; x < window.br().x; ++x) {
        bad += cv::norm(out.flow.at<cv::Vec2f>(y + roi.y, x + roi.x) - s.flow(x, y)) > 1.0;
      }
    }
    return bad;
  };
  const sf::FlowField planes = sf::slantedPlaneFlow(image, s.search, kept, 1.0);
  const sf::FlowField bridged =
      sf::slantedPlaneFlow(image, s.search, kept, 1.0, sf::SlantedPlaneOptions(), cv::Mat(), true);
  EXPECT_GT(windowErrors(planes), window.area() / 2);  // the planes follow the reflection
  EXPECT_EQ(windowErrors(bridged), 0);
  // The body keeps its flow.
  int body_bad = 0;
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      if (window.contains(cv::Point(x, y))) continue;
      body_bad += cv::norm(bridged.flow.at<cv::Vec2f>(y + roi.y, x + roi.x) - s.flow(x, y)) > 1.0;
    }
  }
  EXPECT_LT(body_bad, roi.area() / 100);
}
