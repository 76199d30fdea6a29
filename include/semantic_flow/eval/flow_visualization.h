#pragma once
// Flow pictures: the Middlebury colour wheel and the KITTI devkit's error image.
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

// BGR CV_8UC3 (for cv::imwrite). Hue = direction, saturation = magnitude / max_flow;
// max_flow <= 0 picks the largest valid magnitude. Invalid pixels are black.
cv::Mat flowToColor(const FlowField& flow, float max_flow = -1.f);

// The Middlebury colour of one flow vector already divided by max_flow (BGR, as flowToColor).
// Magnitudes above 1 are drawn at 75 % brightness, as in Middlebury's computeColor.
cv::Vec3b flowVectorColor(float u, float v);

// BGR CV_8UC3 like the KITTI devkit's flow error image: log-scaled colours of
// min(EPE/3, 20*EPE/|gt|) (blue = good ... red = bad), black where there is no ground truth;
// where `dilate_px` > 0 the valid pixels are dilated for visibility of sparse ground truth
// (the devkit paints a 3x3 block per pixel, i.e. dilate_px = 1). As in the devkit the estimate
// is first filled with interpolateBackground() (flow_metrics.h). Throws on a size mismatch.
cv::Mat flowErrorImage(const FlowField& gt, const FlowField& estimate, int dilate_px = 1);
// The devkit's two-ground-truth form: colours from `gt_occ`, halved in brightness where
// `gt_noc` has no ground truth (occluded pixels).
cv::Mat flowErrorImage(const FlowField& gt_occ, const FlowField& gt_noc, const FlowField& estimate,
                       int dilate_px = 1);

}  // namespace semantic_flow
