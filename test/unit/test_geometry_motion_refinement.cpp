// Tests of the robust Levenberg-Marquardt refinement of a calibrated two-view motion.
#include <gtest/gtest.h>

#include "geometry_test_camera.h"

#include <random>
#include <vector>

#include <Eigen/Geometry>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/motion_refinement.h"

namespace semantic_flow {
namespace {

using test::kittiK;
using test::project;

struct Matches {
  std::vector<Eigen::Vector2d> p1, p2;
};

// A forward drive (the case where the epipole is hard to pin down): points of a road and two
// facades seen from two positions 1 m apart with a small yaw; Gaussian noise; a share of the
// second-image points replaced by random pixels.
Matches forwardDrive(const Eigen::Matrix3d& K, const Eigen::Matrix3d& R, const Eigen::Vector3d& t,
                     int n, double noise_px, double outlier_ratio, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> along(8, 60), across(-6, 6), up(-1.6, 4), unit(0, 1);
  std::uniform_real_distribution<double> u(0, 1242), v(0, 375);
  std::normal_distribution<double> noise(0, noise_px);
  Matches m;
  while (static_cast<int>(m.p1.size()) < n) {
    const double kind = unit(rng);
    Eigen::Vector3d X;
    if (kind < 0.4) {
      X = {across(rng), 1.6, along(rng)};  // road, 1.6 m below the camera
    } else {
      X = {kind < 0.7 ? -6.0 : 6.0, -up(rng), along(rng)};  // facades
    }
    const Eigen::Vector3d X2 = R * X + t;
    if (X2.z() < 1) continue;
    const Eigen::Vector2d a = project(K, X), b = project(K, X2);
    if (a.x() < 0 || a.x() >= 1242 || a.y() < 0 || a.y() >= 375) continue;
    if (b.x() < 0 || b.x() >= 1242 || b.y() < 0 || b.y() >= 375) continue;
    m.p1.push_back(a + Eigen::Vector2d(noise(rng), noise(rng)));
    m.p2.push_back(unit(rng) < outlier_ratio
                       ? Eigen::Vector2d(u(rng), v(rng))
                       : Eigen::Vector2d(b + Eigen::Vector2d(noise(rng), noise(rng))));
  }
  return m;
}

const Eigen::Matrix3d kR = Eigen::AngleAxisd(0.01, Eigen::Vector3d::UnitY()).toRotationMatrix();
const Eigen::Vector3d kT = Eigen::Vector3d(0.05, -0.01, -1.0);  // forward: X2 = X1 - drive

// Image-1 epipole (focus of expansion) of a motion, pixels.
Eigen::Vector2d epipole(const Eigen::Matrix3d& K, const Eigen::Vector3d& t) {
  return (K * t).hnormalized();
}

// How far t's epipole is from the true one, pixels.
double epipoleErrorPx(const Eigen::Matrix3d& K, const Eigen::Vector3d& t) {
  return (epipole(K, t) - epipole(K, kT)).norm();
}

// A start a few pixels of epipole and a few milliradians of rotation away from the truth.
void perturbedStart(Eigen::Matrix3d* R, Eigen::Vector3d* t) {
  *R = Eigen::AngleAxisd(0.004, Eigen::Vector3d(0.3, 1, -0.2).normalized()) * kR;
  *t = (kT.normalized() + Eigen::Vector3d(0.012, -0.008, 0)).normalized();
}

TEST(MotionRefinement, ConvergesToTheTruthOnExactMatches) {
  const Eigen::Matrix3d K = kittiK();
  const Matches m = forwardDrive(K, kR, kT, 200, 0.0, 0.0, 1);
  Eigen::Matrix3d R;
  Eigen::Vector3d t;
  perturbedStart(&R, &t);
  const double start_px = epipoleErrorPx(K, t);
  ASSERT_GT(start_px, 5.0);
  MotionRefinementOptions o;
  o.inlier_threshold_px = 50;  // the start is far off: keep every match
  const MotionRefinement r = refineMotion(m.p1, m.p2, K, &R, &t, o);
  EXPECT_TRUE(r.refined);
  EXPECT_EQ(r.matches_used, 200);
  EXPECT_LT(r.cost_after, 1e-6 * r.cost_before);
  EXPECT_LT(epipoleErrorPx(K, t), 1e-3);
  EXPECT_LT(Eigen::AngleAxisd(R * kR.transpose()).angle(), 1e-7);
  EXPECT_NEAR(t.norm(), 1.0, 1e-12);
}

TEST(MotionRefinement, NoisyMatchesWithOutliersMoveTheEpipoleTowardsTheTruth) {
  const Eigen::Matrix3d K = kittiK();
  // SIFT-like noise (0.1 px) and 20 % mismatches; the start is the truth moved by ~10 px of
  // epipole, as the 5-point RANSAC's minimal-sample solutions were on the synthetic scenes.
  const Matches m = forwardDrive(K, kR, kT, 400, 0.1, 0.2, 7);
  Eigen::Matrix3d R;
  Eigen::Vector3d t;
  perturbedStart(&R, &t);
  const double start_px = epipoleErrorPx(K, t);
  MotionRefinementOptions o;
  o.inlier_threshold_px = 3;
  const MotionRefinement r = refineMotion(m.p1, m.p2, K, &R, &t, o);
  EXPECT_TRUE(r.refined);
  EXPECT_LT(r.cost_after, r.cost_before);
  EXPECT_LT(r.matches_used, 400);  // most mismatches are beyond 3 px of their lines
  const double end_px = epipoleErrorPx(K, t);
  EXPECT_LT(end_px, 0.2 * start_px) << "start " << start_px << " px, end " << end_px << " px";
  EXPECT_LT(Eigen::AngleAxisd(R * kR.transpose()).angle(), 5e-4);
}

TEST(MotionRefinement, TooFewMatchesLeaveTheMotionAlone) {
  const Eigen::Matrix3d K = kittiK();
  const Matches m = forwardDrive(K, kR, kT, 7, 0.0, 0.0, 3);
  Eigen::Matrix3d R;
  Eigen::Vector3d t;
  perturbedStart(&R, &t);
  const Eigen::Matrix3d R0 = R;
  const Eigen::Vector3d t0 = t;
  const MotionRefinement r = refineMotion(m.p1, m.p2, K, &R, &t);
  EXPECT_FALSE(r.refined);
  EXPECT_EQ(R, R0);
  EXPECT_EQ(t, t0);
  // Zero translation: no epipolar geometry to refine.
  Eigen::Vector3d zero = Eigen::Vector3d::Zero();
  EXPECT_FALSE(refineMotion(m.p1, m.p2, K, &R, &zero).refined);
}

TEST(MotionRefinement, BadArgumentsThrow) {
  const Eigen::Matrix3d K = kittiK();
  const Matches m = forwardDrive(K, kR, kT, 20, 0.0, 0.0, 4);
  Eigen::Matrix3d R = kR;
  Eigen::Vector3d t = kT;
  EXPECT_THROW(refineMotion(m.p1, m.p2, K, nullptr, &t), Error);
  EXPECT_THROW(refineMotion(m.p1, {}, K, &R, &t), Error);
  EXPECT_THROW(refineMotion(m.p1, m.p2, Eigen::Matrix3d::Zero(), &R, &t), Error);
  MotionRefinementOptions o;
  o.scale_px = 0;
  EXPECT_THROW(refineMotion(m.p1, m.p2, K, &R, &t, o), Error);
}

}  // namespace
}  // namespace semantic_flow
