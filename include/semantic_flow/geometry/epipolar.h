#pragma once
// Two-view epipolar geometry from known motion.
//
// Convention (used throughout the project, also by the synthetic ground truth): a rigid motion
// (R, t) maps camera-1 coordinates to camera-2 coordinates, X2 = R * X1 + t. For a static scene
// that is the ego motion; for a moving object it is the object's apparent motion in camera
// coordinates. The essential matrix is E = [t]x R and the fundamental matrix
// F = K2^-T [t]x R K1^-1, so that x2^T F x1 = 0 for homogeneous pixels x1 = (u1, v1, 1) of image
// 1 and x2 of image 2 (pixel coordinates as OpenCV's: integer values at pixel centres).
#include <cmath>
#include <limits>

#include <Eigen/Core>

#include "semantic_flow/geometry/rigid_motion.h"

namespace semantic_flow {

// The cross-product matrix: skew(v) * w == v.cross(w).
Eigen::Matrix3d skew(const Eigen::Vector3d& v);

// E = [t]x R (not normalised).
Eigen::Matrix3d essentialFromMotion(const Eigen::Matrix3d& R, const Eigen::Vector3d& t);

// F = K2^-T [t]x R K1^-1, scaled to unit Frobenius norm (F is defined up to scale). When t is
// (numerically) zero the two views are related by a homography, no epipolar constraint exists and
// the zero matrix is returned; callers must treat a zero F as "no constraint".
Eigen::Matrix3d fundamentalFromMotion(const Eigen::Matrix3d& K1, const Eigen::Matrix3d& K2,
                                      const Eigen::Matrix3d& R, const Eigen::Vector3d& t);
Eigen::Matrix3d fundamentalFromMotion(const Eigen::Matrix3d& K, const Eigen::Matrix3d& R,
                                      const Eigen::Vector3d& t);
inline Eigen::Matrix3d fundamentalFromMotion(const Eigen::Matrix3d& K, const RigidMotion& m) {
  return fundamentalFromMotion(K, m.R, m.t);
}

// Every coefficient exactly 0: "no F" (the distances below are 0 for it, epipoles() throws).
inline bool isZeroFundamental(const Eigen::Matrix3d& F) {
  return F.cwiseAbs().maxCoeff() == 0.0;
}

// Distance in pixels of p2 (image 2) from the epipolar line F * p1: |x2^T F x1| / |(F x1)_12|.
// Returns 0 for a zero F (no constraint) and +inf when F*x1 is not a line (p1 is the epipole of
// a non-zero F, where every p2 is consistent; it is reported as inf so callers notice it).
double epipolarDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                        const Eigen::Vector2d& p2);
// Symmetric variant: the mean of the distance of p2 from F p1 (image 2) and of p1 from F^T p2
// (image 1); 0 for a zero F, +inf when either is not a line. Inline because RANSAC ranks every
// hypothesis with it over thousands of matches (10 % of a pipeline profile out of line, with
// std::hypot): both distances share the residual x2^T F x1, and the line norms use sqrt (line
// coefficients of a unit-norm F on pixel coordinates are far from overflow).
inline double symmetricEpipolarDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                                        const Eigen::Vector2d& p2) {
  if (isZeroFundamental(F)) return 0.0;
  const auto distance = [](double residual, double a, double b) {
    const double n2 = a * a + b * b;
    return n2 > 1e-300 ? residual / std::sqrt(n2) : std::numeric_limits<double>::infinity();
  };
  const double x1 = p1.x(), y1 = p1.y(), x2 = p2.x(), y2 = p2.y();
  const double a2 = F(0, 0) * x1 + F(0, 1) * y1 + F(0, 2);  // F x1: line in image 2
  const double b2 = F(1, 0) * x1 + F(1, 1) * y1 + F(1, 2);
  const double c2 = F(2, 0) * x1 + F(2, 1) * y1 + F(2, 2);
  const double a1 = F(0, 0) * x2 + F(1, 0) * y2 + F(2, 0);  // F^T x2: line in image 1
  const double b1 = F(0, 1) * x2 + F(1, 1) * y2 + F(2, 1);
  const double residual = std::abs(a2 * x2 + b2 * y2 + c2);
  return 0.5 * (distance(residual, a1, b1) + distance(residual, a2, b2));
}
// First-order geometric error (Sampson distance, in pixels).
double sampsonDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                       const Eigen::Vector2d& p2);
// The same with the sign of the algebraic residual x2^T F x1, smooth through zero (what a
// least-squares refinement differentiates); 0 for a zero F, +inf when F p1 and F^T p2 are not
// lines.
double signedSampsonDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                             const Eigen::Vector2d& p2);

// The epipoles as homogeneous unit vectors: e1 in image 1 (F * e1 = 0, the projection of camera
// 2's centre) and e2 in image 2 (F^T * e2 = 0), signed so that the last coordinate is >= 0. For
// a forward-moving camera e1 is the focus of expansion. Throws semantic_flow::Error for a zero F.
struct Epipoles {
  Eigen::Vector3d e1;
  Eigen::Vector3d e2;
};
Epipoles epipoles(const Eigen::Matrix3d& F);

}  // namespace semantic_flow
