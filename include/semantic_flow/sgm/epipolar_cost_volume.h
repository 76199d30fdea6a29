#pragma once
// Matching costs along epipolar lines, for the generic SGM kernel (sgm_kernel.h).
//
// Each pixel p of image A searches image B along its own line: label k sits at
//     position(p, k) = origin(p) + scale(p) * steps[k] * direction(p)
// The per-object stage uses scale = 1 and steps = disparities in pixels; the background stage
// uses scale = delta_p = |q - o'| and steps = omega_k / (1 - omega_k) (vz-ratio bins), so both
// fill the same volume (epipolar_lines.h has the geometry).
//
// Cost = the network's matching score with the paper's cost aggregation (section 3.3: 4
// iterations of a 5x5 window average, here over the label slices of the line search, restricted
// to the search's own pixels so a car's costs do not bleed into the road), turned into SGM cost
// units per pixel: cost_k = cost_per_logit * (max_j s_j - s_k), clamped. The network is trained
// with a softmax over its dot products, so a difference of one in score is a factor e in match
// probability; with the default 8 units per score unit, the paper's P1 = 32 lets a one-label
// step happen when it gains a factor e^4, and P2 = 256 asks a factor e^32 for a jump. The
// paper does not give its cost units; 8 was chosen on the validation scenes (sf_object_bench
// and sf_background_bench on the first 8 / 4 pairs of the training data's validation split):
// background Fl-bg occ at 1242x375 32: 18.49 %, 12: 17.25, 8: 16.95, 4: 16.65 (sf_run --scale
// 0.5, 8 pairs: 32: 21.51, 16: 21.12, 8: 21.15, 4: 21.27); objects (delta-scaled labels, dense
// Fl-fg) 32: 28.65, 16: 27.62, 8: 25.34, 4: 26.01, 2: 27.05. Per-pixel scores are noisy on
// texture-less and specular surfaces, which are smooth in depth.
// Scores at sub-pixel positions are the bilinear interpolation of the four integer neighbours'
// dot products (equal to the dot product with bilinearly interpolated features).
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/matcher/feature_map.h"
#include "semantic_flow/sgm/sgm_kernel.h"

namespace semantic_flow {

struct EpipolarSearch {
  cv::Rect roi;  // the pixels of image A the search covers (image-A coordinates)
  // The epipole of image B (pixels) when it is finite: the centre of the lines' expansion.
  bool has_epipole = false;
  cv::Point2f epipole;
  cv::Mat mask;              // CV_8U, roi size: pixels taking part
  cv::Mat origin;            // CV_32FC2, roi size: q(p) in image-B coordinates
  cv::Mat direction;         // CV_32FC2, roi size: unit search direction
  cv::Mat scale;             // CV_32F, roi size; empty = 1 everywhere
  std::vector<float> steps;  // label k -> scale(p) * steps[k] pixels along the line
  // A second label family (two parameterisations for SGM to choose between per pixel): labels
  // k >= second_from mean second_scale(p) * steps[k] pixels instead. second_scale: CV_32F, roi
  // size, or empty (one family; second_from is then ignored). Sub-pixel labels interpolate
  // within a family only. The SGM kernel sees one chain of labels, so the last label of the
  // first family and the first of the second are one P1 step apart: both are ends of their
  // ranges, rarely the neighbours' winners.
  cv::Mat second_scale;
  int second_from = 0;

  int labels() const { return static_cast<int>(steps.size()); }
  bool twoFamilies() const { return !second_scale.empty() && second_from > 0; }
  // Whether a (sub-pixel) label belongs to the second family: it rounds to one of its labels.
  bool inSecondFamily(float label) const {
    return twoFamilies() && label >= static_cast<float>(second_from) - 0.5f;
  }
  // The per-pixel scale of integer label k at roi pixel (x, y).
  float scaleOf(int x, int y, int k) const {
    if (twoFamilies() && k >= second_from) return second_scale.at<float>(y, x);
    return scale.empty() ? 1.f : scale.at<float>(y, x);
  }
  // Disparity in pixels of a (sub-pixel) label at roi pixel (x, y); labels between two steps
  // interpolate linearly.
  float disparity(int x, int y, float label) const;
  // Image-B position of a (sub-pixel) label at roi pixel (x, y).
  cv::Point2f position(int x, int y, float label) const;
  // How much the image around roi pixel (x, y) is magnified from image A to image B when the
  // label is right: |position - o'| / |origin - o'| (o' the epipole) -- for a translation and a
  // fronto-parallel surface exactly the scale change 1 / (1 - vz-ratio); 1 without a finite
  // epipole (motion parallel to the image plane does not change the scale).
  float expansion(int x, int y, float label) const;
};

// Features of one image computed on a resized copy, for matching across a scale change: the
// image was resized by 1 / scale (scale > 1 shrinks it) before the features were computed.
struct ScaledFeatures {
  double scale = 1.0;
  const FeatureMap* features = nullptr;  // not owned
};

// A search over the pixels of `mask_roi` (roi-sized CV_8U) of `roi` with the line geometry of
// `field`; with `scale_by_delta` the per-pixel scale is delta_p (vz-ratio steps).
EpipolarSearch makeEpipolarSearch(const EpipolarLineField& field, const cv::Rect& roi,
                                  const cv::Mat& mask_roi, std::vector<float> steps,
                                  bool scale_by_delta);

struct EpipolarCostOptions {
  int aggregation_iterations = 4;  // paper: 4
  int aggregation_window = 5;      // paper: 5x5
  float cost_per_score = 8.f;      // SGM cost units per unit of network score (see header)
  int max_cost = 1023;             // clamp; the kernel needs paths * (max_cost + P2) <= 65535
  // Labels whose position leaves image B get this cost (no evidence either way: the SGM
  // smoothness decides, and the left-right check then rejects pixels that leave the view).
  int out_of_view_cost = 256;
  // Scores from int8 copies of the features (AVX-512 VNNI; matcher/quantized_features.h)
  // instead of fp32: several times faster, costs within about one unit.
  bool int8 = true;
  // With scale-adaptive levels (below): 0 scores each label on the copy nearest to its
  // expansion e only; a > 0 also scores it on the copy nearest to e^a and keeps the better of
  // the two (not in the paper). The side of a parked car seen at a grazing angle stretches
  // along the epipolar line by about e^2 and across it by e, the back of a car ahead by e both
  // ways, so no single copy suits every surface; FlowPipeline runs the objects with several
  // such rules and keeps, per object, the flow that image 2 confirms best (flow_selection.h).
  float alternative_level_exponent = 0.f;
};

// Buffers of aggregateScores, kept between calls (one per thread).
struct ScoreAggregationScratch {
  cv::Mat values, row_sums, sums, inv_count;
};

// The paper's cost aggregation (section 3.3) on one label's scores: `iterations` times the mean
// over a window x window neighbourhood (cv::boxFilter's anchor) of the pixels that have a score
// (finite, inside `mask`); pixels without one keep theirs (NaN). Throws Error on a slice that
// is not CV_32F or a mask that is not CV_8U of its size.
void aggregateScores(cv::Mat& slice, const cv::Mat& mask, int iterations, int window,
                     ScoreAggregationScratch& scratch);

// Costs of `search` between features of image A and image B (full-image feature maps).
// Throws Error when the search does not fit the feature maps or has no labels.
//
// Scale-adaptive matching (optional; not in the paper): objects close to the camera grow by
// 20-50 % from one frame to the next, and the network's fixed-size patches then no longer look
// alike (measured with sf_object_bench). With `levels_a` / `levels_b` (features of shrunk copies
// of image A / B, scales > 1), each label's score compares patches at about the same physical
// size: a label magnifying by e = expansion() > 1 compares A's full-size feature with B's
// level whose scale is nearest to e (in log scale; full size when none is nearer), a label with
// e < 1 compares A's level nearest to 1 / e with B's full-size feature. Empty lists give the
// plain costs.
CostVolume buildEpipolarCostVolume(const FeatureMap& features_a, const FeatureMap& features_b,
                                   const EpipolarSearch& search,
                                   const EpipolarCostOptions& options = EpipolarCostOptions(),
                                   const std::vector<ScaledFeatures>& levels_a = {},
                                   const std::vector<ScaledFeatures>& levels_b = {});

// buildEpipolarCostVolume for several rules at once: volume r equals the one built with
// options.alternative_level_exponent = rules[r]. Each label's score on each pair of copies is
// computed once for all the rules that read it (they share the copies nearest to the label's
// expansion), so three rules cost about twice one, not three times (FlowPipeline's scale rules).
// The rules' score slices are held together while they are scored: memory grows with the
// number of rules. `rule_masks` (optional; one per rule, roi-sized CV_8U within search.mask):
// volume r is then the one of the same search restricted to rule_masks[r] (its aggregation
// window sees those pixels only; the others keep the out-of-view cost), so that rules whose
// searches differ only in their pixels share the scores. Throws Error as
// buildEpipolarCostVolume does, on an empty rule list and on bad masks.
std::vector<CostVolume> buildEpipolarCostVolumes(
    const FeatureMap& features_a, const FeatureMap& features_b, const EpipolarSearch& search,
    const EpipolarCostOptions& options, const std::vector<float>& rules,
    const std::vector<ScaledFeatures>& levels_a = {},
    const std::vector<ScaledFeatures>& levels_b = {}, const std::vector<cv::Mat>& rule_masks = {});

}  // namespace semantic_flow
