#pragma once
// The 1D parameterisation of flow along epipolar lines (Yamaguchi et al., CVPR 2013; paper
// section 4.2-4.3).
//
// Flow is split into a rotational part u_w(p) and a translational part along the epipolar line.
// Yamaguchi linearise the rotation with the five-parameter instantaneous rotational field
//     u_w = ( a1 - a3 y' + a4 x'^2 + a5 x'y',  a2 + a3 x' + a4 x'y' + a5 y'^2 )
// and fit it so that p + u_w(p) lies on the epipolar line of p. Measured here: with five free
// parameters that fit is degenerate for forward driving -- (a4 x' + a5 y') (x', y') is a radial
// field, i.e. a motion *along* the lines when the epipole is near the centre -- and absorbs
// 6-8 px of expansion (test RotationalModelRecoversASmallRotation), which would corrupt the
// vz-ratios. We therefore tie the parameters through the focal length as the model's own
// derivation does (a1 = f w_y, a2 = -f w_x, a3 = w_z, a4 = w_y / f, a5 = -w_x / f): three
// unknowns w = (w_x, w_y, w_z), linear least squares for the start, then Gauss-Newton on the
// exact rotation u_w(p) = pi(K R(w) K^-1 p) - p, which removes the linearisation error
// (f w^2 ~ 2 px at 3 deg of yaw). K is the camera's when known, else assumedIntrinsics().
//
// After removing u_w the two views differ by a translation only, so every match lies on
// the line through the rotated point q = p + u_w(p) and the epipole o' of image 2:
//     p' = q + d * dir(q),  dir(q) = (q - o') / |q - o'|        (disparity d, in pixels)
//     p' = o' + (q - o') / (1 - omega)                          (vz-ratio omega = v_z / Z_p)
// so d = |q - o'| * omega / (1 - omega). d > 0 is expansion (moving towards the object), d < 0
// contraction. When the epipole is at infinity (motion parallel to the image plane, e.g. a car
// crossing in front of a static camera) dir is the constant direction of the epipole and the
// vz-ratio is undefined (omega = 0 everywhere): the per-object stage therefore works with d,
// which covers both cases, and the background stage with omega, as the paper does.
#include <Eigen/Core>
#include <opencv2/core.hpp>

namespace semantic_flow {

// Intrinsics guessed from the image size when none are known: principal point at the centre,
// f = 0.58 * width (KITTI's colour cameras: 721.5 / 1242; typical of automotive cameras).
Eigen::Matrix3d assumedIntrinsics(cv::Size size);

struct RotationalFlow {
  Eigen::Vector3d w = Eigen::Vector3d::Zero();  // rotation vector (axis * angle), camera frame
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  Eigen::Matrix3d H = Eigen::Matrix3d::Identity();     // K R(w) K^-1, the infinite homography
  Eigen::Vector2d at(const Eigen::Vector2d& p) const;  // u_w(p)
};

// Fit of the rotation so that p + u_w(p) lies on F p for the pixels of `region` (CV_8U mask,
// != 0; empty = the whole image of `size`) on a grid of `step` px. A small ridge term keeps the
// fit well posed for tiny regions (it pulls w towards 0 along unconstrained directions).
// Throws for a zero F.
RotationalFlow fitRotationalFlow(const Eigen::Matrix3d& F, cv::Size size, const Eigen::Matrix3d& K,
                                 const cv::Mat& region = cv::Mat(), int step = 8);

// Per-pixel geometry of the 1D search for one rigid part of the scene.
class EpipolarLineField {
 public:
  // F: x2^T F x1 = 0. The rotational model is fitted on `region` (see fitRotationalFlow).
  EpipolarLineField(const Eigen::Matrix3d& F, cv::Size size, const Eigen::Matrix3d& K,
                    const cv::Mat& region = cv::Mat());

  const Eigen::Matrix3d& F() const { return F_; }
  const RotationalFlow& rotation() const { return rot_; }
  // The epipole of image 2 in pixels; meaningful only when !epipoleAtInfinity().
  const Eigen::Vector2d& epipole() const { return epipole_; }
  bool epipoleAtInfinity() const { return at_infinity_; }

  // q = p + u_w(p), projected onto the epipolar line F p (so it lies on it exactly).
  Eigen::Vector2d rotated(const Eigen::Vector2d& p) const;
  // Unit direction of increasing disparity along p's epipolar line at q (away from o').
  Eigen::Vector2d direction(const Eigen::Vector2d& p) const;
  // Position in image 2 of disparity d, and the disparity of a point of image 2 (its
  // projection on the line), so that disparity(p, position(p, d)) == d.
  Eigen::Vector2d position(const Eigen::Vector2d& p, double d) const;
  double disparity(const Eigen::Vector2d& p, const Eigen::Vector2d& p2) const;
  // Distance |q - o'| (delta_p in the paper); +inf when the epipole is at infinity.
  double delta(const Eigen::Vector2d& p) const;

  // Dense maps for the kernels (CV_32FC2, size of the image): q and dir for every pixel.
  void maps(cv::Mat& rotated_points, cv::Mat& directions) const;

 private:
  Eigen::Matrix3d F_;
  RotationalFlow rot_;
  Eigen::Vector2d epipole_ = Eigen::Vector2d::Zero();
  Eigen::Vector2d infinity_dir_ = Eigen::Vector2d::UnitX();
  bool at_infinity_ = false;
  cv::Size size_;
};

// vz-ratio <-> disparity along the line (paper eq. for d(p, Z_p)); omega < 1.
inline double disparityFromOmega(double delta, double omega) {
  return delta * omega / (1.0 - omega);
}
inline double omegaFromDisparity(double delta, double d) {
  return d / (delta + d);
}

}  // namespace semantic_flow
