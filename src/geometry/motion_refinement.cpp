#include "semantic_flow/geometry/motion_refinement.h"

#include <algorithm>
#include <array>
#include <cmath>

#include <Eigen/Cholesky>
#include <Eigen/Geometry>
#include <Eigen/LU>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"

namespace semantic_flow {
namespace {

using Vec5 = Eigen::Matrix<double, 5, 1>;
using Mat5 = Eigen::Matrix<double, 5, 5>;

// The motion moved by a 5-vector: d(0..2) rotates R on the left (rotation vector), d(3), d(4)
// move t along two directions orthogonal to it; t stays a unit vector.
struct Motion {
  Eigen::Matrix3d R;
  Eigen::Vector3d t;

  Motion moved(const Vec5& d) const {
    const Eigen::Vector3d w = d.head<3>();
    const double angle = w.norm();
    const Eigen::Matrix3d dR = angle > 0 ? Eigen::AngleAxisd(angle, w / angle).toRotationMatrix()
                                         : Eigen::Matrix3d::Identity();
    const Eigen::Vector3d b1 = t.unitOrthogonal(), b2 = t.cross(b1);
    return {dR * R, (t + d(3) * b1 + d(4) * b2).normalized()};
  }
};

class Problem {
 public:
  Problem(const std::vector<Eigen::Vector2d>& p1, const std::vector<Eigen::Vector2d>& p2,
          const Eigen::Matrix3d& K, double scale_px)
      : p1_(p1), p2_(p2), Kinv_(K.inverse()), s2_(scale_px * scale_px) {}

  Eigen::Matrix3d fundamental(const Motion& m) const {
    return Kinv_.transpose() * essentialFromMotion(m.R, m.t) * Kinv_;
  }

  // The matches within `threshold` of m's epipolar geometry.
  void select(const Motion& m, double threshold) {
    const Eigen::Matrix3d F = fundamental(m);
    used_.clear();
    for (size_t i = 0; i < p1_.size(); ++i) {
      if (std::abs(signedSampsonDistance(F, p1_[i], p2_[i])) <= threshold) used_.push_back(i);
    }
  }
  size_t used() const { return used_.size(); }

  double cost(const Motion& m) const {
    const Eigen::Matrix3d F = fundamental(m);
    double c = 0;
    for (size_t i : used_) {
      const double r = signedSampsonDistance(F, p1_[i], p2_[i]);
      c += s2_ * std::log1p(r * r / s2_);
    }
    return c;
  }

  // Gauss-Newton normal equations of the iteratively reweighted problem at m: Cauchy weights
  // w = 1 / (1 + r^2 / s^2), the Jacobian by central differences (5 parameters, a few hundred
  // matches: cheap, and free of the algebra of d(Sampson)/d(R, t)).
  void normalEquations(const Motion& m, Mat5* H, Vec5* g) const {
    constexpr double kStep = 1e-6;  // radians / unit-vector components
    const Eigen::Matrix3d F0 = fundamental(m);
    std::array<Eigen::Matrix3d, 5> Fp, Fm;
    for (int k = 0; k < 5; ++k) {
      const Vec5 d = Vec5::Unit(k) * kStep;
      Fp[k] = fundamental(m.moved(d));
      Fm[k] = fundamental(m.moved(-d));
    }
    H->setZero();
    g->setZero();
    for (size_t i : used_) {
      const double r = signedSampsonDistance(F0, p1_[i], p2_[i]);
      Vec5 J;
      for (int k = 0; k < 5; ++k) {
        J(k) = (signedSampsonDistance(Fp[k], p1_[i], p2_[i]) -
                signedSampsonDistance(Fm[k], p1_[i], p2_[i])) /
               (2 * kStep);
      }
      const double w = 1.0 / (1.0 + r * r / s2_);
      H->noalias() += w * J * J.transpose();
      g->noalias() += w * r * J;
    }
  }

 private:
  const std::vector<Eigen::Vector2d>& p1_;
  const std::vector<Eigen::Vector2d>& p2_;
  Eigen::Matrix3d Kinv_;
  double s2_;
  std::vector<size_t> used_;
};

}  // namespace

MotionRefinement refineMotion(const std::vector<Eigen::Vector2d>& p1,
                              const std::vector<Eigen::Vector2d>& p2, const Eigen::Matrix3d& K,
                              Eigen::Matrix3d* R, Eigen::Vector3d* t,
                              const MotionRefinementOptions& o) {
  if (!R || !t) throw Error("refineMotion: R and t must not be null");
  if (p1.size() != p2.size()) throw Error("refineMotion: p1 and p2 differ in length");
  if (!(o.scale_px > 0) || !(o.inlier_threshold_px > 0) || o.max_iterations < 0) {
    throw Error("refineMotion: scale and threshold must be positive, iterations >= 0");
  }
  if (!K.allFinite() || std::abs(K.determinant()) < 1e-12) {
    throw Error("refineMotion: K must be a finite, invertible intrinsics matrix");
  }
  MotionRefinement out;
  if (!R->allFinite() || !t->allFinite() || !(t->norm() > 0)) return out;  // nothing to refine
  Motion m{*R, t->normalized()};
  Problem problem(p1, p2, K, o.scale_px);
  problem.select(m, o.inlier_threshold_px);
  out.matches_used = static_cast<int>(problem.used());
  if (problem.used() < 8) return out;
  double cost = problem.cost(m);
  out.cost_before = out.cost_after = cost;
  double lambda = 1e-3;
  bool converged = false;
  while (!converged && out.iterations < o.max_iterations) {
    ++out.iterations;
    Mat5 H;
    Vec5 g;
    problem.normalEquations(m, &H, &g);
    bool stepped = false;
    for (int attempt = 0; attempt < 10 && !stepped; ++attempt) {
      Mat5 A = H;
      A.diagonal() *= 1.0 + lambda;
      const Vec5 d = -A.ldlt().solve(g);
      if (!d.allFinite()) break;
      const Motion next = m.moved(d);
      const double c = problem.cost(next);
      if (c < cost) {
        converged = cost - c <= 1e-10 * cost;
        m = next;
        cost = c;
        lambda = std::max(lambda * 0.3, 1e-9);
        stepped = true;
        out.refined = true;
      } else {
        lambda *= 10;
      }
    }
    converged = converged || !stepped;
  }
  out.cost_after = cost;
  *R = m.R;
  *t = m.t;
  return out;
}

}  // namespace semantic_flow
