#pragma once
// KITTI 2015 flow metrics, as the devkit defines them: a pixel with ground truth is an
// outlier when its end-point error is > 3 px AND > 5 % of the ground-truth flow length.
// Counts are pooled over all pixels of a set (not averaged per image). As in the devkit
// (evaluate_flow.cpp / io_flow.h, FlowImage::interpolateBackground), an estimate with holes is
// first filled and then scored; `density` reports the share of ground-truth pixels that had a
// valid estimate before filling. The devkit's filling, which interpolateBackground() reproduces:
//  1. per row, a run of invalid pixels with valid pixels on both sides (and not starting at
//     column 0) takes the component-wise minimum of those two neighbours' (u, v);
//  2. per row, pixels left of the first valid one copy it, pixels right of the last copy it;
//  3. per column, rows above the first valid row copy it, rows below the last valid row copy it
//     (rows with no valid pixel *between* valid rows are not filled by the devkit: they keep
//     the devkit's invalid value (0, 0) and are scored as zero flow);
// an estimate without any valid pixel is scored as zero flow everywhere.
#include <string>
#include <vector>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

struct FlowErrorCounts {
  long long gt_pixels = 0;   // pixels with ground truth
  long long outliers = 0;    // Fl outliers among them
  double epe_sum = 0.0;      // sum of end-point errors over gt pixels (after filling)
  long long est_pixels = 0;  // gt pixels with a valid estimate
  void add(const FlowErrorCounts& o);
  double fl() const;       // outliers / gt_pixels, in percent; NaN when no gt pixel
  double epe() const;      // mean EPE, NaN when empty
  double density() const;  // est_pixels / gt_pixels, in percent
};

// One image or a pooled set: all / background / foreground (obj_map > 0).
struct FlowErrorSummary {
  FlowErrorCounts all, bg, fg;
  void add(const FlowErrorSummary& o);
};

// Scores `estimate` against `gt`. `obj_map` (CV_8U or CV_16U, may be empty) splits fg/bg; when
// empty every pixel is background-and-all, fg stays empty. Throws on size mismatch.
FlowErrorSummary evaluateFlow(const FlowField& gt, const FlowField& estimate,
                              const cv::Mat& obj_map = cv::Mat());

// The same scoring split by a per-pixel label (CV_8U, e.g. the pipeline's FlowSource map):
// element i pools the ground-truth pixels labelled i (labels >= the vector's size grow it).
// The estimate is filled as in evaluateFlow, so the counts add up to evaluateFlow's `all`.
std::vector<FlowErrorCounts> evaluateFlowByLabel(const FlowField& gt, const FlowField& estimate,
                                                 const cv::Mat& labels);

// The devkit's hole filling (steps above). Returns a field that is valid wherever the devkit's
// filled field is valid; remaining holes (see step 3) are set to (0, 0) and stay invalid.
// Invalid input pixels are treated as (0, 0), their stored values are ignored.
FlowField interpolateBackground(const FlowField& estimate);

// True when the pixel is a KITTI Fl outlier (exposed for tests and other stages). Evaluated in
// float exactly as the devkit (f_dist > 3.0 && f_dist / f_mag > 0.05 with float f_dist, f_mag),
// so the tie EPE = 5 % of |gt| counts as an outlier (0.05f > 0.05), and |gt| = 0 with EPE > 3 is
// one (x / 0 = inf).
bool isFlOutlier(float du, float dv, float gt_u, float gt_v);

}  // namespace semantic_flow
