// See eight_point.h. Its own file because Eigen's Householder QR, inlined with -march=native,
// makes GCC 12 report -Wmaybe-uninitialized inside its AVX-512 reductions (avx512fintrin.h, a
// false positive, as in sift_matching.cpp); the warning is silenced for this file only.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

#include "semantic_flow/geometry/eight_point.h"

#include <cmath>

#include <Eigen/Geometry>
#include <Eigen/QR>
#include <Eigen/SVD>

#include "semantic_flow/error.h"

namespace semantic_flow {

namespace {

constexpr int kSampleSize = kEightPointMinimalSample;

// Hartley's normalisation: centroid to the origin, mean distance sqrt(2).
Eigen::Matrix3d normalizer(const std::vector<Eigen::Vector2d>& p) {
  Eigen::Vector2d c = Eigen::Vector2d::Zero();
  for (const auto& q : p) c += q;
  c /= static_cast<double>(p.size());
  double mean_dist = 0;
  for (const auto& q : p) mean_dist += (q - c).norm();
  mean_dist /= static_cast<double>(p.size());
  const double s = mean_dist > 0 ? std::sqrt(2.0) / mean_dist : 1.0;
  Eigen::Matrix3d T;
  T << s, 0, -s * c.x(), 0, s, -s * c.y(), 0, 0, 1;
  return T;
}

// x2^T F x1 = sum_ij x2_i F_ij x1_j: the row of the design matrix A of one (normalised) match,
// F row-major.
Eigen::Matrix<double, 9, 1> designRow(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  Eigen::Matrix<double, 9, 1> row;
  row << b.x() * a.x(), b.x() * a.y(), b.x(), b.y() * a.x(), b.y() * a.y(), b.y(), a.x(), a.y(),
      1.0;
  return row;
}

// F from the normalised solution f (row-major 3x3): rank 2 enforced (Hartley), then back to
// pixel coordinates and unit norm. False for a zero or non-finite result.
bool finishFundamental(const Eigen::Matrix<double, 9, 1>& f, const Eigen::Matrix3d& T1,
                       const Eigen::Matrix3d& T2, Eigen::Matrix3d* F) {
  Eigen::Matrix3d Fn;
  Fn << f(0), f(1), f(2), f(3), f(4), f(5), f(6), f(7), f(8);
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(Fn, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Vector3d s = svd.singularValues();
  s(2) = 0;
  const Eigen::Matrix3d F2 = svd.matrixU() * s.asDiagonal() * svd.matrixV().transpose();
  const Eigen::Matrix3d out = T2.transpose() * F2 * T1;
  const double n = out.norm();
  if (!(n > 0) || !std::isfinite(n)) return false;
  *F = out / n;
  return true;
}

// The minimal sample (RANSAC's hypotheses): f is the null vector of the 8x9 design matrix A,
// i.e. the last column of Q in a column-pivoted Householder QR of A^T (Q's last column is
// orthogonal to every row of A). 2.7 us against 13 us for the 9x9 SVD of A^T A per fit here;
// the SVD was 3.5 % of a frame's CPU, in the objects' RANSAC. Also better conditioned: A's
// condition number is not squared. The rank test matches the SVD's (sigma_8 <= 1e-6 sigma_1) up to
// QR's estimate of the singular values by |R_kk|.
bool minimalEightPoint(const std::vector<Eigen::Vector2d>& p1,
                       const std::vector<Eigen::Vector2d>& p2, Eigen::Matrix3d* F) {
  const Eigen::Matrix3d T1 = normalizer(p1), T2 = normalizer(p2);
  Eigen::Matrix<double, 9, kSampleSize> At;
  for (int i = 0; i < kSampleSize; ++i) {
    At.col(i) = designRow(T1 * p1[i].homogeneous(), T2 * p2[i].homogeneous());
  }
  const Eigen::ColPivHouseholderQR<Eigen::Matrix<double, 9, kSampleSize>> qr(At);
  const auto& R = qr.matrixR();
  const double r0 = std::abs(R(0, 0)), r7 = std::abs(R(kSampleSize - 1, kSampleSize - 1));
  if (!(r0 > 0) || r7 <= 1e-6 * r0) return false;
  const Eigen::Matrix<double, 9, 9> Q = qr.householderQ();
  return finishFundamental(Q.col(8), T1, T2, F);
}

}  // namespace

bool weightedEightPoint(const std::vector<Eigen::Vector2d>& p1,
                        const std::vector<Eigen::Vector2d>& p2, const Eigen::Matrix3d* prior,
                        Eigen::Matrix3d* F) {
  if (p1.size() != p2.size() || p1.size() < static_cast<size_t>(kSampleSize)) {
    throw Error("eightPoint: need two equally long lists of at least 8 points");
  }
  if (!prior && p1.size() == static_cast<size_t>(kSampleSize)) return minimalEightPoint(p1, p2, F);
  const Eigen::Matrix3d T1 = normalizer(p1), T2 = normalizer(p2);
  // Least squares over many matches: the normal equations A^T A are well conditioned on
  // normalised coordinates and keep this O(n).
  Eigen::Matrix<double, 9, 9> AtA = Eigen::Matrix<double, 9, 9>::Zero();
  for (size_t i = 0; i < p1.size(); ++i) {
    const Eigen::Matrix<double, 9, 1> row =
        designRow(T1 * p1[i].homogeneous(), T2 * p2[i].homogeneous());
    double w = 1.0;
    if (prior) {
      // Sampson weighting: the algebraic residual x2^T F x1 divided by its first-order standard
      // deviation (in pixels) under the previous estimate, so the least squares approximate
      // the geometric error instead of favouring points far from the image centre.
      const Eigen::Vector3d l2 = *prior * p1[i].homogeneous();
      const Eigen::Vector3d l1 = prior->transpose() * p2[i].homogeneous();
      const double den = l2.head<2>().squaredNorm() + l1.head<2>().squaredNorm();
      if (!(den > 0)) continue;
      // The row lives in normalised coordinates: x2n^T Fn x1n = s * x2^T F x1 for one global
      // scale s, which does not change the minimiser; the weight is 1 / den.
      w = 1.0 / den;
    }
    AtA.noalias() += w * row * row.transpose();
  }
  // AtA is symmetric PSD, so its SVD is its eigendecomposition (JacobiSVD: accurate at this
  // size; this path runs a few times per fit, not per hypothesis).
  const Eigen::JacobiSVD<Eigen::Matrix<double, 9, 9>> svd9(AtA, Eigen::ComputeFullV);
  const auto& ev = svd9.singularValues();  // descending, = squared singular values of A
  // A second (near-)null direction means the matches do not pin F down.
  if (!(ev(0) > 0) || ev(7) <= 1e-12 * ev(0)) return false;
  return finishFundamental(svd9.matrixV().col(8), T1, T2, F);
}

bool eightPoint(const std::vector<Eigen::Vector2d>& p1, const std::vector<Eigen::Vector2d>& p2,
                Eigen::Matrix3d* F) {
  return weightedEightPoint(p1, p2, nullptr, F);
}

}  // namespace semantic_flow
