#include <cmath>
#include <random>

#include <gtest/gtest.h>

#include "geometry_test_camera.h"

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"

namespace semantic_flow {
namespace {

using test::kittiK;
using test::project;

TEST(Epipolar, SkewIsCrossProduct) {
  const Eigen::Vector3d v(0.3, -1.2, 2.5), w(-0.7, 0.4, 1.1);
  EXPECT_LT((skew(v) * w - v.cross(w)).norm(), 1e-12);
  EXPECT_LT((skew(v) + skew(v).transpose()).norm(), 1e-15);
}

TEST(Epipolar, FundamentalSatisfiedByProjectedPoints) {
  const Eigen::Matrix3d K = kittiK();
  const Eigen::Matrix3d R =
      (rotationY(0.04) * rotationX(-0.01) * rotationZ(0.005));  // camera 1 -> camera 2
  const Eigen::Vector3d t(0.05, 0.01, -1.3);                    // forward drive: t_z < 0
  const Eigen::Matrix3d F = fundamentalFromMotion(K, R, t);
  EXPECT_NEAR(F.norm(), 1.0, 1e-12);
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> ux(-15, 15), uy(-3, 1.6), uz(3, 80);
  for (int i = 0; i < 200; ++i) {
    const Eigen::Vector3d X1(ux(rng), uy(rng), uz(rng));
    const Eigen::Vector3d X2 = R * X1 + t;
    const Eigen::Vector2d p1 = project(K, X1), p2 = project(K, X2);
    EXPECT_LT(epipolarDistance(F, p1, p2), 1e-6);
    EXPECT_LT(symmetricEpipolarDistance(F, p1, p2), 1e-6);
    EXPECT_LT(sampsonDistance(F, p1, p2), 1e-6);
    // A point moved off its epipolar line by 3 px perpendicular to the line is 3 px away.
    const Eigen::Vector3d l = F * p1.homogeneous();
    const Eigen::Vector2d n = Eigen::Vector2d(l.x(), l.y()).normalized();
    EXPECT_NEAR(epipolarDistance(F, p1, p2 + 3.0 * n), 3.0, 1e-6);
  }
}

TEST(Epipolar, DifferentIntrinsicsVariant) {
  Eigen::Matrix3d K2 = kittiK();
  K2(0, 0) = 700;
  K2(0, 2) = 600;
  const Eigen::Matrix3d K1 = kittiK();
  const Eigen::Matrix3d R = rotationY(-0.02);
  const Eigen::Vector3d t(0.4, 0.0, -0.9);
  const Eigen::Matrix3d F = fundamentalFromMotion(K1, K2, R, t);
  const Eigen::Vector3d X1(-5.0, 1.5, 7.0);
  EXPECT_LT(epipolarDistance(F, project(K1, X1), project(K2, R * X1 + t)), 1e-6);
  // The same F does not hold for the wrong intrinsics.
  EXPECT_GT(
      epipolarDistance(fundamentalFromMotion(K1, R, t), project(K1, X1), project(K2, R * X1 + t)),
      1.0);
}

TEST(Epipolar, EpipolesAreNullVectors) {
  const Eigen::Matrix3d K = kittiK();
  const Eigen::Matrix3d R = rotationY(0.03);
  const Eigen::Vector3d t(0.1, -0.02, -1.5);
  const Eigen::Matrix3d F = fundamentalFromMotion(K, R, t);
  const Epipoles e = epipoles(F);
  EXPECT_LT((F * e.e1).norm(), 1e-9);
  EXPECT_LT((F.transpose() * e.e2).norm(), 1e-9);
  // e1 is the image of camera 2's centre in camera 1: C2 = -R^T t.
  const Eigen::Vector2d c2_in_1 = project(K, -(R.transpose() * t));
  EXPECT_LT((e.e1.hnormalized() - c2_in_1).norm(), 1e-6);
  // e2 is the image of camera 1's centre (origin) in camera 2: t.
  EXPECT_LT((e.e2.hnormalized() - project(K, t)).norm(), 1e-6);
}

TEST(Epipolar, ZeroTranslationGivesNoConstraint) {
  const Eigen::Matrix3d F =
      fundamentalFromMotion(kittiK(), rotationY(0.02), Eigen::Vector3d(0, 0, 0));
  EXPECT_EQ(F.norm(), 0.0);
  EXPECT_EQ(epipolarDistance(F, Eigen::Vector2d(1, 2), Eigen::Vector2d(300, 4)), 0.0);
  EXPECT_THROW(epipoles(F), Error);
}

TEST(RigidMotion, ComposeAndInverse) {
  const RigidMotion a(rotationY(0.3) * rotationX(0.1), Eigen::Vector3d(1, 2, 3));
  const RigidMotion b(rotationZ(-0.2), Eigen::Vector3d(-0.5, 0.1, 2));
  const Eigen::Vector3d X(0.3, -0.7, 5);
  EXPECT_LT(((a * b).apply(X) - a.apply(b.apply(X))).norm(), 1e-12);
  EXPECT_LT((a.inverse().apply(a.apply(X)) - X).norm(), 1e-12);
  // Positive yaw turns the optical axis to the right.
  EXPECT_GT((rotationY(0.1) * Eigen::Vector3d::UnitZ()).x(), 0.0);
}

}  // namespace
}  // namespace semantic_flow
