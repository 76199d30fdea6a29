#include "semantic_flow/geometry/fundamental_estimation.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <random>
#include <sstream>

#include <Eigen/SVD>
#include <opencv2/calib3d.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/eight_point.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/percentile.h"

namespace semantic_flow {

namespace {

constexpr int kSampleSize = kEightPointMinimalSample;
// Most matches the 5-point RANSAC sees (see estimateEssential).
constexpr size_t kMaxEssentialRansacMatches = 20000;

struct Matches {
  std::vector<Eigen::Vector2d> p1, p2;
  size_t size() const { return p1.size(); }
};

Matches convertMatches(const std::vector<cv::Point2f>& p1, const std::vector<cv::Point2f>& p2,
                       const char* who) {
  if (p1.size() != p2.size()) {
    std::ostringstream s;
    s << who << ": " << p1.size() << " points in image 1 but " << p2.size() << " in image 2";
    throw Error(s.str());
  }
  Matches m;
  m.p1.reserve(p1.size());
  m.p2.reserve(p2.size());
  for (size_t i = 0; i < p1.size(); ++i) {
    if (!std::isfinite(p1[i].x) || !std::isfinite(p1[i].y) || !std::isfinite(p2[i].x) ||
        !std::isfinite(p2[i].y)) {
      throw Error(std::string(who) + ": non-finite coordinate in match " + std::to_string(i));
    }
    m.p1.emplace_back(p1[i].x, p1[i].y);
    m.p2.emplace_back(p2[i].x, p2[i].y);
  }
  return m;
}

void checkOptions(const FundamentalOptions& o, const char* who) {
  const bool ok =
      o.min_matches >= kSampleSize && o.inlier_threshold_px > 0 && o.confidence > 0 &&
      o.confidence < 1 && o.min_iterations >= 1 && o.max_iterations >= o.min_iterations &&
      o.max_scoring_matches >= 0 && o.min_median_motion_px >= 0 && o.min_spread_px >= 0 &&
      o.homography_threshold_px > 0 && o.min_inlier_ratio >= 0 && o.min_inlier_ratio <= 1;
  if (!ok) {
    throw Error(std::string(who) +
                ": invalid options (need min_matches >= 8, thresholds > 0, 0 < confidence < 1, "
                "1 <= min_iterations <= max_iterations, 0 <= min_inlier_ratio <= 1)");
  }
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  return *mid;
}

// sqrt of the smallest eigenvalue of the points' 2x2 covariance: the spread across the
// principal direction (0 for collinear points).
double minorSpread(const std::vector<Eigen::Vector2d>& p) {
  Eigen::Vector2d mean = Eigen::Vector2d::Zero();
  for (const auto& q : p) mean += q;
  mean /= static_cast<double>(p.size());
  Eigen::Matrix2d cov = Eigen::Matrix2d::Zero();
  for (const auto& q : p) cov += (q - mean) * (q - mean).transpose();
  cov /= static_cast<double>(p.size());
  // Smallest eigenvalue of the symmetric 2x2 matrix, in closed form.
  const double half_trace = 0.5 * (cov(0, 0) + cov(1, 1));
  const double half_diff = 0.5 * (cov(0, 0) - cov(1, 1));
  const double lambda_min = half_trace - std::hypot(half_diff, cov(0, 1));
  return std::sqrt(std::max(0.0, lambda_min));
}

// The checks that need no model. Returns false (with status and reason set) on failure.
bool precheck(const Matches& m, const FundamentalOptions& o, EpipolarFit* fit) {
  fit->num_matches = static_cast<int>(m.size());
  fit->inliers.assign(m.size(), 0);
  std::ostringstream s;
  if (static_cast<int>(m.size()) < o.min_matches) {
    s << m.size() << " matches, need at least " << o.min_matches;
    fit->status = FitStatus::TooFewMatches;
    fit->reason = s.str();
    return false;
  }
  std::vector<double> motion(m.size());
  for (size_t i = 0; i < m.size(); ++i) motion[i] = (m.p2[i] - m.p1[i]).norm();
  const double med_motion = median(motion);
  if (med_motion < o.min_median_motion_px) {
    s << "no motion: median flow " << med_motion << " px < " << o.min_median_motion_px << " px";
    fit->status = FitStatus::Degenerate;
    fit->reason = s.str();
    return false;
  }
  const double spread = std::min(minorSpread(m.p1), minorSpread(m.p2));
  if (spread < o.min_spread_px) {
    s << "points (nearly) collinear: spread across the line " << spread << " px < "
      << o.min_spread_px << " px";
    fit->status = FitStatus::Degenerate;
    fit->reason = s.str();
    return false;
  }
  return true;
}

// Indices 0..n-1, or, when n > max_size, a random max_size of them (rng advances only then).
std::vector<size_t> randomSubset(size_t n, size_t max_size, std::mt19937_64& rng) {
  std::vector<size_t> idx(n);
  std::iota(idx.begin(), idx.end(), size_t{0});
  if (n > max_size) {
    std::shuffle(idx.begin(), idx.end(), rng);
    idx.resize(max_size);
  }
  return idx;
}

// Draws kSampleSize distinct indices of [0, n).
void drawSample(std::mt19937_64& rng, size_t n, size_t* idx) {
  std::uniform_int_distribution<size_t> pick(0, n - 1);
  for (int k = 0; k < kSampleSize; ++k) {
    bool fresh;
    do {
      idx[k] = pick(rng);
      fresh = std::find(idx, idx + k, idx[k]) == idx + k;
    } while (!fresh);
  }
}

// MSAC's cost: the sum of min(e, t2) over squared errors e (a match at an epipole, +inf,
// counts t2).
double truncatedCost(const std::vector<double>& sq_errors, double t2) {
  double sum = 0;
  for (double e : sq_errors) sum += std::min(e, t2);
  return sum;
}

void scoreAll(const Eigen::Matrix3d& F, const Matches& m, const FundamentalOptions& o,
              EpipolarFit* fit) {
  const std::vector<double> err = squaredEpipolarErrors(F, m.p1, m.p2);
  const double thr2 = o.inlier_threshold_px * o.inlier_threshold_px;
  fit->F = F;
  fit->inliers.assign(m.size(), 0);
  fit->num_inliers = 0;
  double sum = 0;
  for (size_t i = 0; i < m.size(); ++i) {
    if (err[i] <= thr2) {
      fit->inliers[i] = 1;
      ++fit->num_inliers;
      sum += err[i];
    }
  }
  fit->median_sq_error = median(err);
  fit->truncated_cost = truncatedCost(err, thr2);
  fit->inlier_rms_px = fit->num_inliers ? std::sqrt(sum / fit->num_inliers) : 0;
}

cv::Mat toCv(const Eigen::Matrix3d& M);
Eigen::Matrix3d fromCv(const cv::Mat& M);

// BadFit / Degenerate decisions on a scored model; sets Ok when everything passes.
void finalChecks(const Matches& m, const FundamentalOptions& o, EpipolarFit* fit) {
  std::ostringstream s;
  const double ratio = static_cast<double>(fit->num_inliers) / static_cast<double>(m.size());
  if (ratio < o.min_inlier_ratio || fit->num_inliers < o.min_matches) {
    s << "bad fit: " << fit->num_inliers << " of " << m.size() << " matches within "
      << o.inlier_threshold_px << " px of their epipolar lines (need " << o.min_inlier_ratio * 100
      << " % and " << o.min_matches << ")";
    fit->status = FitStatus::BadFit;
    fit->reason = s.str();
    return;
  }
  if (o.homography_inlier_fraction > 0 && o.homography_inlier_fraction <= 1) {
    std::vector<cv::Point2f> q1, q2;
    for (size_t i = 0; i < m.size(); ++i) {
      if (!fit->inliers[i]) continue;
      q1.emplace_back(static_cast<float>(m.p1[i].x()), static_cast<float>(m.p1[i].y()));
      q2.emplace_back(static_cast<float>(m.p2[i].x()), static_cast<float>(m.p2[i].y()));
    }
    cv::Mat mask;
    const cv::Mat H =
        cv::findHomography(q1, q2, cv::RANSAC, o.homography_threshold_px, mask, 2000, 0.995);
    // OpenCV's mask is that of the RANSAC sample, before its final refinement; a noisy
    // 4-point sample undercounts, so count the refined homography's inliers again.
    fit->homography_inliers = 0;
    if (!H.empty()) {
      const Eigen::Matrix3d He = fromCv(H);
      const double thr2 = o.homography_threshold_px * o.homography_threshold_px;
      for (size_t i = 0; i < q1.size(); ++i) {
        const Eigen::Vector3d x = He * Eigen::Vector3d(q1[i].x, q1[i].y, 1.0);
        if (!(std::abs(x.z()) > 1e-12)) continue;
        const Eigen::Vector2d d = x.hnormalized() - Eigen::Vector2d(q2[i].x, q2[i].y);
        fit->homography_inliers += d.squaredNorm() <= thr2;
      }
    }
    if (fit->homography_inliers >= o.homography_inlier_fraction * fit->num_inliers) {
      s << "degenerate: a homography explains " << fit->homography_inliers << " of the "
        << fit->num_inliers << " inliers (no translation, or a planar object)";
      fit->status = FitStatus::Degenerate;
      fit->reason = s.str();
      return;
    }
  }
  fit->status = FitStatus::Ok;
  fit->reason.clear();
}

void toSubset(const Matches& m, const std::vector<size_t>& idx, std::vector<Eigen::Vector2d>* a,
              std::vector<Eigen::Vector2d>* b) {
  a->clear();
  b->clear();
  for (size_t i : idx) {
    a->push_back(m.p1[i]);
    b->push_back(m.p2[i]);
  }
}

cv::Mat toCv(const Eigen::Matrix3d& M) {
  cv::Mat out(3, 3, CV_64F);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) out.at<double>(r, c) = M(r, c);
  }
  return out;
}

Eigen::Matrix3d fromCv(const cv::Mat& M) {
  Eigen::Matrix3d out;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) out(r, c) = M.at<double>(r, c);
  }
  return out;
}

}  // namespace

const char* toString(FitStatus status) {
  switch (status) {
    case FitStatus::Ok:
      return "ok";
    case FitStatus::TooFewMatches:
      return "too_few_matches";
    case FitStatus::Degenerate:
      return "degenerate";
    case FitStatus::BadFit:
      return "bad_fit";
  }
  return "unknown";
}

namespace {

// Whether the median of F's squared symmetric errors on (p1, p2) (median() above: the element at
// position n / 2) could be below `bound`, decided without the median: it is not once n - n / 2
// errors are >= bound. Most RANSAC hypotheses fail after about half the matches.
bool medianMayBeBelow(const Eigen::Matrix3d& F, const std::vector<Eigen::Vector2d>& p1,
                      const std::vector<Eigen::Vector2d>& p2, double bound) {
  const size_t limit = p1.size() - p1.size() / 2;
  size_t at_or_above = 0;
  for (size_t i = 0; i < p1.size(); ++i) {
    const double d = symmetricEpipolarDistance(F, p1[i], p2[i]);
    if (d * d >= bound && ++at_or_above >= limit) return false;
  }
  return true;
}

}  // namespace

std::vector<double> squaredEpipolarErrors(const Eigen::Matrix3d& F,
                                          const std::vector<Eigen::Vector2d>& p1,
                                          const std::vector<Eigen::Vector2d>& p2) {
  std::vector<double> err(p1.size());
  for (size_t i = 0; i < p1.size(); ++i) {
    const double d = symmetricEpipolarDistance(F, p1[i], p2[i]);
    err[i] = d * d;
  }
  return err;
}

EpipolarFit estimateFundamental(const std::vector<cv::Point2f>& p1_in,
                                const std::vector<cv::Point2f>& p2_in, const FundamentalOptions& o,
                                const Eigen::Matrix3d* prior) {
  checkOptions(o, "estimateFundamental");
  const Matches m = convertMatches(p1_in, p2_in, "estimateFundamental");
  EpipolarFit fit;
  if (!precheck(m, o, &fit)) return fit;
  const size_t n = m.size();
  std::mt19937_64 rng(o.seed);

  // A fixed random subset ranks the hypotheses (all matches when small enough).
  const std::vector<size_t> scoring = randomSubset(
      n, o.max_scoring_matches > 0 ? static_cast<size_t>(o.max_scoring_matches) : n, rng);
  std::vector<Eigen::Vector2d> s1, s2, h1(kSampleSize), h2(kSampleSize);
  toSubset(m, scoring, &s1, &s2);
  const double thr2 = o.inlier_threshold_px * o.inlier_threshold_px;

  Eigen::Matrix3d best_F = Eigen::Matrix3d::Zero();
  double best_median = std::numeric_limits<double>::infinity();
  bool best_is_prior = false;
  int needed = o.max_iterations, degenerate_samples = 0;
  // Ranks hypothesis F; a new best also sets the number of samples still needed.
  const auto consider = [&](const Eigen::Matrix3d& F) {
    if (!medianMayBeBelow(F, s1, s2, best_median)) return false;
    const std::vector<double> err = squaredEpipolarErrors(F, s1, s2);
    const double med = median(err);
    if (med >= best_median) return false;
    best_median = med;
    best_F = F;
    const double w = static_cast<double>(std::count_if(err.begin(), err.end(),
                                                       [thr2](double e) { return e <= thr2; })) /
                     static_cast<double>(err.size());
    const double p_good = std::pow(w, kSampleSize);
    double n_needed = o.max_iterations;
    if (p_good >= 1.0 - 1e-12) {
      n_needed = o.min_iterations;
    } else if (p_good > 0) {
      n_needed = std::ceil(std::log(1.0 - o.confidence) / std::log(1.0 - p_good));
    }
    needed = static_cast<int>(std::clamp<double>(n_needed, o.min_iterations, o.max_iterations));
    return true;
  };
  if (prior && prior->allFinite() && prior->norm() > 0) {
    best_is_prior = consider(*prior / prior->norm());
  }
  size_t idx[kSampleSize];
  for (fit.iterations = 0; fit.iterations < needed; ++fit.iterations) {
    drawSample(rng, n, idx);
    for (int k = 0; k < kSampleSize; ++k) {
      h1[k] = m.p1[idx[k]];
      h2[k] = m.p2[idx[k]];
    }
    Eigen::Matrix3d F;
    if (!eightPoint(h1, h2, &F)) {
      ++degenerate_samples;
      continue;
    }
    if (consider(F)) best_is_prior = false;
  }
  fit.from_prior = best_is_prior;
  if (!std::isfinite(best_median)) {
    std::ostringstream s;
    s << "degenerate: all " << degenerate_samples
      << " samples of 8 matches left F undetermined (repeated, collinear or homography-related "
         "points)";
    fit.status = FitStatus::Degenerate;
    fit.reason = s.str();
    return fit;
  }

  // Refit on the inliers while that lowers the truncated squared error sum(min(e, thr^2)) (MSAC's
  // score: unlike the inlier count it rewards a better fit of the inliers, unlike the median it
  // is not blind to half of them): least-squares 8-point, Sampson weighted by the previous
  // estimate (one reweighting per round, converging towards the geometric-error fit).
  scoreAll(best_F, m, o, &fit);
  for (int round = 0; round < 6 && fit.num_inliers >= kSampleSize; ++round) {
    std::vector<size_t> in;
    for (size_t i = 0; i < n; ++i) {
      if (fit.inliers[i]) in.push_back(i);
    }
    std::vector<Eigen::Vector2d> a, b;
    toSubset(m, in, &a, &b);
    Eigen::Matrix3d F;
    if (!weightedEightPoint(a, b, &fit.F, &F)) break;
    EpipolarFit refit = fit;
    scoreAll(F, m, o, &refit);
    if (refit.truncated_cost >= fit.truncated_cost) break;
    const bool same = refit.inliers == fit.inliers;
    fit = std::move(refit);
    if (same && round >= 2) break;
  }
  finalChecks(m, o, &fit);
  return fit;
}

EssentialFit estimateEssential(const std::vector<cv::Point2f>& p1,
                               const std::vector<cv::Point2f>& p2, const Eigen::Matrix3d& K,
                               const FundamentalOptions& o) {
  checkOptions(o, "estimateEssential");
  const Matches m = convertMatches(p1, p2, "estimateEssential");
  if (!K.allFinite() || std::abs(K.determinant()) < 1e-12) {
    throw Error("estimateEssential: K must be a finite, invertible intrinsics matrix");
  }
  EssentialFit fit;
  if (!precheck(m, o, &fit)) return fit;
  const cv::Mat Kcv = toCv(K);
  cv::Mat mask;
  // OpenCV 4.6's USAC throws std::bad_alloc on very large inputs (51871 matches of a near
  // object at full resolution did), and its 5-point hypotheses gain nothing from that many:
  // above kMaxEssentialRansacMatches a fixed random subset (the options' seed) runs it. The
  // candidates are still ranked, scored and refined on all matches below.
  std::vector<cv::Point2f> r1, r2;
  const bool subset = p1.size() > kMaxEssentialRansacMatches;
  if (subset) {
    std::mt19937_64 rng(o.seed);
    for (size_t i : randomSubset(p1.size(), kMaxEssentialRansacMatches, rng)) {
      r1.push_back(p1[i]);
      r2.push_back(p2[i]);
    }
  }
  const cv::Mat Es =
      cv::findEssentialMat(subset ? r1 : p1, subset ? r2 : p2, Kcv, cv::USAC_ACCURATE, o.confidence,
                           o.inlier_threshold_px, mask);
  if (Es.empty() || Es.rows % 3 != 0) {
    fit.status = FitStatus::Degenerate;
    fit.reason = "degenerate: the 5-point RANSAC found no essential matrix";
    return fit;
  }
  // The 5-point solver may return up to 10 candidates: rank them like the F hypotheses.
  double best_median = std::numeric_limits<double>::infinity();
  for (int k = 0; k < Es.rows / 3; ++k) {
    const Eigen::Matrix3d E = fromCv(Es.rowRange(3 * k, 3 * k + 3));
    const Eigen::Matrix3d F = fundamentalFromEssential(E, K, K);
    const double med = median(squaredEpipolarErrors(F, m.p1, m.p2));
    if (med < best_median) {
      best_median = med;
      fit.E = E / E.norm();
    }
  }
  scoreAll(fundamentalFromEssential(fit.E, K, K), m, o, &fit);
  fit.iterations = 1;
  cv::Mat R, t, pose_mask(static_cast<int>(m.size()), 1, CV_8U);
  for (size_t i = 0; i < m.size(); ++i) pose_mask.at<uint8_t>(static_cast<int>(i)) = fit.inliers[i];
  fit.cheirality_inliers = cv::recoverPose(toCv(fit.E), p1, p2, Kcv, R, t, pose_mask);
  fit.R = fromCv(R);
  fit.t = Eigen::Vector3d(t.at<double>(0), t.at<double>(1), t.at<double>(2));
  if (o.essential_refine_scale_px > 0) {
    MotionRefinementOptions ro;
    ro.inlier_threshold_px = o.inlier_threshold_px;
    ro.scale_px = o.essential_refine_scale_px;
    fit.refinement = refineMotion(m.p1, m.p2, K, &fit.R, &fit.t, ro);
    if (fit.refinement.refined) {
      fit.E = essentialFromMotion(fit.R, fit.t);
      fit.E /= fit.E.norm();
      scoreAll(fundamentalFromEssential(fit.E, K, K), m, o, &fit);
    }
  }
  finalChecks(m, o, &fit);
  return fit;
}

Eigen::Matrix3d fundamentalFromEssential(const Eigen::Matrix3d& E, const Eigen::Matrix3d& K1,
                                         const Eigen::Matrix3d& K2) {
  const Eigen::Matrix3d F = K2.inverse().transpose() * E * K1.inverse();
  const double n = F.norm();
  if (!(n > 0)) throw Error("fundamentalFromEssential: zero essential matrix");
  return F / n;
}

Eigen::Matrix3d essentialFromFundamental(const Eigen::Matrix3d& F, const Eigen::Matrix3d& K1,
                                         const Eigen::Matrix3d& K2) {
  const Eigen::Matrix3d E = K2.transpose() * F * K1;
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(E, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const double s = 0.5 * (svd.singularValues()(0) + svd.singularValues()(1));
  if (!(s > 0)) throw Error("essentialFromFundamental: zero fundamental matrix");
  const Eigen::Matrix3d out =
      svd.matrixU() * Eigen::Vector3d(s, s, 0).asDiagonal() * svd.matrixV().transpose();
  return out / out.norm();
}

EpipolarComparison compareOnMatches(const std::vector<double>& sq_errors_a,
                                    const std::vector<double>& sq_errors_b, double truncation_px) {
  if (sq_errors_a.empty() || sq_errors_a.size() != sq_errors_b.size()) {
    throw Error("compareOnMatches: needs two non-empty error lists of one length");
  }
  if (!std::isfinite(truncation_px)) throw Error("compareOnMatches: truncation must be finite");
  EpipolarComparison c;
  // percentile(., 0.5) takes element n / 2, as the background's F / E choice was measured with.
  c.median_a_px = std::sqrt(percentile(sq_errors_a, 0.5));
  c.median_b_px = std::sqrt(percentile(sq_errors_b, 0.5));
  c.truncated = truncation_px > 0 && std::min(c.median_a_px, c.median_b_px) > truncation_px;
  if (!c.truncated) {
    c.b_better = c.median_b_px < c.median_a_px;
    return c;
  }
  const double t2 = truncation_px * truncation_px;
  const double n = static_cast<double>(sq_errors_a.size());
  c.score_a = truncatedCost(sq_errors_a, t2) / n;
  c.score_b = truncatedCost(sq_errors_b, t2) / n;
  c.b_better = c.score_b < c.score_a;
  return c;
}

}  // namespace semantic_flow
