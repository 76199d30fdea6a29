// Tests of the scene triangulation (flow_triangulation.h) on exact synthetic geometry: the
// generator's ground-truth flow and motions must give back its ground-truth depths.
#include <gtest/gtest.h>

#include "geometry_test_camera.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <vector>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/flow_triangulation.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace semantic_flow {
namespace {

using test::kittiK;

const cv::Size kSize(621, 188);  // half of KITTI's 1242x375

double angleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return std::acos(std::clamp(a.normalized().dot(b.normalized()), -1.0, 1.0)) * 180.0 / M_PI;
}

double rotationDeg(const Eigen::Matrix3d& A, const Eigen::Matrix3d& B) {
  return Eigen::AngleAxisd(A.transpose() * B).angle() * 180.0 / M_PI;
}

double quantile(std::vector<double> v, double q) {
  if (v.empty()) return std::nan("");
  const size_t i = std::min(v.size() - 1, static_cast<size_t>(q * (v.size() - 1)));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(i), v.end());
  return v[i];
}

const ObjectTruth* objectTruth(const SyntheticPair& p, int id) {
  for (const ObjectTruth& o : p.objects)
    if (o.instance_id == id) return &o;
  return nullptr;
}

// Relative depth errors |z - depth1| / depth1 of the points of one instance (all: -1).
std::vector<double> depthErrors(const SceneTriangulation& s, const SyntheticPair& p, int id) {
  std::vector<double> e;
  for (const ScenePoint& pt : s.points) {
    if (id >= 0 && pt.instance_id != id) continue;
    const double gt = p.depth1.at<float>(pt.v, pt.u);
    e.push_back(std::abs(pt.X.z() - gt) / gt);
  }
  return e;
}

std::vector<RigidPartGeometry> groundTruthParts(const SyntheticPair& p, bool object_scale,
                                                bool background_metric) {
  std::vector<RigidPartGeometry> parts;
  RigidPartGeometry bg;
  bg.F = p.F_background;
  if (background_metric) bg.translation_norm = p.ego.t.norm();
  parts.push_back(bg);
  for (const ObjectTruth& o : p.objects) {
    RigidPartGeometry g;
    g.instance_id = o.instance_id;
    g.F = o.F;
    if (object_scale) g.translation_norm = o.motion.t.norm();
    parts.push_back(g);
  }
  return parts;
}

TEST(Triangulation, MidpointOfExactRaysIsThePoint) {
  const Eigen::Matrix3d K = kittiK();
  const RigidMotion m(rotationY(0.02) * rotationX(-0.01), Eigen::Vector3d(0.1, -0.02, -1.0));
  for (const Eigen::Vector3d& X :
       {Eigen::Vector3d(3, 1.2, 12), Eigen::Vector3d(-8, -2, 40), Eigen::Vector3d(0.5, 1.6, 5)}) {
    const Eigen::Vector2d p = test::project(K, X);
    const Eigen::Vector2d u = test::project(K, m.apply(X)) - p;
    Eigen::Vector3d Y;
    double parallax = 0;
    ASSERT_TRUE(triangulateMidpoint(m, K.inverse(), p, u, &Y, &parallax));
    EXPECT_LT((Y - X).norm(), 1e-9 * X.norm());
    EXPECT_GT(parallax, 0.0);
  }
  // A point at infinity (flow = the rotation's alone): parallel rays.
  const RigidMotion rot(rotationY(0.02), Eigen::Vector3d::Zero());
  const Eigen::Vector2d p(300, 100);
  const Eigen::Vector2d q = (K * rot.R * K.inverse() * p.homogeneous()).hnormalized();
  Eigen::Vector3d Y;
  EXPECT_FALSE(triangulateMidpoint(rot, K.inverse(), p, q - p, &Y));
}

TEST(Triangulation, MotionFromFundamentalIsTheEgoMotion) {
  for (int index = 0; index < 3; ++index) {
    const SyntheticPair p = generatePair(31, index, kSize);
    if (p.ego.t.norm() < 0.2) continue;  // a (nearly) standing car: no epipolar geometry
    SCOPED_TRACE("pair " + std::to_string(index));
    const MotionFromFlow m =
        motionFromFundamental(p.F_background, p.K, p.flow_occ, p.instance == 0);
    ASSERT_TRUE(m.ok) << m.reason;
    EXPECT_NEAR(m.motion.t.norm(), 1.0, 1e-12);
    EXPECT_LT(angleDeg(m.motion.t, p.ego.t), 1e-3);  // the sign too: cheirality
    EXPECT_LT(rotationDeg(m.motion.R, p.ego.R), 1e-3);
    EXPECT_GT(m.in_front, 0.99 * m.samples);
  }
}

TEST(Triangulation, BackgroundDepthsAreTheGroundTruthsUpToTheEgoTranslation) {
  const SyntheticPair p = generatePair(32, 0, kSize);
  ASSERT_GT(p.ego.t.norm(), 0.2);
  const double t = p.ego.t.norm();
  TriangulationOptions o;
  o.max_depth = 1e6;  // keep everything: the test is about exactness
  // Up to scale (|t| = 1): depth * |t| is the ground truth.
  const SceneTriangulation unit =
      triangulateScene(p.flow_occ, p.instance, groundTruthParts(p, false, false), p.K, o);
  ASSERT_FALSE(unit.parts.empty());
  ASSERT_TRUE(unit.parts[0].included) << unit.parts[0].reason;
  EXPECT_FALSE(unit.parts[0].metric);
  std::vector<double> e;
  for (const ScenePoint& pt : unit.points) {
    if (pt.instance_id != 0) continue;
    const double gt = p.depth1.at<float>(pt.v, pt.u);
    e.push_back(std::abs(pt.X.z() * t - gt) / gt);
  }
  const int gt_pixels = cv::countNonZero(p.flow_occ.valid & (p.instance == 0));
  ASSERT_GT(static_cast<int>(e.size()), gt_pixels / 2) << "most background pixels triangulate";
  EXPECT_LT(quantile(e, 0.5), 1e-4);
  EXPECT_LT(quantile(e, 0.99), 2e-3);
  // Metric with the given |t|: the ground truth itself, and the depth map agrees.
  const SceneTriangulation metric =
      triangulateScene(p.flow_occ, p.instance, groundTruthParts(p, false, true), p.K, o);
  ASSERT_TRUE(metric.parts[0].metric);
  const std::vector<double> em = depthErrors(metric, p, 0);
  EXPECT_LT(quantile(em, 0.5), 1e-4);
  EXPECT_LT(quantile(em, 0.99), 2e-3);
  for (const ScenePoint& pt : metric.points) {
    ASSERT_FLOAT_EQ(metric.depth.at<float>(pt.v, pt.u), pt.X.z());
    // Every kept pixel is outside the epipole's disc.
    const Eigen::Vector3d e1 = epipoles(p.F_background).e1;
    if (pt.instance_id == 0 && e1.z() > 1e-9) {
      EXPECT_GE((Eigen::Vector2d(pt.u, pt.v) - e1.head<2>() / e1.z()).norm(),
                o.min_epipole_distance_px);
    }
  }
}

TEST(Triangulation, ObjectsAreExactWithTheirScaleAndPlausibleFromTheirRoadContact) {
  int checked = 0, dense = 0, placed = 0;
  std::vector<double> placement_errors;
  for (int index = 0; index < 6; ++index) {
    const SyntheticPair p = generatePair(33, index, kSize);
    if (p.ego.t.norm() < 0.2) continue;
    SCOPED_TRACE("pair " + std::to_string(index));
    TriangulationOptions o;
    o.max_depth = 1e6;
    const SceneTriangulation exact =
        triangulateScene(p.flow_occ, p.instance, groundTruthParts(p, true, true), p.K, o);
    const SceneTriangulation contact =
        triangulateScene(p.flow_occ, p.instance, groundTruthParts(p, false, true), p.K, o);
    ASSERT_EQ(exact.parts.size(), 1 + p.objects.size());
    for (size_t i = 1; i < exact.parts.size(); ++i) {
      const PartTriangulation& part = exact.parts[i];
      const ObjectTruth* truth = objectTruth(p, part.instance_id);
      ASSERT_NE(truth, nullptr);
      // Pixels with ground-truth flow (a near car at the border may leave image 2).
      const int with_flow = cv::countNonZero(p.flow_occ.valid & (p.instance == part.instance_id));
      if (truth->motion.t.norm() < 0.05 || with_flow < 300) continue;  // no depth to find
      ASSERT_TRUE(part.included) << "object " << part.instance_id << ": " << part.reason;
      EXPECT_LT(angleDeg(part.motion.t, truth->motion.t), 1e-2) << part.instance_id;
      // A car ahead moving with us is near its own epipole with little parallax: few of its
      // pixels are well-conditioned, but those are exact.
      const std::vector<double> e = depthErrors(exact, p, part.instance_id);
      if (!e.empty()) {
        EXPECT_LT(quantile(e, 0.5), 1e-3) << part.instance_id;
      }
      dense += static_cast<int>(e.size()) > with_flow / 2;
      ++checked;
      // The road-contact scale: close, not exact (see flow_triangulation.h).
      const PartTriangulation& c = contact.parts[i];
      if (!c.included) {
        EXPECT_NE(c.reason.find("left out"), std::string::npos);
        continue;
      }
      ++placed;
      EXPECT_TRUE(c.metric);
      const double err = quantile(depthErrors(contact, p, c.instance_id), 0.5);
      placement_errors.push_back(err);
      std::printf(
          "pair %d object %d (%s, %d px): contact scale %.3f vs |t| %.3f, median depth "
          "error %.1f %% (%d columns)\n",
          index, c.instance_id, truth->state.c_str(), truth->pixels, c.scale,
          truth->motion.t.norm(), 100 * err, c.contact_columns);
    }
  }
  EXPECT_GE(checked, 3) << "too few objects in the sample to test";
  EXPECT_GE(dense, checked / 2) << "most objects triangulate on most of their pixels";
  ASSERT_GE(placed, 5) << "the road contact placed almost no object";
  // Measured: 1.2 % median, 7.8 % at the 90th percentile over 31 objects (seed 33, 6 pairs).
  EXPECT_LT(quantile(placement_errors, 0.5), 0.04);
  EXPECT_LT(quantile(placement_errors, 0.9), 0.15);
}

TEST(Triangulation, RejectsFarPointsFlowOffTheLinesAndPartsWithoutGeometry) {
  const SyntheticPair p = generatePair(32, 0, kSize);
  TriangulationOptions o;
  const SceneTriangulation all =
      triangulateScene(p.flow_occ, p.instance, groundTruthParts(p, false, true), p.K, o);
  std::vector<double> z;
  for (const ScenePoint& pt : all.points)
    if (pt.instance_id == 0) z.push_back(pt.X.z());
  o.max_depth = quantile(z, 0.5);
  const SceneTriangulation near =
      triangulateScene(p.flow_occ, p.instance, groundTruthParts(p, false, true), p.K, o);
  for (const ScenePoint& pt : near.points) EXPECT_LE(pt.X.z(), o.max_depth);
  EXPECT_GT(near.parts[0].rejected.too_far, 0);
  EXPECT_LT(near.parts[0].points, all.parts[0].points);
  // Flow 3 px off every pixel's epipolar line (in image 2): rejected, nothing triangulates.
  FlowField off(p.flow_occ.flow.clone(), p.flow_occ.valid);
  for (int y = 0; y < kSize.height; ++y) {
    for (int x = 0; x < kSize.width; ++x) {
      const Eigen::Vector3d l = p.F_background * Eigen::Vector3d(x, y, 1);
      const Eigen::Vector2d n = l.head<2>().normalized();
      off.flow.at<cv::Vec2f>(y, x) +=
          cv::Vec2f(static_cast<float>(3 * n.x()), static_cast<float>(3 * n.y()));
    }
  }
  std::vector<RigidPartGeometry> bg_only = {groundTruthParts(p, false, true)[0]};
  const SceneTriangulation none = triangulateScene(off, p.instance, bg_only, p.K, o);
  EXPECT_EQ(none.parts[0].points, 0);
  EXPECT_GT(none.parts[0].rejected.off_epipolar, all.parts[0].points);
  // A part with a zero F, or an object when no background was triangulated: left out.
  std::vector<RigidPartGeometry> parts = groundTruthParts(p, false, false);
  parts[0].F.setZero();
  const SceneTriangulation left = triangulateScene(p.flow_occ, p.instance, parts, p.K, o);
  for (const PartTriangulation& part : left.parts) {
    EXPECT_FALSE(part.included) << part.instance_id;
    EXPECT_NE(part.reason.find("left out"), std::string::npos) << part.reason;
  }
  EXPECT_TRUE(left.points.empty());
}

TEST(Triangulation, BadInputThrows) {
  const SyntheticPair p = generatePair(32, 0, cv::Size(207, 63));
  const std::vector<RigidPartGeometry> parts = groundTruthParts(p, false, false);
  EXPECT_THROW(triangulateScene(p.flow_occ, cv::Mat::zeros(10, 10, CV_16U), parts, p.K), Error);
  EXPECT_THROW(triangulateScene(FlowField(), p.instance, parts, p.K), Error);
  EXPECT_THROW(triangulateScene(p.flow_occ, p.instance, parts, Eigen::Matrix3d::Zero()), Error);
  TriangulationOptions o;
  o.stride = 0;
  EXPECT_THROW(triangulateScene(p.flow_occ, p.instance, parts, p.K, o), Error);
}

}  // namespace
}  // namespace semantic_flow
