#include <gtest/gtest.h>

#include "geometry_test_camera.h"

#include <cmath>
#include <random>

#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/geometry/rigid_motion.h"

namespace sf = semantic_flow;

namespace {

using semantic_flow::test::kittiK;
using semantic_flow::test::project;

struct Correspondence {
  Eigen::Vector2d p1, p2;
  double depth1;
};

// Random visible points of a scene 4-60 m away, seen before and after motion m.
std::vector<Correspondence> correspondences(const sf::RigidMotion& m, int n, unsigned seed) {
  const Eigen::Matrix3d K = kittiK();
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> ux(0, 1242), uy(0, 375), uz(4, 60);
  std::vector<Correspondence> out;
  while (static_cast<int>(out.size()) < n) {
    const double z = uz(rng);
    const Eigen::Vector3d X = K.inverse() * Eigen::Vector3d(ux(rng), uy(rng), 1.0) * z;
    const Eigen::Vector3d X2 = m.apply(X);
    if (X2.z() < 1.0) continue;
    out.push_back({project(K, X), project(K, X2), z});
  }
  return out;
}

}  // namespace

TEST(EpipolarLines, MatchesLieOnTheLineThroughTheRotatedPointAndTheEpipole) {
  const sf::RigidMotion m(sf::rotationY(0.03) * sf::rotationX(0.005),
                          Eigen::Vector3d(0.1, 0.02, -1.5));
  const Eigen::Matrix3d F = sf::fundamentalFromMotion(kittiK(), m);
  const sf::EpipolarLineField field(F, cv::Size(1242, 375), kittiK());
  ASSERT_FALSE(field.epipoleAtInfinity());
  for (const auto& c : correspondences(m, 200, 1)) {
    const Eigen::Vector2d dir = field.direction(c.p1);
    const Eigen::Vector2d off = c.p2 - field.rotated(c.p1);
    // perpendicular distance of the true match from the search line
    EXPECT_LT(std::abs(off.x() * dir.y() - off.y() * dir.x()), 1e-6);
    const double d = field.disparity(c.p1, c.p2);
    EXPECT_LT((field.position(c.p1, d) - c.p2).norm(), 1e-6);
  }
}

TEST(EpipolarLines, RotationalModelRecoversASmallRotation) {
  // Forward driving with 2.3 deg of yaw: the fitted u_w must equal the true rotational flow,
  // i.e. the motion of points at infinity -- including its component along the epipolar lines,
  // which the untied five-parameter model gets wrong by 6-8 px here (see the header).
  const sf::RigidMotion m(sf::rotationY(0.04), Eigen::Vector3d(0, 0, -1.0));
  const Eigen::Matrix3d K = kittiK();
  const sf::EpipolarLineField field(sf::fundamentalFromMotion(K, m), cv::Size(1242, 375), kittiK());
  for (double x : {100.0, 600.0, 1100.0}) {
    for (double y : {50.0, 200.0, 350.0}) {
      const Eigen::Vector3d ray = K.inverse() * Eigen::Vector3d(x, y, 1.0);
      const Eigen::Vector2d at_inf = project(K, m.R * ray);  // a point at infinity moves by R only
      const Eigen::Vector2d u_true = at_inf - Eigen::Vector2d(x, y);
      const Eigen::Vector2d u_fit = field.rotation().at(Eigen::Vector2d(x, y));
      // The rotational flow is ~29 px here.
      EXPECT_LT((u_fit - u_true).norm(), 0.05) << x << "," << y;
    }
  }
}

TEST(EpipolarLines, OmegaRoundTripOnExactForwardMotion) {
  const double forward = 1.2;
  const sf::RigidMotion m(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0, 0, -forward));
  const sf::EpipolarLineField field(sf::fundamentalFromMotion(kittiK(), m), cv::Size(1242, 375),
                                    kittiK());
  for (const auto& c : correspondences(m, 100, 2)) {
    const double omega = forward / c.depth1;  // v_z / Z
    const double d = sf::disparityFromOmega(field.delta(c.p1), omega);
    EXPECT_LT((field.position(c.p1, d) - c.p2).norm(), 1e-6);
    EXPECT_NEAR(sf::omegaFromDisparity(field.delta(c.p1), field.disparity(c.p1, c.p2)), omega,
                1e-9);
  }
}

TEST(EpipolarLines, CrossingCarHasItsEpipoleAtInfinityAndStillWorks) {
  // A car crossing in front of a static camera: motion parallel to the image plane.
  const sf::RigidMotion m(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0.8, 0, 0));
  const sf::EpipolarLineField field(sf::fundamentalFromMotion(kittiK(), m), cv::Size(1242, 375),
                                    kittiK());
  EXPECT_TRUE(field.epipoleAtInfinity());
  for (const auto& c : correspondences(m, 100, 3)) {
    const double d = field.disparity(c.p1, c.p2);
    EXPECT_GT(d, 0.0);  // the direction follows the motion
    EXPECT_LT((field.position(c.p1, d) - c.p2).norm(), 1e-6);
  }
}

TEST(EpipolarLines, DenseMapsAgreeWithThePointQueries) {
  const sf::RigidMotion m(sf::rotationY(-0.02), Eigen::Vector3d(-0.05, 0, -0.9));
  const sf::EpipolarLineField field(sf::fundamentalFromMotion(kittiK(), m), cv::Size(64, 40),
                                    sf::assumedIntrinsics(cv::Size(64, 40)));
  cv::Mat q, dir;
  field.maps(q, dir);
  ASSERT_EQ(q.size(), cv::Size(64, 40));
  const Eigen::Vector2d qq = field.rotated(Eigen::Vector2d(10, 30));
  EXPECT_NEAR(q.at<cv::Vec2f>(30, 10)[0], qq.x(), 1e-3);
  EXPECT_NEAR(q.at<cv::Vec2f>(30, 10)[1], qq.y(), 1e-3);
  EXPECT_NEAR(std::hypot(dir.at<cv::Vec2f>(5, 5)[0], dir.at<cv::Vec2f>(5, 5)[1]), 1.0, 1e-5);
}

TEST(EpipolarLines, ZeroFundamentalMatrixIsAnError) {
  EXPECT_ANY_THROW(sf::EpipolarLineField(Eigen::Matrix3d::Zero(), cv::Size(10, 10),
                                         sf::assumedIntrinsics(cv::Size(10, 10))));
}

TEST(EpipolarLines, OmegaRoundTripWithYawIsExactForKnownIntrinsics) {
  // Forward driving while turning: R = yaw 2.5 deg, X2 = R X1 + t. After de-rotation
  // (q = K R K^-1 p) the vz-ratio is omega = -t_z' / Z' with Z' the depth of R X1.
  const sf::RigidMotion m(sf::rotationY(0.044), Eigen::Vector3d(0.05, 0.0, -1.6));
  const sf::EpipolarLineField field(sf::fundamentalFromMotion(kittiK(), m), cv::Size(1242, 375),
                                    kittiK());
  for (const auto& c : correspondences(m, 100, 4)) {
    const Eigen::Vector3d X1 =
        kittiK().inverse() * Eigen::Vector3d(c.p1.x(), c.p1.y(), 1) * c.depth1;
    const double omega = -m.t.z() / (m.R * X1).z();
    const double d = sf::disparityFromOmega(field.delta(c.p1), omega);
    EXPECT_LT((field.position(c.p1, d) - c.p2).norm(), 1e-3);
  }
}
