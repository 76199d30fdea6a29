#pragma once
// The normalised 8-point algorithm (Hartley 1997) for the fundamental matrix: the minimal solver
// of RANSAC's hypotheses and the (Sampson-weighted) least-squares refit on the inliers.
#include <vector>

#include <Eigen/Core>

namespace semantic_flow {

// The minimal sample: eightPoint takes its QR solver at exactly this many matches (RANSAC's
// hypotheses in estimateFundamental).
inline constexpr int kEightPointMinimalSample = 8;

// On the given matches (8 or more, least squares beyond): Hartley normalisation, null vector,
// rank 2 enforced, unit Frobenius norm. Returns false (and leaves F untouched) when the matches
// do not determine F (null space of dimension > 1, e.g. collinear or repeated points). Exactly
// 8 matches take the minimal solver (a QR of the 8x9 design matrix), more the SVD of the normal
// equations. Throws Error for lists of different lengths or fewer than 8 matches.
bool eightPoint(const std::vector<Eigen::Vector2d>& p1, const std::vector<Eigen::Vector2d>& p2,
                Eigen::Matrix3d* F);

// eightPoint's least squares with each match weighted by the inverse of its first-order
// (Sampson) variance under `prior`, so that the algebraic residuals approximate the geometric
// error; `prior` = nullptr is eightPoint. Matches whose weight is undefined under the prior (a
// zero epipolar gradient) are skipped.
bool weightedEightPoint(const std::vector<Eigen::Vector2d>& p1,
                        const std::vector<Eigen::Vector2d>& p2, const Eigen::Matrix3d* prior,
                        Eigen::Matrix3d* F);

}  // namespace semantic_flow
