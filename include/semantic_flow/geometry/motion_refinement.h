// Robust refinement of a calibrated two-view motion (R, t) on the matches' Sampson distances.
#pragma once

#include <vector>

#include <Eigen/Core>

namespace semantic_flow {

struct MotionRefinementOptions {
  // Matches whose Sampson distance under the start is above this (pixels) are left out.
  double inlier_threshold_px = 1.0;
  // Scale of the Cauchy loss rho(r) = s^2 log(1 + r^2 / s^2) (pixels): matches within a few s of
  // their epipolar lines pull with nearly full weight, the rest fade. It should be of the order
  // of the keypoint noise (SIFT at its own resolution: ~0.1 px).
  double scale_px = 0.1;
  int max_iterations = 30;
};

struct MotionRefinement {
  bool refined = false;  // false: fewer than 8 usable matches, or no step lowered the cost
  int matches_used = 0;  // matches within the inlier threshold of the start
  int iterations = 0;
  double cost_before = 0, cost_after = 0;  // sum of the Cauchy loss over matches_used
};

// Levenberg-Marquardt over the 5 degrees of freedom of a calibrated motion X2 = R X1 + t (3 for R
// as a left-multiplied rotation vector, 2 for the direction of t on the unit sphere), minimising
// the Cauchy loss of the Sampson distances (in pixels) of the matches p1[i] <-> p2[i] under
// F = K^-T [t]x R K^-1. R and t are updated in place; |t| = 1 on return.
//
// Why: OpenCV's 5-point RANSAC returns its minimal-sample E, scored by inlier count, without a
// final fit to all its inliers. On 6 synthetic pairs at half scale its epipole was 3-63 px off
// while the true motion fitted the same SIFT matches better (median symmetric distance
// 0.05-0.20 px against 0.10-0.26 px).
// Gold-standard refinement of the RANSAC result on its inliers is what Hartley & Zisserman
// (sec. 11.4.3) prescribe; the robust loss keeps the near-threshold matches (a mismatch close
// to its line) from pulling it.
MotionRefinement refineMotion(const std::vector<Eigen::Vector2d>& p1,
                              const std::vector<Eigen::Vector2d>& p2, const Eigen::Matrix3d& K,
                              Eigen::Matrix3d* R, Eigen::Vector3d* t,
                              const MotionRefinementOptions& options = MotionRefinementOptions());

}  // namespace semantic_flow
