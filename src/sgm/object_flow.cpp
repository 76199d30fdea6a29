#include "semantic_flow/sgm/object_flow.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <sstream>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/percentile.h"
#include "semantic_flow/sgm/bidirectional_sgm.h"

namespace semantic_flow {
namespace {

// The object's semi-dense flow is the network's confident matches inside its mask.
void useNetworkMatches(ObjectFlowResult& r, const cv::Mat& mask, const FlowField& confident,
                       const std::string& why) {
  r.status = ObjectFlowStatus::kFallback;
  r.status_text = "fallback: " + why;
  r.flow = FlowField(confident.flow.clone(), cv::Mat::zeros(mask.size(), CV_8U));
  confident.valid.copyTo(r.flow.valid, mask);
  r.lr_kept = cv::countNonZero(r.flow.valid);
}

// The background's F scored on the object's matches as estimateFundamental scores its winner
// (symmetric epipolar distance, inliers within the threshold, median squared error over all).
// Ok when at least `min_matches` matches and `min_inlier_ratio` of them are inliers; no
// refinement (the object's matches would pull it towards their noise).
EpipolarFit scoreBackgroundF(const Eigen::Matrix3d& F, const std::vector<cv::Point2f>& p1,
                             const std::vector<cv::Point2f>& p2, const FundamentalOptions& fo,
                             int min_matches, double min_inlier_ratio) {
  EpipolarFit fit;
  fit.F = F;
  fit.num_matches = static_cast<int>(p1.size());
  fit.inliers.assign(p1.size(), 0);
  if (p1.empty()) return fit;
  std::vector<Eigen::Vector2d> a(p1.size()), b(p2.size());
  for (size_t i = 0; i < p1.size(); ++i) {
    a[i] = Eigen::Vector2d(p1[i].x, p1[i].y);
    b[i] = Eigen::Vector2d(p2[i].x, p2[i].y);
  }
  std::vector<double> err = squaredEpipolarErrors(F, a, b);
  const double thr2 = fo.inlier_threshold_px * fo.inlier_threshold_px;
  double sum = 0;
  for (size_t i = 0; i < err.size(); ++i) {
    fit.truncated_cost += std::min(err[i], thr2);
    if (err[i] > thr2) continue;
    fit.inliers[i] = 1;
    ++fit.num_inliers;
    sum += err[i];
  }
  fit.inlier_rms_px = fit.num_inliers ? std::sqrt(sum / fit.num_inliers) : 0;
  std::nth_element(err.begin(), err.begin() + static_cast<std::ptrdiff_t>(err.size() / 2),
                   err.end());
  fit.median_sq_error = err[err.size() / 2];
  const bool enough = fit.num_matches >= min_matches && fit.num_inliers >= min_matches;
  if (enough && fit.num_inliers >= min_inlier_ratio * fit.num_matches) {
    fit.status = FitStatus::Ok;
  } else {
    fit.status = enough ? FitStatus::BadFit : FitStatus::TooFewMatches;
    std::ostringstream s;
    s << "background F: " << fit.num_inliers << " of " << fit.num_matches << " matches within "
      << fo.inlier_threshold_px << " px";
    fit.reason = s.str();
  }
  return fit;
}

// One label family's steps from the inlier matches' values along their lines: disparities in
// pixels (`scale` empty), or with a per-pixel scale (roi-sized, over the `mask` pixels: delta_p,
// or delta_p times the wall normalisation) disparities divided by it. Range: the percentiles of
// ObjectFlowOptions widened by the margin (in pixels at the object's median scale); spacing 1 px
// at the object's pixel of the largest scale. lo/hi come back in pixels (at the median scale)
// for the status text.
std::vector<float> labelSteps(const std::vector<float>& values, const cv::Mat& scale,
                              const cv::Mat& mask, const ObjectFlowOptions& o, float* lo_px,
                              float* hi_px) {
  float unit_max = 1.f, unit_median = 1.f;  // pixels per label value
  if (!scale.empty()) {
    std::vector<float> deltas;
    for (int y = 0; y < mask.rows; ++y) {
      for (int x = 0; x < mask.cols; ++x) {
        if (mask.at<uchar>(y, x)) deltas.push_back(scale.at<float>(y, x));
      }
    }
    if (!deltas.empty()) {
      unit_max = std::max(1.f, *std::max_element(deltas.begin(), deltas.end()));
      unit_median = std::max(1.f, percentile(deltas, 0.5));
    }
  }
  const float lo = percentile(values, o.disparity_percentile) * unit_median - o.disparity_margin_px;
  const float hi =
      percentile(values, 1.0 - o.disparity_percentile) * unit_median + o.disparity_margin_px;
  *lo_px = lo;
  *hi_px = hi;
  // disparitySteps spaces 1 px in its own units: pixels at the farthest pixel.
  const float to_far = unit_max / unit_median;
  std::vector<float> steps = disparitySteps(lo * to_far, hi * to_far, o.max_labels);
  for (float& v : steps) v /= unit_max;
  return steps;
}

// ObjectFlowOptions::label_frame kWalls / kBoth: max(|u|, min_offset) over the search's roi, (u, v)
// the de-rotated pixel's offset from the epipole (the search's origin minus its epipole).
cv::Mat wallNormalisation(const EpipolarSearch& s, double min_offset) {
  cv::Mat n(s.roi.size(), CV_32F);
  for (int y = 0; y < s.roi.height; ++y)
    for (int x = 0; x < s.roi.width; ++x) {
      const double u = s.origin.at<cv::Vec2f>(y, x)[0] - s.epipole.x;
      n.at<float>(y, x) = static_cast<float>(std::max(std::abs(u), min_offset));
    }
  return n;
}

// Whether the search's pixels lie on both sides of the vertical through the epipole (de-rotated
// coordinates): then the camera looks at the object's back or front, and its sides, if any, are
// seen edge-on (ObjectFlowOptions::label_frame).
bool straddlesEpipole(const EpipolarSearch& s) {
  bool left = false, right = false;
  for (int y = 0; y < s.roi.height && !(left && right); ++y) {
    for (int x = 0; x < s.roi.width; ++x) {
      if (!s.mask.at<uchar>(y, x)) continue;
      const double u = s.origin.at<cv::Vec2f>(y, x)[0] - s.epipole.x;
      left |= u < 0;
      right |= u > 0;
    }
  }
  return left && right;
}

// The value of roi-sized `m` at image pixel p (nearest, clamped to the roi).
float atRoi(const cv::Mat& m, const cv::Rect& roi, const Eigen::Vector2d& p) {
  const int x = std::clamp(static_cast<int>(std::lround(p.x())) - roi.x, 0, roi.width - 1);
  const int y = std::clamp(static_cast<int>(std::lround(p.y())) - roi.y, 0, roi.height - 1);
  return m.at<float>(y, x);
}

// The labels of `s` (its scale: delta, or empty for plain disparities) from the inlier matches'
// values g at their image-1 positions `at`: as they are (`norm` empty), wall-normalised (g / norm,
// s.scale becomes delta * norm), or both as two label families (kBoth). lo/hi: the first
// family's range for the status text.
void setLabels(EpipolarSearch& s, const std::vector<float>& g,
               const std::vector<Eigen::Vector2d>& at, const cv::Mat& norm, bool both,
               const ObjectFlowOptions& o, float* lo, float* hi) {
  if (norm.empty()) {
    s.steps = labelSteps(g, s.scale, s.mask, o, lo, hi);
    return;
  }
  std::vector<float> h(g.size());
  for (size_t i = 0; i < g.size(); ++i) h[i] = g[i] / atRoi(norm, s.roi, at[i]);
  const cv::Mat wall_scale = s.scale.mul(norm);
  if (!both) {
    s.scale = wall_scale;
    s.steps = labelSteps(h, s.scale, s.mask, o, lo, hi);
    return;
  }
  s.steps = labelSteps(g, s.scale, s.mask, o, lo, hi);
  float lo2 = 0, hi2 = 0;
  const std::vector<float> walls = labelSteps(h, wall_scale, s.mask, o, &lo2, &hi2);
  s.second_from = static_cast<int>(s.steps.size());
  s.steps.insert(s.steps.end(), walls.begin(), walls.end());
  s.second_scale = wall_scale;
}

// The object's F from its confident matches p1 -> p2: the 8-point fit, the 5-point E as its
// rescue, the background's F when it explains them (ObjectFlowOptions), into r.fit and the
// flags that say which.
void fitObjectF(const std::vector<cv::Point2f>& p1, const std::vector<cv::Point2f>& p2,
                const Eigen::Matrix3d& K, const Eigen::Matrix3d& background_F,
                const ObjectFlowOptions& o, bool intrinsics_known, ObjectFlowResult& r) {
  r.fit = estimateFundamental(p1, p2, o.fundamental);
  // The 8-point F is undetermined when the matches are (nearly) coplanar -- one side of a car --
  // while Nister's 5-point essential matrix is not: with calibrated intrinsics it rescues such
  // objects before they fall back (measured with sf_object_bench on the validation scenes).
  // Only as a rescue: when both fit, the free F's lower median wins the comparison anyway.
  if (!r.fit.ok() && o.essential_hypothesis &&
      (intrinsics_known || o.essential_with_assumed_intrinsics)) {
    FundamentalOptions eo = o.fundamental;
    eo.homography_inlier_fraction = 0;  // a plane does not make E degenerate
    const EssentialFit e = estimateEssential(p1, p2, K, eo);
    if (e.ok()) {
      r.fit = e;  // its EpipolarFit part: F = K^-T E K^-1, inliers, residuals, status
      r.essential_F = true;
    }
  }
  if (o.background_hypothesis && background_F.allFinite() && background_F.norm() > 0) {
    EpipolarFit bg =
        scoreBackgroundF(background_F, p1, p2, o.fundamental, std::max(8, o.min_background_matches),
                         o.background_min_inlier_ratio);
    bool take = bg.ok() && (!r.fit.ok() || bg.median_sq_error <= r.fit.median_sq_error);
    if (!take && bg.ok() && o.held_out_selection) {
      take = heldOutPrefersBackground(background_F, p1, p2, o.fundamental, o.held_out_margin);
      r.held_out_background = take;
    }
    // background_last_resort: a BadFit has enough inliers, too small a share of them.
    if (!take && !r.fit.ok() && o.background_last_resort && bg.status == FitStatus::BadFit) {
      bg.reason =
          std::string("own F ") + toString(r.fit.status) + ": " + r.fit.reason + "; " + bg.reason;
      take = true;
      r.last_resort_background = true;
    }
    if (take) {
      r.fit = std::move(bg);
      r.background_F = true;
    } else if (!r.fit.ok()) {
      r.fit.reason += "; " + bg.reason;
    }
  }
}

}  // namespace

const char* toString(ObjectLabelFrame f) {
  switch (f) {
    case ObjectLabelFrame::kDelta:
      return "delta";
    case ObjectLabelFrame::kWalls:
      return "walls";
    case ObjectLabelFrame::kBoth:
      return "both";
  }
  return "?";
}

ObjectLabelFrame parseObjectLabelFrame(const std::string& s) {
  if (s == "delta") return ObjectLabelFrame::kDelta;
  if (s == "walls") return ObjectLabelFrame::kWalls;
  if (s == "both") return ObjectLabelFrame::kBoth;
  throw Error("object labels must be delta, walls or both (got '" + s + "')");
}

const char* toString(ObjectFlowStatus s) {
  switch (s) {
    case ObjectFlowStatus::kOk:
      return "ok";
    case ObjectFlowStatus::kFallback:
      return "fallback";
    case ObjectFlowStatus::kEmpty:
      return "empty";
  }
  return "?";
}

std::vector<float> disparitySteps(float lo, float hi, int max_labels) {
  if (!(hi >= lo) || max_labels < 2) throw Error("disparitySteps: bad range or label count");
  const int n1 = static_cast<int>(std::floor(hi - lo)) + 1;
  const int n = std::clamp(n1, 2, max_labels);
  std::vector<float> steps(n);
  const float step = n1 <= max_labels ? 1.f : (hi - lo) / (n - 1);
  for (int i = 0; i < n; ++i) steps[i] = lo + step * i;
  return steps;
}

bool heldOutPrefersBackground(const Eigen::Matrix3d& background_F,
                              const std::vector<cv::Point2f>& p1,
                              const std::vector<cv::Point2f>& p2, const FundamentalOptions& fo,
                              double margin) {
  if (p1.size() < 2) return false;
  std::vector<cv::Point2f> fit1, fit2, test1, test2;
  for (size_t i = 0; i < p1.size(); ++i) {
    (i % 2 == 0 ? fit1 : test1).push_back(p1[i]);
    (i % 2 == 0 ? fit2 : test2).push_back(p2[i]);
  }
  const EpipolarFit half = estimateFundamental(fit1, fit2, fo);
  if (!half.ok()) return true;
  // scoreBackgroundF's truncated_cost is the MSAC score of a fixed F on the given matches.
  auto msac = [&](const Eigen::Matrix3d& F) {
    return scoreBackgroundF(F, test1, test2, fo, 1, 0.0).truncated_cost;
  };
  // A match costs at most thr^2 in MSAC: the background's F may lose `margin` of the held-out
  // matches' worth to the own F.
  const double thr2 = fo.inlier_threshold_px * fo.inlier_threshold_px;
  return msac(background_F) <= msac(half.F) + margin * static_cast<double>(test1.size()) * thr2;
}

namespace {

// An object's result from its SGM run with the left-right check (estimateObjectFlows): the
// surviving labels as flow, the search and labels for the slanted planes, and the status text.
void addSgmFlow(const BidirectionalSgmResult& both, const EpipolarSearch& search,
                const cv::Rect& roi, bool scaled, bool two, bool walls, float median_g,
                ObjectFlowResult& r) {
  r.sgm_valid = both.sgm_valid;
  const cv::Mat& kept = both.kept;
  const LeftRightStats& stats = both.stats;
  r.lr_kept = stats.kept();
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      const float l = kept.at<float>(y, x);
      if (!(l >= 0) || !search.mask.at<uchar>(y, x)) continue;
      const cv::Point2f q = search.position(x, y, l);
      const int gx = x + roi.x, gy = y + roi.y;
      r.flow.flow.at<cv::Vec2f>(gy, gx) = cv::Vec2f(q.x - gx, q.y - gy);
      r.flow.valid.at<uchar>(gy, gx) = 255;
    }
  }
  if (scaled) {
    r.search = search;
    r.kept_labels = kept.clone();
    r.depth_sign = median_g >= 0 ? 1.0 : -1.0;
  }
  r.status = ObjectFlowStatus::kOk;
  std::ostringstream text;
  text << "ok: " << (r.background_F ? "background " : "") << (r.essential_F ? "essential " : "")
       << (r.held_out_background ? "(held-out matches) " : "")
       << (r.last_resort_background ? "(last resort: " + r.fit.reason + ") " : "") << "F from "
       << r.fit.num_inliers << "/" << r.fit.num_matches << " matches, rms " << r.fit.inlier_rms_px
       << " px; " << search.steps.size()
       << (two ? " delta-scaled + wall-normalised"
               : (walls ? " wall-normalised" : (scaled ? " delta-scaled" : "")))
       << " labels [" << r.disparity_min << ", " << r.disparity_max << "] px; kept " << r.lr_kept
       << "/" << r.sgm_valid << " after LR";
  r.status_text = text.str();
}

}  // namespace

ObjectFlowResult estimateObjectFlow(const FeatureMap& f1, const FeatureMap& f2, const cv::Mat& mask,
                                    const FlowField& confident, const Eigen::Matrix3d& K,
                                    int instance_id, const ObjectFlowOptions& o,
                                    const ObjectFlowInputs& in) {
  return std::move(estimateObjectFlows(f1, f2, mask, confident, K, instance_id, o, in,
                                       {o.cost.alternative_level_exponent})
                       .front());
}

std::vector<ObjectFlowResult> estimateObjectFlows(const FeatureMap& f1, const FeatureMap& f2,
                                                  const cv::Mat& mask, const FlowField& confident,
                                                  const Eigen::Matrix3d& K, int instance_id,
                                                  const ObjectFlowOptions& o,
                                                  const ObjectFlowInputs& in,
                                                  const std::vector<float>& rules) {
  const Eigen::Matrix3d& background_F = in.background_F;
  const auto t0 = std::chrono::steady_clock::now();
  const cv::Size size(f1.width, f1.height);
  if (mask.size() != size || mask.type() != CV_8UC1 || confident.size() != size ||
      f2.width != f1.width || f2.height != f1.height) {
    throw Error("estimateObjectFlow: mask, matches and features must share the image size");
  }
  if (rules.empty()) throw Error("estimateObjectFlows: no scale rules");
  ObjectFlowResult r;
  r.instance_id = instance_id;
  r.pixels = cv::countNonZero(mask);
  r.flow = FlowField(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  // Every rule's result is this one until the costs differ: an empty mask or a fallback (no
  // cost changes those) is the same for all rules.
  auto finish = [&]() {
    r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::vector<ObjectFlowResult> same(rules.size(), r);
    for (size_t v = 1; v < same.size(); ++v) {  // own buffers
      same[v].flow = FlowField(r.flow.flow.clone(), r.flow.valid.clone());
    }
    return same;
  };
  if (r.pixels == 0) {
    r.status_text = "empty mask";
    return finish();
  }

  std::vector<cv::Point2f> p1, p2;
  for (int y = 0; y < size.height; ++y) {
    const uchar* m = mask.ptr<uchar>(y);
    const uchar* v = confident.valid.ptr<uchar>(y);
    const cv::Vec2f* f = confident.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < size.width; ++x) {
      if (!m[x] || !v[x] || !std::isfinite(f[x][0])) continue;
      p1.emplace_back(static_cast<float>(x), static_cast<float>(y));
      p2.emplace_back(x + f[x][0], y + f[x][1]);
    }
  }
  r.confident_matches = static_cast<int>(p1.size());
  fitObjectF(p1, p2, K, background_F, o, in.intrinsics_known, r);
  if (!r.fit.ok() && !r.last_resort_background) {
    useNetworkMatches(r, mask, confident,
                      std::string(toString(r.fit.status)) + ": " + r.fit.reason);
    return finish();
  }

  const EpipolarLineField field(r.fit.F, size, K, mask);
  r.epipole_at_infinity = field.epipoleAtInfinity();
  r.epipole = field.epipole();
  // Forward: image 1 -> image 2 over the object's bounding box.
  const cv::Rect roi = cv::boundingRect(mask);
  auto inlier_pairs = [&](auto&& fn) {
    for (size_t i = 0; i < p1.size(); ++i) {
      if (r.fit.inliers[i])
        fn(Eigen::Vector2d(p1[i].x, p1[i].y), Eigen::Vector2d(p2[i].x, p2[i].y));
    }
  };
  const bool scaled = o.scaled_labels && !field.epipoleAtInfinity();
  EpipolarSearch search = makeEpipolarSearch(field, roi, mask(roi), {0.f}, scaled);
  const bool walls =
      scaled && o.label_frame != ObjectLabelFrame::kDelta && !straddlesEpipole(search);
  const bool two = walls && o.label_frame == ObjectLabelFrame::kBoth;
  const double min_offset = std::max(1.0, o.wall_min_offset_width * size.width);
  if (walls && !two) r.delta = search.scale.clone();  // kBoth keeps delta as the scale
  float median_g = 0;  // the inliers' median g: its sign says expansion / contraction
  {
    std::vector<float> g_fwd;
    std::vector<Eigen::Vector2d> at;
    inlier_pairs([&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
      const double g = field.disparity(a, b) / (scaled ? field.delta(a) : 1.0);
      if (!std::isfinite(g)) return;  // a match on the epipole: no line, no scale
      g_fwd.push_back(static_cast<float>(g));
      at.push_back(a);
    });
    setLabels(search, g_fwd, at, walls ? wallNormalisation(search, min_offset) : cv::Mat(), two, o,
              &r.disparity_min, &r.disparity_max);
    median_g = percentile(g_fwd, 0.5);
  }
  // Backward: image 2 -> image 1 over where the object landed, with the reverse geometry.
  auto make_backward = [&](const cv::Mat& mask2) {
    const EpipolarLineField back(r.fit.F.transpose(), size, K, mask2);
    const bool back_scaled = o.scaled_labels && !back.epipoleAtInfinity();
    const cv::Rect roi2 = cv::boundingRect(mask2);
    EpipolarSearch s2 = makeEpipolarSearch(back, roi2, mask2(roi2), {0.f}, back_scaled);
    std::vector<float> g_bwd;
    std::vector<Eigen::Vector2d> at;
    inlier_pairs([&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
      const double g = back.disparity(b, a) / (back_scaled ? back.delta(b) : 1.0);
      if (!std::isfinite(g)) return;  // as above
      g_bwd.push_back(static_cast<float>(g));
      at.push_back(b);
    });
    float blo = 0, bhi = 0;
    setLabels(s2, g_bwd, at, back_scaled && walls ? wallNormalisation(s2, min_offset) : cv::Mat(),
              two, o, &blo, &bhi);
    return s2;
  };
  const std::vector<BidirectionalSgmResult> runs =
      sgmWithLeftRightCheckRules(f1, f2, search, make_backward, o.cost, rules, o.sgm,
                                 o.lr_tolerance_px, o.backward_dilation_px, in.levels1, in.levels2);
  if (!runs.front().backward_ran) {  // the same for every rule: they share one footprint
    r.status = ObjectFlowStatus::kOk;
    r.status_text = "ok (every SGM match left the image)";
    std::vector<ObjectFlowResult> results = finish();
    for (size_t v = 0; v < runs.size(); ++v) results[v].sgm_valid = runs[v].sgm_valid;
    return results;
  }
  // Up to here the rules share every step; from here each has its own result.
  const ObjectFlowResult common = r;
  std::vector<ObjectFlowResult> results;
  for (const BidirectionalSgmResult& both : runs) {
    r = common;
    r.flow = FlowField(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
    addSgmFlow(both, search, roi, scaled, two, walls, median_g, r);
    results.push_back(std::move(r));
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  for (ObjectFlowResult& x : results) x.seconds = seconds;
  return results;
}

}  // namespace semantic_flow
