#pragma once
// Robust two-view geometry from point matches (paper section 4.2, foreground; 4.3, background).
//
// estimateFundamental: RANSAC over minimal samples of the normalised 8-point algorithm
// (Hartley, PAMI 1997), rank 2 enforced, each hypothesis ranked as the paper does -- "we choose
// the hypothesis with smaller median squared error, where error is defined as the shortest
// distance between each matching point and its epipolar line" (LMedS ranking; the error here is
// the symmetric point-to-line distance of semantic_flow::symmetricEpipolarDistance). The number
// of samples adapts to the inlier ratio of the best hypothesis; the winner is refitted on its
// inliers. Deterministic for a given seed.
//
// estimateEssential: the calibrated alternative (OpenCV's 5-point RANSAC + recoverPose), scored
// with the same error so the background stage can compare the two on real data.
//
// Failures are reported, not thrown, so a caller can fall back to the network's matches (the
// paper's "fallback"): TooFewMatches, Degenerate (collinear points, no motion, or a homography
// explains the matches -- pure rotation / no translation, or a planar object -- so the epipolar
// geometry is not determined) and BadFit (too few inliers). Errors (thrown semantic_flow::Error)
// are reserved for caller bugs: mismatched sizes, non-finite coordinates, bad options.
#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/geometry/eight_point.h"
#include "semantic_flow/geometry/motion_refinement.h"

namespace semantic_flow {

enum class FitStatus { Ok, TooFewMatches, Degenerate, BadFit };
const char* toString(FitStatus status);

struct FundamentalOptions {
  // Fewer matches than this (after the caller's confidence selection) is TooFewMatches.
  int min_matches = 20;
  // A match is an inlier when its symmetric epipolar distance is at most this (pixels).
  double inlier_threshold_px = 1.0;
  // RANSAC stops when a better hypothesis is unlikely to exist: N = log(1 - confidence) /
  // log(1 - w^8), w the inlier ratio of the best hypothesis, clamped to [min, max] iterations.
  double confidence = 0.999;
  int min_iterations = 50;
  int max_iterations = 2000;
  uint64_t seed = 0x5eedf00d;
  // Hypotheses are ranked on at most this many matches (a fixed random subset, LMedS style);
  // the final inliers and residuals use all of them. 0 = always all.
  int max_scoring_matches = 2000;
  // Degenerate: the median flow magnitude is below this (no motion to estimate), ...
  double min_median_motion_px = 0.5;
  // ... or the points of either image spread less than this across their principal direction
  // (sqrt of the smallest covariance eigenvalue, pixels: collinear points), ...
  double min_spread_px = 1.0;
  // ... or a homography (RANSAC, transfer error <= homography_threshold_px) explains at least
  // this fraction of the fundamental matrix's inliers. F is then not determined by the data
  // (any F = [e']x H fits). <= 0 or > 1 disables the test.
  double homography_inlier_fraction = 0.95;
  double homography_threshold_px = 1.5;
  // BadFit: fewer than this fraction of the matches (or fewer than min_matches) are inliers.
  double min_inlier_ratio = 0.5;
  // estimateEssential only: the Cauchy scale (pixels of the matches' coordinates) of the robust
  // Levenberg-Marquardt refinement of the 5-point result on its matches (refineMotion); <= 0
  // skips it. 0.1 px is SIFT's noise at its own resolution; the background divides it by the
  // SIFT-to-processing scale factor like its other keypoint thresholds. Validation (sf_run
  // --scale 0.5, SIFT on the input images), Fl-bg by the scale at the processing resolution:
  // 19.25 % unrefined, 18.41 at 0.025, 18.35 at 0.05 (this default), 18.45 at 0.1, 18.64 at
  // 0.2, 18.90 at 0.5.
  double essential_refine_scale_px = 0.1;
};

struct EpipolarFit {
  FitStatus status = FitStatus::TooFewMatches;
  std::string reason;  // empty when Ok; otherwise what failed, with the numbers
  // x2^T F x1 = 0, rank 2, unit Frobenius norm. Zero when no hypothesis was found; for BadFit and
  // a homography Degenerate it is the best hypothesis (for diagnostics, not for use).
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();
  std::vector<uint8_t> inliers;  // per match, 1 = inlier of F
  int num_matches = 0;
  int num_inliers = 0;
  double median_sq_error = 0;   // median over all matches of the squared distance, px^2
  double inlier_rms_px = 0;     // RMS distance over the inliers
  double truncated_cost = 0;    // sum over matches of min(e^2, threshold^2) (MSAC score)
  int iterations = 0;           // RANSAC samples drawn
  int homography_inliers = -1;  // inliers of F explained by the homography (-1: not tested)
  bool from_prior = false;      // the prior hypothesis ranked best (and was refined)
  bool ok() const { return status == FitStatus::Ok; }
};

// p1[i] in image 1 matches p2[i] in image 2 (pixels, OpenCV convention).
// prior (optional, e.g. the F of an odometry / tf ego motion): one extra hypothesis, ranked by
// the same median criterion as the samples (and setting the adaptive sample count like them);
// when it ranks best it is refined on its inliers like any winner (from_prior says so). A
// zero or non-finite prior is ignored. It does not bypass the pre-checks or the final checks.
EpipolarFit estimateFundamental(const std::vector<cv::Point2f>& p1,
                                const std::vector<cv::Point2f>& p2,
                                const FundamentalOptions& options = FundamentalOptions(),
                                const Eigen::Matrix3d* prior = nullptr);

struct EssentialFit : EpipolarFit {
  Eigen::Matrix3d E = Eigen::Matrix3d::Zero();  // unit Frobenius norm
  // The motion X2 = R X1 + t (camera 1 to camera 2) recovered from E; |t| = 1 (scale unknown).
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  int cheirality_inliers = 0;   // matches in front of both cameras for OpenCV's (R, t)
  MotionRefinement refinement;  // what refineMotion made of OpenCV's (R, t); E, R, t are after it
};

// Same checks and scoring as estimateFundamental (the options' inlier threshold drives
// OpenCV's RANSAC too; the iteration options do not apply), for matches of one camera with
// intrinsics K in both frames.
EssentialFit estimateEssential(const std::vector<cv::Point2f>& p1,
                               const std::vector<cv::Point2f>& p2, const Eigen::Matrix3d& K,
                               const FundamentalOptions& options = FundamentalOptions());

// F = K2^-T E K1^-1 (unit Frobenius norm).
Eigen::Matrix3d fundamentalFromEssential(const Eigen::Matrix3d& E, const Eigen::Matrix3d& K1,
                                         const Eigen::Matrix3d& K2);
// E = K2^T F K1 projected onto the essential manifold (two equal singular values, one zero),
// unit Frobenius norm.
Eigen::Matrix3d essentialFromFundamental(const Eigen::Matrix3d& F, const Eigen::Matrix3d& K1,
                                         const Eigen::Matrix3d& K2);

// Squared symmetric epipolar distance of every match (px^2; +inf for a match at an epipole).
std::vector<double> squaredEpipolarErrors(const Eigen::Matrix3d& F,
                                          const std::vector<Eigen::Vector2d>& p1,
                                          const std::vector<Eigen::Vector2d>& p2);

// Which of two epipolar geometries A and B independent matches support better, from their
// squared distances under each (squaredEpipolarErrors, same matches in the same order).
// The median distance decides while it is meaningful: when at least one of the two medians is
// at most truncation_px, more than half of the matches lie inside that band for it. When both
// exceed it, more than half are outliers to both, the medians measure how the outliers spread
// rather than how well either geometry fits, and the mean truncated squared distance
// min(d^2, truncation_px^2) decides instead (MSAC's score: it does not break down with the
// outlier share). truncation_px <= 0: the median always. Throws Error when the two lists differ
// in length or are empty, or truncation_px is not finite.
struct EpipolarComparison {
  double median_a_px = 0, median_b_px = 0;
  bool truncated = false;           // the truncated score decided
  double score_a = 0, score_b = 0;  // mean min(d^2, truncation^2), px^2 (when truncated)
  bool b_better = false;            // strictly better; ties keep A
};
EpipolarComparison compareOnMatches(const std::vector<double>& sq_errors_a,
                                    const std::vector<double>& sq_errors_b, double truncation_px);

}  // namespace semantic_flow
