#include "semantic_flow/background/background_flow.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <sstream>

#include <Eigen/Core>
#include <opencv2/calib3d.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/image_conversion.h"
#include "semantic_flow/percentile.h"
#include "semantic_flow/sgm/bidirectional_sgm.h"
#include "semantic_flow/sgm/object_flow.h"

namespace semantic_flow {
namespace {

using Clock = std::chrono::steady_clock;
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

double since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// SIFT matches with Lowe's ratio test between keypoints of image 1 and of image 2.
void siftMatches(const SiftKeypoints& k1, const SiftKeypoints& k2, const BackgroundFlowOptions& o,
                 std::vector<cv::Point2f>& p1, std::vector<cv::Point2f>& p2) {
  for (const cv::DMatch& m : ratioTestMatches(k1.descriptors, k2.descriptors, o.sift_ratio)) {
    p1.push_back(k1.keypoints[m.queryIdx].pt);
    p2.push_back(k2.keypoints[m.trainIdx].pt);
  }
}

// A cached image's keypoints, checked against the image SIFT runs on and the options.
const SiftKeypoints& checkedCache(const SiftKeypoints* keys, const cv::Mat& image,
                                  const BackgroundFlowOptions& o) {
  if (!keys->foundWith(image.size(), o.sift_features) ||
      keys->descriptors.rows != static_cast<int>(keys->keypoints.size())) {
    throw Error(
        "estimateBackgroundGeometry: the cached SIFT keypoints were found on another image size "
        "or with another sift_features");
  }
  return *keys;
}

// The lowest g the labels reach: g > -1 keeps omega = g / (1 + g) finite.
constexpr double kMinG = -0.95;

// Labels uniform in g = omega / (1 - omega) (see the header): `gs` are the inliers' g, `deltas`
// a sample of the searched pixels' delta.
std::vector<float> omegaSteps(std::vector<double> gs, std::vector<double> deltas,
                              const BackgroundFlowOptions& o, double* delta_ref_out) {
  if (gs.empty() || deltas.empty()) throw Error("omegaSteps: no inliers or pixels");
  double lo = std::min(percentile(gs, o.range_low_percentile), 0.0);
  double hi = std::max(percentile(gs, o.range_high_percentile), 0.0);
  if (o.one_sided_range) {
    const double median = percentile(gs, 0.5);
    if (median > 0) lo = 0;
    if (median < 0) hi = 0;
  }
  // Widen away from g = 0 on the side(s) with motion, then by the pixel margin.
  lo *= o.range_high_factor;
  hi *= o.range_high_factor;
  const double delta_ref = std::max(percentile(deltas, o.reference_delta_percentile), 1.0);
  lo -= o.range_margin_px / delta_ref;
  hi += o.range_margin_px / delta_ref;
  lo = std::max(lo, kMinG);
  if (delta_ref_out) *delta_ref_out = delta_ref;
  const int n1 = static_cast<int>(std::floor((hi - lo) * delta_ref)) + 1;
  const int n = std::clamp(n1, 2, std::max(2, o.max_labels));
  const double step = n1 <= n ? 1.0 / delta_ref : (hi - lo) / (n - 1);
  std::vector<float> steps(n);
  for (int i = 0; i < n; ++i) steps[i] = static_cast<float>(lo + step * i);
  return steps;
}

double gOfLabel(const std::vector<float>& steps, float label) {
  const int n = static_cast<int>(steps.size());
  const float l = std::clamp(label, 0.f, static_cast<float>(n - 1));
  const int k = std::min(static_cast<int>(l), n - 2);
  const float a = l - k;
  return (1 - a) * steps[k] + a * steps[k + 1];
}

cv::Mat deltaMap(const EpipolarLineField& field, cv::Size size) {
  cv::Mat d(size, CV_32F);
  cv::parallel_for_(cv::Range(0, size.height), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y)
      for (int x = 0; x < size.width; ++x)
        d.at<float>(y, x) = static_cast<float>(field.delta(Eigen::Vector2d(x, y)));
  });
  return d;
}

std::vector<double> sampleValues(const cv::Mat& values, const cv::Mat& mask, int step) {
  std::vector<double> v;
  for (int y = 0; y < values.rows; y += step)
    for (int x = 0; x < values.cols; x += step)
      if (mask.empty() || mask.at<uchar>(y, x)) v.push_back(values.at<float>(y, x));
  return v;
}

// The per-pixel factor n(p) of BackgroundFlowOptions::LabelFrame: label h means g = h * n(p).
// 1 everywhere for kOmega.
//
// Why kPlanesThroughEpipole: a plane that contains the translation direction t has its vanishing
// line through the epipole (the image of the point at infinity along t), and 1 / Z is affine in
// the image and zero on that line, so its vz-ratio is omega = a u + b v, (u, v) the offset of the
// de-rotated pixel from the epipole. The road and the pavements are such planes with a = 0
// (omega proportional to v): with plain vz-ratio labels SGM has to step one label every two or
// three pixels down each column of the near road, P1 at every step, and on texture-less asphalt
// the smoothness wins and holds the road too far. The facades along the street have b = 0
// (omega proportional to u), the same along the rows. With n proportional to v in the wedge
// below the epipole (the road's) and to |u| beside it (the facades'), both are runs of one label.
// The wedge's edge v = wall_slope |u| lies below a facade's foot when the facade stands more than
// camera height / wall_slope to the side (11 m for a 1.65 m camera and 0.15), so nearer facades'
// lower parts and the pavements fall in the road's wedge. Near the epipole n is held at
// min_offset (a surface seen there, the far end of the street, is nearly fronto-parallel);
// above it the facades' |u| term applies and the sky's g is zero in any frame. First order in
// omega: g = omega / (1 - omega), not omega, is proportional to n, within 25 % where omega < 0.2
// (labels exactly proportional in omega were no better on the validation scenes: README).
cv::Mat labelNormalisation(const EpipolarLineField& field, cv::Size size, const cv::Mat& region,
                           BackgroundFlowOptions::LabelFrame frame,
                           const BackgroundFlowOptions& o) {
  cv::Mat n(size, CV_32F, cv::Scalar(1));
  // kBoth: this is its first family's (the second is kOmega's, n = 1).
  if (frame != BackgroundFlowOptions::LabelFrame::kPlanesThroughEpipole &&
      frame != BackgroundFlowOptions::LabelFrame::kBoth) {
    return n;
  }
  const Eigen::Vector2d e = field.epipole();
  const double min_offset = std::max(1.0, o.min_offset_width * size.width);
  cv::parallel_for_(cv::Range(0, size.height), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y) {
      for (int x = 0; x < size.width; ++x) {
        const Eigen::Vector2d d = field.rotated(Eigen::Vector2d(x, y)) - e;
        n.at<float>(y, x) =
            static_cast<float>(std::max({d.y(), o.wall_slope * std::abs(d.x()), min_offset}));
      }
    }
  });
  // Normalised at the same percentile as the label spacing's reference delta, so that h has
  // the scale of g there.
  std::vector<double> v = sampleValues(n, region, 4);
  const double ref = v.empty() ? 1.0 : std::max(percentile(v, o.reference_delta_percentile), 1e-6);
  n *= 1.0 / ref;
  return n;
}

// The value of `m` (CV_32F) at the pixel nearest to p, clamped to the image.
float valueAt(const cv::Mat& m, const Eigen::Vector2d& p) {
  const int x = std::clamp(static_cast<int>(std::lround(p.x())), 0, m.cols - 1);
  const int y = std::clamp(static_cast<int>(std::lround(p.y())), 0, m.rows - 1);
  return m.at<float>(y, x);
}

FlowField homographyFlow(const Eigen::Matrix3d& H, const cv::Mat& background) {
  FlowField f(cv::Mat(background.size(), CV_32FC2, cv::Scalar(0, 0)), background.clone());
  for (int y = 0; y < background.rows; ++y) {
    for (int x = 0; x < background.cols; ++x) {
      const Eigen::Vector3d q = H * Eigen::Vector3d(x, y, 1);
      if (!background.at<uchar>(y, x) || std::abs(q.z()) < 1e-12) {
        f.valid.at<uchar>(y, x) = 0;
        continue;
      }
      f.flow.at<cv::Vec2f>(y, x) =
          cv::Vec2f(static_cast<float>(q.x() / q.z() - x), static_cast<float>(q.y() / q.z() - y));
    }
  }
  return f;
}

// Least squares omega = a * delta + b with one rejection pass (3 robust sigmas).
bool fitLine(const std::vector<double>& d, const std::vector<double>& w, double min_spread,
             double* a, double* b) {
  const size_t n = d.size();
  std::vector<uint8_t> use(n, 1);
  for (int pass = 0; pass < 2; ++pass) {
    double sw = 0, sd = 0, sdd = 0, sdw = 0, sww = 0, dmin = 1e300, dmax = -1e300;
    size_t m = 0;
    for (size_t i = 0; i < n; ++i) {
      if (!use[i]) continue;
      ++m;
      sd += d[i];
      sdd += d[i] * d[i];
      sw += w[i];
      sdw += d[i] * w[i];
      sww += w[i] * w[i];
      dmin = std::min(dmin, d[i]);
      dmax = std::max(dmax, d[i]);
    }
    if (m == 0) return false;
    const double var = sdd / m - (sd / m) * (sd / m);
    if (dmax - dmin < min_spread || var <= 1e-12) {
      *a = 0;
      *b = sw / m;
    } else {
      *a = (sdw / m - (sd / m) * (sw / m)) / var;
      *b = sw / m - *a * sd / m;
    }
    if (pass == 1) break;
    std::vector<double> res;
    for (size_t i = 0; i < n; ++i) res.push_back(std::abs(w[i] - (*a * d[i] + *b)));
    const double sigma = 1.4826 * percentile(res, 0.5);
    if (!(sigma > 0)) break;
    for (size_t i = 0; i < n; ++i) use[i] = res[i] <= 3 * sigma;
  }
  return true;
}

// omega = a * delta: a is the median of omega / delta over the samples at least 1 px from the
// epipole (closer, the ratio is ill-conditioned). False with fewer than min_samples of them.
bool fitProportional(const std::vector<double>& d, const std::vector<double>& w, int min_samples,
                     double* a, std::vector<double>& ratios) {
  ratios.clear();
  for (size_t i = 0; i < d.size(); ++i)
    if (d[i] >= 1.0) ratios.push_back(w[i] / d[i]);
  if (ratios.empty() || static_cast<int>(ratios.size()) < min_samples) return false;
  *a = percentile(ratios, 0.5);
  return true;
}

}  // namespace

ExtrapolationModel parseExtrapolationModel(const std::string& name) {
  if (name == "proportional") return ExtrapolationModel::kProportional;
  if (name == "affine") return ExtrapolationModel::kAffine;
  throw Error("extrapolation model must be proportional or affine (got '" + name + "')");
}

const char* toString(ExtrapolationModel m) {
  return m == ExtrapolationModel::kProportional ? "proportional" : "affine";
}

BackgroundGeometry estimateBackgroundGeometry(const cv::Mat& image1, const cv::Mat& image2,
                                              const cv::Mat& foreground, const Eigen::Matrix3d& K,
                                              bool intrinsics_known, const BackgroundFlowOptions& o,
                                              const Eigen::Matrix3d* prior_F,
                                              const SiftSource* sift_source,
                                              const SiftCache* sift_cache) {
  const auto t0 = Clock::now();
  if (image1.empty() || image2.size() != image1.size()) {
    throw Error("estimateBackgroundGeometry: the two images must be non-empty and of one size");
  }
  if (!foreground.empty() && (foreground.size() != image1.size() || foreground.type() != CV_8UC1)) {
    throw Error("estimateBackgroundGeometry: foreground must be an image-sized CV_8U mask");
  }
  if (!(o.sift_min_threshold_px >= 0) || !std::isfinite(o.sift_min_threshold_px)) {
    throw Error("estimateBackgroundGeometry: sift_min_threshold_px must be finite and >= 0");
  }
  const bool hires = sift_source && !sift_source->image1.empty();
  if (hires && (sift_source->image2.size() != sift_source->image1.size() ||
                sift_source->image1.cols < image1.cols || sift_source->image1.rows < image1.rows)) {
    throw Error(
        "estimateBackgroundGeometry: the SIFT images must be of one size, at least the "
        "flow's");
  }
  // The images SIFT runs on (detectSift makes them grey; with a cache only their size matters).
  const cv::Mat& g1 = hires ? sift_source->image1 : image1;
  const cv::Mat& g2 = hires ? sift_source->image2 : image2;
  // SIFT-image pixels per flow pixel, per axis.
  const double fx = static_cast<double>(g1.cols) / image1.cols;
  const double fy = static_cast<double>(g1.rows) / image1.rows;
  cv::Mat sift_mask(g1.size(), CV_8U, cv::Scalar(255));
  if (!foreground.empty()) {
    cv::Mat grown = foreground != 0;
    if (hires) cv::resize(grown, grown, g1.size(), 0, 0, cv::INTER_NEAREST);
    const int margin = static_cast<int>(std::lround(o.foreground_margin_px * fx));
    if (margin > 0) {
      const int k = 2 * margin + 1;
      cv::dilate(grown, grown, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(k, k)));
    }
    sift_mask.setTo(0, grown);
  }
  BackgroundGeometry g;
  if (sift_cache && sift_cache->image1 && sift_cache->image2) {
    siftMatches(selectByMask(checkedCache(sift_cache->image1, g1, o), sift_mask),
                checkedCache(sift_cache->image2, g2, o), o, g.p1, g.p2);
  } else {
    siftMatches(selectByMask(detectSift(g1, o.sift_features), sift_mask),
                detectSift(g2, o.sift_features), o, g.p1, g.p2);
  }
  if (hires) {
    for (auto* pts : {&g.p1, &g.p2})
      for (cv::Point2f& p : *pts) {
        p.x = static_cast<float>((p.x + 0.5) / fx - 0.5);
        p.y = static_cast<float>((p.y + 0.5) / fy - 0.5);
      }
  }
  // The homography (degeneracy) test's threshold stands for keypoint noise, which is in pixels
  // of the image SIFT ran on: at the processing scale it shrinks with it. Left at processing
  // pixels it let a plane explain the slow, distant parallax of a forward drive that the
  // sharper input-resolution keypoints resolve (sf_run on a synthetic set: one of 6 pairs
  // flagged degenerate, its F good). The E refinement's robust scale is keypoint noise too.
  FundamentalOptions fo = o.fundamental;
  if (hires) {
    fo.homography_threshold_px /= std::max(fx, fy);
    fo.essential_refine_scale_px /= std::max(fx, fy);
  }
  // The floor scales with the SIFT image's width (sift_min_threshold_px is at KITTI's 1242 px).
  const double floor_sift_px = o.sift_min_threshold_px * g1.cols / 1242.0;
  fo.inlier_threshold_px = std::max(fo.inlier_threshold_px, floor_sift_px / std::max(fx, fy));
  g.fit = estimateFundamental(g.p1, g.p2, fo, prior_F);
  if (intrinsics_known || (o.essential_with_assumed_intrinsics &&
                           o.geometry == BackgroundFlowOptions::Geometry::kBestOnMatches)) {
    g.has_essential = true;
    g.essential = estimateEssential(g.p1, g.p2, K, fo);
  }
  g.seconds = since(t0);
  return g;
}

const char* toString(BackgroundStatus s) {
  switch (s) {
    case BackgroundStatus::kOk:
      return "ok";
    case BackgroundStatus::kDegenerate:
      return "degenerate";
    case BackgroundStatus::kFailed:
      return "failed";
  }
  return "?";
}

const char* toString(EgoPriorUse u) {
  switch (u) {
    case EgoPriorUse::kNone:
      return "none";
    case EgoPriorUse::kRankedLower:
      return "ranked_lower";
    case EgoPriorUse::kSelected:
      return "selected";
    case EgoPriorUse::kFallback:
      return "fallback";
  }
  return "?";
}

FlowField flowFromOmega(const EpipolarLineField& field, const cv::Mat& omega) {
  if (field.epipoleAtInfinity()) throw Error("flowFromOmega: the epipole is at infinity");
  if (omega.type() != CV_32FC1) throw Error("flowFromOmega: omega must be CV_32F");
  FlowField f(cv::Mat(omega.size(), CV_32FC2, cv::Scalar(0, 0)),
              cv::Mat::zeros(omega.size(), CV_8U));
  cv::parallel_for_(cv::Range(0, omega.rows), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y) {
      for (int x = 0; x < omega.cols; ++x) {
        const float w = omega.at<float>(y, x);
        if (!(w < 1.f)) continue;  // NaN or >= 1
        const Eigen::Vector2d p(x, y);
        const Eigen::Vector2d q = field.position(p, disparityFromOmega(field.delta(p), w));
        f.flow.at<cv::Vec2f>(y, x) =
            cv::Vec2f(static_cast<float>(q.x() - x), static_cast<float>(q.y() - y));
        f.valid.at<uchar>(y, x) = 255;
      }
    }
  });
  return f;
}

cv::Mat omegaFromFlow(const EpipolarLineField& field, const FlowField& flow) {
  if (field.epipoleAtInfinity()) throw Error("omegaFromFlow: the epipole is at infinity");
  cv::Mat omega(flow.size(), CV_32F, cv::Scalar(kNaN));
  for (int y = 0; y < omega.rows; ++y) {
    for (int x = 0; x < omega.cols; ++x) {
      if (!flow.valid.empty() && !flow.valid.at<uchar>(y, x)) continue;
      const cv::Vec2f u = flow.flow.at<cv::Vec2f>(y, x);
      const Eigen::Vector2d p(x, y);
      const double d = field.disparity(p, p + Eigen::Vector2d(u[0], u[1]));
      omega.at<float>(y, x) = static_cast<float>(omegaFromDisparity(field.delta(p), d));
    }
  }
  return omega;
}

namespace {

// The measured vz-ratios (and their deltas) on the line through pixel (x, y) and the epipole,
// nearest first: the segment towards the epipole, `len` steps of (sx, sy), and with
// o.both_sides also the ray beyond p, the two walked in lockstep; unmeasured pixels are skipped,
// at most o.samples are kept. The paper searches the segment only. Why the ray beyond p too: the
// background an object hides in image 2 lies on the object's side away from the epipole (a
// nearer surface moves away from the epipole faster than what is behind it), so the segment
// crosses the object and samples whatever lies beyond it, often a farther surface near the
// epipole, whose omega / delta overshoots; on a plane that contains the translation (the road,
// the facades) omega is proportional to delta along the whole line, and the nearest samples on
// either side are the likeliest to be on p's own surface. For the same reason a foreground
// pixel ends a side's walk with o.stop_at_foreground (the paper excludes foreground pixels and
// walks on); a pixel left without samples is the slanted planes' to fill.
void collectLineSamples(const cv::Mat& omega, const cv::Mat& delta, const cv::Mat& background,
                        int x, int y, double sx, double sy, int len, const ExtrapolationOptions& o,
                        std::vector<double>& ds, std::vector<double>& ws) {
  ds.clear();
  ws.clear();
  // -1: (qx, qy) is outside the image, -2: a foreground pixel that ends the walk; otherwise
  // whether the walk goes on.
  const auto sample = [&](int qx, int qy) {
    if (qx < 0 || qy < 0 || qx >= omega.cols || qy >= omega.rows) return -1;
    if (o.stop_at_foreground && !background.at<uchar>(qy, qx)) return -2;
    const float w = omega.at<float>(qy, qx);
    if (background.at<uchar>(qy, qx) && std::isfinite(w)) {
      ds.push_back(delta.at<float>(qy, qx));
      ws.push_back(w);
    }
    return static_cast<int>(ds.size()) < o.samples ? 1 : 0;
  };
  bool towards = true, away = o.both_sides;
  for (int t = 1; towards || away; ++t) {
    if (towards) {
      if (t > len) {
        towards = false;
      } else {
        const int r = sample(static_cast<int>(std::lround(x + t * sx)),
                             static_cast<int>(std::lround(y + t * sy)));
        // The epipole may lie outside the image: a first step outside is skipped, but the
        // segment never re-enters once it has left towards an outside epipole.
        if (r == 0) return;
        if (r == -2 || (r < 0 && t > 1)) towards = false;
      }
    }
    if (away) {
      const int r = sample(static_cast<int>(std::lround(x - t * sx)),
                           static_cast<int>(std::lround(y - t * sy)));
      if (r == 0) return;
      if (r < 0) away = false;
    }
  }
}

void checkGroundInputs(const cv::Mat& omega, const cv::Mat& background, double epipole_y,
                       double sign, int first_row_offset, const char* who) {
  if (omega.type() != CV_32FC1 || background.type() != CV_8UC1 ||
      omega.size() != background.size() || !std::isfinite(epipole_y) ||
      (sign != 1.0 && sign != -1.0) || first_row_offset < 1) {
    throw Error(std::string(who) +
                ": needs CV_32F omega, a CV_8U background of its size, a finite epipole row, "
                "sign +-1 and a row offset >= 1");
  }
}

// First row at least first_row_offset below the epipole's (`rows` when none is).
int firstGroundRow(double epipole_y, int first_row_offset, int rows) {
  const double y0 = std::ceil(epipole_y + first_row_offset);
  return y0 <= 0 ? 0 : static_cast<int>(std::min<double>(y0, rows));
}

}  // namespace

double groundSlope(const cv::Mat& omega, const cv::Mat& background, double epipole_y, double sign,
                   int first_row_offset, int min_samples) {
  checkGroundInputs(omega, background, epipole_y, sign, first_row_offset, "groundSlope");
  std::vector<double> log_b;
  for (int y = firstGroundRow(epipole_y, first_row_offset, omega.rows); y < omega.rows; ++y) {
    const float* w = omega.ptr<float>(y);
    const uchar* m = background.ptr<uchar>(y);
    for (int x = 0; x < omega.cols; ++x) {
      const double b = sign * w[x] / (y - epipole_y);
      if (m[x] && b > 1e-9 && std::isfinite(b)) log_b.push_back(std::log(b));
    }
  }
  if (static_cast<int>(log_b.size()) < std::max(min_samples, 1)) return 0;
  const auto range = std::minmax_element(log_b.begin(), log_b.end());
  constexpr double kBin = 0.02;  // 2 % in b
  const double lo = *range.first;
  const int bins = static_cast<int>((*range.second - lo) / kBin) + 1;
  std::vector<int> count(static_cast<size_t>(bins), 0);
  for (double v : log_b) ++count[std::min(bins - 1, static_cast<int>((v - lo) / kBin))];
  // Smoothed over three bins: wide enough for the noise of thousands of samples, narrow enough
  // that a road and a sidewalk 10 % apart stay two peaks.
  std::vector<long> smooth(static_cast<size_t>(bins), 0);
  for (int i = 0; i < bins; ++i) {
    for (int j = std::max(0, i - 1); j <= std::min(bins - 1, i + 1); ++j) smooth[i] += count[j];
  }
  // The ground is the farthest surface: of the peaks, the smallest slope with at least half the
  // highest one's support (a sidewalk beside the road is a second, ~10 % steeper, peak).
  const long top = *std::max_element(smooth.begin(), smooth.end());
  int best = 0;
  for (int i = 0; i < bins; ++i) {
    const bool peak =
        (i == 0 || smooth[i] >= smooth[i - 1]) && (i + 1 == bins || smooth[i] >= smooth[i + 1]);
    if (peak && 2 * smooth[i] >= top) {
      best = i;
      break;
    }
  }
  // The peak's centre: the mean of log b over its three bins.
  double sum = 0;
  long n = 0;
  for (int j = std::max(0, best - 1); j <= std::min(bins - 1, best + 1); ++j) {
    sum += count[j] * (lo + (j + 0.5) * kBin);
    n += count[j];
  }
  return std::exp(sum / n);
}

GroundPlane fitGroundPlane(const cv::Mat& omega, const cv::Mat& background,
                           const Eigen::Vector2d& epipole, double sign, int first_row_offset,
                           double slope, double tolerance, int iterations, int min_samples) {
  checkGroundInputs(omega, background, epipole.y(), sign, first_row_offset, "fitGroundPlane");
  if (!std::isfinite(epipole.x()) || !(slope > 0) || !std::isfinite(slope) || !(tolerance > 0) ||
      iterations < 0) {
    throw Error(
        "fitGroundPlane: needs a finite epipole, a finite slope > 0, a tolerance > 0 and "
        "iterations >= 0");
  }
  const double ex = epipole.x(), ey = epipole.y();
  const GroundPlane start = GroundPlane::fromSlope(slope, ey);
  GroundPlane plane = start;
  const int y_first = firstGroundRow(ey, first_row_offset, omega.rows);
  for (int it = 0; it < iterations; ++it) {
    // Least squares of v = a (x - ex) + b (y - ey) over the pixels in the band.
    Eigen::Matrix2d A = Eigen::Matrix2d::Zero();
    Eigen::Vector2d rhs = Eigen::Vector2d::Zero();
    int n = 0;
    for (int y = y_first; y < omega.rows; ++y) {
      const float* w = omega.ptr<float>(y);
      const uchar* m = background.ptr<uchar>(y);
      for (int x = 0; x < omega.cols; ++x) {
        const double model = plane.at(x, y), v = sign * w[x];
        if (!m[x] || !(model > 0) || !(std::abs(v - model) <= tolerance * model)) continue;
        const Eigen::Vector2d row(x - ex, y - ey);
        A += row * row.transpose();
        rhs += row * v;
        ++n;
      }
    }
    if (n < std::max(min_samples, 2)) return start;
    const Eigen::Vector2d q = A.ldlt().solve(rhs);
    if (!q.allFinite() || !(q(1) > 0)) return start;
    plane = GroundPlane{q(0), q(1), -q(0) * ex - q(1) * ey};
  }
  return plane;
}

int raiseToGround(cv::Mat& omega, const cv::Mat& background, double epipole_y, double sign,
                  const GroundPlane& ground, double factor, int first_row_offset) {
  checkGroundInputs(omega, background, epipole_y, sign, first_row_offset, "raiseToGround");
  if (!(factor >= 0) || !std::isfinite(factor) || !std::isfinite(ground.a + ground.b + ground.c)) {
    throw Error("raiseToGround: the plane must be finite and the factor finite and >= 0");
  }
  int raised = 0;
  for (int y = firstGroundRow(epipole_y, first_row_offset, omega.rows); y < omega.rows; ++y) {
    float* w = omega.ptr<float>(y);
    const uchar* m = background.ptr<uchar>(y);
    for (int x = 0; x < omega.cols; ++x) {
      const float bound = static_cast<float>(factor * ground.at(x, y));  // in sign * omega
      if (!m[x] || !(bound > 0) || !std::isfinite(w[x]) || sign * w[x] >= bound) continue;
      w[x] = static_cast<float>(sign * bound);
      ++raised;
    }
  }
  return raised;
}

cv::Mat nearSideOfDepthEdges(const cv::Mat& omega, int radius_px, double ratio) {
  if (omega.type() != CV_32FC1) throw Error("nearSideOfDepthEdges: omega must be CV_32F");
  if (radius_px < 0 || !(ratio >= 1)) {
    throw Error("nearSideOfDepthEdges: the radius must be >= 0 and the ratio >= 1");
  }
  // |omega| (larger = nearer, whichever way the camera moves), missing pixels as +inf so that
  // they never count as the far side; then the smallest within the radius.
  constexpr float kMissing = std::numeric_limits<float>::max();
  cv::Mat near = cv::abs(omega);
  // ~(omega == omega), not omega != omega: OpenCV 4.6's vectorised CMP_NE reports NaN != NaN as
  // false, so the missing pixels stayed NaN and reached the erosion below.
  near.setTo(kMissing, ~(omega == omega));
  cv::Mat farthest;
  const int side = 2 * radius_px + 1;
  cv::erode(near, farthest, cv::getStructuringElement(cv::MORPH_RECT, cv::Size(side, side)));
  return (near < kMissing) & (near > farthest * ratio);
}

cv::Mat extrapolateOmega(const cv::Mat& omega, const cv::Mat& delta, const cv::Mat& background,
                         const Eigen::Vector2d& epipole, const ExtrapolationOptions& o,
                         int* filled) {
  if (omega.type() != CV_32FC1 || delta.type() != CV_32FC1 || delta.size() != omega.size() ||
      background.size() != omega.size() || background.type() != CV_8UC1) {
    throw Error("extrapolateOmega: omega, delta (CV_32F) and background (CV_8U) must match");
  }
  if (!epipole.allFinite()) throw Error("extrapolateOmega: the epipole must be finite");
  cv::Mat out = omega.clone();
  std::vector<int> counts(static_cast<size_t>(omega.rows), 0);
  const int W = omega.cols, H = omega.rows;
  cv::parallel_for_(cv::Range(0, H), [&](const cv::Range& r) {
    std::vector<double> ds, ws, ratios;
    for (int y = r.start; y < r.end; ++y) {
      for (int x = 0; x < W; ++x) {
        if (!background.at<uchar>(y, x) || std::isfinite(omega.at<float>(y, x))) continue;
        const float dp = delta.at<float>(y, x);
        if (!std::isfinite(dp)) continue;
        // Walk p's line through the epipole, one pixel along the dominant axis per step.
        const double vx = epipole.x() - x, vy = epipole.y() - y;
        const double len = std::max(std::abs(vx), std::abs(vy));
        if (len < 1) continue;
        collectLineSamples(omega, delta, background, x, y, vx / len, vy / len,
                           static_cast<int>(len), o, ds, ws);
        if (static_cast<int>(ds.size()) < o.min_samples) continue;
        double a = 0, b = 0;
        if (o.model == ExtrapolationModel::kProportional) {
          if (!fitProportional(ds, ws, o.min_samples, &a, ratios)) continue;
        } else if (!fitLine(ds, ws, o.min_spread_px, &a, &b)) {
          continue;
        }
        const double w = std::clamp(a * dp + b, static_cast<double>(o.omega_min),
                                    static_cast<double>(o.omega_max));
        out.at<float>(y, x) = static_cast<float>(w);
        ++counts[static_cast<size_t>(y)];
      }
    }
  });
  if (filled) {
    *filled = 0;
    for (int c : counts) *filled += c;
  }
  return out;
}

BackgroundFlowOptions::Geometry parseBackgroundGeometry(const std::string& name) {
  using Geometry = BackgroundFlowOptions::Geometry;
  if (name == "F") return Geometry::kFundamental;
  if (name == "E") return Geometry::kEssential;
  if (name == "best") return Geometry::kBestOnMatches;
  throw Error("background geometry must be F, E or best (got '" + name + "')");
}

BackgroundFlowOptions::LabelFrame parseLabelFrame(const std::string& name) {
  using Frame = BackgroundFlowOptions::LabelFrame;
  if (name == "omega") return Frame::kOmega;
  if (name == "planes") return Frame::kPlanesThroughEpipole;
  if (name == "auto") return Frame::kAuto;
  if (name == "both") return Frame::kBoth;
  throw Error("background labels must be omega, planes, both or auto (got '" + name + "')");
}

const char* toString(BackgroundFlowOptions::LabelFrame f) {
  switch (f) {
    case BackgroundFlowOptions::LabelFrame::kOmega:
      return "omega";
    case BackgroundFlowOptions::LabelFrame::kPlanesThroughEpipole:
      return "planes";
    case BackgroundFlowOptions::LabelFrame::kAuto:
      return "auto";
    case BackgroundFlowOptions::LabelFrame::kBoth:
      return "both";
  }
  return "?";
}

namespace {

// The F / E comparison on the valid background matches (an even subsample of at most max_n);
// n = 0 when there are none.
struct CheckScores {
  EpipolarComparison comparison;
  int n = 0;
};

CheckScores scoreOnMatches(const FlowField& m, const cv::Mat& foreground,
                           const Eigen::Matrix3d& F_a, const Eigen::Matrix3d& F_b, int max_n,
                           double truncation_px) {
  std::vector<Eigen::Vector2d> a, b;
  for (int y = 0; y < m.flow.rows; ++y) {
    const uchar* v = m.valid.ptr<uchar>(y);
    const uchar* fg = foreground.empty() ? nullptr : foreground.ptr<uchar>(y);
    const cv::Vec2f* f = m.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < m.flow.cols; ++x) {
      if (!v[x] || (fg && fg[x]) || !std::isfinite(f[x][0]) || !std::isfinite(f[x][1])) continue;
      a.emplace_back(x, y);
      b.emplace_back(x + f[x][0], y + f[x][1]);
    }
  }
  CheckScores c;
  if (a.empty()) return c;
  if (max_n > 0 && a.size() > static_cast<size_t>(max_n)) {
    std::vector<Eigen::Vector2d> sa, sb;
    for (int i = 0; i < max_n; ++i) {
      const size_t k = static_cast<size_t>(i) * a.size() / max_n;
      sa.push_back(a[k]);
      sb.push_back(b[k]);
    }
    a.swap(sa);
    b.swap(sb);
  }
  c.n = static_cast<int>(a.size());
  c.comparison = compareOnMatches(squaredEpipolarErrors(F_a, a, b),
                                  squaredEpipolarErrors(F_b, a, b), truncation_px);
  return c;
}

std::string checkText(const BackgroundFlowResult& r) {
  std::ostringstream t;
  t.precision(3);
  t << " (chosen on " << r.check_matches << " network matches: median " << r.check_median_F_px
    << " px under F, " << r.check_median_E_px << " under E";
  if (r.check_truncated) {
    t << "; both above the band, truncated rms " << r.check_truncated_F_px << " / "
      << r.check_truncated_E_px << " px";
  }
  t << ")";
  return t.str();
}

}  // namespace

BackgroundFlowResult estimateBackgroundFlow(
    const cv::Mat& image1, const cv::Mat& image2, const FeatureMap& f1, const FeatureMap& f2,
    const cv::Mat& foreground, const Eigen::Matrix3d& K, bool intrinsics_known,
    const BackgroundFlowOptions& o, const Eigen::Matrix3d* prior_F, const SiftSource* sift_source,
    const FlowField* check_matches, const SiftCache* sift_cache,
    const std::function<void(const Eigen::Matrix3d&)>& on_geometry) {
  const cv::Size size = image1.size();
  if (!(o.check_truncation_px >= 0) || !std::isfinite(o.check_truncation_px)) {
    throw Error("estimateBackgroundFlow: check_truncation_px must be finite and >= 0");
  }
  if (check_matches && check_matches->size() != size) {
    throw Error("estimateBackgroundFlow: check_matches must have the image's size");
  }
  if (image1.empty() || image2.size() != size) {
    throw Error("estimateBackgroundFlow: the two images must be non-empty and of one size");
  }
  if (f1.width != size.width || f1.height != size.height || f2.width != size.width ||
      f2.height != size.height || f1.dim != f2.dim || f1.empty()) {
    throw Error("estimateBackgroundFlow: feature maps must match the image size");
  }
  if (!foreground.empty() && (foreground.size() != size || foreground.type() != CV_8UC1)) {
    throw Error("estimateBackgroundFlow: foreground must be an image-sized CV_8U mask");
  }
  const cv::Mat g1 = toGrey8(image1), g2 = toGrey8(image2);
  BackgroundFlowResult r;
  const cv::Mat background =
      foreground.empty() ? cv::Mat(size, CV_8U, cv::Scalar(255)) : cv::Mat(foreground == 0);
  r.background_pixels = cv::countNonZero(background);
  auto emptyOutputs = [&]() {
    r.omega_sgm = cv::Mat(size, CV_32F, cv::Scalar(kNaN));
    r.omega_extrapolated = r.omega_sgm.clone();
    r.omega_dense = r.omega_sgm.clone();
    const FlowField none(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
    r.flow_sgm = none;
    r.flow_extrapolated = FlowField(none.flow.clone(), none.valid.clone());
    r.flow_dense = FlowField(none.flow.clone(), none.valid.clone());
  };
  emptyOutputs();
  if (r.background_pixels == 0) {
    r.status_text = "failed: no background pixel";
    return r;
  }

  // ---- 1. SIFT on the background, F (and E)
  const bool have_prior = prior_F && prior_F->allFinite() && prior_F->norm() > 0;
  BackgroundGeometry geo =
      estimateBackgroundGeometry(g1, g2, foreground, K, intrinsics_known, o,
                                 have_prior ? prior_F : nullptr, sift_source, sift_cache);
  const std::vector<cv::Point2f>& p1 = geo.p1;
  const std::vector<cv::Point2f>& p2 = geo.p2;
  r.sift_matches = static_cast<int>(p1.size());
  r.fit = geo.fit;
  r.has_essential = geo.has_essential;
  r.essential = geo.essential;
  r.seconds.matching = geo.seconds;

  const bool e_ok = r.has_essential && r.essential.ok();
  bool use_e = e_ok && o.geometry == BackgroundFlowOptions::Geometry::kEssential;
  if (e_ok && r.fit.ok() && o.geometry == BackgroundFlowOptions::Geometry::kBestOnMatches &&
      check_matches) {
    const Eigen::Matrix3d F_e = fundamentalFromEssential(r.essential.E, K, K);
    const CheckScores c = scoreOnMatches(*check_matches, foreground, r.fit.F, F_e,
                                         o.check_max_matches, o.check_truncation_px);
    r.check_matches = c.n;
    if (c.n > 0) {
      r.check_median_F_px = c.comparison.median_a_px;
      r.check_median_E_px = c.comparison.median_b_px;
      r.check_truncated = c.comparison.truncated;
      if (c.comparison.truncated) {
        r.check_truncated_F_px = std::sqrt(c.comparison.score_a);
        r.check_truncated_E_px = std::sqrt(c.comparison.score_b);
      }
    }
    use_e = c.n > 0 && c.comparison.b_better;
  }
  r.used_essential = use_e;
  // The prior stands in for a failed SIFT estimate (before the homography: a prior with a
  // translation says there is depth to estimate).
  const bool use_prior = !r.fit.ok() && !use_e && have_prior;
  if (have_prior) {
    r.prior_use = use_prior ? EgoPriorUse::kFallback
                            : (r.fit.from_prior && !use_e ? EgoPriorUse::kSelected
                                                          : EgoPriorUse::kRankedLower);
  }
  if (!r.fit.ok() && !use_e && !use_prior) {
    if (r.fit.status == FitStatus::Degenerate && p1.size() >= 4) {
      // No translation (or none measurable): one homography maps the background.
      std::vector<uchar> inl;
      const cv::Mat Hcv =
          cv::findHomography(p1, p2, cv::RANSAC, o.fundamental.homography_threshold_px, inl);
      if (!Hcv.empty()) {
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) r.homography(i, j) = Hcv.at<double>(i, j);
        r.status = BackgroundStatus::kDegenerate;
        r.status_text = "degenerate: " + r.fit.reason +
                        "; background flow from the homography of " +
                        std::to_string(cv::countNonZero(inl)) + "/" + std::to_string(p1.size()) +
                        " SIFT matches (no translation to estimate "
                        "depth from)";
        r.flow_sgm = homographyFlow(r.homography, background);
        r.flow_extrapolated = r.flow_sgm;
        r.flow_dense = r.flow_sgm;
        return r;
      }
    }
    r.status = BackgroundStatus::kFailed;
    r.status_text = std::string("failed: F ") + toString(r.fit.status) + ": " + r.fit.reason;
    return r;
  }
  std::vector<uint8_t> prior_inliers;
  if (use_prior) {
    // The SIFT matches within the inlier threshold of the prior's lines set the omega range.
    std::vector<Eigen::Vector2d> a, b;
    for (size_t i = 0; i < p1.size(); ++i) {
      a.emplace_back(p1[i].x, p1[i].y);
      b.emplace_back(p2[i].x, p2[i].y);
    }
    const double thr2 = o.fundamental.inlier_threshold_px * o.fundamental.inlier_threshold_px;
    for (double e : squaredEpipolarErrors(*prior_F, a, b)) prior_inliers.push_back(e <= thr2);
  }
  const std::vector<uint8_t>& inliers =
      use_e ? r.essential.inliers : (use_prior ? prior_inliers : r.fit.inliers);
  r.F_used = use_e ? fundamentalFromEssential(r.essential.E, K, K)
                   : (use_prior ? Eigen::Matrix3d(*prior_F / prior_F->norm()) : r.fit.F);

  // ---- 2. lines through the epipole, omega labels
  auto t0 = Clock::now();
  const EpipolarLineField field(r.F_used, size, K, background);
  r.epipole_at_infinity = field.epipoleAtInfinity();
  r.epipole = field.epipole();
  r.rotation = field.rotation().w;
  if (r.epipole_at_infinity) {
    r.status = BackgroundStatus::kFailed;
    r.status_text =
        "failed: the background epipole is at infinity (motion parallel to the "
        "image plane), the vz-ratio is undefined";
    return r;
  }
  r.delta = deltaMap(field, size);
  // With instance masks the objects are not part of the background: the label frame's `auto`
  // and the depth-edge margin depend on it.
  const bool with_masks = !foreground.empty() && cv::countNonZero(foreground) > 0;
  // Labels h with g = h * n(p) (LabelFrame); the search's per-pixel scale delta * n.
  r.label_frame = o.label_frame != BackgroundFlowOptions::LabelFrame::kAuto
                      ? o.label_frame
                      : (with_masks ? BackgroundFlowOptions::LabelFrame::kPlanesThroughEpipole
                                    : BackgroundFlowOptions::LabelFrame::kBoth);
  const cv::Mat norm1 = labelNormalisation(field, size, background, r.label_frame, o);
  std::vector<double> g_fwd, h_fwd;
  for (size_t i = 0; i < p1.size(); ++i) {
    if (!inliers[i]) continue;
    const Eigen::Vector2d a(p1[i].x, p1[i].y), b(p2[i].x, p2[i].y);
    // Near the epipole g = d / delta is mostly the matches' noise: the range uses matches at
    // least range_min_delta_px away from it.
    const double da = field.delta(a);
    if (da < o.range_min_delta_px) continue;
    g_fwd.push_back(field.disparity(a, b) / da);
    h_fwd.push_back(g_fwd.back() / valueAt(norm1, a));
  }
  if (g_fwd.empty()) {
    r.status = BackgroundStatus::kFailed;
    r.status_text = "failed: no SIFT inlier farther than range_min_delta_px from the epipole";
    return r;
  }
  const bool two = r.label_frame == BackgroundFlowOptions::LabelFrame::kBoth;
  const std::vector<float> steps =
      omegaSteps(h_fwd, sampleValues(r.delta.mul(norm1), background, 4), o, &r.reference_delta);
  // kBoth: the plain vz-ratio labels as a second family.
  const std::vector<float> plain_steps =
      two ? omegaSteps(g_fwd, sampleValues(r.delta, background, 4), o, nullptr)
          : std::vector<float>();
  for (const auto* family : {&steps, &plain_steps})
    for (float g : *family) r.omega_labels.push_back(g / (1 + g));
  {
    double n_max = 1;
    cv::minMaxLoc(norm1, nullptr, &n_max, nullptr, nullptr, background);
    // kMinG as in omegaSteps, which holds the labels there only for n <= 1.
    double lo = std::max(steps.front() * (steps.front() < 0 ? n_max : 1.0), kMinG);
    double hi = std::max(steps.back() * (steps.back() > 0 ? n_max : 1.0), lo);
    if (two) {
      lo = std::min<double>(lo, plain_steps.front());
      hi = std::max<double>(hi, plain_steps.back());
    }
    r.omega_min = static_cast<float>(lo / (1 + lo));
    r.omega_max = static_cast<float>(hi / (1 + hi));
  }
  if (on_geometry) on_geometry(r.F_used);

  // ---- 3. SGM over omega, forward and backward, LR check
  const cv::Rect roi = cv::boundingRect(background);
  // Two families: labels [0, steps.size()) scale delta * n, the plain ones after them delta.
  // Call before the first family's scale is normalised: the plain family keeps delta.
  const auto withPlainFamily = [](EpipolarSearch& s, const std::vector<float>& plain) {
    if (plain.empty()) return;
    s.second_scale = s.scale.clone();
    s.second_from = s.labels();
    s.steps.insert(s.steps.end(), plain.begin(), plain.end());
  };
  EpipolarSearch search = makeEpipolarSearch(field, roi, background(roi), steps, true);
  withPlainFamily(search, plain_steps);
  search.scale = search.scale.mul(norm1(roi));
  auto make_backward = [&](const cv::Mat& mask2) {
    const EpipolarLineField back(r.F_used.transpose(), size, K, mask2);
    const cv::Rect roi2 = cv::boundingRect(mask2);
    if (back.epipoleAtInfinity()) {
      std::vector<float> d;
      for (size_t i = 0; i < p1.size(); ++i) {
        if (!inliers[i]) continue;
        d.push_back(static_cast<float>(
            back.disparity(Eigen::Vector2d(p2[i].x, p2[i].y), Eigen::Vector2d(p1[i].x, p1[i].y))));
      }
      std::sort(d.begin(), d.end());
      return makeEpipolarSearch(back, roi2, mask2(roi2),
                                disparitySteps(d.front() - 12.f, d.back() + 12.f, o.max_labels),
                                false);
    }
    const cv::Mat norm2 = labelNormalisation(back, size, mask2, r.label_frame, o);
    std::vector<double> gb, deltas, gb_plain, deltas_plain;
    for (size_t i = 0; i < p1.size(); ++i) {
      if (!inliers[i]) continue;
      const Eigen::Vector2d a(p2[i].x, p2[i].y), b(p1[i].x, p1[i].y);
      const double da = back.delta(a);
      if (da < o.range_min_delta_px) continue;
      gb_plain.push_back(back.disparity(a, b) / da);
      gb.push_back(gb_plain.back() / valueAt(norm2, a));
    }
    for (int y = 0; y < size.height; y += 4) {
      for (int x = 0; x < size.width; x += 4) {
        if (!mask2.at<uchar>(y, x)) continue;
        deltas_plain.push_back(back.delta(Eigen::Vector2d(x, y)));
        deltas.push_back(deltas_plain.back() * norm2.at<float>(y, x));
      }
    }
    if (deltas.empty()) deltas = deltas_plain = {r.reference_delta};
    if (gb.empty()) gb = gb_plain = {0.0};
    EpipolarSearch s2 =
        makeEpipolarSearch(back, roi2, mask2(roi2), omegaSteps(gb, deltas, o, nullptr), true);
    if (two) withPlainFamily(s2, omegaSteps(gb_plain, deltas_plain, o, nullptr));
    s2.scale = s2.scale.mul(norm2(roi2));
    return s2;
  };
  const BidirectionalSgmResult both = sgmWithLeftRightCheck(
      f1, f2, search, make_backward, o.cost, o.sgm, o.lr_tolerance_px, o.backward_dilation_px);
  r.sgm_valid = both.sgm_valid;
  r.lr_kept = both.stats.kept();
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      const float l = both.kept.at<float>(y, x);
      if (!(l >= 0) || !search.mask.at<uchar>(y, x)) continue;
      // The plain family's labels have n = 1.
      const bool plain = search.inSecondFamily(l);
      const double g =
          std::max(plain ? gOfLabel(plain_steps, std::max(l - search.second_from, 0.f))
                         : gOfLabel(steps, std::min(l, static_cast<float>(steps.size() - 1))) *
                               norm1.at<float>(y + roi.y, x + roi.x),
                   kMinG);
      r.omega_sgm.at<float>(y + roi.y, x + roi.x) = static_cast<float>(g / (1 + g));
    }
  }
  {
    cv::Mat near = cv::Mat::zeros(size, CV_8U);
    if (o.sgm_foreground_margin_px > 0 && !foreground.empty()) {
      const int side = 2 * o.sgm_foreground_margin_px + 1;
      cv::dilate(foreground != 0, near,
                 cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(side, side)));
    }
    const int b = std::min({o.sgm_border_margin_px, size.width / 2, size.height / 2});
    if (b > 0) {
      near.rowRange(0, b).setTo(255);
      near.rowRange(size.height - b, size.height).setTo(255);
      near.colRange(0, b).setTo(255);
      near.colRange(size.width - b, size.width).setTo(255);
    }
    near &= background;
    near &= r.omega_sgm == r.omega_sgm;  // matched
    r.margin_dropped = cv::countNonZero(near);
    r.omega_sgm.setTo(kNaN, near);
  }
  if (o.sgm_depth_edge_margin_px > 0 && with_masks) {
    const cv::Mat edge =
        nearSideOfDepthEdges(r.omega_sgm, o.sgm_depth_edge_margin_px, o.sgm_depth_edge_ratio);
    r.depth_edge_dropped = cv::countNonZero(edge);
    r.omega_sgm.setTo(kNaN, edge);
  }
  r.flow_sgm = flowFromOmega(field, r.omega_sgm);
  r.seconds.sgm = since(t0);
  std::ostringstream text;
  if (use_prior) {
    text << "ok: F of the ego-motion prior (SIFT F " << toString(r.fit.status) << ": "
         << r.fit.reason << "), "
         << std::count(prior_inliers.begin(), prior_inliers.end(), uint8_t{1}) << "/" << p1.size()
         << " SIFT matches on its lines; epipole (";
  } else {
    text << "ok: " << (use_e ? "E" : "F")
         << (use_e && !intrinsics_known ? " (assumed intrinsics)" : "")
         << (r.fit.from_prior && !use_e ? " (prior ranked best)" : "")
         << (r.check_matches > 0 ? checkText(r) : std::string()) << " from "
         << (use_e ? r.essential.num_inliers : r.fit.num_inliers) << "/" << p1.size()
         << " SIFT matches; epipole (";
  }
  text << r.epipole.x() << ", " << r.epipole.y() << "); " << search.labels() << " "
       << (r.label_frame == BackgroundFlowOptions::LabelFrame::kOmega
               ? "omega"
               : (two ? "plane-normalised + omega" : "plane-normalised"))
       << " labels, omega [" << r.omega_min << ", " << r.omega_max << "] (delta_ref "
       << r.reference_delta << " px); SGM " << r.sgm_valid << ", LR kept " << r.lr_kept << "/"
       << r.background_pixels;
  if (r.margin_dropped > 0) {
    text << ", " << r.margin_dropped << " of them dropped within " << o.sgm_foreground_margin_px
         << " px of the foreground or " << o.sgm_border_margin_px << " px of the border";
  }
  if (r.depth_edge_dropped > 0) {
    text << ", " << r.depth_edge_dropped << " on the near side of depth edges";
  }
  r.status = BackgroundStatus::kOk;
  r.status_text = text.str();
  if (!o.run_extrapolation) return r;

  // ---- 4. extrapolation along the lines through the epipole (image 1's: p's line holds the
  // segment p -> o)
  t0 = Clock::now();
  const Eigen::Vector3d e1 = epipoles(r.F_used).e1;
  const Eigen::Vector2d epipole1 =
      e1.z() > 1e-12 ? Eigen::Vector2d(e1.head<2>() / e1.z()) : r.epipole;
  ExtrapolationOptions eo;
  eo.samples = o.extrapolation_samples;
  eo.min_samples = o.extrapolation_min_samples;
  eo.min_spread_px = o.extrapolation_min_spread_px;
  eo.model = o.extrapolation_model;
  eo.both_sides = o.extrapolation_both_sides;
  eo.stop_at_foreground = o.extrapolation_stop_at_foreground;
  eo.omega_min = r.omega_min;
  eo.omega_max = r.omega_max;
  r.omega_extrapolated =
      extrapolateOmega(r.omega_sgm, r.delta, background, epipole1, eo, &r.extrapolated);
  r.flow_extrapolated = flowFromOmega(field, r.omega_extrapolated);
  r.seconds.extrapolation = since(t0);
  r.status_text += "; extrapolated " + std::to_string(r.extrapolated);
  if (!o.run_slanted_planes) return r;

  // ---- 5. slanted planes
  t0 = Clock::now();
  std::vector<double> g_sorted = g_fwd;
  const double depth_sign = percentile(g_sorted, 0.5) >= 0 ? 1.0 : -1.0;
  const cv::Mat measured = r.omega_sgm == r.omega_sgm;  // not NaN
  const SlantedPlaneResult planes = fitSlantedPlanes(image1, r.omega_extrapolated, measured,
                                                     r.delta, background, depth_sign, o.planes);
  r.omega_dense = planes.omega.clone();
  // ---- 6. the ground's bound (see BackgroundFlowOptions::ground_bound_factor)
  // Only where epipole1 is image 1's own epipole (not its fallback, image 2's).
  if (o.ground_bound_factor > 0 && with_masks && e1.z() > 1e-12) {
    const double ey = epipole1.y();
    const int offset =
        std::max(1, static_cast<int>(std::lround(o.ground_horizon_margin * size.height)));
    if (ey >= 0 && ey < size.height) {
      r.ground_slope = groundSlope(r.omega_sgm, background, ey, depth_sign, offset);
      if (r.ground_slope > 0) {
        r.ground = o.ground_plane_fit ? fitGroundPlane(r.omega_sgm, background, epipole1,
                                                       depth_sign, offset, r.ground_slope)
                                      : GroundPlane::fromSlope(r.ground_slope, ey);
        r.ground_raised = raiseToGround(r.omega_dense, background, ey, depth_sign, r.ground,
                                        o.ground_bound_factor, offset);
      }
    }
  }
  // Planes may leave the label range where they extrapolate; keep omega < 1. (An ordered
  // compare rather than cv::min, whose vectorised form turns NaN into the bound.)
  r.omega_dense.setTo(r.omega_max, r.omega_dense > r.omega_max);
  r.omega_dense.setTo(kNaN, background == 0);
  r.superpixels = planes.labels;
  r.plane_stats = planes.stats;
  r.flow_dense = flowFromOmega(field, r.omega_dense);
  r.seconds.slanted_planes = since(t0);
  std::ostringstream t2;
  t2 << "; planes: " << planes.stats.superpixels << " superpixels, " << planes.stats.coplanar
     << " coplanar / " << planes.stats.hinge << " hinge / " << planes.stats.occlusion
     << " occlusion boundaries";
  if (r.ground_raised > 0) {
    t2 << "; ground slope " << r.ground_slope << ", plane (" << r.ground.a << ", " << r.ground.b
       << ", " << r.ground.c << "), " << r.ground_raised << " pixels raised to it";
  }
  r.status_text += t2.str();
  return r;
}

}  // namespace semantic_flow
