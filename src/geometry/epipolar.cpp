#include "semantic_flow/geometry/epipolar.h"

#include <cmath>
#include <limits>

#include <Eigen/SVD>

#include "semantic_flow/error.h"

namespace semantic_flow {

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d s;
  s << 0.0, -v.z(), v.y(), v.z(), 0.0, -v.x(), -v.y(), v.x(), 0.0;
  return s;
}

Eigen::Matrix3d essentialFromMotion(const Eigen::Matrix3d& R, const Eigen::Vector3d& t) {
  return skew(t) * R;
}

Eigen::Matrix3d fundamentalFromMotion(const Eigen::Matrix3d& K1, const Eigen::Matrix3d& K2,
                                      const Eigen::Matrix3d& R, const Eigen::Vector3d& t) {
  // A translation below a micrometre is a pure rotation for any scene in metres.
  if (t.norm() < 1e-9) return Eigen::Matrix3d::Zero();
  const Eigen::Matrix3d F =
      K2.inverse().transpose() * essentialFromMotion(R, t.normalized()) * K1.inverse();
  return F / F.norm();
}

Eigen::Matrix3d fundamentalFromMotion(const Eigen::Matrix3d& K, const Eigen::Matrix3d& R,
                                      const Eigen::Vector3d& t) {
  return fundamentalFromMotion(K, K, R, t);
}

namespace {

// Distance of the homogeneous point x from the line l (both in the same image).
double pointLineDistance(const Eigen::Vector3d& l, const Eigen::Vector3d& x) {
  const double n = std::hypot(l.x(), l.y());
  if (n < 1e-300) return std::numeric_limits<double>::infinity();
  return std::abs(l.dot(x)) / n;
}

}  // namespace

double epipolarDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                        const Eigen::Vector2d& p2) {
  if (isZeroFundamental(F)) return 0.0;
  return pointLineDistance(F * p1.homogeneous(), p2.homogeneous());
}

double signedSampsonDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                             const Eigen::Vector2d& p2) {
  if (isZeroFundamental(F)) return 0.0;
  const Eigen::Vector3d x1 = p1.homogeneous();
  const Eigen::Vector3d x2 = p2.homogeneous();
  const Eigen::Vector3d l2 = F * x1;
  const Eigen::Vector3d l1 = F.transpose() * x2;
  const double den = l2.x() * l2.x() + l2.y() * l2.y() + l1.x() * l1.x() + l1.y() * l1.y();
  if (den < 1e-300) return std::numeric_limits<double>::infinity();
  return x2.dot(l2) / std::sqrt(den);
}

double sampsonDistance(const Eigen::Matrix3d& F, const Eigen::Vector2d& p1,
                       const Eigen::Vector2d& p2) {
  return std::abs(signedSampsonDistance(F, p1, p2));
}

Epipoles epipoles(const Eigen::Matrix3d& F) {
  if (isZeroFundamental(F))
    throw Error("epipoles: F is zero (no translation), the epipoles are undefined");
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(F, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Epipoles e;
  e.e1 = svd.matrixV().col(2);
  e.e2 = svd.matrixU().col(2);
  if (e.e1.z() < 0) e.e1 = -e.e1;
  if (e.e2.z() < 0) e.e2 = -e.e2;
  return e;
}

}  // namespace semantic_flow
