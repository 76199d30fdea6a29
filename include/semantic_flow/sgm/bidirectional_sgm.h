#pragma once
// Forward + backward SGM along epipolar lines and the left-right consistency check, for any
// pair of EpipolarSearch parameterisations (the per-object stage searches disparities, the
// background stage vz-ratio bins; both call this so the two stages treat the check the same).
//
// The backward search is built by the caller from the forward result's footprint in image 2
// (where the forward winners landed, dilated), because only the caller knows its own reverse
// parameterisation (label range, F^T, region of the rotational fit).
#include <functional>
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/matcher/feature_map.h"
#include "semantic_flow/sgm/epipolar_cost_volume.h"
#include "semantic_flow/sgm/sgm_kernel.h"

namespace semantic_flow {

struct BidirectionalSgmResult {
  SgmResult forward;   // over forward.roi
  SgmResult backward;  // over the backward search's roi (empty when no backward search ran)
  cv::Mat kept;        // CV_32F forward labels (roi-sized) after the LR check, < 0 = rejected
  LeftRightStats stats;
  int sgm_valid = 0;          // forward pixels with an SGM label
  bool backward_ran = false;  // false: every forward match left image 2 (kept is all invalid)
  double seconds_forward = 0, seconds_backward = 0, seconds_check = 0;
};

// Where the forward winners (SgmResult::subpixel, roi-sized, < 0 = none) land in image 2 of
// `size2`: CV_8U, 255 at the rounded positions, dilated by `dilation_px` (an ellipse).
cv::Mat forwardFootprint(const EpipolarSearch& forward, const cv::Mat& labels, cv::Size size2,
                         int dilation_px);

// Runs SGM on `forward` (features1 -> features2), builds the backward search with
// `make_backward(footprint)` (footprint: forwardFootprint of the forward winners), runs SGM on
// it (features2 -> features1) and keeps the forward labels whose round trip is within
// `lr_tolerance_px`. `make_backward` is not called when the footprint is empty.
// `levels1` / `levels2`: shrunk-image features of frame 1 / 2 for scale-adaptive costs (see
// buildEpipolarCostVolume; both directions use them), or empty.
BidirectionalSgmResult sgmWithLeftRightCheck(
    const FeatureMap& features1, const FeatureMap& features2, const EpipolarSearch& forward,
    const std::function<EpipolarSearch(const cv::Mat& footprint2)>& make_backward,
    const EpipolarCostOptions& cost, const SgmParams& sgm, float lr_tolerance_px,
    int backward_dilation_px, const std::vector<ScaledFeatures>& levels1 = {},
    const std::vector<ScaledFeatures>& levels2 = {});

// The same for several cost rules at once (EpipolarCostOptions::alternative_level_exponent =
// rules[r] for result r; the other cost options are shared): the forward and the backward scores
// are computed once for all rules (buildEpipolarCostVolumes): the one backward search (its
// line geometry and labels from make_backward) covers the union of the rules' forward
// footprints, while each rule's backward costs are aggregated and its SGM runs over its own
// footprint. With one rule this is sgmWithLeftRightCheck. Every result's seconds are those of
// the shared steps (all rules together).
std::vector<BidirectionalSgmResult> sgmWithLeftRightCheckRules(
    const FeatureMap& features1, const FeatureMap& features2, const EpipolarSearch& forward,
    const std::function<EpipolarSearch(const cv::Mat& footprint2)>& make_backward,
    const EpipolarCostOptions& cost, const std::vector<float>& rules, const SgmParams& sgm,
    float lr_tolerance_px, int backward_dilation_px,
    const std::vector<ScaledFeatures>& levels1 = {},
    const std::vector<ScaledFeatures>& levels2 = {});

}  // namespace semantic_flow
