#pragma once
// Flow pictures: the Middlebury colour wheel and the KITTI devkit's error image.
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

// BGR CV_8UC3 (for cv::imwrite). Hue = direction, saturation = magnitude / max_flow;
// max_flow <= 0 picks the largest valid magnitude. Invalid pixels are black.
cv::Mat flowToColor(const FlowField& flow, float max_flow = -1.f);

// BGR CV_8UC3 like the KITTI devkit's flow error image: log-scaled colours of
// min(EPE/3, 20*EPE/|gt|) (blue = good ... red = bad), black where there is no ground truth;
// where `dilate_px` > 0 the valid pixels are dilated for visibility of sparse ground truth.
cv::Mat flowErrorImage(const FlowField& gt, const FlowField& estimate, int dilate_px = 1);

}  // namespace semantic_flow
