#pragma once
// KITTI 2015 flow metrics, as the devkit defines them: a pixel with ground truth is an
// outlier when its end-point error is > 3 px AND > 5 % of the ground-truth flow length.
// Counts are pooled over all pixels of a set (not averaged per image). As in the devkit, an
// estimate with holes is first filled (interpolateBackground: each invalid pixel takes the
// value of the nearest valid pixel to its left in the row, rows starting invalid take the first
// valid value; rows with none are filled from the nearest row) and then scored; `density`
// reports the share of ground-truth pixels that had a valid estimate before filling.
#include <string>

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

// True when the pixel is a KITTI Fl outlier (exposed for tests and other stages).
bool isFlOutlier(float du, float dv, float gt_u, float gt_v);

}  // namespace semantic_flow
