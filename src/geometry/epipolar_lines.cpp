#include "semantic_flow/geometry/epipolar_lines.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include <Eigen/Dense>
#include <Eigen/Geometry>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"

namespace semantic_flow {
namespace {

// The epipolar line F p with (a, b) of unit length, or false when F p is not a line.
bool unitLine(const Eigen::Matrix3d& F, const Eigen::Vector2d& p, Eigen::Vector3d& l) {
  l = F * Eigen::Vector3d(p.x(), p.y(), 1.0);
  const double n = std::hypot(l(0), l(1));
  if (!(n > 1e-15)) return false;
  l /= n;
  return true;
}

Eigen::Matrix3d rotationFromVector(const Eigen::Vector3d& w) {
  const double angle = w.norm();
  if (angle < 1e-15) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(angle, w / angle).toRotationMatrix();
}

struct LineSample {
  Eigen::Vector2d p;
  Eigen::Vector3d l;  // unit epipolar line of p in image 2
};

// Signed distance of the rotated point H p from p's epipolar line.
double residual(const Eigen::Matrix3d& H, const LineSample& s) {
  const Eigen::Vector3d q = H * Eigen::Vector3d(s.p.x(), s.p.y(), 1.0);
  return s.l(0) * q(0) / q(2) + s.l(1) * q(1) / q(2) + s.l(2);
}

// Small-angle start. With X2 = (I + [w]x) X and x', y' relative to the principal point:
//   u_w = -(x'y'/f) w_x + (f + x'^2/f) w_y - y' w_z
//   v_w = -(f + y'^2/f) w_x + (x'y'/f) w_y + x' w_z
// (Yamaguchi's five-parameter field with a1 = f w_y, a2 = -f w_x, a3 = w_z, a4 = w_y / f,
// a5 = -w_x / f in this sign convention).
Eigen::Matrix<double, 2, 3> smallAngleBasis(double x, double y, double f) {
  Eigen::Matrix<double, 2, 3> B;
  // columns: w_x, w_y, w_z
  B << -x * y / f, f + x * x / f, -y,  //
      -(f + y * y / f), x * y / f, x;
  return B;
}

}  // namespace

Eigen::Matrix3d assumedIntrinsics(cv::Size size) {
  Eigen::Matrix3d K;
  const double f = 0.58 * size.width;
  K << f, 0, (size.width - 1) / 2.0, 0, f, (size.height - 1) / 2.0, 0, 0, 1;
  return K;
}

Eigen::Vector2d RotationalFlow::at(const Eigen::Vector2d& p) const {
  const Eigen::Vector3d q = H * Eigen::Vector3d(p.x(), p.y(), 1.0);
  return q.head<2>() / q(2) - p;
}

RotationalFlow fitRotationalFlow(const Eigen::Matrix3d& F, cv::Size size, const Eigen::Matrix3d& K,
                                 const cv::Mat& region, int step) {
  if (F.norm() < 1e-12) throw Error("fitRotationalFlow: zero fundamental matrix");
  if (!region.empty() && (region.size() != size || region.type() != CV_8UC1)) {
    throw Error("fitRotationalFlow: region must be a CV_8U mask of the image size");
  }
  std::vector<LineSample> samples;
  step = std::max(1, step);
  for (int y = step / 2; y < size.height; y += step) {
    for (int x = step / 2; x < size.width; x += step) {
      if (!region.empty() && !region.at<uchar>(y, x)) continue;
      LineSample s{Eigen::Vector2d(x, y), Eigen::Vector3d::Zero()};
      if (unitLine(F, s.p, s.l)) samples.push_back(s);
    }
  }
  RotationalFlow rot;
  rot.K = K;
  if (samples.empty()) return rot;
  const double f = 0.5 * (K(0, 0) + K(1, 1));
  const Eigen::Vector2d c(K(0, 2), K(1, 2));
  // Linear start: l . (p + B w, 1) = 0.
  Eigen::Matrix3d AtA = Eigen::Matrix3d::Zero();
  Eigen::Vector3d Atb = Eigen::Vector3d::Zero();
  for (const auto& s : samples) {
    const Eigen::Vector2d d = s.p - c;
    const Eigen::RowVector3d row = s.l.head<2>().transpose() * smallAngleBasis(d.x(), d.y(), f);
    AtA += row.transpose() * row;
    Atb += row.transpose() * -(s.l(0) * s.p.x() + s.l(1) * s.p.y() + s.l(2));
  }
  const double ridge = 1e-9 * std::max(AtA.trace(), 1e-12);
  const Eigen::Matrix3d reg = ridge * Eigen::Matrix3d::Identity();
  Eigen::Vector3d w = (AtA + reg).ldlt().solve(Atb);
  // Gauss-Newton on the exact rotation (numerical Jacobian; three unknowns).
  const Eigen::Matrix3d Kinv = K.inverse();
  // Explicit return type: an `auto` lambda would return a dangling Eigen product expression.
  auto homography = [&](const Eigen::Vector3d& v) -> Eigen::Matrix3d {
    return K * rotationFromVector(v) * Kinv;
  };
  for (int it = 0; it < 6; ++it) {
    const Eigen::Matrix3d H = homography(w);
    Eigen::Matrix3d JtJ = Eigen::Matrix3d::Zero();
    Eigen::Vector3d Jtr = Eigen::Vector3d::Zero();
    const double h = 1e-7;
    const Eigen::Matrix3d Hx = homography(w + Eigen::Vector3d(h, 0, 0));
    const Eigen::Matrix3d Hy = homography(w + Eigen::Vector3d(0, h, 0));
    const Eigen::Matrix3d Hz = homography(w + Eigen::Vector3d(0, 0, h));
    for (const auto& s : samples) {
      const double r = residual(H, s);
      const Eigen::RowVector3d J((residual(Hx, s) - r) / h, (residual(Hy, s) - r) / h,
                                 (residual(Hz, s) - r) / h);
      JtJ += J.transpose() * J;
      Jtr += J.transpose() * r;
    }
    // Levenberg-style damping scaled to this Jacobian keeps the step defined when a direction
    // is unconstrained (e.g. w_z for a tiny region).
    Eigen::Matrix3d damped = JtJ;
    damped.diagonal() *= 1.0 + 1e-6;
    damped.diagonal().array() += 1e-12 * std::max(JtJ.trace(), 1e-30);
    const Eigen::Vector3d step_w = damped.ldlt().solve(-Jtr);
    if (!step_w.allFinite()) break;
    w += step_w;
    if (step_w.norm() < 1e-12) break;
  }
  rot.w = w;
  rot.H = homography(w);
  return rot;
}

EpipolarLineField::EpipolarLineField(const Eigen::Matrix3d& F, cv::Size size,
                                     const Eigen::Matrix3d& K, const cv::Mat& region)
    : F_(F), rot_(fitRotationalFlow(F, size, K, region)), size_(size) {
  const Eigen::Vector3d e2 = epipoles(F).e2;  // unit vector, e2(2) >= 0
  const double xy = e2.head<2>().norm();
  // Beyond ~1e6 px the epipole is numerically at infinity: the lines are parallel to it.
  at_infinity_ = e2(2) * 1e6 < xy;
  if (at_infinity_) {
    infinity_dir_ = e2.head<2>() / xy;
  } else {
    epipole_ = e2.head<2>() / e2(2);
  }
}

Eigen::Vector2d EpipolarLineField::rotated(const Eigen::Vector2d& p) const {
  const Eigen::Vector2d q0 = p + rot_.at(p);
  Eigen::Vector3d l;
  if (!unitLine(F_, p, l)) return q0;
  return q0 - (l(0) * q0.x() + l(1) * q0.y() + l(2)) * l.head<2>();
}

Eigen::Vector2d EpipolarLineField::direction(const Eigen::Vector2d& p) const {
  Eigen::Vector3d l;
  const bool has_line = unitLine(F_, p, l);
  const Eigen::Vector2d along = has_line ? Eigen::Vector2d(-l(1), l(0)) : infinity_dir_;
  if (at_infinity_) return along.dot(infinity_dir_) >= 0 ? along : -along;
  const Eigen::Vector2d away = rotated(p) - epipole_;
  const double n = away.norm();
  // At the epipole itself the direction is undefined: use the line's (sign arbitrary but fixed).
  if (n < 1e-9) return along;
  return away / n;
}

Eigen::Vector2d EpipolarLineField::position(const Eigen::Vector2d& p, double d) const {
  return rotated(p) + d * direction(p);
}

double EpipolarLineField::disparity(const Eigen::Vector2d& p, const Eigen::Vector2d& p2) const {
  return (p2 - rotated(p)).dot(direction(p));
}

double EpipolarLineField::delta(const Eigen::Vector2d& p) const {
  if (at_infinity_) return std::numeric_limits<double>::infinity();
  return (rotated(p) - epipole_).norm();
}

void EpipolarLineField::maps(cv::Mat& rotated_points, cv::Mat& directions) const {
  rotated_points.create(size_, CV_32FC2);
  directions.create(size_, CV_32FC2);
  cv::parallel_for_(cv::Range(0, size_.height), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y) {
      auto* q = rotated_points.ptr<cv::Vec2f>(y);
      auto* dir = directions.ptr<cv::Vec2f>(y);
      for (int x = 0; x < size_.width; ++x) {
        const Eigen::Vector2d p(x, y);
        const Eigen::Vector2d qq = rotated(p), dd = direction(p);
        q[x] = cv::Vec2f(static_cast<float>(qq.x()), static_cast<float>(qq.y()));
        dir[x] = cv::Vec2f(static_cast<float>(dd.x()), static_cast<float>(dd.y()));
      }
    }
  });
}

}  // namespace semantic_flow
